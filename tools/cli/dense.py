"""``vsplam dense``: the dense planar map of a run (planes and the pixels on them); the work is
:func:`vsplam.tools.dense.dense_from_run`."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dense", help="dense planar map of a run: planes and the pixels on them")
    p.add_argument("run", type=Path, help="the output log of `vsplam run`")
    p.add_argument("-o", "--output", type=Path, required=True, help="dense log (.mcap)")
    p.add_argument(
        "--images",
        type=Path,
        metavar="LOG",
        help="the log with the run's images (default: the run's input, from its metadata)",
    )
    p.add_argument(
        "--gt",
        type=Path,
        metavar="LOG",
        help="a log with ground truth: the metric scale of the map (default: the run's input "
        "simulator log's camera height, when there is one)",
    )
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vsplam.tools.dense import dense_from_run

    report = dense_from_run(
        args.run, args.output, images=args.images, gt=args.gt, overwrite=args.overwrite
    )
    print(report.summary())
    return 0
