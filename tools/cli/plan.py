"""``vsplam plan``: a heading-constrained path and velocity profile on a map (a simulator
world, or the map a ``vsplam run`` has built); the planning is
:func:`vsplam.planning.plan.plan`."""

from __future__ import annotations

import argparse
from pathlib import Path

from vsplam.tools.options import FRAME_RATE, between, comma_floats


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vsplam.planning.config import FreeSpaceRule, Planner, PlanningConfig

    p = sub.add_parser("plan", help="plan a SLAM-aware path and velocity profile")
    p.add_argument(
        "map",
        help="world YAML, demo, KIND[:SEED], a simulator log, or the output log of `vsplam run`",
    )
    p.add_argument("--start", required=True, help="x,y,theta (m, m, rad)")
    p.add_argument(
        "--goal",
        required=True,
        help="x,y,theta, or 'auto': the best viewpoint near the map's structures (run maps)",
    )
    p.add_argument(
        "--camera-height",
        type=between(0, 100, "m", lo_open=True),
        help="camera height above the floor (m) for a run's map: sets the metric scale "
        "(default: from the run's input simulator log when it is there)",
    )
    p.add_argument(
        "--gt",
        type=Path,
        help="a log with ground truth (e.g. the run's input): scale and frame from a Sim(3) alignment",
    )
    p.add_argument(
        "--dense",
        type=Path,
        help="the run's dense planar map (`vsplam dense`): its planes' dense points join the "
        "map points for the obstacle grid and the depth query (run maps only)",
    )
    p.add_argument(
        "--free-space",
        default=str(FreeSpaceRule.AUTO),
        choices=[str(f) for f in FreeSpaceRule],
        help="which cells of a run's map are free: hull = every cell of the map's extent "
        "without map points; unhidden = the extent less what obstacles hide from every "
        "keyframe; faced = those a keyframe also faced (between its image's left and right "
        "edges); visible = the cells whose floor a keyframe had in view with a clear sight "
        "line; seen = only where a keyframe saw floor points (or the robot drove); with all but "
        "hull the rest is unknown and avoided; auto (default) = seen with --dense, hull without",
    )
    p.add_argument(
        "--planner",
        default=str(Planner.FLAT),
        choices=[str(p) for p in Planner],
        help="rrt: the unconstrained baseline (OMPL)",
    )
    p.add_argument("-o", "--output", type=Path, required=True, help="plan log (.mcap)")
    p.add_argument("--plots", type=Path, help="folder for PNG plots (paper Fig. 2 and 3)")
    p.add_argument(
        "--config",
        type=Path,
        help="vsplam config file: its planning section (on a world also frontend.tracking's "
        "fine_radius and sim.fps: the budget of the run that will track the rendered plan)",
    )
    p.add_argument(
        "--robot-radius",
        type=between(0, 100, "m"),
        help=f"m (default: the config's planning.robot_radius, {PlanningConfig.robot_radius})",
    )
    p.add_argument(
        "--fps",
        type=FRAME_RATE,
        help="frame rate of the tracker's budget (default: the run's; on a world the rate "
        "`vsplam sim` renders the plan at, the config's sim.fps)",
    )
    p.add_argument(
        "--focal",
        type=between(0, 1e6, "px", lo_open=True),
        help="focal length, px (default: the run's refined or tracked camera, or the "
        "simulator's on a world)",
    )
    p.add_argument("--overwrite", action="store_true")


def _pose(text: str, what: str) -> tuple[float, float, float]:
    return comma_floats(text, what, "x,y,theta")  # type: ignore[return-value]


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from vsplam.datasets.errors import InputError
    from vsplam.datasets.fileio import check_output
    from vsplam.planning.budget import budget_from_run_log, world_budget
    from vsplam.planning.config import FreeSpaceRule
    from vsplam.planning.map_inputs import MapInputs
    from vsplam.planning.plan import PlanLimits, Planner, plan
    from vsplam.planning.plan_log import write_plan
    from vsplam.planning.plan_plots import write_plan_plots
    from vsplam.planning.space import is_run_log, load_space
    from vsplam.tools.config import load_config

    config = load_config(args.config)
    planning = config.planning
    if args.robot_radius is not None:
        planning = dataclasses.replace(planning, robot_radius=args.robot_radius)
    inputs = [Path(args.map), *(p for p in (args.gt, args.config, args.dense) if p is not None)]
    check_output(args.output, args.overwrite, inputs=inputs)
    if args.plots:
        check_output(args.plots, args.overwrite, inputs=inputs, folder=True)
    if args.plots and args.planner == Planner.RRT:
        raise InputError(None, "--plots shows the flatness plan's figures; the RRT has none")
    start = _pose(args.start, "start")
    goal = None if args.goal == "auto" else _pose(args.goal, "goal")
    dense = None
    if args.dense is not None:
        from vsplam.datasets.log.access import read_dense_map
        from vsplam.datasets.log.reader import LogReader

        with LogReader(args.dense) as reader:
            dense = read_dense_map(reader)
        if dense is None:
            raise InputError(args.dense, "no /slam/plane_map: not an output log of `vsplam dense`")
    if args.free_space != FreeSpaceRule.AUTO and not is_run_log(args.map):
        raise InputError(None, f"--free-space applies to a run's map only, not to {args.map}")
    space = load_space(
        args.map,
        planning.robot_radius,
        args.camera_height,
        args.gt,
        dense,
        free_space=FreeSpaceRule(args.free_space),
    )
    if isinstance(space, MapInputs):
        budget = budget_from_run_log(args.map, fps=args.fps, focal_px=args.focal)
    else:
        budget = world_budget(
            fps=config.sim.fps if args.fps is None else args.fps,
            pixels_per_frame=config.frontend.tracking.fine_radius,
            focal_px=args.focal,
        )
    result = plan(
        space,
        start,
        goal,
        PlanLimits.of(budget, planning),
        Planner(args.planner),
        path_config=planning.path,
        rrt=planning.rrt,
    )
    write_plan(args.output, result, args.overwrite)
    if args.plots and result.path is not None:
        write_plan_plots(args.plots, result, space, args.overwrite)
    info = result.info
    line = f"{args.output}: {info.planner} path {info.length_m:.2f} m in {info.duration_s:.2f} s"
    line += f", solved in {info.solve_ms:.0f} ms"
    line += f", camera rotation {info.rotation_deg:.0f} deg, {info.cusps} cusps"
    if info.flat is not None:
        line += f", phi {info.flat.phi_rad_per_m:.2f} rad/m"
        line += f", largest violation of (7) {100 * info.flat.max_violation_of_phi:.2f}% of phi"
    if info.budget is not None:
        b = info.budget
        line += (
            f"; tracker budget {b.pixels_per_frame:g} px/frame at "
            f"{b.fps:.2f} frames/s, f = {b.focal_px:.1f} px"
        )
    print(line)
    return 0
