"""``vsplam plan``: a heading-constrained path and velocity profile on a map (a simulator
world, or the map a ``vsplam run`` has built); the planning is
:func:`vsplam.tools.plan_cli.run_plan`."""

from __future__ import annotations

import argparse
from pathlib import Path

from vsplam.tools.options import FRAME_RATE, between


def add_parser(sub: argparse._SubParsersAction) -> None:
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
        "--planner",
        default="flat",
        choices=("flat", "rrt"),
        help="rrt: the unconstrained baseline (OMPL)",
    )
    p.add_argument("-o", "--output", type=Path, required=True, help="plan log (.mcap)")
    p.add_argument("--plots", type=Path, help="folder for PNG plots (paper Fig. 2 and 3)")
    p.add_argument("--robot-radius", type=between(0, 100, "m"), default=0.25, help="m")
    p.add_argument(
        "--fps",
        type=FRAME_RATE,
        help="frame rate of the tracker's budget (default: the run's, or 30 on a world)",
    )
    p.add_argument(
        "--focal",
        type=between(0, 1e6, "px", lo_open=True),
        help="focal length, px (default: the run's refined or tracked camera, or the "
        "simulator's on a world)",
    )
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vsplam.tools.plan_cli import run_plan

    _, info = run_plan(args)
    line = f"{args.output}: {info['planner']} path {info['length_m']:.2f} m in {info['duration_s']:.2f} s"
    line += f", solved in {info['solve_ms']:.0f} ms"
    if "phi_rad_per_m" in info:
        line += f", phi {info['phi_rad_per_m']:.2f} rad/m"
        line += f", largest violation of (7) {100 * info['max_violation_of_phi']:.2f}% of phi"
    if "budget_px_per_frame" in info:
        line += (
            f"; tracker budget {info['budget_px_per_frame']:g} px/frame at "
            f"{info['budget_fps']:.2f} frames/s, f = {info['budget_focal_px']:.1f} px"
        )
    print(line)
    return 0
