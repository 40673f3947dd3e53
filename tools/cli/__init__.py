"""The ``vsplam`` command line: a parser, a ``run(args)`` that calls the library, and a
``main`` that turns vsplam errors into one-line messages and exit code 2."""

# The docstring above is the parser's description (``vsplam --help``). Each command is a
# module of this package (``COMMAND_NAMES``) with ``add_parser(sub)`` and ``run(args)``:
# it parses its options, makes one library call and prints the result; ``main`` holds the
# error handling that every command shares.

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

from vsplam.datasets import __version__
from vsplam.datasets.errors import VsplamError
from vsplam.tools.options import OneLineParser

EXIT_USER_ERROR = 2
EXIT_BROKEN_PIPE = 128 + 13  # SIGPIPE

COMMAND_NAMES = (
    "convert",
    "info",
    "recover",
    "export",
    "run",
    "dense",
    "eval",
    "gtcheck",
    "compare",
    "plan",
    "splam",
    "sim",
    "config",
    "experiment",
    "demo",
    "sheet",
    "bench",
)
"""The commands, in the order ``vsplam --help`` lists them; each is ``tools/cli/NAME.py``."""

MODULES: dict[str, ModuleType] = {
    name: importlib.import_module(f"{__name__}.{name}") for name in COMMAND_NAMES
}
"""Command name -> its module (``add_parser(sub)``, ``run(args) -> int``)."""

COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    name: module.run for name, module in MODULES.items()
}
"""Command name -> the function that runs it; ``run_command`` looks it up on every call."""


def build_parser() -> argparse.ArgumentParser:
    """The ``vsplam`` parser: global options and one subparser per command."""
    parser = OneLineParser(prog="vsplam", description=__doc__)
    parser.add_argument("--version", action="version", version=f"vsplam {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in MODULES.values():
        module.add_parser(sub)
    return parser


def run_command(args: argparse.Namespace) -> int:
    """Run a parsed command; returns the exit code."""
    return COMMANDS[args.command](args)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"vsplam: warning: {message}", file=sys.stderr)


def _quiet_stdout() -> None:
    """Point stdout at /dev/null after a broken pipe, so that the interpreter's final flush
    does not fail again (as the Python documentation on SIGPIPE recommends)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is not a file (e.g. captured in-process)
        pass


_WRITE_ERRNOS = {errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def _os_error_line(exc: OSError, args: argparse.Namespace) -> str | None:
    """The one-line message for an OSError that names a file, or that a write to the
    command's output raised (disk full, read-only filesystem); None for any other."""
    output = getattr(args, "output", None)
    output = Path(output) if output is not None else None
    reason = exc.strerror or str(exc)
    if exc.filename is None:
        if exc.errno in _WRITE_ERRNOS and output is not None:
            return f"{output}: cannot write ({reason})"
        return None
    path = Path(os.fsdecode(exc.filename))
    if output is not None and exc.errno in (errno.EEXIST, errno.ENOTDIR):
        blocker = next((p for p in output.parents if p.exists() and not p.is_dir()), None)
        if blocker is not None:
            return f"{output}: cannot write: {blocker} is a file, not a folder"
    name = str(path) if exc.filename2 is None else f"{path} -> {os.fsdecode(exc.filename2)}"
    if exc.errno in _WRITE_ERRNOS or (output is not None and _is_output(path, output)):
        return f"{name}: cannot write ({reason})"
    return f"{name}: {reason}"


def _is_output(path: Path, output: Path) -> bool:
    """Whether ``path`` is the output, one of its parents, a file inside it (a folder output)
    or a temporary file next to it."""
    path, output = path.absolute(), output.absolute()
    return (
        path == output
        or path in output.parents
        or path.is_relative_to(output)
        or (path.parent == output.parent and output.name in path.name)
    )


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the command. Returns the exit code: 0 on success, 2 for a user
    error (one line ``vsplam: error: ...`` on stderr: a bad option value, a bad input, an output
    that cannot be written), 130 on Ctrl-C and 143 on SIGTERM (the partial outputs are
    finished first), 141 when stdout is a pipe that was closed (``vsplam info LOG | head``)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a one-line usage error
        return exc.code if isinstance(exc.code, int) else EXIT_USER_ERROR
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="vsplam: %(levelname)s: %(message)s",
    )
    warnings.showwarning = _show_warning
    from vsplam.tools.signals import EXIT_TERMINATED, Terminated, sigterm_as_interrupt

    try:
        with sigterm_as_interrupt():
            code = run_command(args)
            sys.stdout.flush()
        return code
    except VsplamError as exc:
        print(f"vsplam: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except Terminated:
        print("vsplam: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("vsplam: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_BROKEN_PIPE
    except OSError as exc:
        line = _os_error_line(exc, args)
        if line is None:
            raise
        print(f"vsplam: error: {line}", file=sys.stderr)
        return EXIT_USER_ERROR
