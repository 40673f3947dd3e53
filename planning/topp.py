"""Time-optimal velocity profile along a planned path by TOPP-RA (the ``toppra`` package, extra
``plan``), as the reference for the paper's non-linear time scaling (Sec. IV, eq. 13-16).

The path is given to TOPP-RA as a two-"joint" geometric path parametrised by its arc length
s (m): p(s) = (s, theta(s)), theta the world heading (rad, unwrapped). With dp/ds = (1,
dtheta/ds), the joint-velocity limits are exactly the robot's limits:

    |ds/dt|     <= v_max(s)     (m/s; from depth and clearance, as for the time scaling)
    |dtheta/dt| <= omega_max    (rad/s)

and nothing else (the time scaling has no acceleration limit either). TOPP-RA then gives
the largest admissible speed at each grid point; the time follows from constant path
acceleration between grid points (toppra's ``ParametrizeConstAccel``): dt = 2 ds / (v_i +
v_{i+1}). Both profiles start and end at the largest admissible speed (the time scaling
does too: dq/dt = s_max at its end nodes).

``toppra`` is imported when a profile is asked for, so planning works without the extra.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ToppProfile:
    """TOPP-RA's time-optimal profile on its grid (arrays over the grid points)."""

    s: np.ndarray  # arc length (m)
    t: np.ndarray  # time (s) from the start
    v: np.ndarray  # speed ds/dt (m/s)
    omega: np.ndarray  # turn rate dtheta/dt (rad/s), from the path's spline
    kappa: np.ndarray  # dtheta/ds (rad/m) of the path TOPP-RA was given (its spline)
    v_max: np.ndarray  # the speed limit at the grid points (m/s)
    omega_max: float

    @property
    def duration(self) -> float:
        return float(self.t[-1])


def arc_length(samples: dict[str, np.ndarray]) -> np.ndarray:
    """Arc length (m) at the samples of a path (``PlannedPath.sample``), by the chords."""
    return np.r_[0.0, np.cumsum(np.hypot(np.diff(samples["x"]), np.diff(samples["y"])))]


def toppra_profile(
    samples: dict[str, np.ndarray], v_max: np.ndarray, omega_max: float, grid_points: int = 1000
) -> ToppProfile:
    """Time-optimal profile of a path under v <= v_max (per sample, m/s) and |omega| <=
    omega_max (rad/s). ``samples`` are dense path samples (x, y, theta in the world frame);
    raises ImportError (with the extra to install) without toppra and RuntimeError if
    TOPP-RA fails."""
    try:
        import toppra
        import toppra.algorithm as algo
        import toppra.constraint as constraint
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("the TOPP-RA comparison needs toppra (pip install -e '.[plan]')") from exc
    logging.getLogger("toppra").setLevel(logging.WARNING)
    s_all = arc_length(samples)
    keep = np.r_[True, np.diff(s_all) > 1e-9]  # strictly increasing knots for the spline
    s = s_all[keep]
    theta = np.unwrap(samples["theta"][keep])
    vlim = np.asarray(v_max, dtype=np.float64)[keep]
    path = toppra.SplineInterpolator(s, np.c_[s, theta])
    grid = np.linspace(0.0, s[-1], grid_points)

    def limits(u: float) -> np.ndarray:
        v = float(np.interp(u, s, vlim))
        return np.array([[-v, v], [-omega_max, omega_max]])

    vel = constraint.JointVelocityConstraintVarying(limits)
    solver = algo.TOPPRA([vel], path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    kappa = path(grid, 1)[:, 1]
    v_lim = np.interp(grid, s, vlim)
    bound = np.minimum(v_lim, omega_max / np.maximum(np.abs(kappa), 1e-12))
    solver.compute_parameterization(bound[0], bound[-1])
    data = solver.problem_data
    ok = data.return_code.name == "Ok"
    sd_vec = data.sd_vec if ok else None
    if sd_vec is None:
        raise RuntimeError(f"TOPP-RA failed ({data.return_code})")
    v = np.asarray(sd_vec, dtype=np.float64)
    dt = 2.0 * np.diff(grid) / np.maximum(v[:-1] + v[1:], 1e-12)
    t = np.r_[0.0, np.cumsum(dt)]
    return ToppProfile(grid, t, v, kappa * v, kappa, v_lim, float(omega_max))
