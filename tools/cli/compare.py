"""``vsplam compare``: runs side by side (ATE, RPE, Q1-Q3, breaks)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("compare", help="runs side by side (ATE, RPE, Q1-Q3, breaks)")
    p.add_argument("runs", type=Path, nargs="+")
    p.add_argument("--gt", type=Path, help="ground-truth log (default: each run's input)")
    p.add_argument(
        "--gt-file",
        type=Path,
        metavar="REF.tum",
        help="reference trajectory, TUM (camera-to-world, the logs' clock in seconds) for every run",
    )
    p.add_argument("--align", default="sim3", choices=("sim3", "se3", "scale", "none"))


def run(args: argparse.Namespace) -> int:
    from vsplam.tools.evaluate import compare_runs

    print(compare_runs(args.runs, args.gt, args.align, gt_file=args.gt_file))
    return 0
