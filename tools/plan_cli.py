"""``vsplam plan``: a heading-constrained path and velocity profile on a world's map."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import yaml

from vsplam.datasets.errors import InputError
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.poses import make_transform
from vsplam.datasets.sim.world import World, world_from_spec
from vsplam.frontend.config import TrackingConfig
from vsplam.planning.flatness import PathConfig, plan_path
from vsplam.planning.limits import RobotLimits, TrackerBudget, omega_max, v_max_from_depth
from vsplam.planning.timescale import Profile, time_scale
from vsplam.planning.world_inputs import clearance, median_depth, obstacle_circles

MAX_PHI = 2.0  # rad/m: a 0.5 m turning radius


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="plan a SLAM-aware path and velocity profile")
    p.add_argument("map", help="world YAML, demo, KIND[:SEED], or a simulator log (.mcap)")
    p.add_argument("--start", required=True, help="x,y,theta (m, m, rad)")
    p.add_argument("--goal", required=True, help="x,y,theta")
    p.add_argument(
        "--planner",
        default="flat",
        choices=("flat", "rrt"),
        help="rrt: the unconstrained baseline (OMPL)",
    )
    p.add_argument("-o", "--output", type=Path, required=True, help="plan log (.mcap)")
    p.add_argument("--plots", type=Path, help="folder for PNG plots (paper Fig. 2 and 3)")
    p.add_argument("--robot-radius", type=float, default=0.25)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--focal", type=float, default=500.0)
    p.add_argument("--overwrite", action="store_true")


def _pose(text: str, what: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3:
        raise InputError(None, f"--{what} wants x,y,theta, got {text!r}")
    return v  # type: ignore[return-value]


def _world(spec: str) -> World:
    if spec.endswith(".mcap"):
        from vsplam.datasets.log.reader import LogReader

        with LogReader(spec) as r:
            if r.schema_of(topics.SIM_WORLD_DESCRIPTION) is None:
                raise InputError(
                    spec,
                    "planning on a run's map needs its ground plane and scale (not yet supported): give a simulator log or world",
                )
            return World.from_yaml(
                next(r.messages([topics.SIM_WORLD_DESCRIPTION])).message.yaml, spec
            )
    return world_from_spec(spec)


def plan_on_world(
    world: World, start, goal, budget: TrackerBudget, robot: RobotLimits, robot_radius: float
):
    """(path, profile, info) of the flatness planner with depth-driven limits; raises
    InputError with the reason when there is no admissible path."""
    for name, p in (("start", start), ("goal", goal)):
        if not world.inside_free_space(np.array([p[:2]]), robot_radius)[0]:
            raise InputError(
                None,
                f"{name} ({p[0]:.2f}, {p[1]:.2f}) is off the map or within {robot_radius} m of a wall or obstacle",
            )
    # Curvature bound from the scene depth along the straight line (its median), clipped
    # to what a wheeled robot can turn.
    line = np.linspace(start[:2], goal[:2], 20)
    heading = math.atan2(goal[1] - start[1], goal[0] - start[0])
    z_med = float(np.median([median_depth(world, x, y, heading) for x, y in line]))
    w_max = omega_max(budget, robot)
    v_line = float(v_max_from_depth(np.array([z_med]), budget, robot)[0])
    phi = min(w_max / v_line, MAX_PHI)
    path = plan_path(start, goal, phi, PathConfig(), obstacle_circles(world, robot_radius))
    if not path.success:
        raise InputError(
            None,
            f"no path meets the heading-rate bound phi = {phi:.2f} rad/m ({path.message}, goal missed by {path.goal_error_m:.2f} m)",
        )
    s = path.sample()
    xy = np.c_[s["x"], s["y"]]
    inside = world.inside_free_space(xy, 0.5 * robot_radius)
    if not inside.all():
        k = int(np.flatnonzero(~inside)[0])
        raise InputError(
            None,
            f"the planned path leaves the free space at ({xy[k, 0]:.2f}, {xy[k, 1]:.2f}); try other waypoints",
        )
    depth = np.array(
        [
            median_depth(world, x, y, th)
            for x, y, th in zip(s["x"][::10], s["y"][::10], s["theta"][::10], strict=True)
        ]
    )
    depth = np.interp(np.arange(len(s["x"])), np.arange(0, len(s["x"]), 10)[: len(depth)], depth)
    v_lim = v_max_from_depth(depth, budget, robot, clearance(world, xy))
    prof = time_scale(s, v_lim, w_max)
    info = {
        "planner": "flat",
        "phi_rad_per_m": phi,
        "omega_max": w_max,
        "v_max_line": v_line,
        "median_depth_m": z_med,
        "solve_ms": path.solve_ms,
        "max_violation_of_phi": path.max_violation,
        "segments": len(path.segments),
        "duration_s": prof.duration,
        "length_m": float(np.sum(np.hypot(np.diff(s["x"]), np.diff(s["y"])))),
    }
    return path, prof, info


def plan_rrt(world: World, start, goal, robot: RobotLimits, robot_radius: float, seed: int = 0):
    import time as _time

    from vsplam.planning.rrt import drive, rrt_waypoints

    t0 = _time.perf_counter()
    wp = rrt_waypoints(world, start[:2], goal[:2], robot_radius, seed)
    if wp is None:
        raise InputError(None, "RRT found no path between start and goal")
    prof = drive(wp, start[2], goal[2], robot)
    info = {
        "planner": "rrt",
        "solve_ms": (_time.perf_counter() - t0) * 1e3,
        "duration_s": prof.duration,
        "length_m": float(np.sum(np.hypot(*np.diff(wp, axis=0).T))),
        "waypoints": len(wp),
    }
    return prof, info


def run_plan(args: argparse.Namespace) -> tuple[Profile, dict]:
    world = _world(args.map)
    start, goal = _pose(args.start, "start"), _pose(args.goal, "goal")
    robot = RobotLimits()
    budget = TrackerBudget(TrackingConfig().fine_radius, args.fps, args.focal)
    if args.planner == "rrt":
        prof, info = plan_rrt(world, start, goal, robot, args.robot_radius)
        _write(args.output, prof, info, args.overwrite)
        return prof, info
    path, prof, info = plan_on_world(world, start, goal, budget, robot, args.robot_radius)
    _write(args.output, prof, info, args.overwrite)
    if args.plots:
        _plots(
            args.plots,
            path,
            prof,
            path.sample(),
            start,
            goal,
            info["phi_rad_per_m"],
            args.overwrite,
        )
    return prof, info


def _write(output: Path, prof: Profile, info: dict, overwrite: bool) -> None:
    with LogWriter(
        output, overwrite=overwrite, metadata={"vsplam.plan": {k: str(v) for k, v in info.items()}}
    ) as w:
        T = make_transform(
            np.stack(
                [
                    np.array(
                        [[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1.0]]
                    )
                    for t in prof.theta
                ]
            ),
            np.c_[prof.x, prof.y, np.zeros(len(prof.x))],
        )
        w.write(topics.PLAN_PATH, messages.poses_in_frame(0, T[::5], topics.WORLD_FRAME), 0)
        w.write(
            topics.PLAN_PROFILE,
            schemas.PlanProfile(
                timestamp_ns=0,
                planner=info["planner"],
                t=prof.t.tolist(),
                q=prof.q.tolist(),
                x=prof.x.tolist(),
                y=prof.y.tolist(),
                theta=prof.theta.tolist(),
                v=prof.v.tolist(),
                omega=prof.omega.tolist(),
                info_yaml=yaml.safe_dump(info),
            ),
            0,
        )


def _plots(folder: Path, path, prof: Profile, s, start, goal, phi, overwrite) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vsplam.datasets.fileio import atomic_path

    with atomic_path(folder, overwrite) as tmp:
        tmp.mkdir()
        fig, ax = plt.subplots(1, 2, figsize=(11, 4))
        ax[0].plot(s["x"], s["y"], "b-", label="heading-constrained")
        ax[0].plot(
            [start[0], goal[0]], [start[1], goal[1]], "r--", label="straight (unconstrained)"
        )
        ax[0].set_aspect("equal")
        ax[0].legend(fontsize=8)
        ax[0].set_title("Fig. 2(a): path")
        ax[1].plot(s["q"], np.abs(s["kappa"]), label="|dtheta/ds|")
        ax[1].axhline(phi, color="r", ls="--", label="phi")
        ax[1].set_xlabel("q")
        ax[1].legend(fontsize=8)
        ax[1].set_title("Fig. 2(b): constraint (7)")
        fig.savefig(tmp / "fig2_path.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        fig, ax = plt.subplots(1, 3, figsize=(14, 3.5))
        ax[0].plot(s["q"], s["ds_dq"], label="ds/dq")
        ax[0].plot(s["q"], s["dtheta_dq"], label="dtheta/dq")
        ax[0].legend(fontsize=8)
        ax[0].set_title("Fig. 3(a): path derivatives")
        ax[1].plot(prof.q, prof.s_max, label="s_max (admissible)")
        ax[1].plot(prof.q, prof.scale, label="dq/dt = k1 exp(-k2 q)")
        ax[1].set_yscale("log")
        ax[1].legend(fontsize=8)
        ax[1].set_title("Fig. 3(b): scaling")
        ax[2].plot(prof.t, prof.v, label="v (m/s)")
        ax[2].plot(prof.t, prof.omega, label="omega (rad/s)")
        ax[2].set_xlabel("t (s)")
        ax[2].legend(fontsize=8)
        ax[2].set_title(f"Fig. 3(c): {prof.duration:.2f} s")
        fig.savefig(tmp / "fig3_velocity.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
