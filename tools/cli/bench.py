"""``vsplam bench NAME``: benchmarks, figures and ratios against a peer measured in the same
run; one subcommand per benchmark (``tools/bench_NAME.py``), each with its own options."""

from __future__ import annotations

import argparse
from pathlib import Path

from vsplam.tools.options import POSITIVE_INT, READOUT, between, bounded_int

FRAMES = bounded_int(1, 10_000)
REPEATS = bounded_int(1, 1000)
LOG_HELP = "the camera log (default: 7-Scenes if present, else the demo)"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (figures and ratios against a peer)")
    benches = p.add_subparsers(dest="which", required=True)
    q = benches.add_parser("io", help="log read/write speed against bare JPEG files")
    q.add_argument("--frames", type=FRAMES, default=300)
    q.add_argument("--repeats", type=REPEATS, default=5)
    q = benches.add_parser("sim", help="rendering speed in a 12-surface world")
    q.add_argument("--frames", type=FRAMES, default=300)
    q.add_argument("--repeats", type=REPEATS, default=5)
    q = benches.add_parser("run", help="end-to-end frames/s of vsplam run, ms per stage")
    q.add_argument("--log", type=Path, help=LOG_HELP)
    q.add_argument(
        "--config",
        type=Path,
        help="YAML whose 'frontend:' and 'backend:' sections vsplam run uses (as `vsplam run "
        "--config`)",
    )
    q = benches.add_parser(
        "long", help="vsplam run on a long simulated drive: frames/s and memory against a short one"
    )
    q.add_argument(
        "--frames", type=bounded_int(2, 100_000), default=6000, help="frames of the long log"
    )
    q.add_argument(
        "--short", type=bounded_int(1, 99_999), default=600, help="frames of the short run"
    )
    q = benches.add_parser("ba", help="GTSAM backend against pycolmap/Ceres on the same problems")
    q.add_argument("--repeats", type=REPEATS, default=3, help="timed runs, at most 3")
    q = benches.add_parser("plan", help="flatness planner vs RRT over random start/goal pairs")
    q.add_argument(
        "--pairs", type=bounded_int(1, 1000), default=50, help="start/goal pairs to plan"
    )
    q = benches.add_parser("sfm", help="COLMAP's incremental SfM (accuracy peer) vs vsplam run")
    q.add_argument("--log", type=Path, help=LOG_HELP)
    q.add_argument("--step", type=POSITIVE_INT, default=2, help="COLMAP on every STEP-th frame")
    q.add_argument("--refine-focal", action="store_true", help="COLMAP refines the focal")
    q.add_argument("--rolling-shutter", type=READOUT, default=0.0, help="readout for vsplam run")
    q = benches.add_parser(
        "dense", help="dense planar map in random rooms: time, and the grid against the footprint"
    )
    q.add_argument("--rooms", type=bounded_int(1, 1000), default=10, help="random rooms")
    q.add_argument("--seed", type=bounded_int(0, 2**31 - 1), default=0, help="picks the rooms")
    q.add_argument(
        "--duration",
        type=between(0, 600, "s", lo_open=True),
        default=10.0,
        help="seconds of the circle simulated in each room",
    )


def _io(args: argparse.Namespace) -> str:
    from vsplam.tools import bench_io

    return bench_io.format_result(bench_io.run(frames=args.frames, repeats=args.repeats))


def _sim(args: argparse.Namespace) -> str:
    from vsplam.tools import bench_sim

    return bench_sim.format_result(bench_sim.run(frames=args.frames, repeats=args.repeats))


def _run(args: argparse.Namespace) -> str:
    from vsplam.tools import bench_run
    from vsplam.tools.config import load_config

    return bench_run.format_result(bench_run.run(args.log, load_config(args.config)))


def _long(args: argparse.Namespace) -> str:
    from vsplam.datasets.errors import InputError
    from vsplam.tools import bench_long

    if args.short >= args.frames:
        raise InputError(None, f"--short ({args.short}) must be less than --frames ({args.frames})")
    return bench_long.format_result(bench_long.run(frames=args.frames, short=args.short))


def _ba(args: argparse.Namespace) -> str:
    from vsplam.tools import bench_ba

    return bench_ba.format_result(bench_ba.run(repeats=min(args.repeats, 3)))


def _plan(args: argparse.Namespace) -> str:
    from vsplam.tools import bench_plan

    return bench_plan.format_result(bench_plan.run(pairs=args.pairs))


def _sfm(args: argparse.Namespace) -> str:
    from vsplam.tools import bench_sfm

    result = bench_sfm.run(args.log, args.step, args.refine_focal, args.rolling_shutter)
    return bench_sfm.format_result(result)


def _dense(args: argparse.Namespace) -> str:
    from vsplam.tools import bench_dense

    result = bench_dense.run(rooms=args.rooms, seed=args.seed, duration=args.duration)
    return bench_dense.format_result(result)


BENCHES = {
    "io": _io,
    "sim": _sim,
    "run": _run,
    "long": _long,
    "ba": _ba,
    "plan": _plan,
    "sfm": _sfm,
    "dense": _dense,
}
"""Benchmark name -> the function that runs it and formats its figures."""


def run(args: argparse.Namespace) -> int:
    print(BENCHES[args.which](args))
    return 0
