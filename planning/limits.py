"""Speed and curvature limits from the map's depth (what the design card asks of the map).

A tracker finds a point if it moved at most ``b`` pixels between frames (its search radius).
At frame rate F, focal length f and depth Z, image motion is about f * v / Z per second for a
translation at speed v and f * omega for a rotation at rate omega, so

    v_max(Z)  = b * F * Z / f          (all of the budget spent on translation)
    omega_max = b * F / f              (all of it on rotation)
    phi(Z)    = omega_max / v_max(Z) = 1 / Z   (heading change per metre, rad/m)

and everything is clipped to the robot's own limits (the paper: 0.4 m/s, 0.2 m/s near
obstacles).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from vsplam.datasets.errors import InputError


def _positive(obj: object, what: str) -> None:
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if isinstance(value, int | float) and not (math.isfinite(value) and value > 0):
            raise InputError(None, f"{what}.{f.name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class RobotLimits:
    v_max: float = 0.4  # m/s
    v_near: float = 0.2  # m/s within ``near_distance`` of an obstacle
    near_distance: float = 0.6  # m
    omega_max: float = 1.0  # rad/s
    a_max: float = 0.5  # m/s^2, braking into and pulling out of a cusp (a reversal)

    def __post_init__(self) -> None:
        _positive(self, "robot")


@dataclass(frozen=True)
class TrackerBudget:
    """The tracker's per-frame pixel budget ``b`` (its fine search radius, px), the frame rate
    F (frames/s) and the focal length f (px) of the camera it tracks.

    :func:`vsplam.planning.budget.budget_from_run_log` reads all three from a run's log.
    """

    pixels_per_frame: float
    fps: float
    focal_px: float

    def __post_init__(self) -> None:
        _positive(self, "tracker budget")

    @property
    def rate_per_s(self) -> float:
        """b * F / f (1/s): the turn rate that spends the whole budget, and v_max(Z) / Z."""
        return self.pixels_per_frame * self.fps / self.focal_px


def v_max_from_depth(
    depth_m: np.ndarray,
    budget: TrackerBudget,
    robot: RobotLimits,
    clearance_m: np.ndarray | None = None,
) -> np.ndarray:
    """Speed limit (m/s) for a median scene depth Z (m), clipped to the robot's limits."""
    depth = np.asarray(depth_m, dtype=np.float64)
    v = budget.rate_per_s * depth
    v = np.minimum(v, robot.v_max)
    if clearance_m is not None:
        v = np.where(np.asarray(clearance_m) < robot.near_distance, np.minimum(v, robot.v_near), v)
    return v


def omega_max(budget: TrackerBudget, robot: RobotLimits) -> float:
    """Turn-rate limit (rad/s): the pixel budget spent on rotation, clipped to the robot's."""
    return float(min(budget.rate_per_s, robot.omega_max))


def curvature_bound(depth_m: float, budget: TrackerBudget, robot: RobotLimits) -> float:
    """phi (rad/m): the heading change per metre that keeps a turn at v_max within the
    budget, omega_max / v_max(Z)."""
    return float(omega_max(budget, robot) / v_max_from_depth(np.array([depth_m]), budget, robot)[0])
