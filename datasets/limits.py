"""Resource limits: the most one input may make vsplam allocate, checked before the allocation.

Each limit has a default and an environment variable that replaces it (a positive number,
e.g. ``VSPLAM_MAX_IMAGE_PIXELS=400e6``):

==========================  =========  ========================================================
variable                    default    bounds
==========================  =========  ========================================================
``VSPLAM_MAX_IMAGE_PIXELS`` 100e6      pixels of one image, read from its header before it is
                                       decoded (``vsplam run``, the importers, photo textures)
``VSPLAM_MAX_SIM_FRAMES``   1e6        frames of one ``vsplam sim`` log (duration x fps)
``VSPLAM_MAX_WORLD_TEXELS`` 1e9        texels of a simulator world's textures (surface area /
                                       texel_size^2), checked when the world is loaded
==========================  =========  ========================================================

An input over a limit is a one-line :class:`~vsplam.datasets.errors.InputError` that names
the limit and its variable.
"""

from __future__ import annotations

import math
import os

from vsplam.datasets.errors import ConfigError

MAX_IMAGE_PIXELS = "VSPLAM_MAX_IMAGE_PIXELS"
MAX_SIM_FRAMES = "VSPLAM_MAX_SIM_FRAMES"
MAX_WORLD_TEXELS = "VSPLAM_MAX_WORLD_TEXELS"

DEFAULTS = {MAX_IMAGE_PIXELS: 100e6, MAX_SIM_FRAMES: 1e6, MAX_WORLD_TEXELS: 1e9}


def limit(name: str) -> float:
    """The value of the limit ``name`` (a key of :data:`DEFAULTS`): the environment variable
    when set, else the default. A variable that is not a positive number is a ConfigError."""
    text = os.environ.get(name)
    if text is None or not text.strip():
        return DEFAULTS[name]
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a positive number, got {text!r}")
    return value


def over_limit(name: str, what: str, amount: float, unit: str, advice: str = "") -> str:
    """The message for ``what`` needing ``amount`` ``unit`` where the limit ``name`` allows
    less; ``advice`` (e.g. "use a larger texel_size") comes before raising the limit."""
    how = f"{advice}, or raise" if advice else "raise"
    return (
        f"{what} ({amount:.3g} {unit}), above the limit of {limit(name):.3g} {unit}: "
        f"{how} the limit with the environment variable {name}={_round_up(amount)}"
    )


def _round_up(amount: float) -> str:
    """``amount`` rounded up to two significant digits, written as ``1.3e8`` (``4e8``)."""
    if amount < 100:
        return str(max(1, math.ceil(amount)))
    k = math.floor(math.log10(amount)) - 1
    m = math.ceil(amount / 10**k)  # 10..100
    if m == 100:
        m, k = 10, k + 1
    return f"{m / 10:g}e{k + 1}"
