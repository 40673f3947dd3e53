"""``vsplam config``: print the default config file, or check one and print what it resolves to
(:mod:`vsplam.tools.config`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "config",
        help="print the default config file, or check one (the --config of run, plan, sim and experiment)",
        description="With --defaults: print the whole default config file (every section and "
        "setting; --config takes it back unchanged). With FILE: check it and print the "
        "resolved config (the file's settings and the defaults of the rest), or a one-line "
        "error that names the bad section, key or value.",
    )
    p.add_argument("file", nargs="?", type=Path, help="config file to check")
    p.add_argument("--defaults", action="store_true", help="print the default config file")


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.errors import InputError
    from vsplam.tools.config import defaults_yaml, load_config

    if args.defaults and args.file is not None:
        raise InputError(args.file, "vsplam config takes FILE or --defaults, not both")
    if not args.defaults and args.file is None:
        raise InputError(None, "vsplam config needs FILE (to check) or --defaults")
    if args.defaults:
        print(defaults_yaml(), end="")
    else:
        print(load_config(args.file).to_yaml(), end="")
    return 0
