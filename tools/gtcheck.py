"""``vsplam gtcheck``: is a log's ground truth consistent with its own images and depth?

A check of the reference, not of a run. For every depth image of a log (7-Scenes, the
simulator) the colour image taken with it is aligned to the colour image ``gap`` frames later
by direct photometric alignment: the depth image gives metric 3D points for the colour image's
textured pixels; scipy's robust least squares finds the 6-DoF relative pose and an affine
brightness change that best warp one image into the other (coarse to fine, from several
starts). The fitted translation is a metric motion measured from the raw sensors alone,
independent of the ground-truth trajectory and of any SLAM run. Summed over windows of frames,
its ratio to the ground truth's translations shows where the ground truth's local scale departs
from what the images support; a run's translations (scaled by its Sim(3) alignment to the
ground truth) can be checked the same way.

Frames: poses are T_world_cam; a relative pose T_b_a maps points of camera a into camera b.
The depth camera may sit beside the colour camera: ``depth_offset`` is the colour camera's
centre in the depth camera's frame (rotation taken as identity), used to look up each colour
pixel's depth and, when the ground truth belongs to the depth camera (7-Scenes), to move it to
the colour camera.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import atomic_path
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import (
    decode_depth,
    depth_scale_m,
    iter_images,
    read_camera,
)
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.metrics import umeyama
from vsplam.datasets.poses import interpolate_poses
from vsplam.datasets.trajectory import Trajectory
from vsplam.tools.evaluate import read_segments, run_segments


@dataclass(frozen=True)
class CheckConfig:
    """How frame pairs are chosen and aligned.

    Attributes:
        gap: the partner of a depth frame is the colour frame this many frames later.
        window: frames per window of the summary (by colour-frame index).
        every: use every ``every``-th depth image (logs with depth at the full frame rate).
        depth_offset: (3,) metres, the colour camera's centre in the depth camera's frame.
        gt_is_depth_camera: the ground-truth poses are the depth camera's (7-Scenes); they are
            moved to the colour camera by ``depth_offset`` before comparing.
        pixel_stride: textured pixels are taken on a grid of this step (level 0 px).
        texture_quantile: keep pixels whose gradient magnitude is above this quantile.
        max_depth_step: a pixel is used only where the depth varies by less than this fraction
            within 5x5 depth pixels (depth edges and their misregistration are skipped).
        blur_px: Gaussian blur sigmas of the coarse-to-fine stages (px).
        huber_grey: Huber threshold of the photometric residual, grey levels.
        length_starts: besides the ground truth's relative pose, start from it with its
            translation scaled by these factors (runs' poses are never starts: the fit is a
            property of the log).
        agree_m: fits from different starts within this translation distance count as one
            optimum; pairs whose fits disagree are reported but left out of the summary.
    """

    gap: int = 5
    window: int = 100
    every: int = 1
    depth_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gt_is_depth_camera: bool = False
    pixel_stride: int = 2
    texture_quantile: float = 0.8
    max_depth_step: float = 0.03
    blur_px: tuple[float, ...] = (4.0, 2.0, 1.0)
    huber_grey: float = 10.0
    length_starts: tuple[float, ...] = (0.75, 1.25)
    agree_m: float = 0.005

    def __post_init__(self) -> None:
        if min(self.gap, self.window, self.every, self.pixel_stride) < 1:
            raise InputError(None, "gap, window, every and pixel stride must be at least 1")
        if len(self.depth_offset) != 3 or not all(math.isfinite(v) for v in self.depth_offset):
            raise InputError(None, f"depth offset must be 3 finite metres, got {self.depth_offset}")
        if not self.blur_px:
            raise InputError(None, "at least one blur stage is needed")


@dataclass(frozen=True)
class PairFit:
    """The photometric fit of one frame pair (frame a has the depth image, b = a + gap).

    Attributes:
        frame_a, frame_b: colour-frame indices.
        t_photo: (3,) metres, fitted translation of T_b_a.
        agree: whether the fits from every start reached the same optimum.
        residual_photo: median |photometric residual| at the fit (grey levels).
        t_ref: reference name -> (3,) translation of its T_b_a (metres; runs scaled).
        residual_ref: reference name -> median |residual| at its pose (brightness refitted).
        points: pixels used.
    """

    frame_a: int
    frame_b: int
    t_photo: np.ndarray
    agree: bool
    residual_photo: float
    t_ref: dict[str, np.ndarray]
    residual_ref: dict[str, float]
    points: int


@dataclass(frozen=True)
class WindowSummary:
    """Pairs whose first frame lies in [start, end) (colour-frame indices) and reach one
    optimum from every start; per reference (``gt`` and each run's name, NaN where it has no
    pair):

    Attributes:
        pairs: pairs summarised.
        ratio: sum of fitted translation lengths over the sum of the reference's (1.0 = the
            reference's local scale agrees with the images).
        residual: median |grey-level residual| at the reference's poses.
        error_mm: median |k t_ref - t_fit| in mm, with k the reference's ratio over the whole
            log (the error of its relative translations once its overall scale is matched).
        residual_fit: median |grey-level residual| at the fitted poses.
    """

    start: int
    end: int
    pairs: int
    ratio: dict[str, float]
    residual: dict[str, float]
    error_mm: dict[str, float]
    residual_fit: float


@dataclass(frozen=True)
class GtCheck:
    """The check of a log's ground truth (and of runs) against its own images and depth.

    Attributes:
        log: the checked log.
        config: how the pairs were chosen and fitted.
        pairs: every fitted pair, by first frame.
        windows: summaries of ``config.window`` frames each.
        overall: the summary of the whole log.
        run_scales: run name -> the Sim(3) scale of its longest segment to the ground truth
            (the factor its translations are multiplied by before comparing).
    """

    log: str
    config: CheckConfig
    pairs: list[PairFit]
    windows: list[WindowSummary]
    overall: WindowSummary
    run_scales: dict[str, float] = field(default_factory=dict)


def textured_points(
    gray: np.ndarray,
    depth: np.ndarray,
    cam: CameraModel,
    depth_cam: CameraModel,
    config: CheckConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Metric 3D points of the textured pixels of a colour image.

    Args:
        gray: (H, W) float32 colour image (grey levels).
        depth: (Hd, Wd) z-depth of the depth camera, metres, 0 = no reading.
    Returns:
        (X (N, 3) points in the colour camera's frame, uv (N, 2) their pixels).
    """
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1)
    g = np.hypot(gx, gy)
    s = config.pixel_stride
    vv, uu = np.mgrid[4 : gray.shape[0] - 4 : s, 4 : gray.shape[1] - 4 : s]
    uu, vv = uu.ravel(), vv.ravel()
    keep = g[vv, uu] > np.quantile(g, config.texture_quantile)
    uv = np.c_[uu[keep], vv[keep]].astype(np.float64)
    rays = np.c_[cam.unproject(uv), np.ones(len(uv))]
    valid = np.where(depth > 0, depth, np.inf)
    dmax = cv2.dilate(np.where(depth > 0, depth, 0.0), np.ones((5, 5)))
    dmin = cv2.erode(valid, np.ones((5, 5)))
    b = np.asarray(config.depth_offset, float)
    z = np.full(len(uv), np.median(depth[depth > 0]) if (depth > 0).any() else 1.0)
    ok = np.zeros(len(uv), bool)
    for _ in range(4):  # the depth along each colour ray, through the offset depth camera
        p, front = depth_cam.project(z[:, None] * rays + b)
        pu = np.round(np.nan_to_num(p[:, 0], nan=-1)).astype(int)
        pv = np.round(np.nan_to_num(p[:, 1], nan=-1)).astype(int)
        inside = front & (pu >= 0) & (pu < depth.shape[1]) & (pv >= 0) & (pv < depth.shape[0])
        pu, pv = np.clip(pu, 0, depth.shape[1] - 1), np.clip(pv, 0, depth.shape[0] - 1)
        d = depth[pv, pu]
        ok = inside & (d > 0) & (dmax[pv, pu] - dmin[pv, pu] < config.max_depth_step * d)
        z = np.where(ok, d - b[2], z)
    return z[ok, None] * rays[ok], uv[ok]


def _warp(
    T_b_a: np.ndarray, X: np.ndarray, img: np.ndarray, cam: CameraModel
) -> tuple[np.ndarray, np.ndarray]:
    """Image ``img`` sampled (bilinear) where points X (N, 3) of camera a land under T_b_a:
    (values (N,), inside (N,) bool)."""
    uv, front = cam.project(X @ T_b_a[:3, :3].T + T_b_a[:3, 3])
    inside = front & cam.in_image(np.nan_to_num(uv, nan=-1e6), border=2.0)
    return _sample(img, np.where(inside[:, None], uv, 0.0)), inside


def _sample(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    uv = uv.astype(np.float32)
    return cv2.remap(img, uv[:, :1], uv[:, 1:], cv2.INTER_LINEAR).ravel()


@dataclass(frozen=True)
class _Stage:
    """One blur level of an image: intensities and their x/y derivatives (per px)."""

    img: np.ndarray
    gx: np.ndarray
    gy: np.ndarray


def _stack(gray: np.ndarray, config: CheckConfig) -> list[_Stage]:
    out = []
    for s in config.blur_px:
        im = cv2.GaussianBlur(gray, (0, 0), s)
        out.append(
            _Stage(im, cv2.Sobel(im, cv2.CV_32F, 1, 0) / 8, cv2.Sobel(im, cv2.CV_32F, 0, 1) / 8)
        )
    return out


class _Photometric:
    """Residuals and Jacobian of warping points Q (N, 3), already in camera b by a starting
    pose, by the increment x = (rotation vector w, translation d, log gain, bias):
    P = Exp(w) Q + d, r = exp(log gain) I_b(pi(P)) + bias - ref, for a pinhole ``cam`` (the
    images are undistorted first). A point that leaves the image gets the constant residual
    ``outside`` (and a zero Jacobian row), so that pushing points out does not lower the cost."""

    def __init__(
        self, Q: np.ndarray, ref: np.ndarray, stage: _Stage, cam: CameraModel, outside: float
    ):
        self.Q, self.ref, self.stage, self.cam = Q, ref, stage, cam
        self.outside = outside  # the residual of a point that leaves the image

    def _at(self, x: np.ndarray):
        P = self.Q @ Rotation.from_rotvec(x[:3]).as_matrix().T + x[3:6]
        uv, front = self.cam.project(P)
        inside = front & self.cam.in_image(np.nan_to_num(uv, nan=-1e6), border=2.0)
        uv = np.where(inside[:, None], uv, 0.0)
        return P, uv, inside

    def residuals(self, x: np.ndarray) -> np.ndarray:
        _, uv, inside = self._at(x)
        val = _sample(self.stage.img, uv)
        return np.where(inside, math.exp(x[6]) * val + x[7] - self.ref, self.outside)

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        P, uv, inside = self._at(x)
        g = math.exp(x[6])
        gu = g * _sample(self.stage.gx, uv) * self.cam.fx
        gv = g * _sample(self.stage.gy, uv) * self.cam.fy
        z = np.where(inside, P[:, 2], 1.0)
        xn, yn = P[:, 0] / z, P[:, 1] / z
        dP = np.c_[gu / z, gv / z, -(gu * xn + gv * yn) / z]  # dr/dP (N, 3)
        W = P - x[3:6]  # dP/dw = -[W]x (left increment)
        J = np.empty((len(P), 8))
        J[:, 3:6] = dP
        J[:, 0:3] = np.cross(W, dP)
        J[:, 6] = g * _sample(self.stage.img, uv)
        J[:, 7] = 1.0
        J[~inside] = 0.0
        return J


def _increment(x: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
    T[:3, 3] = x[3:6]
    return T


def _refine(
    T: np.ndarray,
    gain_bias: np.ndarray,
    X: np.ndarray,
    uv_a: np.ndarray,
    sa: _Stage,
    sb: _Stage,
    cam: CameraModel,
    config: CheckConfig,
) -> tuple[np.ndarray, np.ndarray, float]:
    """One stage: scipy least_squares (Huber) from T; returns (T, gain and bias, cost)."""
    prob = _Photometric(
        X @ T[:3, :3].T + T[:3, 3], _sample(sa.img, uv_a), sb, cam, config.huber_grey
    )
    sol = least_squares(
        prob.residuals,
        np.r_[np.zeros(6), gain_bias],
        jac=prob.jacobian,
        loss="huber",
        f_scale=config.huber_grey,
        x_scale=np.r_[[0.01] * 3, [0.005] * 3, 0.01, 1.0],
    )
    return _increment(sol.x) @ T, sol.x[6:], float(sol.cost)


def align_pair(
    X: np.ndarray,
    uv_a: np.ndarray,
    stack_a: list[_Stage],
    stack_b: list[_Stage],
    cam: CameraModel,
    T0_b_a: np.ndarray,
    config: CheckConfig,
) -> tuple[np.ndarray, float]:
    """The relative pose T_b_a (4, 4) best warping image a into b, from T0_b_a, coarse to
    fine; and the final cost per point. The finest stage is also solved straight from
    T0_b_a and the lower cost kept: a coarse stage can lead into another minimum."""
    T0 = np.array(T0_b_a, float)
    T, gain_bias = T0, np.zeros(2)
    for sa, sb in zip(stack_a, stack_b, strict=True):
        T, gain_bias, cost = _refine(T, gain_bias, X, uv_a, sa, sb, cam, config)
    if len(stack_a) > 1:
        T_direct, _, cost_direct = _refine(
            T0, np.zeros(2), X, uv_a, stack_a[-1], stack_b[-1], cam, config
        )
        if cost_direct < cost:
            T, cost = T_direct, cost_direct
    return T, cost / max(len(X), 1)


def _residual_at(T_b_a, X, uv_a, stack_a, stack_b, cam) -> float:
    """Median |residual| at a fixed pose (gain and bias fitted linearly), finest stage."""
    ref = _sample(stack_a[-1].img, uv_a)
    val, inside = _warp(T_b_a, X, stack_b[-1].img, cam)
    if inside.sum() < 10:
        return math.nan
    A = np.c_[val[inside], np.ones(inside.sum())]
    coef, *_ = np.linalg.lstsq(A, ref[inside], rcond=None)
    return float(np.median(np.abs(A @ coef - ref[inside])))


def _poses_at(traj: Trajectory, t_ns: np.ndarray) -> dict[int, np.ndarray]:
    """index into t_ns -> pose, for the queries the trajectory covers."""
    T, idx = interpolate_poses(t_ns, traj.t_ns, traj.T_world_cam)
    return {int(i): T[k] for k, i in enumerate(idx)}


def _scaled_run(run: dict[str, Trajectory], gt: Trajectory, t_ns: np.ndarray):
    """A run's poses at the colour frames with translations in metres: each segment scaled by
    its Sim(3) alignment to the ground truth. Returns (frame -> (segment, pose), scale of the
    longest segment)."""
    out: dict[int, tuple[str, np.ndarray]] = {}
    best = (0, math.nan)
    for name, seg in run.items():
        poses = _poses_at(seg, t_ns)
        frames = sorted(poses)
        if len(frames) < 3:
            continue
        gt_at = _poses_at(gt, t_ns[frames])  # keys index ``frames``
        if len(gt_at) < 3:
            continue
        src = np.array([poses[frames[k]][:3, 3] for k in sorted(gt_at)])
        dst = np.array([gt_at[k][:3, 3] for k in sorted(gt_at)])
        s = umeyama(src, dst, allow_collinear=True).s
        for f in frames:
            T = poses[f].copy()
            T[:3, 3] *= s
            out[f] = (name, T)
        if len(frames) > best[0]:
            best = (len(frames), s)
    return out, best[1]


def check_ground_truth(
    log: str | Path,
    runs: dict[str, dict[str, Trajectory]] | None = None,
    config: CheckConfig | None = None,
) -> GtCheck:
    """Fit every (depth frame, depth frame + gap) pair of ``log`` and compare the ground
    truth's translations (and each run's: name -> segments) with the fitted ones."""
    config = config or CheckConfig()
    runs = runs or {}
    with LogReader(log) as r:
        if r.schema_of(topics.GT_POSE) is None:
            raise InputError(log, f"no ground truth ({topics.GT_POSE}) in the log")
        if r.schema_of(topics.DEPTH) is None:
            raise InputError(log, f"no depth images ({topics.DEPTH}): nothing to check against")
        gt = next(iter(read_segments(r, topics.GT_POSE).values()), None)
        if gt is None or len(gt) < 2:
            raise InputError(log, f"fewer than two usable ground-truth poses on {topics.GT_POSE}")
        cam = read_camera(r)
        depth_cam = (
            read_camera(r, topics.DEPTH_CALIBRATION)
            if r.schema_of(topics.DEPTH_CALIBRATION)
            else cam
        )
        scale = depth_scale_m(r)
        t_img = np.array([f.t_ns for f in iter_images(r)], dtype=np.int64)
        if len(t_img) < 2:
            raise InputError(log, "fewer than two colour images")
        half = np.median(np.diff(t_img)) / 2
        depth_of: dict[int, np.ndarray] = {}
        for n, m in enumerate(r.messages([topics.DEPTH])):
            if n % config.every:
                continue
            k = int(np.argmin(np.abs(t_img - m.log_time_ns)))
            if abs(t_img[k] - m.log_time_ns) <= half and k + config.gap < len(t_img):
                try:
                    d = decode_depth(m.message, scale)
                except ValueError as exc:
                    raise InputError(log, f"depth image at t={m.log_time_ns} ns: {exc}") from None
                if d.shape != (depth_cam.height, depth_cam.width):
                    raise InputError(
                        log,
                        f"depth image at t={m.log_time_ns} ns is {d.shape[1]}x{d.shape[0]}, "
                        f"its calibration {depth_cam.width}x{depth_cam.height}",
                    )
                depth_of[k] = d
        needed = set(depth_of) | {k + config.gap for k in depth_of}
        gray = {}
        maps = cam.undistort_maps() if cam.is_distorted else None
        for k, f in enumerate(iter_images(r)):
            if k in needed:
                try:
                    img = f.decode(gray=True)
                except ValueError as exc:
                    raise InputError(log, str(exc)) from None
                if maps is not None:  # the fit's Jacobian is the pinhole one
                    img = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR)
                gray[k] = img.astype(np.float32)
    cam = cam.without_distortion()
    if not depth_of:
        raise InputError(log, "no depth image matches a colour image with a partner frame")
    if config.gt_is_depth_camera:  # T_world_colour = T_world_depth T_depth_colour
        T_dc = np.eye(4)
        T_dc[:3, 3] = config.depth_offset
        gt = Trajectory(gt.t_ns, gt.T_world_cam @ T_dc)
    T_gt = _poses_at(gt, t_img)
    scaled = {}
    run_scales = {}
    for name, segs in runs.items():
        scaled[name], run_scales[name] = _scaled_run(segs, gt, t_img)
        if not scaled[name]:
            warnings.warn(
                f"{name}: no segment overlaps the ground truth in 3 frames; not compared",
                stacklevel=2,
            )

    pairs: list[PairFit] = []
    for a in sorted(depth_of):
        b = a + config.gap
        if a not in T_gt or b not in T_gt:
            continue
        X, uv = textured_points(gray[a], depth_of[a], cam, depth_cam, config)
        if len(X) < 100:
            continue
        sa, sb = _stack(gray[a], config), _stack(gray[b], config)
        refs = {"gt": np.linalg.inv(T_gt[b]) @ T_gt[a]}
        for name, poses in scaled.items():
            if a in poses and b in poses and poses[a][0] == poses[b][0]:
                refs[name] = np.linalg.inv(poses[b][1]) @ poses[a][1]
        # Starts from the ground truth only, so the fit is the log's and not the runs'; it
        # must not inherit the start's length either.
        starts = [refs["gt"]]
        for f in config.length_starts:
            T0 = refs["gt"].copy()
            T0[:3, 3] *= f
            starts.append(T0)
        fits = [align_pair(X, uv, sa, sb, cam, T0, config) for T0 in starts]
        T_fit, _ = min(fits, key=lambda f: f[1])
        agree = all(np.linalg.norm(T[:3, 3] - T_fit[:3, 3]) <= config.agree_m for T, _ in fits)
        pairs.append(
            PairFit(
                a,
                b,
                T_fit[:3, 3].copy(),
                agree,
                _residual_at(T_fit, X, uv, sa, sb, cam),
                {n: T[:3, 3].copy() for n, T in refs.items()},
                {n: _residual_at(T, X, uv, sa, sb, cam) for n, T in refs.items()},
                len(X),
            )
        )
    if not pairs:
        raise InputError(
            log,
            "no frame pair to fit: the ground truth must cover both frames and the first must "
            "have at least 100 textured pixels with a depth reading",
        )
    windows, overall = _summaries(pairs, ["gt", *runs], config.window)
    return GtCheck(str(log), config, pairs, windows, overall, run_scales)


def _summary(
    pairs: list[PairFit], names: list[str], start: int, end: int, k: dict[str, float]
) -> WindowSummary:
    sel = [p for p in pairs if start <= p.frame_a < end and p.agree]
    ratio: dict[str, float] = {}
    residual: dict[str, float] = {}
    error: dict[str, float] = {}
    for n in names:
        have = [p for p in sel if n in p.t_ref]
        ref = sum(float(np.linalg.norm(p.t_ref[n])) for p in have)
        fit = sum(float(np.linalg.norm(p.t_photo)) for p in have)
        ratio[n] = fit / ref if have and ref > 0 else math.nan
        residual[n] = float(np.median([p.residual_ref[n] for p in have])) if have else math.nan
        err = [1e3 * float(np.linalg.norm(k.get(n, 1.0) * p.t_ref[n] - p.t_photo)) for p in have]
        error[n] = float(np.median(err)) if have else math.nan
    residual_fit = float(np.median([p.residual_photo for p in sel])) if sel else math.nan
    return WindowSummary(start, end, len(sel), ratio, residual, error, residual_fit)


def _summaries(
    pairs: list[PairFit], names: list[str], window: int
) -> tuple[list[WindowSummary], WindowSummary]:
    """Windows of ``window`` frames and the whole log."""
    last = max((p.frame_a for p in pairs), default=0)
    overall = _summary(pairs, names, 0, last + 1, {})
    k = {n: r for n, r in overall.ratio.items() if math.isfinite(r)}
    overall = _summary(pairs, names, 0, last + 1, k)
    windows = [
        _summary(pairs, names, start, start + window, k) for start in range(0, last + 1, window)
    ]
    return windows, overall


def format_gtcheck(c: GtCheck) -> str:
    """The check as text: per window, the local scale ratios, translation errors (mm) and
    grey-level residuals of every reference, and each run's scale."""
    names = ["gt", *c.run_scales]
    agree = sum(p.agree for p in c.pairs)
    lines = [
        f"{c.log}: {len(c.pairs)} frame pairs (gap {c.config.gap}), {agree} reach one optimum "
        "from every start (the others are left out)"
    ]
    width = max(12, *(len(n) for n in names))
    tables = (
        (
            "ratio",
            "local scale: sum of fitted translation lengths / the reference's (1 = agrees)",
            "{:.3f}",
            names,
        ),
        (
            "error_mm",
            "translation error, mm: median |k t_ref - t_fit|, k = the ratio over all frames",
            "{:.1f}",
            names,
        ),
        (
            "residual",
            "median |grey-level residual| at the reference's poses (and the fit's)",
            "{:.2f}",
            [*names, "fit"],
        ),
    )
    for attr, title, fmt, cols in tables:
        lines.append(f"  {title}")
        lines.append(f"    {'frames':>9}  {'pairs':>5}" + "".join(f"  {n:>{width}}" for n in cols))
        for w in [*c.windows, c.overall]:
            label = "all" if w is c.overall else f"{w.start}-{w.end - 1}"
            vals = _figures(w, attr)
            lines.append(
                f"    {label:>9}  {w.pairs:>5}"
                + "".join(f"  {fmt.format(vals[n]):>{width}}" for n in cols)
            )
    for n, s in c.run_scales.items():
        lines.append(f"  {n}: scaled by {s:.4f} (Sim(3) of its longest segment to the GT)")
    return "\n".join(lines)


def _figures(w: WindowSummary, attr: str) -> dict[str, float]:
    """A window's figures ``attr`` by reference; the residuals with the fit's as ``fit``."""
    if attr == "residual":
        return {**w.residual, "fit": w.residual_fit}
    return getattr(w, attr)


def load_runs(paths: list[str | Path]) -> dict[str, dict[str, Trajectory]]:
    """Runs to check beside the ground truth: file name -> segments (refined poses if the
    run has them, as ``vsplam eval`` uses)."""
    out = {}
    for path in map(Path, paths):
        with LogReader(path) as r:
            out[path.name] = run_segments(r)
    return out


def _finite(v):
    """NaN and infinities as null (strict JSON)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    return v


def write_json(c: GtCheck, path: str | Path, overwrite: bool = False) -> Path:
    """Every pair's fit and the windows as JSON (written atomically)."""

    def win(w: WindowSummary) -> dict:
        return {
            "start": w.start,
            "end": w.end,
            "pairs": w.pairs,
            "ratio": w.ratio,
            "residual": _figures(w, "residual"),
            "error_mm": w.error_mm,
        }

    doc = {
        "log": str(c.log),
        "config": dataclasses.asdict(c.config),
        "run_scales": c.run_scales,
        "windows": [win(w) for w in c.windows],
        "overall": win(c.overall),
        "pairs": [
            {
                "frame_a": p.frame_a,
                "frame_b": p.frame_b,
                "t_photo_m": p.t_photo.tolist(),
                "agree": p.agree,
                "residual_photo": p.residual_photo,
                "t_ref_m": {n: t.tolist() for n, t in p.t_ref.items()},
                "residual_ref": p.residual_ref,
                "points": p.points,
            }
            for p in c.pairs
        ],
    }
    with atomic_path(path, overwrite) as tmp:
        tmp.write_text(json.dumps(_finite(doc), indent=1, allow_nan=False))
    return Path(path)
