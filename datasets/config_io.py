"""Config dataclasses from plain data (a YAML file's mappings) and back.

:func:`from_dict` builds a frozen config dataclass from a dict, checking every key and value;
:func:`to_plain` turns one back into dicts, lists, numbers and strings (what ``yaml.safe_dump``
writes). Every section of a vsplam config file goes through them (:mod:`vsplam.tools.config`).

The checks, in the order they apply to a value:

- a key the dataclass does not have is an error that lists the valid ones;
- a nested dataclass wants a mapping (empty or null: its defaults);
- a tuple wants a list (of the length of the default, unless its type is ``tuple[X, ...]``),
  each element checked as a number of the default's element type;
- a bool wants ``true`` or ``false``; a string field (an enum's too) wants a string, which
  the dataclass itself checks;
- a number is converted to the type of the default (an int must be integral) and must be
  finite, within :data:`MAX_CONFIG_INT` / :data:`MAX_CONFIG_FLOAT`, >= 0 unless its name is in
  :data:`SIGNED_FIELDS`, and within its :data:`RANGES` entry if it has one.

Errors are :class:`~vsplam.datasets.errors.ConfigError` with one-line messages that start
with the dotted name of the value (``frontend.tracking.fine_radius: must be >= 0, got -1``).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import Any, NamedTuple

from vsplam.datasets.errors import ConfigError

SIGNED_FIELDS = frozenset({"rolling_shutter", "mip_bias"})
"""Numeric config fields that may be negative (a rolling shutter read bottom to top, a mip
bias that sharpens); every other one is >= 0."""
MAX_CONFIG_INT = 2**31 - 1
MAX_CONFIG_FLOAT = 1e9
"""Bounds on numeric config values (magnitude)."""


class Range(NamedTuple):
    """The values a number may take: from ``lo`` (excluded with ``lo_open``) to ``hi``."""

    lo: float
    hi: float = math.inf
    lo_open: bool = False

    def __contains__(self, value: object) -> bool:
        v = float(value)  # type: ignore[arg-type]
        return (v > self.lo if self.lo_open else v >= self.lo) and v <= self.hi

    def __str__(self) -> str:
        """``> 0``, ``>= 1`` or ``in [0, 1]``, ``in (0, 1e9]``."""
        lo = _number(self.lo)
        if math.isinf(self.hi):
            return f"{'>' if self.lo_open else '>='} {lo}"
        return f"in {'(' if self.lo_open else '['}{lo}, {_number(self.hi)}]"


def _number(x: float) -> str:
    """A bound as a config file would write it: 0, 0.5, 1e9."""
    return f"{x:g}".replace("e+0", "e").replace("e+", "e")


RANGES: dict[str, Range] = {
    "sim.fps": Range(0.0, 1e9, lo_open=True),  # one frame per nanosecond at most
    "sim.jpeg_quality": Range(0, 100),
    "sim.render.tile_size": Range(0.0, lo_open=True),
    "sim.render.near": Range(0.0, lo_open=True),
    "sim.render.noise_sigma": Range(0.0, 255.0),
    "sim.render.vignetting": Range(0.0, 1.0),
    "sim.render.gain_sigma": Range(0.0, 10.0),
    "sim.render.exposure_s": Range(0.0, 10.0),
    "sim.render.blur_max_samples": Range(1),
    "sim.render.background": Range(0, 255),
    "sim.render.rolling_shutter": Range(-1.0, 1.0),
    "sim.render.rolling_shutter_bands": Range(1),
}
"""Numbers with a narrower range than the bounds above, by dotted name (the ranges that the
matching ``vsplam sim`` options check)."""


def from_dict(cls: type, d: Any, where: str) -> Any:
    """The config dataclass ``cls`` from the mapping ``d`` (``where``: its dotted name, which
    error messages start with); see the module's list of checks."""
    if d is None:
        d = {}
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        names = ", ".join(sorted(map(str, unknown)))
        raise ConfigError(f"{where}: unknown keys {names}; valid: {', '.join(fields)}")
    defaults = cls()
    kwargs = {}
    for name, value in d.items():
        default = getattr(defaults, name)
        if dataclasses.is_dataclass(default):
            kwargs[name] = from_dict(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            fixed = "..." not in str(fields[name].type)
            if (
                not isinstance(value, list | tuple)
                or (default and not value)
                or (fixed and len(value) != len(default))
            ):
                count = f"{len(default)} numbers" if fixed else "a list of numbers"
                raise ConfigError(f"{where}.{name}: expected {count}, got {_show(value)}")
            kwargs[name] = tuple(
                _value(default[0], v, where, name) if default else v for v in value
            )
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where}.{name}: expected true or false, got {_show(value)}")
            kwargs[name] = value
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise ConfigError(f"{where}.{name}: expected a string, got {_show(value)}")
            kwargs[name] = value
        else:
            kwargs[name] = _value(default, value, where, name)
    return cls(**kwargs)


def to_plain(v: Any) -> Any:
    """Dicts, lists, numbers and strings of a config dataclass (or of its ``asdict``): nested
    dataclasses and dicts as dicts, tuples as lists, enums by value."""
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: to_plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, dict):
        return {k: to_plain(x) for k, x in v.items()}
    if isinstance(v, tuple | list):
        return [to_plain(x) for x in v]
    if isinstance(v, enum.Enum):
        return v.value
    return v


def _show(value: Any, width: int = 60) -> str:
    """``repr(value)``, shortened to ``width`` characters (an error message stays one line)."""
    text = repr(value)
    return text if len(text) <= width else text[: width - 3] + "..."


def _value(default: int | float, value: Any, where: str, name: str) -> int | float:
    """``value`` converted to the type of ``default`` (int or float) and checked: finite,
    integral for an int, within the bounds, non-negative unless ``name`` is signed, and within
    ``RANGES[f"{where}.{name}"]`` if there is one."""
    kind = type(default)
    if kind not in (int, float):
        raise ConfigError(f"{where}.{name}: cannot be set in a config file")
    if isinstance(value, bool | str):
        raise ConfigError(f"{where}.{name}: expected {kind.__name__}, got {_show(value)}")
    try:
        out = kind(value)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{where}.{name}: expected {kind.__name__}, got {_show(value)}") from None
    if kind is float:
        if not math.isfinite(out) or abs(out) > MAX_CONFIG_FLOAT:
            raise ConfigError(
                f"{where}.{name}: expected a finite number within {_number(MAX_CONFIG_FLOAT)}, "
                f"got {_show(value)}"
            )
    elif kind is int:
        if isinstance(value, float) and value != out:
            raise ConfigError(f"{where}.{name}: expected an integer, got {_show(value)}")
        if abs(out) > MAX_CONFIG_INT:
            raise ConfigError(
                f"{where}.{name}: expected an integer within {MAX_CONFIG_INT}, got {_show(value)}"
            )
    if out < 0 and name not in SIGNED_FIELDS:
        raise ConfigError(f"{where}.{name}: must be >= 0, got {_show(value)}")
    bounds = RANGES.get(f"{where}.{name}")
    if bounds is not None and out not in bounds:
        raise ConfigError(f"{where}.{name}: must be {bounds}, got {_show(value)}")
    return out
