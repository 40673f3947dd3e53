"""``vsplam sheet``: a PNG contact sheet of a log's images."""

from __future__ import annotations

import argparse
from pathlib import Path

from vsplam.tools.options import POSITIVE_INT


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sheet", help="a PNG contact sheet of a log's images")
    p.add_argument("log", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--count", type=POSITIVE_INT, default=12, help="number of frames, evenly spaced")
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vsplam.tools.sheet import contact_sheet

    print(contact_sheet(args.log, args.output, count=args.count, overwrite=args.overwrite))
    return 0
