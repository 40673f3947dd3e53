"""``vsplam bench plan``: the flatness planner over random start/goal pairs in random
simulator rooms, with the RRT baseline (OMPL) on the same pairs.

Figures: success rate, solve time (median, 95th percentile), the largest violation of (7) on
the dense grid, path length and traversal time against RRT. (The TOPP-RA comparison of the
traversal time is not implemented yet.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.datasets.sim.world import World
from vsplam.frontend.config import TrackingConfig
from vsplam.planning.limits import RobotLimits, TrackerBudget
from vsplam.tools.plan_cli import plan_on_world, plan_rrt


@dataclass
class PlanBench:
    pairs: int = 0
    flat_ok: int = 0
    rrt_ok: int = 0
    solve_ms: list[float] = field(default_factory=list)
    violation: list[float] = field(default_factory=list)
    length_ratio: list[float] = field(default_factory=list)
    duration_ratio: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)


def _free_point(world: World, rng: np.random.Generator, margin: float) -> tuple[float, float]:
    x0, y0, x1, y1 = world.bounds()
    for _ in range(1000):
        p = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
        if world.inside_free_space(np.array([p]), margin)[0]:
            return p
    raise RuntimeError("no free point")


def run(pairs: int = 50, seed: int = 0, per_world: int = 5) -> PlanBench:
    rng = np.random.default_rng(seed)
    robot, budget = RobotLimits(), TrackerBudget(TrackingConfig().fine_radius, 30.0, 500.0)
    out = PlanBench()
    world = None
    for k in range(pairs):
        if k % per_world == 0:
            world = World.random(rng, "room")
        while True:
            a, b = _free_point(world, rng, 0.6), _free_point(world, rng, 0.6)
            if math.dist(a, b) >= 2.5:
                break
        start = (*a, float(rng.uniform(-math.pi, math.pi)))
        goal = (*b, float(rng.uniform(-math.pi, math.pi)))
        out.pairs += 1
        try:
            _rrt_prof, rrt_info = plan_rrt(world, start, goal, robot, 0.25, seed=k)
            out.rrt_ok += 1
        except InputError:
            rrt_info = None
        try:
            _, _prof, info = plan_on_world(world, start, goal, budget, robot, 0.25)
        except InputError as exc:
            out.failures.append(str(exc))
            continue
        out.flat_ok += 1
        out.solve_ms.append(info["solve_ms"])
        out.violation.append(info["max_violation_of_phi"])
        if rrt_info is not None:
            out.length_ratio.append(info["length_m"] / rrt_info["length_m"])
            out.duration_ratio.append(info["duration_s"] / rrt_info["duration_s"])
    return out


def format_result(r: PlanBench) -> str:
    ms = np.array(r.solve_ms) if r.solve_ms else np.array([np.nan])
    v = np.array(r.violation) if r.violation else np.array([np.nan])
    lines = [
        f"bench plan: {r.pairs} random start/goal pairs in random rooms",
        f"  flatness planner success {r.flat_ok}/{r.pairs} ({100 * r.flat_ok / max(r.pairs, 1):.0f}%)   RRT success {r.rrt_ok}/{r.pairs}",
        f"  solve time  median {np.median(ms):.0f} ms   95th percentile {np.percentile(ms, 95):.0f} ms   (target median <= 50 ms)",
        f"  violation of (7) on the dense grid: max {100 * np.max(v):.2f}% of phi, median {100 * np.median(v):.2f}%   (target <= 1%)",
    ]
    if r.length_ratio:
        lines.append(
            f"  path length flat / RRT: median {np.median(r.length_ratio):.2f}   traversal time flat / RRT: median {np.median(r.duration_ratio):.2f}"
        )
    lines.append("  TOPP-RA traversal-time comparison: not implemented yet")
    for f in r.failures[:5]:
        lines.append(f"  failure: {f}")
    return "\n".join(lines)
