"""A unicycle robot carrying a camera, and the trajectories it can drive.

Frames: the robot base frame has x forward, y left, z up, at floor level; the world frame is
z up. The camera (x right, y down, z forward) sits on a mount: ``forward`` metres ahead of the
base origin, ``height`` above the floor, turned by ``yaw`` about z (left positive) and pitched
down by ``pitch`` radians.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.datasets.poses import make_transform
from vsplam.datasets.trajectory import Trajectory

PATTERNS = ("circle", "figure8", "line-turn")

# Camera axes in the base frame at zero pitch and yaw: cam z = base x, cam x = -base y,
# cam y = -base z.
R_BASE_CAM0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Mount:
    """Where the camera sits on the robot (metres, radians)."""

    height: float = 0.6
    pitch: float = 0.1
    forward: float = 0.1
    yaw: float = 0.0

    def T_base_cam(self) -> np.ndarray:
        cy, sy = np.cos(self.yaw), np.sin(self.yaw)
        Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        cp, sp = np.cos(self.pitch), np.sin(self.pitch)
        # About cam x by -pitch: cam z (forward) turns toward cam +y (down) for pitch > 0.
        Rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, sp], [0.0, -sp, cp]])
        return make_transform(Rz @ R_BASE_CAM0 @ Rx, [self.forward, 0.0, self.height])


@dataclass(frozen=True)
class RobotPath:
    """Timestamped unicycle poses.

    Attributes:
        t_ns: (N,) int64 strictly increasing times.
        xy: (N, 2) base position, world frame, metres.
        theta: (N,) heading, radians (continuous, not wrapped).
    """

    t_ns: np.ndarray
    xy: np.ndarray
    theta: np.ndarray

    def T_world_base(self) -> np.ndarray:
        c, s = np.cos(self.theta), np.sin(self.theta)
        R = np.zeros((len(c), 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
        return make_transform(R, np.c_[self.xy, np.zeros(len(c))])

    def camera_trajectory(self, mount: Mount) -> Trajectory:
        """T_world_cam at every sample."""
        return Trajectory(self.t_ns, self.T_world_base() @ mount.T_base_cam())

    def resample(self, t_ns: np.ndarray) -> RobotPath:
        """Linear interpolation of position and heading at times inside the path."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        t_ns = t_ns[(t_ns >= self.t_ns[0]) & (t_ns <= self.t_ns[-1])]
        ts = (self.t_ns - self.t_ns[0]) * 1e-9
        tq = (t_ns - self.t_ns[0]) * 1e-9
        xy = np.c_[np.interp(tq, ts, self.xy[:, 0]), np.interp(tq, ts, self.xy[:, 1])]
        return RobotPath(t_ns, xy, np.interp(tq, ts, np.unwrap(self.theta)))


def _timed(points: np.ndarray, speed: float, start_ns: int = 0) -> RobotPath:
    """A path through dense points (N, 2), driven at constant speed, heading along it."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    d = np.gradient(points, axis=0)
    theta = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    keep = np.concatenate([[True], np.diff(s) > 1e-12])
    t = start_ns + np.round(s[keep] / speed * 1e9).astype(np.int64)
    return RobotPath(t, points[keep], theta[keep])


def pattern(
    name: str, center: tuple[float, float], radius: float, speed: float = 0.3, laps: int = 1
) -> RobotPath:
    """A built-in path centred at ``center`` (world xy) within ``radius`` metres, driven
    ``laps`` times without stopping (the closed patterns).

    - ``circle``: a loop of radius ``radius``, counter-clockwise.
    - ``figure8``: a lemniscate of half-width ``radius`` (turns both ways).
    - ``line-turn``: a straight line, a sharp 90-degree turn in place (1.5 rad/s), and a
      straight line: the motion that breaks monocular tracking in the paper (one lap only).
    """
    cx, cy = center
    if speed <= 0 or radius <= 0:
        raise InputError(None, f"speed and radius must be positive, got {speed}, {radius}")
    if not (isinstance(laps, int) and laps >= 1):
        raise InputError(None, f"laps must be a whole number >= 1, got {laps}")
    if name == "circle":
        a = np.linspace(-np.pi / 2, -np.pi / 2 + 2 * np.pi * laps, 2000 * laps)
        return _timed(np.c_[cx + radius * np.cos(a), cy + radius * np.sin(a)], speed)
    if name == "figure8":
        a = np.linspace(0, 2 * np.pi * laps, 4000 * laps)
        return _timed(
            np.c_[cx + radius * np.sin(a), cy + 0.6 * radius * np.sin(a) * np.cos(a)], speed
        )
    if name == "line-turn":
        if laps != 1:
            raise InputError(None, f"line-turn is not a closed pattern: laps must be 1, got {laps}")
        leg = radius
        first = _timed(np.c_[np.linspace(cx - leg, cx, 500), np.full(500, cy - leg / 2)], speed)
        turn_s = (np.pi / 2) / 1.5
        tt = first.t_ns[-1] + np.round(np.linspace(0, turn_s, 60)[1:] * 1e9).astype(np.int64)
        th = np.linspace(0, np.pi / 2, 60)[1:]
        second = _timed(
            np.c_[np.full(500, cx), np.linspace(cy - leg / 2, cy + leg / 2, 500)],
            speed,
            int(tt[-1]),
        )
        return RobotPath(
            np.concatenate([first.t_ns, tt, second.t_ns[1:]]),
            np.concatenate([first.xy, np.repeat(first.xy[-1:], len(tt), axis=0), second.xy[1:]]),
            np.concatenate([first.theta, th, second.theta[1:]]),
        )
    raise InputError(None, f"unknown trajectory pattern {name!r}; valid: {', '.join(PATTERNS)}")


def path_from_plan_log(path: str | Path) -> RobotPath:
    """The robot path of a planning log (``/plan/profile``: t, x, y, theta)."""
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.reader import LogReader

    with LogReader(path) as reader:
        profile = None
        for m in reader.messages([topics.PLAN_PROFILE]):
            profile = m.message
    if profile is None or len(profile.t) < 2:
        raise InputError(path, f"no {topics.PLAN_PROFILE} with at least two samples")
    t = np.round(np.asarray(profile.t) * 1e9).astype(np.int64)
    if np.any(np.diff(t) <= 0):
        raise InputError(path, "plan profile times are not increasing")
    return RobotPath(t, np.c_[profile.x, profile.y], np.unwrap(np.asarray(profile.theta)))
