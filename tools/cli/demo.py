"""``vsplam demo``: the whole system on one world, both planners, in a report folder."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vsplam.tools.cli.experiment import report, say
from vsplam.tools.experiment.config import LOOPS
from vsplam.tools.options import NON_NEGATIVE_INT

DEMO_OUTPUT = Path("vsplam-demo")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the SLAM loop on one world: C-slam against U-slam (< 3 min)")
    p.add_argument("-o", "--output", type=Path, default=DEMO_OUTPUT, help="report folder")
    p.add_argument("--seed", type=NON_NEGATIVE_INT, default=0)
    p.add_argument(
        "--loop",
        choices=LOOPS,
        default="slam",
        help="slam (default): the robot plans on vsplam's map while it drives, C-slam against "
        "U-slam, with the open-loop C as reference; world: both paths planned on the true "
        "world, then rendered and tracked",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing report folder")


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.fileio import check_output, is_vsplam_folder
    from vsplam.tools.experiment import ExperimentConfig, run_experiment

    out = args.output
    # the default folder holding an earlier demo is refreshed without --overwrite
    overwrite = args.overwrite or (out == DEMO_OUTPUT and is_vsplam_folder(out))
    check_output(out, overwrite, folder=True)  # before the banner: an error is one line
    config = ExperimentConfig(worlds=1, seed=args.seed, loop=args.loop)
    if config.loop == "slam":
        what = (
            "vsplam demo: one random room and a start/goal pair; the robot drives there twice,\n"
            "planning on the map vsplam builds from its camera as it goes: with the constrained\n"
            "planner (C-slam) and with RRT (U-slam); C's path planned on the true world, rendered\n"
            "and tracked, is the reference. Judged against the simulator's world and ground truth."
        )
    else:
        what = (
            "vsplam demo: one random room, a start/goal pair, the constrained planner (C) and RRT\n"
            f"(U); both paths rendered at {config.fps:g} frames/s, tracked and mapped by vsplam,\n"
            "evaluated against the simulator's ground truth."
        )
    print(what, file=sys.stderr)
    res = run_experiment(config, out, jobs=2, overwrite=overwrite, progress=say)
    return report(res)
