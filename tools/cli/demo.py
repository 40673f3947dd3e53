"""``vsplam demo``: the whole system on one world, both planners, in a report folder."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vsplam.tools.cli.experiment import report, say
from vsplam.tools.options import NON_NEGATIVE_INT

DEMO_OUTPUT = Path("vsplam-demo")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the whole system on one world, both planners (< 3 min)")
    p.add_argument("-o", "--output", type=Path, default=DEMO_OUTPUT, help="report folder")
    p.add_argument("--seed", type=NON_NEGATIVE_INT, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace an existing report folder")


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.fileio import check_output, is_vsplam_folder
    from vsplam.tools.experiment import ExperimentConfig, run_experiment

    out = args.output
    # the default folder holding an earlier demo is refreshed without --overwrite
    overwrite = args.overwrite or (out == DEMO_OUTPUT and is_vsplam_folder(out))
    check_output(out, overwrite, folder=True)  # before the banner: an error is one line
    config = ExperimentConfig(worlds=1, seed=args.seed)
    print(
        "vsplam demo: one random room, a start/goal pair, the constrained planner (C) and RRT (U);\n"
        f"both paths rendered at {config.fps:g} frames/s, tracked and mapped by vsplam, evaluated\n"
        "against the simulator's ground truth.",
        file=sys.stderr,
    )
    res = run_experiment(config, out, jobs=2, overwrite=overwrite, progress=say)
    return report(res)
