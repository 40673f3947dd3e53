"""Camera pose refinement from 2D-3D matches with pycolmap (Ceres, robust Cauchy loss).
pycolmap puts pixel (0, 0) at the corner of the first pixel: +0.5 here."""

from __future__ import annotations

import numpy as np
import pycolmap

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.exporters import colmap_camera


def _rigid(T_cw: np.ndarray) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(np.ascontiguousarray(T_cw[:3, :4]))


def _matrix(rigid: pycolmap.Rigid3d) -> np.ndarray:
    T = np.eye(4)
    T[:3, :4] = rigid.matrix()
    return T


class PoseSolver:
    """Robust pose refinement (Cauchy loss of scale ``loss_scale_px``, at most ``iterations``
    iterations), and RANSAC pose estimation seeded with ``seed`` (the refinement has no
    randomness)."""

    def __init__(
        self,
        camera: CameraModel,
        loss_scale_px: float,
        iterations: int,
        seed: int | None = None,
    ):
        self.camera = colmap_camera(camera)
        self.seed = 0 if seed is None else seed
        self.refine_options = pycolmap.AbsolutePoseRefinementOptions()
        self.refine_options.loss_function_scale = loss_scale_px
        self.refine_options.max_num_iterations = iterations

    def refine(self, T_cw: np.ndarray, uv: np.ndarray, X: np.ndarray) -> np.ndarray | None:
        """Robustly refined T_cw (4, 4) from level-0 pixels (N, 2) of world points (N, 3)."""
        if len(uv) < 4:
            return None
        res = pycolmap.refine_absolute_pose(
            _rigid(T_cw), uv + 0.5, X, np.ones(len(uv), bool), self.camera, self.refine_options
        )
        return None if res is None else _matrix(res["cam_from_world"])

    def estimate(
        self, uv: np.ndarray, X: np.ndarray, max_error_px: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """T_cw (4, 4) and its inlier mask (N,) by LO-RANSAC and refinement (pycolmap) from
        level-0 pixels (N, 2) of world points (N, 3); seeded, so reruns agree. None: no pose."""
        if len(uv) < 4:
            return None
        options = pycolmap.AbsolutePoseEstimationOptions()
        options.ransac.max_error = max_error_px
        options.ransac.random_seed = self.seed
        res = pycolmap.estimate_and_refine_absolute_pose(
            np.ascontiguousarray(uv + 0.5, float),
            np.ascontiguousarray(X, float),
            self.camera,
            options,
            self.refine_options,
        )
        if res is None:
            return None
        return _matrix(res["cam_from_world"]), np.asarray(res["inlier_mask"], bool)
