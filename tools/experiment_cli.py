"""``vsplam experiment table1`` and ``vsplam demo``: the paper's experiment from the CLI."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vsplam.datasets.fileio import check_output, is_vsplam_folder
from vsplam.tools.experiment import ExperimentConfig, format_table, run_experiment
from vsplam.tools.options import NON_NEGATIVE_INT, bounded_int, scheduler_address

DEMO_OUTPUT = Path("vsplam-demo")


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="the paper's experiments (Table I over many worlds)")
    p.add_argument("which", choices=("table1",))
    p.add_argument("--worlds", type=bounded_int(1, 100_000), default=ExperimentConfig.worlds)
    p.add_argument("--seed", type=NON_NEGATIVE_INT, default=ExperimentConfig.seed)
    p.add_argument("--kind", default=ExperimentConfig.kind, choices=("room", "corridor", "open"))
    p.add_argument("--no-ba", action="store_true", help="frontend only (no bundle adjustment)")
    p.add_argument("-o", "--output", type=Path, required=True, help="report folder")
    p.add_argument(
        "-j",
        "--jobs",
        type=bounded_int(1, 1024),
        help="local worker processes (default: all cores)",
    )
    p.add_argument(
        "--scheduler",
        type=scheduler_address,
        help="tcp://HOST:PORT of a Dask scheduler (extra 'cluster')",
    )
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--resume", action="store_true", help="keep the worlds already finished")
    p = sub.add_parser("demo", help="the whole system on one world, both planners (< 3 min)")
    p.add_argument("-o", "--output", type=Path, default=DEMO_OUTPUT, help="report folder")
    p.add_argument("--seed", type=NON_NEGATIVE_INT, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace an existing report folder")


def _say(msg: str) -> None:
    print(f"  {msg}", file=sys.stderr, flush=True)


def run_experiment_cmd(args: argparse.Namespace) -> int:
    config = ExperimentConfig(
        worlds=args.worlds, seed=args.seed, kind=args.kind, bundle_adjustment=not args.no_ba
    )
    res = run_experiment(
        config,
        args.output,
        jobs=args.jobs,
        scheduler=args.scheduler,
        overwrite=args.overwrite,
        resume=args.resume,
        progress=_say,
    )
    print(format_table(res))
    print(f"\nreport: {res.out / 'index.md'} ({res.seconds:.0f} s)")
    return _exit_code(res)


def _exit_code(res) -> int:
    """1 when no world has both runs or a task crashed (the table says which), so a script
    notices; a world without a start/goal pair both planners solve is an outcome, not a
    failure."""
    crashed = any("error" in r for r in res.rows) or any(
        "error" in w and not w["error"].startswith("no start/goal pair") for w in res.worlds
    )
    return 1 if crashed or not res.paired() else 0


def run_demo(args: argparse.Namespace) -> int:
    out = args.output
    if out == DEMO_OUTPUT and is_vsplam_folder(out) and not args.overwrite:
        args.overwrite = True  # the default folder holds an earlier demo: refresh it
    check_output(out, args.overwrite, folder=True)  # before the banner: an error is one line
    print(
        "vsplam demo: one random room, a start/goal pair, the constrained planner (C) and RRT (U);\n"
        "both paths rendered at 30 frames/s, tracked and mapped by vsplam, evaluated against\n"
        "the simulator's ground truth.",
        file=sys.stderr,
    )
    res = run_experiment(
        ExperimentConfig(worlds=1, seed=args.seed),
        out,
        jobs=2,
        overwrite=args.overwrite,
        progress=_say,
    )
    print(format_table(res))
    print(f"\nreport: {res.out / 'index.md'} ({res.seconds:.0f} s)")
    return _exit_code(res)
