"""Bundle adjustment of a map snapshot with GTSAM (Levenberg-Marquardt)."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from vsplam.backend.config import BAConfig
from vsplam.backend.graph import L, X, calibration, distance_factor, pose_prior, robust_noise
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.poses import invert_transform

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BAResult:
    """Outcome of one bundle adjustment.

    ``status``: converged | max_iterations | failed (then the inputs are returned unchanged).
    Costs are GTSAM's graph error (0.5 * sum of robust whitened squared errors); RMS values
    are plain reprojection errors in pixels over the adjusted observations.
    """

    status: str
    iterations: int
    initial_cost: float
    final_cost: float
    initial_rms_px: float
    final_rms_px: float
    keyframe_ids: np.ndarray
    T_world_cam: np.ndarray
    point_ids: np.ndarray
    xyz_world: np.ndarray
    outlier_observations: np.ndarray  # (M, 2) (point id, keyframe id)
    observations: int
    seconds: float


def reprojection_errors(
    snap: MapSnapshot,
    rows: np.ndarray,
    T_world_cam: dict[int, np.ndarray],
    xyz: dict[int, np.ndarray],
) -> np.ndarray:
    """Pixel errors (len(rows),) of observations ``rows`` for the given poses and points."""
    obs = snap.observations
    err = np.empty(len(rows))
    kfs = obs.keyframe_ids[rows]
    for k in np.unique(kfs):
        sel = np.flatnonzero(kfs == k)
        T_cw = invert_transform(T_world_cam[int(k)])
        P = np.array([xyz[int(p)] for p in obs.point_ids[rows[sel]]])
        uv, valid = snap.camera.project(P @ T_cw[:3, :3].T + T_cw[:3, 3])
        e = np.linalg.norm(uv - obs.uv[rows[sel]], axis=1)
        e[~valid] = np.inf
        err[sel] = e
    return err


def bundle_adjust(
    snap: MapSnapshot,
    free_keyframes: np.ndarray,
    fixed_keyframes: np.ndarray,
    config: BAConfig,
    iterations: int,
    scale_pair: tuple[int, int] | None = None,
) -> BAResult:
    """Adjust the free keyframes and every point they see (twice or more) in ``snap``.

    Fixed keyframes that see those points enter as constants (strong priors). With
    ``scale_pair`` (fixed keyframe, free keyframe) their distance is held: the monocular
    scale when no two keyframes are fixed.
    """
    t0 = time.perf_counter()
    obs = snap.observations
    free, fixed = set(map(int, free_keyframes)), set(map(int, fixed_keyframes))
    used = free | fixed
    in_free = np.isin(obs.keyframe_ids, list(free))
    cand_points = np.unique(obs.point_ids[in_free])
    rows = np.flatnonzero(
        np.isin(obs.point_ids, cand_points) & np.isin(obs.keyframe_ids, list(used))
    )
    counts = np.bincount(
        np.searchsorted(cand_points, obs.point_ids[rows]), minlength=len(cand_points)
    )
    points = cand_points[counts >= 2]
    rows = rows[np.isin(obs.point_ids[rows], points)]
    kf_index = {int(k): i for i, k in enumerate(snap.keyframes.ids)}
    poses = {k: snap.keyframes.T_world_cam[kf_index[k]] for k in used}
    pidx = snap.point_index(points)
    xyz = {int(p): snap.points.xyz_world[i] for p, i in zip(points, pidx, strict=True)}
    cal = calibration(snap.camera)
    meas = cal.measurement(snap.camera, obs.uv[rows])
    noises = {}
    graph = gtsam.NonlinearFactorGraph()
    for r, (p, k, lv) in enumerate(
        zip(
            obs.point_ids[rows].tolist(),
            obs.keyframe_ids[rows].tolist(),
            obs.level[rows].tolist(),
            strict=True,
        )
    ):
        if lv not in noises:
            noises[lv] = robust_noise(config, config.pixel_sigma * 2.0**lv)
        graph.add(cal.factor(gtsam.Point2(meas[r]), noises[lv], X(k), L(p), cal.K))
    values = gtsam.Values()
    for k, T in poses.items():
        values.insert(X(k), gtsam.Pose3(T))
        if k in fixed:
            graph.add(pose_prior(X(k), T))
    for p, P in xyz.items():
        values.insert(L(p), gtsam.Point3(P))
    if scale_pair is not None:
        a, b = scale_pair
        d = float(np.linalg.norm(poses[b][:3, 3] - poses[a][:3, 3]))
        graph.add(distance_factor(X(a), X(b), d))
    initial_err = reprojection_errors(snap, rows, poses, xyz)
    initial_cost = graph.error(values)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    params.setRelativeErrorTol(config.relative_tolerance)
    if config.ordering == "SCHUR":
        ordering = gtsam.Ordering()
        for p in sorted(xyz):
            ordering.push_back(L(p))
        for k in sorted(poses):
            ordering.push_back(X(k))
        params.setOrdering(ordering)
    else:
        params.setOrderingType(config.ordering)
    status = "converged"
    try:
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        result = optimizer.optimize()
        its = optimizer.iterations()
        if its >= iterations:
            status = "max_iterations"
    except RuntimeError as exc:  # an indeterminate system (e.g. an unconstrained point)
        log.warning("bundle adjustment failed: %s", exc)
        result, its, status = values, 0, "failed"
    new_poses = {k: result.atPose3(X(k)).matrix() for k in poses}
    new_xyz = {p: np.asarray(result.atPoint3(L(p))) for p in xyz}
    final_err = reprojection_errors(snap, rows, new_poses, new_xyz)
    sig = config.pixel_sigma * 2.0 ** obs.level[rows]
    out = final_err > config.outlier_sigmas * sig
    free_sorted = sorted(free)
    return BAResult(
        status,
        its,
        float(initial_cost),
        float(graph.error(result)),
        float(np.sqrt(np.mean(np.square(initial_err[np.isfinite(initial_err)]))))
        if len(rows)
        else 0.0,
        float(np.sqrt(np.mean(np.square(final_err[np.isfinite(final_err)])))) if len(rows) else 0.0,
        np.array(free_sorted, np.int64),
        np.array([new_poses[k] for k in free_sorted]).reshape(-1, 4, 4),
        np.array(sorted(xyz), np.int64),
        np.array([new_xyz[p] for p in sorted(xyz)]).reshape(-1, 3),
        np.c_[obs.point_ids[rows][out], obs.keyframe_ids[rows][out]]
        .astype(np.int64)
        .reshape(-1, 2),
        len(rows),
        time.perf_counter() - t0,
    )
