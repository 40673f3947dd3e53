"""Automatic two-view map initialisation (no user input).

Corners of a reference frame are tracked frame to frame with pyramidal Lucas-Kanade
(OpenCV, forward-backward checked). Once their median image motion is large enough,
pycolmap's two-view estimator chooses between homography and essential matrix (LO-RANSAC)
and gives the relative pose; the inliers are triangulated and the map is scaled to a median
depth of 1. Pure rotations (pycolmap's "panoramic" configuration), too few inliers and too
little triangulation angle are refused, as is a pair pycolmap classifies without a relative
pose; tracking goes on until an attempt succeeds (or the reference is replaced by a newer
frame).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.exporters import colmap_camera
from vsplam.frontend.config import InitConfig
from vsplam.frontend.features import grid_select, shi_tomasi
from vsplam.frontend.geometry import triangulate

log = logging.getLogger(__name__)

_LK = {
    "winSize": (21, 21),
    "maxLevel": 3,
    "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
}


@dataclass(frozen=True)
class InitResult:
    """A successful initialisation: camera poses (T_cw) of the reference and current frame,
    triangulated points (N, 3) in the reference camera frame (median depth 1), and their
    pixels in both frames."""

    T_cw_ref: np.ndarray
    T_cw_cur: np.ndarray
    X: np.ndarray
    uv_ref: np.ndarray
    uv_cur: np.ndarray
    median_angle_deg: float
    model: str


class Initializer:
    def __init__(self, camera: CameraModel, config: InitConfig, seed: int):
        self.camera = camera
        self.config = config
        self.colmap_camera = colmap_camera(camera)
        self.options = pycolmap.TwoViewGeometryOptions()
        self.options.compute_relative_pose = True
        self.options.ransac.random_seed = seed
        self.options.ransac.max_error = config.ransac_max_error_px
        self.ref_image: np.ndarray | None = None
        self.ref_index = -1
        self.last_reason = ""

    def set_camera(self, camera: CameraModel) -> None:
        """Initialise with ``camera`` from now on (a refined calibration)."""
        self.camera = camera
        self.colmap_camera = colmap_camera(camera)

    def reset(self, gray: np.ndarray, index: int, corners: np.ndarray | None = None) -> None:
        """Make this frame the reference. ``corners`` (M, 2) are its level-0 FAST corners:
        map points are centred on FAST corners, where the tracker searches for them."""
        c = self.config
        if corners is None or len(corners) == 0:
            pts = cv2.goodFeaturesToTrack(
                gray, c.max_corners, 0.01, c.min_corner_distance, blockSize=3
            )
            corners = np.zeros((0, 2)) if pts is None else pts.reshape(-1, 2).astype(np.float64)
        else:
            scores = shi_tomasi(gray, corners)
            keep = grid_select(corners, scores, c.min_corner_distance, c.max_corners)
            corners = corners[keep][scores[keep] > 0.0]
        self.ref_image = gray
        self.ref_index = index
        self.ref_uv = corners.astype(np.float64)
        self.cur_uv = self.ref_uv.copy()
        self.prev = gray

    def track(
        self, gray: np.ndarray, index: int, corners: np.ndarray | None = None
    ) -> InitResult | None:
        """Track the reference corners into ``gray``; try to initialise when there is parallax."""
        if (
            self.ref_image is None
            or index - self.ref_index > self.config.max_frames
            or len(self.cur_uv) < self.config.min_tracks
        ):
            self.reset(gray, index, corners)
            return None
        p0 = self.cur_uv.astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self.prev, gray, p0, None, **_LK)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self.prev, p1, None, **_LK)
        fb = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        ok = (
            (st.ravel() == 1)
            & (st2.ravel() == 1)
            & (fb < 1.0)
            & self.camera.in_image(p1.reshape(-1, 2), 4)
        )
        self.ref_uv, self.cur_uv = self.ref_uv[ok], p1.reshape(-1, 2).astype(np.float64)[ok]
        self.prev = gray
        if len(self.cur_uv) < self.config.min_tracks:
            self.last_reason = f"only {len(self.cur_uv)} tracks"
            return None
        if (
            np.median(np.linalg.norm(self.cur_uv - self.ref_uv, axis=1))
            < self.config.min_parallax_px
        ):
            self.last_reason = "not enough parallax yet"
            return None
        return self._attempt()

    def _attempt(self) -> InitResult | None:
        c = self.config
        n = len(self.ref_uv)
        matches = np.c_[np.arange(n), np.arange(n)].astype(np.uint32)
        geom = pycolmap.estimate_two_view_geometry(
            self.colmap_camera,
            self.ref_uv + 0.5,
            self.colmap_camera,
            self.cur_uv + 0.5,
            matches,
            self.options,
        )
        names = pycolmap.TwoViewGeometryConfiguration
        config = names(int(geom.config))
        if config in (
            names.PANORAMIC,
            names.PLANAR_OR_PANORAMIC,
            names.DEGENERATE,
            names.UNDEFINED,
        ):
            self.last_reason = f"degenerate two-view geometry ({config.name}, e.g. pure rotation)"
            return None
        if getattr(geom, "cam2_from_cam1", None) is None:
            # pycolmap can classify a pair (e.g. PLANAR) without recovering a relative pose
            self.last_reason = f"no relative pose from this pair ({config.name})"
            return None
        inl = (
            np.asarray(geom.inlier_matches)[:, 0] if len(geom.inlier_matches) else np.zeros(0, int)
        )
        if len(inl) < c.min_inliers:
            self.last_reason = f"only {len(inl)} inliers"
            return None
        T_cur = np.eye(4)
        T_cur[:3, :4] = geom.cam2_from_cam1.matrix()
        X, angle, err = triangulate(
            self.camera, np.eye(4), T_cur, self.ref_uv[inl], self.cur_uv[inl]
        )
        good = (angle >= c.min_point_angle_deg) & (err <= c.max_reprojection_px)
        if good.sum() < c.min_inliers:
            self.last_reason = f"only {good.sum()} well-triangulated points"
            return None
        med_angle = float(np.median(angle[good]))
        if med_angle < c.min_triangulation_deg:
            self.last_reason = f"median triangulation angle {med_angle:.2f} deg too small"
            return None
        X = X[good]
        scale = 1.0 / float(np.median(X[:, 2]))
        T_cur[:3, 3] *= scale
        model = "homography" if config == names.PLANAR else "essential"
        log.info("initialised from %d points (%s, median angle %.1f deg)", len(X), model, med_angle)
        return InitResult(
            np.eye(4),
            T_cur,
            X * scale,
            self.ref_uv[inl][good],
            self.cur_uv[inl][good],
            med_angle,
            model,
        )
