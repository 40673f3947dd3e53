"""Bundle adjustment of a map snapshot with GTSAM (Levenberg-Marquardt)."""

from __future__ import annotations

import contextlib
import enum
import logging
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass

import gtsam
import numpy as np

from vsplam.backend.config import INTRINSICS, BAConfig, Intrinsics, Ordering
from vsplam.backend.graph import (
    CalModel,
    L,
    X,
    calibration,
    distance_factor,
    pose_prior,
    robust_noise,
)
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.poses import invert_transform

log = logging.getLogger(__name__)


class BAStatus(enum.StrEnum):
    """How a bundle adjustment ended."""

    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"  # stopped at the iteration cap
    FAILED = "failed"  # the solver gave up; the inputs are returned unchanged


@dataclass(frozen=True)
class BAResult:
    """Outcome of one bundle adjustment.

    ``status``: see :class:`BAStatus` (failed: the inputs are returned unchanged).
    Costs are GTSAM's graph error (0.5 * sum of robust whitened squared errors); RMS values
    are plain reprojection errors in pixels over the adjusted observations.
    """

    status: BAStatus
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
    camera: CameraModel | None = None  # refined intrinsics, if asked
    covariances: dict[int, np.ndarray] | None = None  # keyframe id -> (6, 6), if asked
    sigma_px: float = 1.0  # the level-0 noise the observations were weighed with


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


@contextlib.contextmanager
def _cheirality_messages() -> Iterator[None]:
    """Keep GTSAM's calibration-refining factors off standard output: they print a line for
    every trial step that puts a point behind a camera (C++ std::cout, not a Python warning);
    the count goes to the debug log. Standard output (file descriptor 1) is redirected while
    the optimiser runs."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # no real stdout (captured): nothing to keep
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), fd)
        try:
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            sink.seek(0)
            lines = sink.read().decode(errors="replace").splitlines()
    if lines:
        log.debug("GTSAM: %d cheirality messages (%s)", len(lines), lines[0])


K_KEY = gtsam.symbol("k", 0)
_GENERAL = {
    CalModel.PINHOLE: gtsam.GeneralSFMFactor2Cal3_S2,
    CalModel.UNDISTORTED: gtsam.GeneralSFMFactor2Cal3_S2,
    CalModel.RADTAN: gtsam.GeneralSFMFactor2Cal3DS2,
    CalModel.FISHEYE: gtsam.GeneralSFMFactor2Cal3Fisheye,
}
_PRIOR = {
    CalModel.PINHOLE: gtsam.PriorFactorCal3_S2,
    CalModel.UNDISTORTED: gtsam.PriorFactorCal3_S2,
    CalModel.RADTAN: gtsam.PriorFactorCal3DS2,
    CalModel.FISHEYE: gtsam.PriorFactorCal3Fisheye,
}
_AT_CAL = {
    CalModel.PINHOLE: gtsam.Values.atCal3_S2,
    CalModel.UNDISTORTED: gtsam.Values.atCal3_S2,
    CalModel.RADTAN: gtsam.Values.atCal3DS2,
    CalModel.FISHEYE: gtsam.Values.atCal3Fisheye,
}


def _intrinsics_prior(cal, what: Intrinsics) -> gtsam.NonlinearFactor:
    """Which calibration parameters may move: (fx, fy, s, u0, v0, distortion...)."""
    n = cal.K.dim()
    loose, tight = 1e4, 1e-6
    sig = np.full(n, tight)
    sig[:2] = loose  # focal lengths
    if what in (Intrinsics.FOCAL_PP, Intrinsics.ALL):
        sig[3:5] = loose
    if what == Intrinsics.ALL:
        sig[5:] = 1.0
    return _PRIOR[cal.model](K_KEY, cal.K, gtsam.noiseModel.Diagonal.Sigmas(sig))


def _camera_from(cal_model: CalModel, K, camera: CameraModel) -> CameraModel:
    from dataclasses import replace

    v = np.asarray(K.vector()).ravel()
    fields = {"fx": v[0], "fy": v[1], "cx": v[3], "cy": v[4]}
    if cal_model == CalModel.RADTAN:
        fields["distortion"] = "plumb_bob"
        fields["coeffs"] = (v[5], v[6], v[7], v[8], 0.0)
    elif cal_model == CalModel.FISHEYE:
        fields["coeffs"] = tuple(v[5:9])
    return replace(camera, **fields)


def pixel_sigma(config: BAConfig, errors: np.ndarray, levels: np.ndarray) -> float:
    """The level-0 measurement noise (px) a bundle adjustment weighs its observations with and
    sets its robust kernel by (its outlier gate keeps ``config.pixel_sigma``).

    With ``config.estimate_sigma``: from the observations' reprojection errors at the start
    (median of |e| / 2^level over 1.1774, the median radius of a unit 2-D Gaussian), within
    [config.min_pixel_sigma, config.pixel_sigma]; else ``config.pixel_sigma``."""
    if not config.estimate_sigma:
        return config.pixel_sigma
    e = np.asarray(errors, float) / 2.0 ** np.asarray(levels, float)
    e = e[np.isfinite(e)]
    if len(e) < 20:
        return config.pixel_sigma
    sigma = float(np.median(e)) / 1.1774
    return float(np.clip(sigma, config.min_pixel_sigma, config.pixel_sigma))


def bundle_adjust(
    snap: MapSnapshot,
    free_keyframes: np.ndarray,
    fixed_keyframes: np.ndarray,
    config: BAConfig,
    iterations: int,
    scale_pair: tuple[int, int] | None = None,
    refine_intrinsics: Intrinsics | str = Intrinsics.NONE,
    covariance: bool = False,
) -> BAResult:
    """Adjust the free keyframes and every point they see (twice or more) in ``snap``.

    Fixed keyframes that see those points enter as constants (strong priors). With
    ``scale_pair`` (fixed keyframe, free keyframe) their distance is held: the monocular
    scale when no two keyframes are fixed. ``refine_intrinsics`` makes the calibration a
    variable (focal lengths, one focal length for a camera with square pixels and no
    distortion; with the principal point; or all, distortion included);
    ``covariance`` returns the marginal covariances of the free keyframe poses.
    """
    try:
        intrinsics = Intrinsics(refine_intrinsics)
    except ValueError:
        raise ValueError(
            f"refine_intrinsics must be one of {INTRINSICS}, got {refine_intrinsics!r}"
        ) from None
    if intrinsics == Intrinsics.AUTO:
        raise ValueError(
            "refine_intrinsics 'auto' is the backend's to resolve (Intrinsics.resolved)"
        )
    refine = intrinsics != Intrinsics.NONE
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
    cal = calibration(snap.camera, with_distortion=intrinsics == Intrinsics.ALL)
    meas = cal.measurement(snap.camera, obs.uv[rows])
    # square pixels refine one focal length (fx and fy alone drift apart on small maps)
    one_focal = (
        intrinsics == Intrinsics.FOCAL
        and cal.model == CalModel.PINHOLE
        and snap.camera.fx == snap.camera.fy
    )
    general = gtsam.GeneralSFMFactor2Cal3f if one_focal else _GENERAL.get(cal.model)
    initial_err = reprojection_errors(snap, rows, poses, xyz)
    sigma0 = pixel_sigma(config, initial_err, obs.level[rows])  # weights and kernel
    use = np.ones(len(rows), bool)
    if refine:
        # GTSAM's calibration-refining factors print every point behind a camera; such an
        # observation adds nothing (no gradient) and is culled as an outlier afterwards
        use = np.isfinite(initial_err)
        ids, n_use = np.unique(obs.point_ids[rows[use]], return_counts=True)
        kept = ids[n_use >= 2]
        use &= np.isin(obs.point_ids[rows], kept)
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
        if not use[r]:
            continue
        if lv not in noises:
            noises[lv] = robust_noise(config, sigma0 * 2.0**lv)
        if not refine:
            graph.add(cal.factor(gtsam.Point2(meas[r]), noises[lv], X(k), L(p), cal.K))
        else:
            graph.add(general(gtsam.Point2(meas[r]), noises[lv], X(k), L(p), K_KEY))
    values = gtsam.Values()
    if one_focal:  # Cal3f: the focal length is the one variable
        values.insert(K_KEY, gtsam.Cal3f(cal.K.fx(), cal.K.px(), cal.K.py()))
    elif refine:
        values.insert(K_KEY, cal.K)
        graph.add(_intrinsics_prior(cal, intrinsics))
    for k, T in poses.items():
        values.insert(X(k), gtsam.Pose3(T))
        if k in fixed:
            graph.add(pose_prior(X(k), T))
    in_graph = set(obs.point_ids[rows[use]].tolist())
    for p, P in xyz.items():
        if p in in_graph:
            values.insert(L(p), gtsam.Point3(P))
    if scale_pair is not None:
        a, b = scale_pair
        d = float(np.linalg.norm(poses[b][:3, 3] - poses[a][:3, 3]))
        graph.add(distance_factor(X(a), X(b), d))
    initial_cost = graph.error(values)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    params.setRelativeErrorTol(config.relative_tolerance)
    if config.ordering == Ordering.SCHUR:
        ordering = gtsam.Ordering()
        for p in sorted(in_graph):
            ordering.push_back(L(p))
        for k in sorted(poses):
            ordering.push_back(X(k))
        if refine:
            ordering.push_back(K_KEY)
        params.setOrdering(ordering)
    else:
        params.setOrderingType(str(config.ordering))
    status = BAStatus.CONVERGED
    try:
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        with _cheirality_messages() if refine else contextlib.nullcontext():
            result = optimizer.optimize()
            final_cost = graph.error(result)
        its = optimizer.iterations()
        if its >= iterations:
            status = BAStatus.MAX_ITERATIONS
    except RuntimeError as exc:  # an indeterminate system (e.g. an unconstrained point)
        log.warning("bundle adjustment failed: %s", exc)
        result, its, status = values, 0, BAStatus.FAILED
        final_cost = initial_cost
    new_poses = {k: result.atPose3(X(k)).matrix() for k in poses}
    refined_camera = None
    if refine and status != BAStatus.FAILED:
        K_new = result.atCal3f(K_KEY) if one_focal else _AT_CAL[cal.model](result, K_KEY)
        try:
            refined_camera = _camera_from(cal.model, K_new, snap.camera)
        except CalibrationError as exc:  # diverged (e.g. a focal length far off)
            log.warning("refined intrinsics rejected, calibration kept: %s", exc)
    covs = None
    if covariance and status != BAStatus.FAILED:
        try:
            marginals = gtsam.Marginals(graph, result)
            covs = {k: np.asarray(marginals.marginalCovariance(X(k))) for k in sorted(free)}
        except RuntimeError as exc:
            log.warning("marginal covariances unavailable (%s)", str(exc).strip().splitlines()[0])
    new_xyz = {p: np.asarray(result.atPoint3(L(p))) if p in in_graph else P for p, P in xyz.items()}
    err_snap = (
        snap
        if refined_camera is None
        else MapSnapshot(snap.t_ns, refined_camera, snap.keyframes, snap.points, snap.observations)
    )
    final_err = reprojection_errors(err_snap, rows, new_poses, new_xyz)
    sig = config.pixel_sigma * 2.0 ** obs.level[rows]  # the gate: not the estimate (see config)
    out = final_err > config.outlier_sigmas * sig
    free_sorted = sorted(free)
    return BAResult(
        status,
        its,
        float(initial_cost),
        float(final_cost),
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
        refined_camera,
        covs,
        sigma0,
    )
