"""``vsplam recover``: rewrite the readable part of a damaged log (exit code 1 when parts
were skipped)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("recover", help="rewrite the readable part of a damaged log")
    p.add_argument("log", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.log.recover import recover_log

    rep = recover_log(args.log, args.output, overwrite=args.overwrite)
    for d in rep.damage:
        print(f"damage: {d}")
    print(f"{rep.output}: {rep.messages} messages recovered from {rep.source}")
    if rep.complete:
        return 0
    print(
        f"vsplam: {len(rep.damage)} damaged part(s) of {rep.source} skipped; "
        f"{rep.messages} messages kept",
        file=sys.stderr,
    )
    return 1
