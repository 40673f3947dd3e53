"""Parsing and checking of command-line option values, shared by every ``vsplam`` subcommand.

Numeric options are declared with one of the argparse ``type=`` checkers below, so a bad value
(not a number, NaN, infinite, out of range) ends in argparse's error path before any work:
:class:`OneLineParser` prints it as one line, ``vsplam: error: argument --fps: ...``, and exits
with code 2.

=====================  ==========================================================
checker                accepts
=====================  ==========================================================
:data:`FINITE`         any finite float
:data:`POSITIVE`       a finite float > 0
:data:`NON_NEGATIVE`   a finite float >= 0
:data:`FRACTION`       a finite float in [0, 1]
:data:`READOUT`        a finite float in [-1, 1] (rolling-shutter readout, frames)
:data:`FRAME_RATE`     a finite float in (0, 1e9] frames/s (one frame per nanosecond)
:data:`POSITIVE_INT`   an integer >= 1
:data:`NON_NEGATIVE_INT` an integer >= 0
:func:`between`        a finite float in [lo, hi] (or (lo, hi])
:func:`bounded_int`    an integer in [lo, hi]
:func:`floats`         ``"x,y,..."``: as many finite floats as the form has names
:func:`scheduler_address` ``[tcp|tls|ws|wss|ucx]://HOST:PORT`` of a Dask scheduler
=====================  ==========================================================
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from typing import NoReturn

from vsplam.datasets.errors import InputError

MAX_FRAME_RATE = 1e9
"""frames/s: times are integer nanoseconds, so two frames are at least 1 ns apart."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr, ``vsplam: error: MESSAGE``, and
    exit code 2 (``vsplam COMMAND --help`` shows the usage). Subparsers made by
    :meth:`add_subparsers` are of this class too."""

    def error(self, message: str) -> NoReturn:
        print(
            f"vsplam: error: {message.splitlines()[0] if message else 'bad arguments'}",
            file=sys.stderr,
        )
        raise SystemExit(2)


def _number(
    kind: type,
    what: str,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
) -> Callable[[str], float | int]:
    """An argparse type: ``text`` -> ``kind`` (float or int), finite and within the bounds."""

    def parse(text: str) -> float | int:
        try:
            value = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        if lo is not None and (value < lo or (lo_open and value == lo)):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        if hi is not None and value > hi:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    parse.__name__ = what
    return parse


FINITE = _number(float, "a finite number")
POSITIVE = _number(float, "a finite number > 0", lo=0.0, lo_open=True)
NON_NEGATIVE = _number(float, "a finite number >= 0", lo=0.0)
FRACTION = _number(float, "a number in [0, 1]", lo=0.0, hi=1.0)
READOUT = _number(float, "a number in [-1, 1] (fraction of the frame interval)", lo=-1.0, hi=1.0)
FRAME_RATE = _number(
    float, "a frame rate in (0, 1e9] frames/s", lo=0.0, hi=MAX_FRAME_RATE, lo_open=True
)
POSITIVE_INT = _number(int, "an integer >= 1", lo=1)
NON_NEGATIVE_INT = _number(int, "an integer >= 0", lo=0)


def bounded_int(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse type for an integer in [lo, hi]."""
    return _number(int, f"an integer in [{lo}, {hi}]", lo=lo, hi=hi)  # type: ignore[return-value]


def between(lo: float, hi: float, unit: str = "", lo_open: bool = False) -> Callable[[str], float]:
    """An argparse type for a number in [lo, hi] (``(lo, hi]`` with ``lo_open``), ``unit``
    naming its unit in the error message."""
    what = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]{' ' + unit if unit else ''}"
    return _number(float, what, lo=lo, hi=hi, lo_open=lo_open)  # type: ignore[return-value]


def comma_floats(text: str, option: str, form: str) -> tuple[float, ...]:
    """``"1,2,3"`` -> (1.0, 2.0, 3.0) for the option ``--option`` whose value reads ``form``
    (e.g. ``"x,y,theta"``: as many finite numbers as it has names); anything else is a
    one-line error naming the option."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != form.count(",") + 1 or not all(math.isfinite(v) for v in values):
        raise InputError(None, f"--{option} wants {form} (finite numbers), got {text!r}")
    return values


def floats(form: str) -> Callable[[str], tuple[float, ...]]:
    """An argparse type for ``form`` (e.g. ``"x,y,theta"``): as many comma-separated finite
    numbers as it has names."""

    def parse(text: str) -> tuple[float, ...]:
        try:
            return comma_floats(text, "", form)
        except InputError:
            raise argparse.ArgumentTypeError(
                f"wants {form} (finite numbers), got {text!r}"
            ) from None

    parse.__name__ = form
    return parse


SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")


def scheduler_address(text: str) -> str:
    """An argparse type for a Dask scheduler address ``SCHEME://HOST:PORT`` (SCHEME one of
    :data:`SCHEDULER_SCHEMES`; PORT 1 to 65535). Returns the address as given."""
    want = f"wants SCHEME://HOST:PORT (SCHEME: {', '.join(SCHEDULER_SCHEMES)}), got {text!r}"
    scheme, sep, rest = text.partition("://")
    host, colon, port = rest.rpartition(":")
    if not sep or scheme not in SCHEDULER_SCHEMES or not colon or not host:
        raise argparse.ArgumentTypeError(want)
    if host.startswith("[") != host.endswith("]") or any(c in host for c in "/?#@ "):
        raise argparse.ArgumentTypeError(want)
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"port must be an integer in [1, 65535], got {text!r}")
    return text
