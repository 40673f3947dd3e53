"""``vsplam plan``: a heading-constrained path and velocity profile on a map: a simulator world,
or the map a ``vsplam run`` has built (its output log; see :mod:`vsplam.planning.map_inputs`)."""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import numpy as np
import yaml

from vsplam.datasets.errors import InputError, PlanningError
from vsplam.datasets.fileio import check_output
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.poses import make_transform
from vsplam.datasets.sim.simulate import DEFAULT_CAMERA
from vsplam.datasets.sim.world import World, world_from_spec
from vsplam.frontend.config import TrackingConfig
from vsplam.planning.budget import budget_from_run_log
from vsplam.planning.flatness import PathConfig, plan_path
from vsplam.planning.limits import RobotLimits, TrackerBudget, omega_max, v_max_from_depth
from vsplam.planning.map_inputs import (
    MapInputs,
    OccupancyGrid,
    camera_height_from_sim_log,
    input_log_of,
    load_run_map,
    map_inputs,
    plan_path_on_grid,
)
from vsplam.planning.timescale import Profile, time_scale
from vsplam.planning.viewpoints import Viewpoint, find_viewpoints
from vsplam.planning.world_inputs import clearance, median_depth, obstacle_circles
from vsplam.tools.options import comma_floats

log = logging.getLogger(__name__)

MAX_PHI = 2.0  # rad/m: a 0.5 m turning radius


def _pose(text: str, what: str) -> tuple[float, float, float]:
    return comma_floats(text, what, "x,y,theta")  # type: ignore[return-value]


def _is_run_log(spec: str) -> bool:
    if not spec.endswith(".mcap") or not Path(spec).is_file():
        return False
    from vsplam.datasets.log.reader import LogReader

    with LogReader(spec) as r:
        return r.schema_of(topics.SLAM_MAP_SNAPSHOT) is not None


def _world(spec: str) -> World:
    if spec.endswith(".mcap"):
        from vsplam.datasets.log.reader import LogReader

        with LogReader(spec) as r:
            if r.schema_of(topics.SIM_WORLD_DESCRIPTION) is None:
                raise InputError(
                    spec,
                    f"neither a simulator log ({topics.SIM_WORLD_DESCRIPTION}) nor the output of `vsplam run` ({topics.SLAM_MAP_SNAPSHOT})",
                )
            return World.from_yaml(
                next(r.messages([topics.SIM_WORLD_DESCRIPTION])).message.yaml, spec
            )
    return world_from_spec(spec)


def world_budget(fps: float, focal_px: float | None = None) -> TrackerBudget:
    """The budget of a path planned on a simulator world: vsplam's default tracker (the run that
    tracks the rendered path), at ``fps``, with the simulator's camera unless ``focal_px``."""
    focal = DEFAULT_CAMERA.fx if focal_px is None else focal_px
    return TrackerBudget(TrackingConfig().fine_radius, fps, focal)


def budget_fields(budget: TrackerBudget) -> dict[str, float]:
    """The budget as the plan's info (and plan log metadata) reports it."""
    return {
        "budget_px_per_frame": budget.pixels_per_frame,
        "budget_fps": budget.fps,
        "budget_focal_px": budget.focal_px,
    }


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
    def depth_at(x: float, y: float, theta: float) -> float:
        return median_depth(world, x, y, theta)

    z_med, w_max, v_line, phi = _line_limits(depth_at, start, goal, budget, robot)
    path = plan_path(
        start,
        goal,
        phi,
        PathConfig(),
        obstacle_circles(world, robot_radius),
        free_space=lambda xy: world.inside_free_space(xy, robot_radius),
    )
    if not path.success:
        raise PlanningError(
            f"no path meets the heading-rate bound phi = {phi:.2f} rad/m ({path.message}, goal missed by {path.goal_error_m:.2f} m)",
        )
    s = path.sample()
    xy = np.c_[s["x"], s["y"]]
    inside = world.inside_free_space(xy, 0.5 * robot_radius)
    if not inside.all():
        k = int(np.flatnonzero(~inside)[0])
        raise PlanningError(
            f"the planned path leaves the free space at ({xy[k, 0]:.2f}, {xy[k, 1]:.2f}); try other waypoints",
        )
    prof = _profile(s, depth_at, clearance(world, xy), budget, robot, w_max)
    info = {
        "planner": "flat",
        **_flat_info(path, prof, s, phi, w_max, v_line, z_med),
        **budget_fields(budget),
    }
    return path, prof, info


def _line_limits(depth_at, start, goal, budget: TrackerBudget, robot: RobotLimits):
    """(median depth, omega_max, v_max, phi) along the straight start-goal line: phi from the
    median scene depth seen looking along the line, clipped to what a wheeled robot can turn.
    ``depth_at(x, y, theta)`` is the median depth (m) the camera sees from a pose."""
    line = np.linspace(start[:2], goal[:2], 20)
    heading = math.atan2(goal[1] - start[1], goal[0] - start[0])
    z_med = float(np.median([depth_at(x, y, heading) for x, y in line]))
    w_max = omega_max(budget, robot)
    v_line = float(v_max_from_depth(np.array([z_med]), budget, robot)[0])
    return z_med, w_max, v_line, min(w_max / v_line, MAX_PHI)


def _profile(s, depth_at, clearance_m, budget: TrackerBudget, robot: RobotLimits, w_max: float):
    """The time scaling of a sampled path ``s``: the speed limit from the depth seen every
    10th sample (interpolated; no depth counts as very far) and the clearance (N,)."""
    idx = np.arange(0, len(s["x"]), 10)
    depth = np.array([depth_at(s["x"][k], s["y"][k], s["theta"][k]) for k in idx])
    depth = np.interp(np.arange(len(s["x"])), idx, np.minimum(depth, 1e6))
    return time_scale(s, v_max_from_depth(depth, budget, robot, clearance_m), w_max)


def _flat_info(path, prof: Profile, s, phi: float, w_max: float, v_line: float, z_med: float):
    """The flatness plan's figures for its log and report."""
    return {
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


def plan_rrt(
    world: World | OccupancyGrid,
    start,
    goal,
    robot: RobotLimits,
    robot_radius: float,
    seed: int = 0,
):
    import time as _time

    from vsplam.planning.flatness import same_pose
    from vsplam.planning.rrt import drive, rrt_waypoints

    if same_pose(start, goal):
        x, y, th = start
        raise InputError(
            None, f"start and goal are the same pose ({x:.2f}, {y:.2f}, {th:.2f}): nothing to plan"
        )
    t0 = _time.perf_counter()
    wp = rrt_waypoints(world, start[:2], goal[:2], robot_radius, seed)
    if wp is None:
        raise PlanningError("RRT found no path between start and goal")
    prof = drive(wp, start[2], goal[2], robot)
    info = {
        "planner": "rrt",
        "solve_ms": (_time.perf_counter() - t0) * 1e3,
        "duration_s": prof.duration,
        "length_m": float(np.sum(np.hypot(*np.diff(wp, axis=0).T))),
        "waypoints": len(wp),
    }
    return prof, info


def load_map_inputs(
    spec: str, robot_radius: float, camera_height: float | None, gt: Path | None
) -> MapInputs:
    """Planning inputs of a run's output log: scale from ``gt`` (Sim(3)), else from the camera
    height (given, or the median ground-truth camera height of the run's input simulator
    log)."""
    run = load_run_map(spec, gt)
    if gt is None and camera_height is None:
        src = input_log_of(spec)
        camera_height = camera_height_from_sim_log(src) if src is not None else None
        if camera_height is None:
            raise InputError(
                spec,
                "the camera height is unknown (the run's input is not a simulator log here): give --camera-height (m) or --gt LOG",
            )
        log.info("camera height %.3f m from %s", camera_height, src)
    return map_inputs(run, robot_radius, camera_height if gt is None else None)


def _map_depth(mi: MapInputs, x: float, y: float, theta: float) -> float:
    """Median depth (m) the camera sees from a pose; inf when it sees no map point."""
    return mi.depth((float(x), float(y), float(theta))).median


def _check_pose(mi: MapInputs, name: str, p, spec: str) -> None:
    xy = np.array([p[:2]])
    if not mi.grid.on_map(xy)[0]:
        x0, y0, x1, y1 = mi.grid.bounds()
        raise InputError(
            spec,
            f"{name} ({p[0]:.2f}, {p[1]:.2f}) is off the map (the map covers x {x0:.1f}..{x1:.1f}, y {y0:.1f}..{y1:.1f} m)",
        )
    if not mi.grid.inside_free_space(xy)[0]:
        raise InputError(
            spec,
            f"{name} ({p[0]:.2f}, {p[1]:.2f}) is inside an obstacle of the map (within {mi.grid.robot_radius} m, clearance {mi.grid.clearance_at(xy)[0]:.2f} m)",
        )


def plan_on_map(
    mi: MapInputs, start, goal, budget: TrackerBudget, robot: RobotLimits, spec: str = ""
):
    """(path, profile, info) of the flatness planner on a run's map: phi from the median map
    depth along the straight line, obstacles from the grid, the speed limit from the map depth
    along the path. Raises InputError with the reason when there is no admissible path."""
    for name, p in (("start", start), ("goal", goal)):
        _check_pose(mi, name, p, spec)

    def depth_at(x: float, y: float, theta: float) -> float:
        return _map_depth(mi, x, y, theta)

    z_med, w_max, v_line, phi = _line_limits(depth_at, start, goal, budget, robot)
    path, circles = plan_path_on_grid(start, goal, phi, mi.grid, PathConfig())
    if not path.success:
        raise PlanningError(
            f"no path meets the heading-rate bound phi = {phi:.2f} rad/m around the map's obstacles ({path.message}, goal missed by {path.goal_error_m:.2f} m)",
            spec,
        )
    s = path.sample()
    xy = np.c_[s["x"], s["y"]]
    prof = _profile(s, depth_at, mi.grid.clearance_at(xy), budget, robot, w_max)
    g = mi.ground
    info = {
        "planner": "flat",
        "map": "run",
        "frame": "world (ground-truth alignment)"
        if g.method == "ground_truth" and mi.run.gt_world_is_floor
        else "ground (first keyframe's floor point, x along its view)",
        "scale_from": g.method,
        "metres_per_map_unit": g.scale,
        "camera_height_m": g.camera_height_m,
        "camera_pitch_rad": g.camera_pitch_rad,
        "map_points": len(mi.points),
        "grid_resolution_m": mi.grid.resolution,
        "occupied_cells": int(mi.grid.occupied.sum()),
        "obstacle_circles": len(circles),
        **_flat_info(path, prof, s, phi, w_max, v_line, z_med),
        **budget_fields(budget),
        "goal": [float(v) for v in goal],
    }
    return path, prof, info, circles


def _plan_map(args: argparse.Namespace, start, goal) -> tuple[Profile, dict]:
    mi = load_map_inputs(args.map, args.robot_radius, args.camera_height, args.gt)
    robot = RobotLimits()
    budget = budget_from_run_log(args.map, fps=args.fps, focal_px=args.focal)
    views: tuple[Viewpoint, ...] = ()
    goals = [goal]
    if goal is None:
        _check_pose(mi, "start", start, args.map)
        views = find_viewpoints(mi, budget, robot)
        goals = [v.pose for v in views if math.hypot(v.x - start[0], v.y - start[1]) >= 1.0]
        if not goals:
            raise InputError(
                args.map, "no viewpoint near the map's structures (at least 1 m from the start)"
            )
        goals = goals[:5]  # the best few: the first one a path reaches is the goal
    if args.planner == "rrt":
        for name, p in (("start", start), ("goal", goals[0])):
            _check_pose(mi, name, p, args.map)
        prof, info = plan_rrt(mi.grid, start, goals[0], robot, args.robot_radius)
        info = {**info, "map": "run", "goal": [float(v) for v in goals[0]]}
        write_plan(args.output, prof, info, args.overwrite)
        return prof, info
    errors = []
    for g in goals:
        try:
            path, prof, info, circles = plan_on_map(mi, start, g, budget, robot, args.map)
            break
        except (InputError, PlanningError) as exc:
            if goal is not None:
                raise
            errors.append(exc.problem)
    else:
        raise PlanningError(f"no path to the {len(errors)} best viewpoints ({errors[0]})", args.map)
    if views:
        info["viewpoints"] = len(views)
    write_plan(args.output, prof, info, args.overwrite)
    if args.plots:
        s = path.sample()

        def grid_plot(folder: Path) -> None:
            plot_grid(folder / "map_grid.png", mi, s, start, info["goal"], circles, views)

        _plots(
            args.plots,
            path,
            prof,
            s,
            start,
            info["goal"],
            info["phi_rad_per_m"],
            args.overwrite,
            grid_plot,
        )
    return prof, info


def plot_grid(
    png: Path, mi: MapInputs, s: dict, start, goal, circles=(), views: tuple = ()
) -> None:
    """The obstacle grid (occupied dark, inflated orange, known light grey), the keyframe
    cameras, the obstacle circles the planner used, viewpoints and the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = mi.grid
    x0, y0, x1, y1 = g.bounds()
    img = np.ones((*g.shape, 3))
    img[g.known] = 0.9
    img[g.inflated & g.known] = (1.0, 0.8, 0.6)
    img[g.occupied] = 0.2
    fig, ax = plt.subplots(figsize=(8, 6.5))
    ax.imshow(img, origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest")
    ax.plot(*mi.camera_xy.T, "c.", ms=3, label="keyframe cameras")
    for o in circles:
        ax.add_patch(plt.Circle((o.x, o.y), o.r, fill=False, ec="m", lw=0.8))
    for v in views[:20]:
        ax.arrow(v.x, v.y, 0.3 * math.cos(v.theta), 0.3 * math.sin(v.theta), color="g", width=0.02)
    ax.plot(s["x"], s["y"], "b-", lw=2, label="path")
    ax.plot(*start[:2], "go", label="start")
    ax.plot(*goal[:2], "r*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(f"run map: {g.resolution} m cells, {int(g.occupied.sum())} occupied")
    fig.savefig(png, dpi=110, bbox_inches="tight")
    plt.close(fig)


def run_plan(args: argparse.Namespace) -> tuple[Profile, dict]:
    inputs = [Path(args.map), *([args.gt] if getattr(args, "gt", None) else [])]
    check_output(args.output, args.overwrite, inputs=inputs)
    if args.plots:
        check_output(args.plots, args.overwrite, inputs=inputs, folder=True)
    start = _pose(args.start, "start")
    goal = None if args.goal == "auto" else _pose(args.goal, "goal")
    if _is_run_log(args.map):
        return _plan_map(args, start, goal)
    if goal is None:
        raise InputError(None, "--goal auto needs a run's map (the output log of `vsplam run`)")
    for option, value in (("--gt", args.gt), ("--camera-height", args.camera_height)):
        if value is not None:
            raise InputError(None, f"{option} applies to a run's map only, not to {args.map}")
    world = _world(args.map)
    robot = RobotLimits()
    budget = world_budget(30.0 if args.fps is None else args.fps, args.focal)
    if args.planner == "rrt":
        prof, info = plan_rrt(world, start, goal, robot, args.robot_radius)
        write_plan(args.output, prof, info, args.overwrite)
        return prof, info
    path, prof, info = plan_on_world(world, start, goal, budget, robot, args.robot_radius)
    write_plan(args.output, prof, info, args.overwrite)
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


def write_plan(output: Path, prof: Profile, info: dict, overwrite: bool = False) -> None:
    """A plan log: /plan/path (poses every 5th sample) and /plan/profile (t, q, x, y, theta, v,
    omega and the planner's info as YAML), which `vsplam sim --trajectory` accepts."""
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


def _plots(folder: Path, path, prof: Profile, s, start, goal, phi, overwrite, extra=None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vsplam.datasets.fileio import atomic_path

    with atomic_path(folder, overwrite, folder=True) as tmp:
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
        if extra is not None:
            extra(tmp)
