"""Reeds-Shepp paths: the shortest path between two poses with curvature at most 1 / R for a
robot that may drive forward and backward (Reeds and Shepp 1990), from OMPL
(``ompl.base.ReedsSheppStateSpace``, extra ``plan``).

OMPL gives the shortest path's length and its poses (``interpolate``) but not its pieces. They
are read off the poses: the path is a sequence of arcs of radius R and straight lines, each
driven forward or backward, so every short step along it has one of six (direction,
curvature) classes; the boundaries between classes are found by bisection on OMPL's
interpolation (to 1e-10 of the length), and the pieces rebuilt from them reach OMPL's end pose
(checked). A run of pieces driven in one direction is a *leg*; legs meet at *cusps*, where the
robot stops and reverses.

Poses are (x, y, theta) in the world frame (metres, radians); theta is the robot's (and its
forward camera's) heading. A leg is a :class:`~vsplam.planning.dubins.DubinsPath` in its
*heading of travel*: theta for a forward leg, theta + pi for a reversing one. The curvature
dtheta/ds (s the distance travelled) is the same in both headings.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from vsplam.planning.dubins import DubinsPath, FreeTest, _wrap

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class Leg:
    """A piece of a path driven in one direction.

    Attributes:
        path: the leg in its heading of travel (theta + pi when reversing).
        direction: +1 forward, -1 reversing.
    """

    path: DubinsPath
    direction: int

    def body_pose(self, s: float) -> Pose:
        """The robot's pose (heading theta, not the heading of travel) at ``s`` metres."""
        p = self.path.sample(np.array([s]))
        flip = math.pi if self.direction < 0 else 0.0
        return float(p["x"][0]), float(p["y"][0]), float(p["theta"][0]) + flip


@dataclass(frozen=True)
class ReedsSheppPath(FreeTest):
    """A Reeds-Shepp path: legs of alternating direction from ``start`` (the robot's pose)."""

    start: Pose
    legs: tuple[Leg, ...]
    radius: float

    @property
    def length(self) -> float:
        """Total length (m)."""
        return float(sum(leg.path.length for leg in self.legs))

    @property
    def rotation(self) -> float:
        """Total heading change (rad): the camera's rotation along the path."""
        return float(sum(leg.path.rotation for leg in self.legs))

    @property
    def cusps(self) -> int:
        """Where the robot stops and reverses."""
        return len(self.legs) - 1

    @property
    def word(self) -> str:
        """The pieces, each letter with its direction: e.g. ``L-S-|R+`` ('|' a cusp)."""
        return "|".join(
            "".join(f"{c}{'+' if leg.direction > 0 else '-'}" for c in leg.path.word)
            for leg in self.legs
        )

    def sample(self, s: np.ndarray) -> dict[str, np.ndarray]:
        """Poses at arc lengths ``s`` (m, clipped to [0, length]): x, y (m), theta (the
        robot's heading, rad, continuous through the cusps), kappa (dtheta/ds, rad/m, per
        metre travelled), direction (+1 / -1; the later leg at a cusp)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        out = {k: np.zeros(s.shape) for k in ("x", "y", "theta", "kappa", "direction")}
        s0 = 0.0
        for k, leg in enumerate(self.legs):
            last = k == len(self.legs) - 1
            mine = (s >= s0) & ((s < s0 + leg.path.length) | last)
            p = leg.path.sample(np.where(mine, s - s0, 0.0))
            flip = math.pi if leg.direction < 0 else 0.0
            for key, val in (
                ("x", p["x"]),
                ("y", p["y"]),
                ("theta", p["theta"] - flip),
                ("kappa", p["kappa"]),
                ("direction", np.full(s.shape, float(leg.direction))),
            ):
                out[key] = np.where(mine, val, out[key])
            s0 += leg.path.length
        # the heading of travel flips by pi at a cusp and back: keep theta continuous
        out["theta"] = np.unwrap(out["theta"]) if len(s) > 1 else out["theta"]
        out["s"] = s
        return out

    def end(self) -> Pose:
        """The final pose (theta wrapped to [-pi, pi))."""
        x, y, th = self.legs[-1].body_pose(self.legs[-1].path.length)
        return x, y, _wrap(th)


def legs_of(path: DubinsPath | ReedsSheppPath) -> tuple[Leg, ...]:
    """The legs of a skeleton path: a Dubins path is one forward leg."""
    if isinstance(path, ReedsSheppPath):
        return path.legs
    return (Leg(path, 1),)


def reeds_shepp_path(start: Pose, goal: Pose, radius: float) -> ReedsSheppPath | None:
    """OMPL's shortest Reeds-Shepp path from ``start`` to ``goal`` (world poses) with turning
    radius ``radius`` (m); None when its pieces cannot be recovered to 1e-6 m of the goal.
    Raises ImportError (naming the extra) without OMPL. Results are cached (the skeleton
    search asks for the same pairs at every tier of its test)."""
    return _reeds_shepp_path(
        tuple(float(v) for v in start), tuple(float(v) for v in goal), float(radius)
    )


@functools.lru_cache(maxsize=4096)
def _reeds_shepp_path(start: Pose, goal: Pose, radius: float) -> ReedsSheppPath | None:
    if radius <= 0:
        raise ValueError("the turning radius must be positive")
    space = _space(float(radius))
    a, b, c = space.allocState(), space.allocState(), space.allocState()
    for st, p in ((a, start), (b, goal)):
        st.setX(float(p[0]))
        st.setY(float(p[1]))
        st.setYaw(float(p[2]))
    length = float(space.distance(a, b))
    start = (float(start[0]), float(start[1]), float(start[2]))
    if length <= 1e-12:
        return None

    def pose(t: float) -> tuple[float, float, float]:
        space.interpolate(a, b, min(max(t, 0.0), 1.0), c)
        return c.getX(), c.getY(), c.getYaw()

    for n in (64, 4096):  # a piece shorter than 1/64 of the path can hide between samples
        path = _recover(pose, start, length, float(radius), n)
        e = path.end()
        if math.hypot(e[0] - goal[0], e[1] - goal[1]) <= 1e-6 * max(radius, 1.0) and (
            abs(_wrap(e[2] - goal[2])) <= 1e-6
        ):
            return path
    return None


def _recover(
    pose: Callable[[float], Pose], start: Pose, length: float, radius: float, n: int
) -> ReedsSheppPath:
    """The pieces of the path whose poses ``pose(t)`` (t in [0, 1]) gives, from ``n``
    samples and bisection at every change of (direction, curvature)."""
    h = 1e-9  # a class step, as a fraction of the length

    def klass(t: float) -> tuple[int, int]:
        """(direction, curvature sign) of the step [t, t + h] (t in [0, 1 - h])."""
        x0, y0, t0 = pose(t)
        x1, y1, t1 = pose(t + h)
        along = (x1 - x0) * math.cos(t0) + (y1 - y0) * math.sin(t0)
        turn = _wrap(t1 - t0) / (length * h / radius)  # +-1 on arcs, 0 on lines
        return (1 if along >= 0 else -1), (0 if abs(turn) < 0.5 else (1 if turn > 0 else -1))

    ts = np.linspace(0.0, 1.0 - h, n)
    classes = [klass(float(t)) for t in ts]
    cuts, pieces = [0.0], [classes[0]]
    for k in range(1, n):
        if classes[k] == classes[k - 1]:
            continue
        lo, hi = float(ts[k - 1]), float(ts[k])
        while hi - lo > h:  # the boundary to within one class step
            mid = 0.5 * (lo + hi)
            if klass(mid) == classes[k - 1]:
                lo = mid
            else:
                hi = mid
        cuts.append(hi)
        pieces.append(classes[k])
    cuts.append(1.0)
    legs: list[Leg] = []
    x, y, th = start
    word, lengths, direction = "", [], pieces[0][0]
    for (d, turn), t0, t1 in zip(pieces, cuts[:-1], cuts[1:], strict=True):
        if d != direction:
            legs.append(_leg((x, y, th), word, lengths, direction, radius))
            x, y, th = legs[-1].body_pose(legs[-1].path.length)
            word, lengths, direction = "", [], d
        word += {1: "L", 0: "S", -1: "R"}[turn]
        lengths.append(length * (t1 - t0))
    legs.append(_leg((x, y, th), word, lengths, direction, radius))
    return ReedsSheppPath(start, tuple(legs), radius)


def reeds_shepp_paths(start: Pose, goal: Pose, radius: float) -> list[ReedsSheppPath]:
    """The shortest Reeds-Shepp path as a candidate list (a :data:`PathFamily`): empty when
    it drives forward only (then it is a Dubins word) or cannot be recovered."""
    path = reeds_shepp_path(start, goal, radius)
    reverses = path is not None and any(leg.direction < 0 for leg in path.legs)
    return [path] if reverses else []


def _leg(start: Pose, word: str, lengths: list[float], direction: int, radius: float) -> Leg:
    """A leg from the robot's pose ``start`` (its path in the heading of travel)."""
    flip = math.pi if direction < 0 else 0.0
    travel = (start[0], start[1], start[2] + flip)
    return Leg(DubinsPath(travel, word, tuple(lengths), radius), direction)


@functools.lru_cache(maxsize=16)
def _space(radius: float) -> Any:  # an ompl.base.ReedsSheppStateSpace
    try:
        import ompl.base as ob
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("Reeds-Shepp paths need OMPL (pip install -e '.[plan]')") from exc
    return ob.ReedsSheppStateSpace(radius)


def trimmed(path: ReedsSheppPath, min_leg: float) -> ReedsSheppPath | None:
    """``path`` without a first or last leg shorter than ``min_leg`` (m; OMPL's optimum can
    end with a reversal of a millimetre, which would be a cusp for nothing). None when a
    leg between two cusps is that short or no reversing leg is left."""
    legs = list(path.legs)
    if len(legs) > 1 and legs[0].path.length < min_leg:
        legs.pop(0)
    if len(legs) > 1 and legs[-1].path.length < min_leg:
        legs.pop()
    if any(leg.path.length < min_leg for leg in legs) or all(leg.direction > 0 for leg in legs):
        return None
    start = legs[0].body_pose(0.0)
    return ReedsSheppPath(start, tuple(legs), path.radius)


__all__ = ["Leg", "ReedsSheppPath", "legs_of", "reeds_shepp_path", "reeds_shepp_paths", "trimmed"]
