"""Planning inputs from a simulator world: obstacles as circles for the path NLP, free-space
checks, and the depth query (median depth the camera would see from a robot pose)."""

from __future__ import annotations

import math

import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.datasets.sim.world import World
from vsplam.planning.flatness import Obstacle2D


def random_free_point(
    world: World, rng: np.random.Generator, margin: float, tries: int = 2000
) -> tuple[float, float]:
    """A uniform random (x, y) of the world's bounding box that is at least ``margin`` m inside
    the free space (rejection sampling); InputError when ``tries`` draws found none."""
    x0, y0, x1, y1 = world.bounds()
    for _ in range(tries):
        p = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
        if world.inside_free_space(np.array([p]), margin)[0]:
            return p
    raise InputError(None, f"no free point {margin} m inside the world in {tries} draws")


def obstacle_circles(world: World, robot_radius: float) -> tuple[Obstacle2D, ...]:
    """Each obstacle footprint as its enclosing circle, inflated by the robot radius."""
    out = []
    for fp in world.obstacle_polygons():
        c = fp.mean(axis=0)
        r = float(np.max(np.linalg.norm(fp - c, axis=1)))
        out.append(Obstacle2D(float(c[0]), float(c[1]), r + robot_radius))
    return tuple(out)


def _segments(world: World) -> np.ndarray:
    """(S, 2, 2) wall and obstacle edges in the floor plane."""
    return world.floor_segments


def median_depth(
    world: World, x: float, y: float, theta: float, hfov: float = math.radians(65.0), rays: int = 33
) -> float:
    """Median depth (m, along the optical axis) of the walls and obstacles seen across the
    horizontal field of view from (x, y, theta): a 2D ray cast in the floor plane."""
    segs = _segments(world)
    a, b = segs[:, 0], segs[:, 1]
    angles = theta + np.linspace(-hfov / 2, hfov / 2, rays)
    d = np.c_[np.cos(angles), np.sin(angles)]  # (R, 2)
    e = b - a  # (S, 2)
    p = np.array([x, y])
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (R, S)
    w = a[None] - p  # (1, S, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / denom
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / denom
    hit = (t > 1e-6) & (u >= 0) & (u <= 1)
    dist = np.where(hit, t, np.inf).min(axis=1)
    z = dist * np.cos(angles - theta)
    z = z[np.isfinite(z)]
    return float(np.median(z)) if len(z) else float("inf")


def clearance(world: World, xy: np.ndarray) -> np.ndarray:
    """(N,) distance from points (N, 2) to the nearest wall or obstacle edge."""
    segs = _segments(world)
    best = np.full(len(xy), np.inf)
    for a, b in segs:
        ab = b - a
        t = np.clip(((xy - a) @ ab) / (ab @ ab), 0, 1)
        best = np.minimum(best, np.linalg.norm(xy - (a + t[:, None] * ab), axis=1))
    return best
