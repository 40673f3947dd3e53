"""Parsing of command-line option values shared by the ``vsplam`` subcommands."""

from __future__ import annotations

from vsplam.datasets.errors import InputError


def comma_floats(text: str, option: str, form: str) -> tuple[float, ...]:
    """``"1,2,3"`` -> (1.0, 2.0, 3.0) for the option ``--option`` whose value reads ``form``
    (e.g. ``"x,y,theta"``: as many numbers as it has names); anything else is a one-line
    error naming the option."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != form.count(",") + 1:
        raise InputError(None, f"--{option} wants {form}, got {text!r}")
    return values
