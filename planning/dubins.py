"""Dubins paths: the shortest forward path between two poses with curvature at most 1 / R.

Closed-form geometry (Dubins 1957; the word formulas of Shkel and Lumelsky 2001): the shortest
path is one of six words of at most three pieces, L (left arc, curvature +1/R), S (straight)
and R (right arc, curvature -1/R): LSL, RSR, LSR, RSL, RLR, LRL. Poses are (x, y, theta) in
the world frame (metres, radians, theta counter-clockwise from +x); lengths are metres along
the path and curvatures rad/m (positive = turning left).

The flatness planner (:mod:`vsplam.planning.flatness`) uses a Dubins path as its skeleton:
waypoints, headings and curvatures at the split points come from it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

WORDS = ("LSL", "RSR", "LSR", "RSL", "RLR", "LRL")
_SIGN = {"L": 1.0, "S": 0.0, "R": -1.0}
TWO_PI = 2.0 * math.pi

FreeSpace = Callable[[np.ndarray], np.ndarray]
"""A free-space test: (N, 2) world points (m) -> (N,) bool, True where the robot fits."""
PathFamily = Callable[[tuple[float, float, float], tuple[float, float, float], float], list]
"""Candidate paths between two poses with a turning radius (m), shortest first."""


def _mod2pi(a: float) -> float:
    return a - TWO_PI * math.floor(a / TWO_PI)


class FreeTest:
    """The free-space test of a skeleton path (one with ``length`` and ``sample``)."""

    def is_free(
        self,
        free_space: FreeSpace | None = None,
        circles: tuple[tuple[float, float, float], ...] = (),
        step: float = 0.05,
        tube: float = 0.0,
    ) -> bool:
        """Whether samples every ``step`` metres pass ``free_space`` and keep out of the
        circles (x, y, r; world frame, metres). With ``tube`` > 0 the samples offset by
        +-tube (m) across the path must pass ``free_space`` too: clearance for a path that
        follows this one closely but not exactly."""
        return _free_words([self], free_space, circles, tube, step)[0]


@dataclass(frozen=True)
class DubinsPath(FreeTest):
    """A word of arcs and lines driven forward from ``start``: piece lengths (metres) and
    turning radius (m). A Dubins path has three pieces; a leg of a Reeds-Shepp path
    (:mod:`vsplam.planning.reeds_shepp`), in its direction of travel, has one to three."""

    start: tuple[float, float, float]
    word: str
    lengths: tuple[float, ...]  # metres per piece, one per letter of ``word``
    radius: float

    @property
    def length(self) -> float:
        """Total length (m)."""
        return float(sum(self.lengths))

    @property
    def rotation(self) -> float:
        """Total heading change (rad): the integral of |dtheta/ds| over the path."""
        return float(sum(abs(k) * u for k, u in zip(self.curvatures(), self.lengths, strict=True)))

    def curvatures(self) -> tuple[float, ...]:
        """Signed curvature (rad/m) of each piece."""
        return tuple(_SIGN[c] / self.radius for c in self.word)

    def sample(self, s: np.ndarray) -> dict[str, np.ndarray]:
        """Exact poses at arc lengths ``s`` (m, clipped to [0, length]): x, y (m), theta
        (rad, unwrapped: continuous along the path), kappa (rad/m, of the piece s falls in;
        the later piece at a junction)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        curvatures = self.curvatures()
        starts = [tuple(float(v) for v in self.start)]  # the pose where each piece begins
        begins = [0.0]  # the arc length where each piece begins
        for seg_len, curv in zip(self.lengths[:-1], curvatures[:-1], strict=True):
            starts.append(_advance_scalar(*starts[-1], seg_len, curv))
            begins.append(begins[-1] + seg_len)
        k = np.clip(np.searchsorted(np.array(begins), s, side="right") - 1, 0, len(begins) - 1)
        px, py, pth = (np.array(v)[k] for v in zip(*starts, strict=True))
        kappa = np.array(curvatures)[k]
        u = s - np.array(begins)[k]
        th = pth + kappa * u
        straight = kappa == 0.0
        r = 1.0 / np.where(straight, 1.0, kappa)
        x = np.where(straight, px + u * np.cos(pth), px + r * (np.sin(th) - np.sin(pth)))
        y = np.where(straight, py + u * np.sin(pth), py - r * (np.cos(th) - np.cos(pth)))
        return {"s": s, "x": x, "y": y, "theta": th, "kappa": kappa}

    def end(self) -> tuple[float, float, float]:
        """The final pose (x, y, theta wrapped to [-pi, pi))."""
        x, y, th = (float(v) for v in self.start)
        for seg_len, curv in zip(self.lengths, self.curvatures(), strict=True):
            x, y, th = _advance_scalar(x, y, th, seg_len, curv)
        return x, y, _wrap(th)


def _advance_scalar(
    x: float, y: float, th: float, u: float, curv: float
) -> tuple[float, float, float]:
    """:func:`_advance` for one arc length, in plain floats (no array overhead)."""
    if curv == 0.0:
        return x + u * math.cos(th), y + u * math.sin(th), th
    r = 1.0 / curv
    th1 = th + curv * u
    return x + r * (math.sin(th1) - math.sin(th)), y - r * (math.cos(th1) - math.cos(th)), th1


def _wrap(a: float) -> float:
    return (a + math.pi) % TWO_PI - math.pi


def _word_lengths(word: str, d: float, a: float, b: float) -> tuple[float, float, float] | None:
    """Normalised piece lengths (t, p, q) of a word for the canonical problem: start at the
    origin with heading a, goal at (d, 0) with heading b, unit radius; None if infeasible."""
    sa, sb, ca, cb = math.sin(a), math.sin(b), math.cos(a), math.cos(b)
    c_ab = math.cos(a - b)
    if word == "LSL":
        p2 = 2 + d * d - 2 * c_ab + 2 * d * (sa - sb)
        if p2 < 0:
            return None
        t1 = math.atan2(cb - ca, d + sa - sb)
        return _mod2pi(t1 - a), math.sqrt(p2), _mod2pi(b - t1)
    if word == "RSR":
        p2 = 2 + d * d - 2 * c_ab + 2 * d * (sb - sa)
        if p2 < 0:
            return None
        t1 = math.atan2(ca - cb, d - sa + sb)
        return _mod2pi(a - t1), math.sqrt(p2), _mod2pi(t1 - b)
    if word == "LSR":
        p2 = -2 + d * d + 2 * c_ab + 2 * d * (sa + sb)
        if p2 < 0:
            return None
        p = math.sqrt(p2)
        t1 = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        return _mod2pi(t1 - a), p, _mod2pi(t1 - b)
    if word == "RSL":
        p2 = -2 + d * d + 2 * c_ab - 2 * d * (sa + sb)
        if p2 < 0:
            return None
        p = math.sqrt(p2)
        t1 = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        return _mod2pi(a - t1), p, _mod2pi(b - t1)
    if word == "RLR":
        c = (6 - d * d + 2 * c_ab + 2 * d * (sa - sb)) / 8
        if abs(c) > 1:
            return None
        p = _mod2pi(TWO_PI - math.acos(c))
        t = _mod2pi(a - math.atan2(ca - cb, d - sa + sb) + p / 2)
        return t, p, _mod2pi(a - b - t + p)
    if word == "LRL":
        c = (6 - d * d + 2 * c_ab + 2 * d * (sb - sa)) / 8
        if abs(c) > 1:
            return None
        p = _mod2pi(TWO_PI - math.acos(c))
        t = _mod2pi(-a - math.atan2(ca - cb, d + sa - sb) + p / 2)
        return t, p, _mod2pi(b - a - t + p)
    raise ValueError(f"unknown Dubins word {word!r}")


def dubins_paths(
    start: tuple[float, float, float], goal: tuple[float, float, float], radius: float
) -> list[DubinsPath]:
    """Every feasible Dubins word from start to goal (world poses) with turning radius
    ``radius`` (m), shortest first."""
    if radius <= 0:
        raise ValueError("the turning radius must be positive")
    dx, dy = goal[0] - start[0], goal[1] - start[1]
    d = math.hypot(dx, dy) / radius
    th = math.atan2(dy, dx) if d > 0 else 0.0
    a, b = _mod2pi(start[2] - th), _mod2pi(goal[2] - th)
    out = []
    for word in WORDS:
        tpq = _word_lengths(word, d, a, b)
        if tpq is None:
            continue
        path = DubinsPath(
            (float(start[0]), float(start[1]), float(start[2])),
            word,
            tuple(radius * v for v in tpq),  # type: ignore[arg-type]
            radius,
        )
        # guard against round-off in a degenerate word: keep only words that arrive
        e = path.end()
        if (
            math.hypot(e[0] - goal[0], e[1] - goal[1]) > 1e-6 * max(radius, 1.0)
            or abs(_wrap(e[2] - goal[2])) > 1e-6
        ):
            continue
        out.append(path)
    out.sort(key=lambda p: p.length)
    return out


def skeletons(
    start: tuple[float, float, float],
    goal: tuple[float, float, float],
    radius: float,
    free_space: FreeSpace | None = None,
    circles: tuple[tuple[float, float, float], ...] = (),
    tube: float = 0.0,
    detour_m: tuple[float, ...] = (0.3, 0.8),
    limit: int | None = None,
    family: PathFamily | None = None,
) -> tuple[list[list[DubinsPath]], str]:
    """Chains of Dubins paths from start to goal that stay in free space, shortest first,
    and which test they pass. ``family`` gives the candidate paths between two poses,
    shortest first (default :func:`dubins_paths`; the flatness planner adds Reeds-Shepp
    paths when the robot may reverse: any path with ``length``, ``sample`` and
    ``is_free`` serves).

    The free words of the direct Dubins path come first; when the shortest word (free or
    not) is blocked by a circle, chains through one intermediate pose beside each blocking
    circle are added (on either side of the start-goal line, ``detour_m`` metres beyond the
    circle, heading along the line): a Dubins path alone cannot go round an obstacle.

    The test is relaxed step by step until some chain passes: "circles+tube" (out of the
    circles, and ``free_space`` with the tube clearance), "tube" (``free_space`` with the
    tube only: the circles, enclosing circles of obstacles, can block a gap the free space
    has), "free" (``free_space`` alone); "none" returns the direct words as they are, for
    the NLP to try. With ``limit``, only the ``limit`` shortest chains of the first test
    that has any (the same as the first ``limit`` without it: detour chains are checked in
    the order of a lower bound of their length, and no further once ``limit`` chains are
    known to be shorter than the next bound)."""
    family = family or dubins_paths
    words = family(start, goal, radius)
    tiers: list[tuple[str, tuple, float]] = [("circles+tube", circles, tube)]
    if free_space is not None:
        tiers += [("tube", (), tube), ("free", (), 0.0)]
    for name, circ, tb in tiers:
        out = _chains(
            start, goal, radius, words, free_space, circ, tb, circles, detour_m, limit, family
        )
        if out:
            return out, name
    return [[w] for w in words][:limit], "none"


def _free_words(
    words: list[DubinsPath],
    free_space: FreeSpace | None,
    circles: tuple[tuple[float, float, float], ...],
    tube: float,
    step: float = 0.05,
) -> list[bool]:
    """:meth:`DubinsPath.is_free` for several words with one call of ``free_space``."""
    pts, owner, ok = [], [], []
    for k, w in enumerate(words):
        n = max(2, math.ceil(w.length / step) + 1)
        p = w.sample(np.linspace(0.0, w.length, n))
        xy = np.c_[p["x"], p["y"]]
        ok.append(all(np.all(np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) >= r) for cx, cy, r in circles))
        if tube > 0:
            nrm = np.c_[-np.sin(p["theta"]), np.cos(p["theta"])]
            xy = np.r_[xy, xy + tube * nrm, xy - tube * nrm]
        pts.append(xy)
        owner.append(np.full(len(xy), k))
    if free_space is not None and words:
        inside = free_space(np.concatenate(pts))
        own = np.concatenate(owner)
        ok = [o and bool(np.all(inside[own == k])) for k, o in enumerate(ok)]
    return ok


def _chains(
    start: tuple[float, float, float],
    goal: tuple[float, float, float],
    radius: float,
    words: list[DubinsPath],
    free_space: FreeSpace | None,
    circ: tuple[tuple[float, float, float], ...],
    tube: float,
    blockers_of: tuple[tuple[float, float, float], ...],
    detour_m: tuple[float, ...],
    limit: int | None = None,
    family: PathFamily | None = None,
) -> list[list[DubinsPath]]:
    """The free chains of one test of :func:`skeletons`, shortest first (the first
    ``limit`` of them)."""
    family = family or dubins_paths
    free = _free_words(words, free_space, circ, tube)
    out: list[tuple[float, list[DubinsPath]]] = [
        (w.length, [w]) for w, f in zip(words, free, strict=True) if f
    ]
    if words and (not out or out[0][1][0] is not words[0]):
        blockers = [c for c in blockers_of if not words[0].is_free(None, (c,))]
        ux, uy = goal[0] - start[0], goal[1] - start[1]
        norm = math.hypot(ux, uy)
        vias = []
        if norm > 1e-9:
            ux, uy = ux / norm, uy / norm
            heading = math.atan2(uy, ux)
            vias = [
                (cx - side * uy * (r + m), cy + side * ux * (r + m), heading)
                for cx, cy, r in blockers
                for side in (1.0, -1.0)
                for m in detour_m
            ]
        if vias and free_space is not None:  # one call for all the detour poses
            inside = free_space(np.array([v[:2] for v in vias]))
            vias = [v for v, f in zip(vias, inside, strict=True) if f]
        # a lower bound of each detour chain's length: its legs' shortest words, free or not
        cands = []
        for via in vias:
            first, second = family(start, via, radius), family(via, goal, radius)
            if first and second:
                cands.append((first[0].length + second[0].length, first, second))
        cands.sort(key=lambda t: t[0])
        for bound, first_words, second_words in cands:
            if limit is not None and len(out) >= limit:
                out.sort(key=lambda t: t[0])
                if out[limit - 1][0] <= bound:
                    break
            first = _first_free(first_words, free_space, circ, tube)
            if first is None:
                continue
            second = _first_free(second_words, free_space, circ, tube)
            if second is not None:
                out.append((first.length + second.length, [first, second]))
    out.sort(key=lambda t: t[0])
    return [chain for _, chain in out][:limit]


def _first_free(
    words: list[DubinsPath],
    free_space: FreeSpace | None,
    circles: tuple[tuple[float, float, float], ...],
    tube: float,
) -> DubinsPath | None:
    """The shortest of ``words`` (sorted) that stays in free space, None if none does: the
    shortest alone first (it usually is free), then the rest with one call of the test."""
    if words and _free_words(words[:1], free_space, circles, tube)[0]:
        return words[0]
    for p, f in zip(words[1:], _free_words(words[1:], free_space, circles, tube), strict=True):
        if f:
            return p
    return None
