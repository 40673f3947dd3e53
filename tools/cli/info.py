"""``vsplam info``: what a log holds (exit code 1 when it is damaged)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="what a log holds")
    p.add_argument("log", type=Path)


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.log.info import log_info
    from vsplam.tools.report import format_info

    info = log_info(args.log)
    print(format_info(info))
    return 1 if info.damage else 0
