"""A minimal monocular visual odometry from OpenCV parts: the peer ``vsplam bench run`` times
vsplam against on the same frames.

FAST corners tracked frame to frame by pyramidal Lucas-Kanade; a two-view start (essential
matrix by RANSAC, ``recoverPose``, triangulation) once the median corner has moved
``VoConfig.init_parallax_px``; then each frame's pose from ``solvePnPRansac`` against the
triangulated points, and new points triangulated between the last keyframe and the current
frame whenever fewer than ``VoConfig.min_tracked`` tracked corners have one. No map, no
bundle adjustment, no relocalisation: when a pose fails the odometry stops (it is a cost
peer, not a competitor). Poses are T_world_cam of the first frame's camera, at an arbitrary
scale.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.log.access import image_topic, iter_images, read_camera
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.poses import invert_transform, make_transform
from vsplam.datasets.trajectory import Trajectory


@dataclass(frozen=True)
class VoConfig:
    """Attributes:
    fast_threshold: FAST's intensity threshold.
    max_corners: strongest corners kept at each detection.
    lk_window: Lucas-Kanade window (pixels); lk_levels: its pyramid levels.
    init_parallax_px: median corner motion from the first frame that starts the odometry.
    min_tracked: fewer PnP inliers than this make a keyframe once the corners have moved
        ``init_parallax_px`` from the last one (triangulate the tracked corners without a
        point, detect new corners).
    ransac_px: reprojection threshold of the essential matrix and of the PnP RANSAC.
    min_parallax_deg: a corner is triangulated only where its two rays are this far apart.
    """

    fast_threshold: int = 20
    max_corners: int = 600
    lk_window: int = 21
    lk_levels: int = 3
    init_parallax_px: float = 20.0
    min_tracked: int = 150
    ransac_px: float = 2.0
    min_parallax_deg: float = 1.0


@dataclass
class VoResult:
    """Per-frame cost and the poses of the odometry run."""

    frames: int = 0
    tracked: int = 0
    frame_ms: list[float] = field(default_factory=list)  # per frame run, decode excluded
    trajectory: Trajectory | None = None
    stopped: str = ""  # where and why the odometry stopped early ("" if it did not)

    @property
    def ms_per_frame(self) -> float:
        return float(np.sum(self.frame_ms) / max(self.frames, 1))


class _Odometry:
    def __init__(self, camera: CameraModel, config: VoConfig):
        self.c = config
        self.K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1.0]])
        self.dist = np.zeros(5) if camera.distortion == "none" else np.array(camera.coeffs)
        self.fast = cv2.FastFeatureDetector_create(config.fast_threshold)
        self.lk = dict(
            winSize=(config.lk_window, config.lk_window),
            maxLevel=config.lk_levels,
            criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
        )
        self.prev: np.ndarray | None = None
        self.uv = np.zeros((0, 2), np.float32)  # tracked corners in the previous frame
        self.xyz = np.zeros((0, 3))  # their 3-D points (NaN: none yet)
        self.key_uv = np.zeros((0, 2), np.float32)  # the same corners in the keyframe
        self.key_T_cw: np.ndarray | None = None  # keyframe pose (None: not started)
        self.T_cw: np.ndarray | None = None

    def _keyframe(self, gray: np.ndarray) -> None:
        """Keep the tracked corners, add fresh ones away from them (up to ``max_corners``
        in all); the current frame is the keyframe."""
        mask = np.full(gray.shape, 255, np.uint8)
        for u, v in self.uv.astype(int):
            cv2.circle(mask, (int(u), int(v)), 8, 0, -1)
        kps = sorted(self.fast.detect(gray, mask), key=lambda k: -k.response)
        kps = kps[: max(self.c.max_corners - len(self.uv), 0)]
        new = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        self.uv = np.concatenate([self.uv, new])
        self.xyz = np.concatenate([self.xyz, np.full((len(new), 3), np.nan)])
        self.key_uv = self.uv.copy()
        self.key_T_cw = self.T_cw

    def _triangulate(self, sel: np.ndarray, T1: np.ndarray, T2: np.ndarray, uv1, uv2) -> None:
        """3-D points of corners ``sel`` from views T1, T2 (T_cw); kept where in front of both."""
        n1 = cv2.undistortPoints(uv1.reshape(-1, 1, 2), self.K, self.dist).reshape(-1, 2)
        n2 = cv2.undistortPoints(uv2.reshape(-1, 1, 2), self.K, self.dist).reshape(-1, 2)
        X = cv2.triangulatePoints(T1[:3], T2[:3], n1.T, n2.T)
        X = (X[:3] / X[3]).T
        z1 = X @ T1[:3, :3].T + T1[:3, 3]
        z2 = X @ T2[:3, :3].T + T2[:3, 3]
        c1, c2 = invert_transform(T1)[:3, 3], invert_transform(T2)[:3, 3]
        r1, r2 = X - c1, X - c2
        cos = (r1 * r2).sum(1) / np.maximum(
            np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1), 1e-12
        )
        ok = (
            (z1[:, 2] > 0)
            & (z2[:, 2] > 0)
            & np.isfinite(X).all(1)
            & (cos < np.cos(np.radians(self.c.min_parallax_deg)))
        )
        self.xyz[sel[ok]] = X[ok]

    def step(self, gray: np.ndarray) -> tuple[np.ndarray | None, str]:
        """The frame's T_cw (None before the start), and why the odometry stops ("" if not)."""
        if self.prev is None:  # the first frame: corners, and wait for parallax
            self.prev = gray
            self._keyframe(gray)
            return None, ""
        uv, st, _ = cv2.calcOpticalFlowPyrLK(self.prev, gray, self.uv, None, **self.lk)
        keep = st.ravel() == 1
        self.prev = gray
        self.uv, self.xyz, self.key_uv = uv[keep], self.xyz[keep], self.key_uv[keep]
        if len(self.uv) < 8:
            return None, "fewer than 8 corners tracked"
        if self.key_T_cw is None:  # not started: wait for parallax, then two views
            if np.median(np.linalg.norm(self.uv - self.key_uv, axis=1)) < self.c.init_parallax_px:
                return None, ""
            E, inl = cv2.findEssentialMat(
                self.key_uv, self.uv, self.K, cv2.RANSAC, 0.999, self.c.ransac_px
            )
            if E is None or E.shape != (3, 3):
                return None, ""
            n_e = int((inl.ravel() > 0).sum())
            n, R, t, inl = cv2.recoverPose(E, self.key_uv, self.uv, self.K, mask=inl)
            if n < max(self.c.min_tracked // 2, n_e // 2):  # mostly rotation: wait
                return None, ""
            T1, T2 = np.eye(4), make_transform(R, t.ravel())
            sel = np.flatnonzero(inl.ravel() > 0)
            self._triangulate(sel, T1, T2, self.key_uv[sel], self.uv[sel])
            self.key_T_cw, self.T_cw = T1, T2
            self._keyframe(gray)
            return self.T_cw, ""
        has = np.isfinite(self.xyz).all(1)
        if has.sum() < 6:
            return None, "fewer than 6 tracked corners with a 3-D point"
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            self.xyz[has],
            self.uv[has],
            self.K,
            self.dist,
            reprojectionError=self.c.ransac_px,
            iterationsCount=100,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
        if not ok or inl is None or len(inl) < 6:
            return None, "solvePnPRansac found no pose"
        self.T_cw = make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
        outl = np.flatnonzero(has)[np.setdiff1d(np.arange(has.sum()), inl.ravel())]
        self.xyz[outl] = np.nan
        moved = np.median(np.linalg.norm(self.uv - self.key_uv, axis=1))
        if len(inl) < self.c.min_tracked and moved >= self.c.init_parallax_px:
            # few points left and a baseline from the keyframe: triangulate, new keyframe
            sel = np.flatnonzero(~np.isfinite(self.xyz).all(1))
            self._triangulate(sel, self.key_T_cw, self.T_cw, self.key_uv[sel], self.uv[sel])
            self._keyframe(gray)
        return self.T_cw, ""


def opencv_odometry(
    log: str | Path, config: VoConfig | None = None, max_frames: int | None = None
) -> VoResult:
    """Run the OpenCV odometry over the images of ``log`` (per-frame time excludes the
    decode, which :mod:`vsplam.tools.bench_run` times on its own)."""
    config = config or VoConfig()
    out = VoResult()
    t_ns, poses = [], []
    with LogReader(log) as reader:
        vo = _Odometry(read_camera(reader), config)
        for i, frame in enumerate(iter_images(reader, image_topic(reader))):
            if max_frames is not None and i >= max_frames:
                break
            gray = frame.decode(gray=True)
            t0 = time.perf_counter()
            T_cw, why = vo.step(gray)
            out.frame_ms.append((time.perf_counter() - t0) * 1e3)
            out.frames += 1
            if why:
                out.stopped = f"frame {i}: {why}"
                break
            if T_cw is not None:
                out.tracked += 1
                t_ns.append(frame.t_ns)
                poses.append(invert_transform(T_cw))
    if poses:
        out.trajectory = Trajectory(np.array(t_ns), np.array(poses))
    return out
