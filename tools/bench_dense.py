"""``vsplam bench dense``: the dense planar map in random simulator rooms, and what it does to
the planner's obstacle grid.

Per room (``World.random(rng, "room")``): a circle of radius 0.3 x the room's smaller side
round its centre (shrunk, then moved, until it clears the obstacles; camera pitched down 0.3
rad), ``duration`` seconds at ``fps`` frames/s rendered in colour, ``vsplam run``
(:func:`vsplam.tools.run.run_log`), ``vsplam dense`` with the simulator log as ground truth
(:func:`vsplam.tools.dense.dense_from_run`), and the planner's grid (ground frame = world
frame, from the ground truth) without and with the dense planes, each with both free-space
rules (``FreeSpaceRule.HULL``: every empty cell of the map's extent is free; ``FreeSpaceRule.SEEN``:
only the floor a keyframe saw, the rest unknown), compared with the true footprint
(:func:`vsplam.planning.footprint.footprint_errors`).

Figures: seconds per keyframe of the dense step (plane fit + dense pixels over the keyframes)
and the plane fit's share of it, medians over rooms, beside the time of a pure-Python loop of
10^7 additions on this machine; per grid, the true obstacle cells marked free (and those on
an obstacle's outline), the truly free cells marked blocked and those left unknown, median and
max over rooms.
"""

from __future__ import annotations

import logging
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vsplam.datasets.errors import InputError, VsplamError
from vsplam.planning.config import FreeSpaceRule
from vsplam.tools.machine import python_loop_seconds

if TYPE_CHECKING:
    from vsplam.planning.footprint import FootprintErrors

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GridCase:
    """One way of building the planner's grid: with or without the dense planes, and its
    free-space rule."""

    dense: bool
    free_space: FreeSpaceRule

    @property
    def label(self) -> str:
        planes = "with the dense planes" if self.dense else "without the dense planes"
        return f"{planes}, free space '{self.free_space}'"


GRID_CASES = (
    GridCase(False, FreeSpaceRule.HULL),
    GridCase(True, FreeSpaceRule.HULL),
    GridCase(False, FreeSpaceRule.SEEN),
    GridCase(True, FreeSpaceRule.SEEN),
)
"""The grids compared in every room; ``GridCase(True, FreeSpaceRule.SEEN)`` is what
``vsplam plan --dense`` builds by default."""


@dataclass
class RoomResult:
    world_seed: int
    keyframes: int
    planes: int
    dense_points: int
    dense_s_per_kf: float
    plane_share: float
    grids: dict[GridCase, FootprintErrors]


@dataclass
class DenseBench:
    rooms: list[RoomResult] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    loop_s: float = math.nan  # pure-Python 10^7 additions
    duration: float = 0.0
    fps: float = 0.0


def room_trajectory(world, duration: float):
    """A circle round the room's centre that clears the obstacles (None if none does)."""
    from vsplam.datasets.sim.robot import Mount, pattern
    from vsplam.datasets.sim.simulate import check_trajectory
    from vsplam.datasets.sim.specs import truncate

    x0, y0, x1, y1 = world.bounds()
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    r0 = 0.3 * min(x1 - x0, y1 - y0)
    for radius in (r0, 0.8 * r0, 0.6 * r0):
        for dx, dy in ((0, 0), (0.5, 0), (-0.5, 0), (0, 0.5), (0, -0.5)):
            path = pattern("circle", (cx + dx, cy + dy), radius, 0.3)
            traj = truncate(path.camera_trajectory(Mount(pitch=0.3)), duration)
            try:
                check_trajectory(world, traj, 0.3)
            except InputError:
                continue
            return traj
    return None


def run(
    rooms: int = 10, seed: int = 0, duration: float = 12.0, fps: float = 10.0, folder=None
) -> DenseBench:
    """The bench over ``rooms`` random rooms (seeded by ``seed``); the logs go to a temporary
    folder, or to ``folder`` when given (kept)."""
    import dataclasses

    from vsplam.datasets.sim.simulate import SimConfig, simulate
    from vsplam.datasets.sim.world import World
    from vsplam.planning.config import PlanningConfig
    from vsplam.planning.footprint import footprint_errors
    from vsplam.planning.map_inputs import GridConfig, load_run_map, map_inputs
    from vsplam.tools.dense import dense_from_run
    from vsplam.tools.run import run_log

    out = DenseBench(duration=duration, fps=fps)
    out.loop_s = python_loop_seconds()
    try:
        import open3d  # noqa: F401  (imported once, outside the timed plane fits)
    except ImportError:
        pass
    rng = np.random.default_rng(seed)
    base = SimConfig(fps=fps)
    config = dataclasses.replace(base, render=dataclasses.replace(base.render, color=True))
    radius = PlanningConfig.robot_radius
    with tempfile.TemporaryDirectory(prefix="vsplam-bench-dense-") as tmp:
        where = Path(folder) if folder is not None else Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        made = 0
        while made < rooms and made + len(out.failures) < 3 * rooms:
            world = World.random(rng, "room")
            tag = f"room {made + len(out.failures)} (world seed {world.seed})"
            traj = room_trajectory(world, duration)
            if traj is None:
                out.failures.append(f"{tag}: no circle clears the obstacles")
                continue
            k = made + len(out.failures)
            sim, run_out, dense_out = (where / f"{n}{k}.mcap" for n in ("sim", "run", "dense"))
            try:
                simulate(world, traj, sim, config=config, overwrite=True)
                run_log(sim, run_out, overwrite=True)
                rep = dense_from_run(run_out, dense_out, gt=sim, overwrite=True)
                run = load_run_map(run_out, sim)
                inputs = {
                    case: map_inputs(
                        run,
                        radius,
                        config=GridConfig(free_space=case.free_space),
                        dense=rep.dense if case.dense else None,
                    )
                    for case in GRID_CASES
                }
            except VsplamError as exc:
                out.failures.append(f"{tag}: {exc}")
                continue
            if inputs[GRID_CASES[0]].ground.method != "ground_truth" or not run.gt_world_is_floor:
                out.failures.append(f"{tag}: the ground frame is not the world frame")
                continue
            total = rep.plane_seconds + rep.dense_seconds
            out.rooms.append(
                RoomResult(
                    world.seed,
                    rep.keyframes,
                    len(rep.dense.planes),
                    len(rep.dense.points),
                    total / max(rep.keyframes, 1),
                    rep.plane_seconds / total if total > 0 else math.nan,
                    {case: footprint_errors(m.grid, world) for case, m in inputs.items()},
                )
            )
            made += 1
    return out


def _stats(values) -> tuple[float, float]:
    v = np.asarray([x for x in values if math.isfinite(x)], float)
    return (float(np.median(v)), float(v.max())) if len(v) else (math.nan, math.nan)


def format_result(r: DenseBench) -> str:
    lines = [
        f"bench dense: {len(r.rooms)} random rooms, a {r.duration:g} s circle at {r.fps:g} frames/s each "
        f"(vsplam sim, run, dense --gt, grid with and without the dense planes)"
    ]
    if not r.rooms:
        lines.append("  no room finished")
    else:
        per_kf = np.median([x.dense_s_per_kf for x in r.rooms])
        share = np.nanmedian([x.plane_share for x in r.rooms])
        lines += [
            f"  keyframes per room: median {np.median([x.keyframes for x in r.rooms]):.0f}; planes: "
            f"median {np.median([x.planes for x in r.rooms]):.0f}; dense points: median "
            f"{np.median([x.dense_points for x in r.rooms]):.0f}",
            f"  dense step: median {per_kf:.2f} s per keyframe, plane fit {100 * share:.0f}% of it   "
            f"(target <= 1 s per keyframe; a pure-Python loop of 10^7 additions takes {r.loop_s:.2f} s here)",
        ]
        for case in GRID_CASES:
            of = _stats(x.grids[case].obstacle_as_free for x in r.rooms)
            ol = _stats(x.grids[case].outline_as_free for x in r.rooms)
            fo = _stats(x.grids[case].free_as_obstacle for x in r.rooms)
            fu = _stats(x.grids[case].free_as_unknown for x in r.rooms)
            cells = sum(x.grids[case].obstacle_cells for x in r.rooms)
            wrong = sum(
                x.grids[case].obstacle_as_free * x.grids[case].obstacle_cells
                for x in r.rooms
                if x.grids[case].obstacle_cells
            )
            pooled = 100 * wrong / cells if cells else math.nan
            lines.append(
                f"  grid {case.label}: true obstacle cells marked free median {100 * of[0]:.1f}%, "
                f"max {100 * of[1]:.1f}%, all rooms' cells together {pooled:.1f}% (outline cells: median {100 * ol[0]:.1f}%, max "
                f"{100 * ol[1]:.1f}%); true free cells marked blocked median {100 * fo[0]:.1f}%, "
                f"max {100 * fo[1]:.1f}%, left unknown median {100 * fu[0]:.1f}%, "
                f"max {100 * fu[1]:.1f}%"
            )
        lines.append(
            "  (target: true obstacle cells marked free <= 2% with the dense planes; "
            "`vsplam plan --dense` uses free space 'seen')"
        )
    for f in r.failures[:8]:
        lines.append(f"  failure: {f}")
    return "\n".join(lines)
