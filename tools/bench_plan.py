"""``vsplam bench plan``: the flatness planner over random start/goal pairs in random
simulator rooms, with the RRT baseline (OMPL) and TOPP-RA on the same pairs.

Figures: success rate over all pairs and over the pairs certified feasible (a Dubins path
with curvature phi, direct or through one detour pose beside an obstacle, lies in the free
space at the robot radius: a path the planner is asked for exists), solve time (wall clock
and CPU time of the process, median and 95th percentile; the machine may be shared), the
largest violation of (7) on the dense grid, the traversal time of the time scaling (13)-(16)
against TOPP-RA's time-optimal profile under the same limits, and path length and traversal
time against RRT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vsplam.datasets.errors import InputError, PlanningError
from vsplam.datasets.sim.world import World
from vsplam.planning.dubins import skeletons
from vsplam.planning.flatness import PathConfig, plan_path
from vsplam.planning.limits import RobotLimits, TrackerBudget, omega_max, v_max_from_depth
from vsplam.planning.timescale import time_scale
from vsplam.planning.world_inputs import (
    clearance,
    median_depth,
    obstacle_circles,
    random_free_point,
)
from vsplam.tools.plan_cli import MAX_PHI, plan_on_world, plan_rrt, world_budget

ROBOT_RADIUS = 0.25  # m


@dataclass
class PlanBench:
    pairs: int = 0
    certified: int = 0  # pairs with a certified feasible path
    flat_ok: int = 0
    flat_ok_certified: int = 0
    rrt_ok: int = 0
    cli_ok: int = 0  # plan_on_world (``vsplam plan``): no wall test reaches plan_path yet
    cli_ok_certified: int = 0
    cli_failures: list[str] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)  # wall clock, successful solves
    cpu_ms: list[float] = field(default_factory=list)  # process CPU time, successful solves
    violation: list[float] = field(default_factory=list)
    length_ratio: list[float] = field(default_factory=list)
    duration_ratio: list[float] = field(default_factory=list)
    topp_ratio: list[float] = field(default_factory=list)  # ours / TOPP-RA traversal time
    topp_note: str = ""
    failures: list[str] = field(default_factory=list)


def line_phi(world: World, start, goal, budget: TrackerBudget, robot: RobotLimits) -> float:
    """phi (rad/m) as ``plan_on_world`` sets it: omega_max over the speed limit at the
    median scene depth along the start-goal line, at most MAX_PHI."""
    line = np.linspace(start[:2], goal[:2], 20)
    heading = math.atan2(goal[1] - start[1], goal[0] - start[0])
    z_med = float(np.median([median_depth(world, x, y, heading) for x, y in line]))
    v_line = float(v_max_from_depth(np.array([z_med]), budget, robot)[0])
    return min(omega_max(budget, robot) / v_line, MAX_PHI)


def certified_feasible(world: World, start, goal, phi: float, robot_radius: float) -> bool:
    """Whether a path with curvature <= phi from start to goal is known to exist: a Dubins
    path (direct, or through one detour pose beside an obstacle) whose samples are all in
    the free space at the robot radius. False means "not certified", not "infeasible"."""

    def free(xy: np.ndarray) -> np.ndarray:
        return world.inside_free_space(xy, robot_radius)

    circles = tuple((o.x, o.y, o.r) for o in obstacle_circles(world, 0.0))
    _, test = skeletons(start, goal, 1.0 / phi, free, circles)
    return test != "none"  # every other test includes the free space


def speed_limit(world: World, s: dict[str, np.ndarray], budget, robot) -> np.ndarray:
    """v_max (m/s) per path sample, as ``plan_on_world`` computes it for the time scaling
    (depth seen from every 10th sample, interpolated; 0.2 m/s near obstacles)."""
    xy = np.c_[s["x"], s["y"]]
    depth = np.array(
        [
            median_depth(world, x, y, th)
            for x, y, th in zip(s["x"][::10], s["y"][::10], s["theta"][::10], strict=True)
        ]
    )
    depth = np.interp(np.arange(len(s["x"])), np.arange(0, len(s["x"]), 10)[: len(depth)], depth)
    return v_max_from_depth(depth, budget, robot, clearance(world, xy))


def run(pairs: int = 50, seed: int = 0, per_world: int = 5, topp: bool = True) -> PlanBench:
    """The bench. Per pair: phi as ``plan_on_world`` sets it; whether the pair is certified
    feasible; RRT; ``plan_on_world`` as ``vsplam plan`` runs it (success only); and
    ``plan_path`` given the world's free-space test besides the obstacle circles (the figures:
    success, times, violation, traversal times, ratios)."""
    rng = np.random.default_rng(seed)
    robot, budget = RobotLimits(), world_budget(30.0)
    w_max = omega_max(budget, robot)
    out = PlanBench()
    try:
        import toppra  # noqa: F401

        from vsplam.planning.topp import toppra_profile
    except ImportError:
        topp = False
        out.topp_note = "toppra is not installed (pip install -e '.[plan]')"
    world = None
    for k in range(pairs):
        if k % per_world == 0:
            world = World.random(rng, "room")
        while True:
            a, b = random_free_point(world, rng, 0.6), random_free_point(world, rng, 0.6)
            if math.dist(a, b) >= 2.5:
                break
        start = (*a, float(rng.uniform(-math.pi, math.pi)))
        goal = (*b, float(rng.uniform(-math.pi, math.pi)))
        out.pairs += 1
        phi = line_phi(world, start, goal, budget, robot)
        cert = certified_feasible(world, start, goal, phi, ROBOT_RADIUS)
        out.certified += cert
        tag = f"{'certified' if cert else 'uncertified'} pair {k}"
        try:
            _rrt_prof, rrt_info = plan_rrt(world, start, goal, robot, ROBOT_RADIUS, seed=k)
            out.rrt_ok += 1
        except (InputError, PlanningError):
            rrt_info = None
        try:
            plan_on_world(world, start, goal, budget, robot, ROBOT_RADIUS)
            out.cli_ok += 1
            out.cli_ok_certified += cert
        except (InputError, PlanningError) as exc:
            out.cli_failures.append(f"{tag}: {exc}")

        def free(xy: np.ndarray, w: World = world) -> np.ndarray:
            return w.inside_free_space(xy, ROBOT_RADIUS)

        circles = obstacle_circles(world, ROBOT_RADIUS)
        path = plan_path(start, goal, phi, PathConfig(), circles, free)
        s = path.sample()
        xy = np.c_[s["x"], s["y"]]
        inside = world.inside_free_space(xy, 0.5 * ROBOT_RADIUS)  # plan_on_world's check
        if not (path.success and inside.all()):
            why = path.message if not path.success else "leaves the free space"
            out.failures.append(f"{tag}: {why}")
            continue
        out.flat_ok += 1
        out.flat_ok_certified += cert
        out.solve_ms.append(path.solve_ms)
        out.cpu_ms.append(path.stats["cpu_ms"])
        out.violation.append(path.max_violation)
        v_lim = speed_limit(world, s, budget, robot)
        ours = time_scale(s, v_lim, w_max)
        length = float(np.sum(np.hypot(np.diff(s["x"]), np.diff(s["y"]))))
        if rrt_info is not None:
            out.length_ratio.append(length / rrt_info["length_m"])
            out.duration_ratio.append(ours.duration / rrt_info["duration_s"])
        if topp:
            try:
                ref = toppra_profile(s, v_lim, w_max)
            except RuntimeError as exc:
                out.topp_note = str(exc)
                continue
            out.topp_ratio.append(ours.duration / ref.duration)
    return out


def _pct(n: int, d: int) -> str:
    return f"{n}/{d} ({100 * n / max(d, 1):.0f}%)"


def format_result(r: PlanBench) -> str:
    ms = np.array(r.solve_ms) if r.solve_ms else np.array([np.nan])
    cpu = np.array(r.cpu_ms) if r.cpu_ms else np.array([np.nan])
    v = np.array(r.violation) if r.violation else np.array([np.nan])
    lines = [
        f"bench plan: {r.pairs} random start/goal pairs (random headings) in random rooms",
        f"  certified feasible: {r.certified}/{r.pairs} pairs (a Dubins path with curvature phi, direct or through one detour pose, lies in the free space)",
        f"  flatness planner (plan_path with the world's free-space test): success all pairs {_pct(r.flat_ok, r.pairs)}; certified pairs {_pct(r.flat_ok_certified, r.certified)}   (target >= 95% where a feasible path exists)",
        f"  vsplam plan (plan_on_world: the same, plus its check of the sampled path): success all pairs {_pct(r.cli_ok, r.pairs)}; certified pairs {_pct(r.cli_ok_certified, r.certified)}",
        f"  RRT success {_pct(r.rrt_ok, r.pairs)}",
        f"  solve time (successful plan_path): wall median {np.median(ms):.0f} ms, 95th percentile {np.percentile(ms, 95):.0f} ms; CPU median {np.median(cpu):.0f} ms, 95th percentile {np.percentile(cpu, 95):.0f} ms   (target median <= 50 ms)",
        f"  violation of (7) on the dense grid: max {100 * np.max(v):.2f}% of phi, median {100 * np.median(v):.2f}%   (target <= 1%)",
    ]
    if r.length_ratio:
        lines.append(
            f"  path length flat / RRT: median {np.median(r.length_ratio):.2f}   traversal time flat / RRT: median {np.median(r.duration_ratio):.2f}"
        )
    if r.topp_ratio:
        tr = np.array(r.topp_ratio)
        lines.append(
            f"  traversal time, time scaling (13)-(16) / TOPP-RA time-optimal (same v_max(s), omega_max): median {np.median(tr):.3f}, min {tr.min():.3f}, max {tr.max():.3f} ({len(tr)} paths)"
        )
    if r.topp_note:
        lines.append(f"  TOPP-RA: {r.topp_note}")
    for f in r.failures[:8]:
        lines.append(f"  failure: {f}")
    for f in r.cli_failures[:3]:
        lines.append(f"  vsplam plan failure: {f}")
    return "\n".join(lines)
