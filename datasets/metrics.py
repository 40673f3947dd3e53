"""Trajectory metrics against ground truth: association, Umeyama alignment, ATE.

Conventions follow the TUM benchmark and evo: ATE is the RMSE (and statistics) of the
translational differences between the aligned estimate and the ground truth at associated
times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vsplam.datasets.errors import VsplamError
from vsplam.datasets.poses import Sim3
from vsplam.datasets.trajectory import Trajectory


class MetricsError(VsplamError):
    """The metric cannot be computed (no overlap, too few poses, degenerate geometry)."""


def associate(
    t_est: np.ndarray, t_gt: np.ndarray, max_dt_ns: int = 10_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_est, i_gt) of nearest timestamps within ``max_dt_ns`` (one-to-one,
    in time order)."""
    t_est, t_gt = np.asarray(t_est, np.int64), np.asarray(t_gt, np.int64)
    if len(t_gt) == 0 or len(t_est) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    j = (
        np.clip(np.searchsorted(t_gt, t_est), 1, len(t_gt) - 1)
        if len(t_gt) > 1
        else np.zeros(len(t_est), np.int64)
    )
    if len(t_gt) > 1:
        left_closer = np.abs(t_est - t_gt[j - 1]) <= np.abs(t_gt[j] - t_est)
        j = np.where(left_closer, j - 1, j)
    ok = np.abs(t_gt[j] - t_est) <= max_dt_ns
    i = np.flatnonzero(ok)
    j = j[ok]
    _, first = np.unique(j, return_index=True)  # one-to-one: keep the first estimate per GT pose
    return i[np.sort(first)], j[np.sort(first)]


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = True, allow_collinear: bool = False
) -> Sim3:
    """The similarity (or rigid, ``with_scale=False``) transform minimising
    sum |dst - (s R src + t)|^2 (Umeyama 1991). src, dst: (N, 3).

    When the positions are collinear (a straight drive) the rotation about the line is
    free: ``allow_collinear`` returns one of the minimisers (the residuals, and so the ATE,
    are the same for all of them) instead of raising."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if len(src) < 3:
        raise MetricsError(f"alignment needs at least 3 associated poses, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs**2).sum() / len(src)
    if var_s < 1e-18:
        raise MetricsError("degenerate alignment: the estimated positions do not move")
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    rank = np.linalg.matrix_rank(cov, tol=1e-12 * max(D[0], 1e-300))
    if rank < 1:
        raise MetricsError("degenerate alignment: the reference positions do not move")
    if rank < 2 and not allow_collinear:
        raise MetricsError("degenerate alignment: all positions are collinear")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return Sim3(s, R, t)


@dataclass(frozen=True)
class AteResult:
    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    pairs: int
    alignment: Sim3
    errors: np.ndarray


def ate(
    est: Trajectory, gt: Trajectory, align: str = "sim3", max_dt_ns: int = 10_000_000
) -> AteResult:
    """Absolute trajectory error after alignment (``sim3``, ``se3``, ``scale`` or ``none``)."""
    i, j = associate(est.t_ns, gt.t_ns, max_dt_ns)
    if len(i) < 3:
        raise MetricsError(
            f"only {len(i)} poses associate with the ground truth (tolerance {max_dt_ns / 1e6:.0f} ms)"
        )
    p, q = est.positions[i], gt.positions[j]
    if align == "none":
        S = Sim3.identity()
    elif align == "scale":
        s = float(np.sqrt(((q - q.mean(0)) ** 2).sum() / max(((p - p.mean(0)) ** 2).sum(), 1e-300)))
        S = Sim3(s, np.eye(3), q.mean(0) - s * p.mean(0))
    elif align in ("sim3", "se3"):
        S = umeyama(p, q, with_scale=align == "sim3", allow_collinear=True)
    else:
        raise MetricsError(f"unknown alignment {align!r}; valid: sim3, se3, scale, none")
    e = np.linalg.norm(S.apply(p) - q, axis=1)
    return AteResult(
        float(np.sqrt((e**2).mean())),
        float(e.mean()),
        float(np.median(e)),
        float(e.std()),
        float(e.min()),
        float(e.max()),
        len(i),
        S,
        e,
    )


@dataclass(frozen=True)
class RpeResult:
    delta: float
    unit: str
    trans_rmse: float
    trans_mean: float
    trans_median: float
    rot_rmse_deg: float
    rot_mean_deg: float
    pairs: int
    trans_errors: np.ndarray
    rot_errors_deg: np.ndarray


def _pairs_by_delta(
    t_ns: np.ndarray, positions: np.ndarray, delta: float, unit: str
) -> tuple[np.ndarray, np.ndarray]:
    n = len(t_ns)
    if unit == "frames":
        d = round(delta)
        if d < 1:
            raise MetricsError("RPE delta in frames must be >= 1")
        i = np.arange(n - d)
        return i, i + d
    if unit == "s":
        j = np.searchsorted(t_ns, t_ns + int(delta * 1e9))
    elif unit == "m":
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
        j = np.searchsorted(s, s + delta)
    else:
        raise MetricsError(f"unknown RPE unit {unit!r}; valid: frames, m, s")
    i = np.arange(n)
    ok = j < n
    return i[ok], j[ok]


def rpe(
    est: Trajectory,
    gt: Trajectory,
    delta: float = 1,
    unit: str = "frames",
    align: str = "sim3",
    max_dt_ns: int = 10_000_000,
) -> RpeResult:
    """Relative pose error over pairs ``delta`` apart (frames, metres or seconds along the
    ground truth). With ``align`` including scale, the estimate's translations are scaled
    first (as evo's ``--correct_scale``). Pairs are formed like evo: on associated poses."""
    i, j = associate(est.t_ns, gt.t_ns, max_dt_ns)
    if len(i) < 3:
        raise MetricsError(f"only {len(i)} poses associate with the ground truth")
    P, Q = est.T_world_cam[i].copy(), gt.T_world_cam[j]
    if align in ("sim3", "scale"):
        P[:, :3, 3] *= ate(est, gt, align, max_dt_ns).alignment.s
    a, b = _pairs_by_delta(gt.t_ns[j], Q[:, :3, 3], delta, unit)
    if len(a) == 0:
        raise MetricsError(f"no pose pairs {delta} {unit} apart")
    from vsplam.datasets.poses import invert_transform

    E = invert_transform(invert_transform(Q[a]) @ Q[b]) @ (invert_transform(P[a]) @ P[b])
    te = np.linalg.norm(E[:, :3, 3], axis=1)
    cos = np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)
    re = np.degrees(np.arccos(cos))
    return RpeResult(
        delta,
        unit,
        float(np.sqrt((te**2).mean())),
        float(te.mean()),
        float(np.median(te)),
        float(np.sqrt((re**2).mean())),
        float(re.mean()),
        len(a),
        te,
        re,
    )


def scale_drift(
    est: Trajectory, gt: Trajectory, window: int = 30, max_dt_ns: int = 10_000_000
) -> np.ndarray:
    """Local scale (GT distance / estimated distance) over sliding windows of associated
    poses, normalised by the global Sim(3) scale: 1 everywhere means no drift."""
    i, j = associate(est.t_ns, gt.t_ns, max_dt_ns)
    if len(i) <= window:
        return np.zeros(0)
    p, q = est.positions[i], gt.positions[j]
    de = np.linalg.norm(p[window:] - p[:-window], axis=1)
    dg = np.linalg.norm(q[window:] - q[:-window], axis=1)
    ok = de > 1e-9
    s = ate(est, gt, "sim3", max_dt_ns).alignment.s
    return dg[ok] / (de[ok] * s)
