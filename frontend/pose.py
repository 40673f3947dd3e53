"""Camera pose from 2D-3D matches with pycolmap (Ceres, robust Cauchy loss; LO-RANSAC for
relocalisation). pycolmap puts pixel (0, 0) at the corner of the first pixel: +0.5 here."""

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
    def __init__(self, camera: CameraModel, loss_scale_px: float, iterations: int, seed: int):
        self.camera = colmap_camera(camera)
        self.refine_options = pycolmap.AbsolutePoseRefinementOptions()
        self.refine_options.loss_function_scale = loss_scale_px
        self.refine_options.max_num_iterations = iterations
        self.estimate_options = pycolmap.AbsolutePoseEstimationOptions()
        self.estimate_options.ransac.random_seed = seed
        self.estimate_options.ransac.max_error = 4.0

    def refine(self, T_cw: np.ndarray, uv: np.ndarray, X: np.ndarray) -> np.ndarray | None:
        """Robustly refined T_cw (4, 4) from level-0 pixels (N, 2) of world points (N, 3)."""
        if len(uv) < 4:
            return None
        res = pycolmap.refine_absolute_pose(
            _rigid(T_cw), uv + 0.5, X, np.ones(len(uv), bool), self.camera, self.refine_options
        )
        return None if res is None else _matrix(res["cam_from_world"])

    def estimate(self, uv: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(T_cw, inlier mask) by P3P LO-RANSAC and refinement, or None."""
        if len(uv) < 6:
            return None
        res = pycolmap.estimate_and_refine_absolute_pose(
            uv + 0.5, X, self.camera, self.estimate_options, self.refine_options
        )
        if res is None:
            return None
        return _matrix(res["cam_from_world"]), np.asarray(res["inlier_mask"], bool).ravel()
