"""``vsplam experiment table1``: the paper's Table I over many random worlds
(:func:`vsplam.tools.experiment.run_experiment`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vsplam.tools.options import NON_NEGATIVE_INT, bounded_int, scheduler_address


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vsplam.datasets.sim.world import WORLD_KINDS
    from vsplam.tools.experiment import ExperimentConfig

    p = sub.add_parser("experiment", help="the paper's experiments (Table I over many worlds)")
    p.add_argument("which", choices=("table1",))
    p.add_argument(
        "--config",
        type=Path,
        help="YAML with 'experiment:', 'planning:', 'frontend:' and/or 'backend:' sections "
        "(the options below override its experiment section)",
    )
    p.add_argument(
        "--worlds",
        type=bounded_int(1, 100_000),
        help=f"number of random worlds (default: the config's, {ExperimentConfig.worlds})",
    )
    p.add_argument(
        "--seed",
        type=NON_NEGATIVE_INT,
        help=f"seeds the worlds and pairs (default: the config's, {ExperimentConfig.seed})",
    )
    p.add_argument(
        "--kind",
        choices=WORLD_KINDS,
        help=f"simulator world kind (default: the config's, {ExperimentConfig.kind})",
    )
    p.add_argument("--no-ba", action="store_true", help="frontend only (no bundle adjustment)")
    p.add_argument(
        "--loop",
        choices=("world", "slam"),
        help="world: paths planned on the true world, then tracked; slam: the robot plans on "
        "vsplam's own map while it drives (default: the config's, world)",
    )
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


def say(msg: str) -> None:
    """A progress line of the experiment, on stderr."""
    print(f"  {msg}", file=sys.stderr, flush=True)


def report(res) -> int:
    """Print the table and where the report is; the exit code: 1 when no world has both runs
    or a task crashed (the table says which), so a script notices; a world without a
    start/goal pair both planners solve is an outcome, not a failure."""
    from vsplam.tools.experiment import format_table

    print(format_table(res))
    print(f"\nreport: {res.out / 'index.md'} ({res.seconds:.0f} s)")
    crashed = any("error" in r for r in res.rows) or any(
        "error" in w and not w["error"].startswith("no start/goal pair") for w in res.worlds
    )
    return 1 if crashed or not res.paired() else 0


def config_of(args: argparse.Namespace):
    """The whole config (a VsplamConfig): the ``--config`` file's (the defaults without one),
    its experiment section changed by the options given."""
    from dataclasses import replace

    from vsplam.tools.config import load_config

    config = load_config(args.config)
    changes = {
        k: getattr(args, k)
        for k in ("worlds", "seed", "kind", "loop")
        if getattr(args, k) is not None
    }
    if args.no_ba:
        changes["bundle_adjustment"] = False
    return replace(config, experiment=replace(config.experiment, **changes))


def run(args: argparse.Namespace) -> int:
    from vsplam.tools.experiment import run_experiment

    res = run_experiment(
        config_of(args),
        args.output,
        jobs=args.jobs,
        scheduler=args.scheduler,
        overwrite=args.overwrite,
        resume=args.resume,
        progress=say,
    )
    return report(res)
