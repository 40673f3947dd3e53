"""``vsplam bench plan``: the flatness planner over random start/goal pairs in random
simulator rooms, with the RRT baseline (OMPL) and TOPP-RA on the same pairs.

Figures: success rate over all pairs and over the pairs certified feasible (a Dubins path
with curvature phi, direct or through one detour pose beside an obstacle, lies in the free
space at the robot radius: a path the planner is asked for exists), solve time (wall clock
and CPU time of the process, median and 95th percentile; the machine may be shared), the
largest violation of (7) on the dense grid, the traversal time of the time scaling (13)-(16)
against TOPP-RA's time-optimal profile under the same limits (on paths without cusps:
TOPP-RA has no stop at a reversal), and path length and traversal time against RRT.

The peer in the same run: the forward-only planner (``allow_reverse`` false, Dubins
skeletons, shortest first) on the same pairs; the camera's total rotation (the integral of
|omega| dt), the cusps and the traversal time of both, and the per-pair ratio of rotations.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from vsplam.datasets.errors import InputError, PlanningError
from vsplam.datasets.sim.simulate import SimConfig
from vsplam.datasets.sim.world import World
from vsplam.frontend.config import TrackingConfig
from vsplam.planning.budget import world_budget
from vsplam.planning.config import PlanningConfig
from vsplam.planning.dubins import skeletons
from vsplam.planning.plan import PlanLimits, Planner, line_limits, plan, world_depth
from vsplam.planning.world_inputs import obstacle_circles, random_free_point
from vsplam.tools.machine import python_loop_seconds


@dataclass
class PlanBench:
    pairs: int = 0
    certified: int = 0  # pairs with a certified feasible path
    flat_ok: int = 0
    flat_ok_certified: int = 0
    rrt_ok: int = 0
    solve_ms: list[float] = field(default_factory=list)  # wall clock, successful solves
    cpu_ms: list[float] = field(default_factory=list)  # process CPU time, successful solves
    violation: list[float] = field(default_factory=list)
    length_ratio: list[float] = field(default_factory=list)
    duration_ratio: list[float] = field(default_factory=list)
    topp_ratio: list[float] = field(default_factory=list)  # ours / TOPP-RA traversal time
    topp_note: str = ""
    failures: list[str] = field(default_factory=list)
    # the planner as configured (reversals allowed by default) against the forward-only peer
    reverse: bool = True  # the configured planner may reverse
    fwd_ok: int = 0  # forward-only peer successes
    fwd_ok_certified: int = 0
    rotation_deg: list[float] = field(default_factory=list)  # successful plans
    duration_s: list[float] = field(default_factory=list)
    cusps: list[int] = field(default_factory=list)
    fwd_rotation_deg: list[float] = field(default_factory=list)  # successful peer plans
    fwd_duration_s: list[float] = field(default_factory=list)
    both: list[tuple[float, float, float, float]] = field(default_factory=list)
    """Pairs both solved: (rotation, peer rotation, duration, peer duration)."""
    loop_s: float = math.nan  # pure-Python 10^7 additions (the machine's speed)


def certified_feasible(world: World, start, goal, phi: float, robot_radius: float) -> bool:
    """Whether a path with curvature <= phi from start to goal is known to exist: a Dubins
    path (direct, or through one detour pose beside an obstacle) whose samples are all in
    the free space at the robot radius. False means "not certified", not "infeasible"."""

    def free(xy: np.ndarray) -> np.ndarray:
        return world.inside_free_space(xy, robot_radius)

    circles = tuple((o.x, o.y, o.r) for o in obstacle_circles(world, 0.0))
    _, test = skeletons(start, goal, 1.0 / phi, free, circles)
    return test != "none"  # every other test includes the free space


def run(
    pairs: int = 50,
    seed: int = 0,
    per_world: int = 5,
    topp: bool = True,
    config: PlanningConfig | None = None,
    fine_radius: float = TrackingConfig.fine_radius,
    fps: float = SimConfig.fps,
) -> PlanBench:
    """The bench. Per pair: phi as :func:`vsplam.planning.plan.plan` sets it; whether the pair
    is certified feasible; the RRT (seeded with the pair's index); the flatness plan as
    ``vsplam plan`` makes it (success, times, violation, traversal times, ratios); TOPP-RA
    under the plan's own speed limit. ``fine_radius`` and ``fps``: the tracker's budget b (px/frame) at the rendered frame rate."""
    config = config or PlanningConfig()
    rng = np.random.default_rng(seed)
    budget = world_budget(fps=fps, pixels_per_frame=fine_radius)
    limits = PlanLimits.of(budget, config)
    forward = dataclasses.replace(limits, allow_reverse=False)
    out = PlanBench(reverse=limits.allow_reverse, loop_s=python_loop_seconds())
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
        phi = line_limits(world_depth(world), start, goal, limits).phi
        cert = certified_feasible(world, start, goal, phi, limits.robot_radius)
        out.certified += cert
        tag = f"{'certified' if cert else 'uncertified'} pair {k}"
        rrt_seed = dataclasses.replace(config.rrt, seed=k)
        try:
            rrt = plan(world, start, goal, limits, Planner.RRT, rrt=rrt_seed).info
            out.rrt_ok += 1
        except (InputError, PlanningError):
            rrt = None
        try:
            peer = plan(world, start, goal, forward, Planner.FLAT, path_config=config.path).info
            out.fwd_ok += 1
            out.fwd_ok_certified += cert
            out.fwd_rotation_deg.append(peer.rotation_deg)
            out.fwd_duration_s.append(peer.duration_s)
        except (InputError, PlanningError):
            peer = None
        try:
            res = plan(world, start, goal, limits, Planner.FLAT, path_config=config.path)
        except (InputError, PlanningError) as exc:
            out.failures.append(f"{tag}: {exc}")
            continue
        out.flat_ok += 1
        out.flat_ok_certified += cert
        out.rotation_deg.append(res.info.rotation_deg)
        out.duration_s.append(res.info.duration_s)
        out.cusps.append(res.info.cusps)
        if peer is not None:
            out.both.append(
                (res.info.rotation_deg, peer.rotation_deg, res.info.duration_s, peer.duration_s)
            )
        assert res.path is not None and res.samples is not None and res.info.flat is not None
        out.solve_ms.append(res.path.solve_ms)
        out.cpu_ms.append(res.path.stats["cpu_ms"])
        out.violation.append(res.info.flat.max_violation_of_phi)
        if rrt is not None:
            out.length_ratio.append(res.info.length_m / rrt.length_m)
            out.duration_ratio.append(res.info.duration_s / rrt.duration_s)
        if topp and res.info.cusps == 0:
            try:
                ref = toppra_profile(res.samples, res.speed_limit, res.info.flat.omega_max)
            except RuntimeError as exc:
                out.topp_note = str(exc)
                continue
            out.topp_ratio.append(res.info.duration_s / ref.duration)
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
        f"  flatness planner (as vsplam plan runs it): success all pairs {_pct(r.flat_ok, r.pairs)}; certified pairs {_pct(r.flat_ok_certified, r.certified)}   (target >= 95% where a feasible path exists)",
        f"  RRT success {_pct(r.rrt_ok, r.pairs)}",
        f"  solve time (successful plans): wall median {np.median(ms):.0f} ms, 95th percentile {np.percentile(ms, 95):.0f} ms; CPU median {np.median(cpu):.0f} ms, 95th percentile {np.percentile(cpu, 95):.0f} ms   (target median <= 50 ms; a pure-Python loop of 10^7 additions takes {r.loop_s:.2f} s here)",
        f"  violation of (7) on the dense grid: max {100 * np.max(v):.2f}% of phi, median {100 * np.median(v):.2f}%   (target <= 1%)",
    ]
    if r.both:
        b = np.array(r.both)
        kind = "with reversals" if r.reverse else "forward only (allow_reverse false)"
        lines += [
            f"  the planner {kind} against the forward-only peer (same pairs, same process):",
            f"    success all pairs {_pct(r.flat_ok, r.pairs)} vs {_pct(r.fwd_ok, r.pairs)}; certified pairs {_pct(r.flat_ok_certified, r.certified)} vs {_pct(r.fwd_ok_certified, r.certified)}",
            f"    camera rotation (integral of |omega| dt), successful plans: median {np.median(r.rotation_deg):.0f} deg vs {np.median(r.fwd_rotation_deg):.0f} deg; on the {len(b)} pairs both solved: median {np.median(b[:, 0]):.0f} vs {np.median(b[:, 1]):.0f} deg ({100 * (1 - np.median(b[:, 0]) / max(np.median(b[:, 1]), 1e-9)):.0f}% less), per-pair ratio median {np.median(b[:, 0] / np.maximum(b[:, 1], 1e-9)):.2f}   (target >= 30% less)",
            f"    traversal time: median {np.median(r.duration_s):.1f} s vs {np.median(r.fwd_duration_s):.1f} s; on the pairs both solved {np.median(b[:, 2]):.1f} vs {np.median(b[:, 3]):.1f} s   (target: no longer)",
            f"    cusps per path: mean {np.mean(r.cusps):.2f}, {int(np.sum(np.array(r.cusps) > 0))} of {len(r.cusps)} paths reverse",
        ]
    if r.length_ratio:
        lines.append(
            f"  path length flat / RRT: median {np.median(r.length_ratio):.2f}   traversal time flat / RRT: median {np.median(r.duration_ratio):.2f}"
        )
    if r.topp_ratio:
        tr = np.array(r.topp_ratio)
        lines.append(
            f"  traversal time, time scaling (13)-(16) / TOPP-RA time-optimal (same v_max(s), omega_max): median {np.median(tr):.3f}, min {tr.min():.3f}, max {tr.max():.3f} ({len(tr)} paths without cusps)"
        )
    if r.topp_note:
        lines.append(f"  TOPP-RA: {r.topp_note}")
    for f in r.failures[:8]:
        lines.append(f"  failure: {f}")
    return "\n".join(lines)
