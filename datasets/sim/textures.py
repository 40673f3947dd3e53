"""Deterministic textures for simulated surfaces.

The procedural texture is a stack of random grey blocks at octave scales (2 to 256 texels),
painted coarse to fine with coverage 1/k for the k-th octave, so every scale keeps an equal
share of the visible area. Block values come from a hash of (seed, octave, cell), so any
window of the unbounded texture can be generated on its own and windows agree. Blocks of every size meet in full-contrast corners, which is what
FAST needs at every pyramid level and viewing distance. Minification is handled by a mip
pyramid (Gaussian pyrDown), from which the renderer picks a level per tile.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.datasets.imagesize import check_image_size

MIN_CELL_TEXELS = 2
MAX_CELL_TEXELS = 256


def _mix(*keys: np.ndarray | int) -> np.ndarray:
    """A 64-bit integer hash of integer arrays (splitmix64 finaliser over a combination)."""
    h = np.uint64(0x9E3779B97F4A7C15)
    with np.errstate(over="ignore"):
        for key in keys:
            h = (h ^ np.asarray(key, dtype=np.int64).astype(np.uint64)) * np.uint64(
                0xBF58476D1CE4E5B9
            )
            h = h ^ (h >> np.uint64(31))
        h = (h ^ (h >> np.uint64(30))) * np.uint64(0x94D049BB133111EB)
        return h ^ (h >> np.uint64(31))


def procedural_texture(seed: int, width: int, height: int, x0: int = 0, y0: int = 0) -> np.ndarray:
    """(height, width) uint8 block texture: texels [x0, x0 + width) x [y0, y0 + height) of an
    unbounded texture defined by ``seed``. Windows of the same seed agree where they
    overlap, so a surface can be generated tile by tile without seams."""
    out = np.zeros((height, width), dtype=np.uint8)
    sizes = []
    s = MAX_CELL_TEXELS
    while s >= MIN_CELL_TEXELS:
        sizes.append(s)
        s //= 2
    for k, s in enumerate(sizes, start=1):
        off = int(_mix(seed, k, 7) % np.uint64(s))
        cx = (np.arange(x0, x0 + width) + off) // s
        cy = (np.arange(y0, y0 + height) + off) // s
        gx, gy = np.arange(cx[0], cx[-1] + 1), np.arange(cy[0], cy[-1] + 1)
        h = _mix(seed, k, gy[:, None], gx[None, :])
        values = (h & np.uint64(255)).astype(np.uint8)
        keep = ((h >> np.uint64(11)).astype(np.float64) * 2.0**-53) < 1.0 / k
        rows, cols = cy - gy[0], cx - gx[0]
        sel = keep[np.ix_(rows, cols)]
        out[sel] = values[np.ix_(rows, cols)][sel]
    return out


def photo_texture(
    path: str | Path, width: int, height: int, x0: int = 0, y0: int = 0
) -> np.ndarray:
    """Texels [x0, x0 + width) x [y0, y0 + height) of a greyscale image file repeated over
    the plane (pixel (0, 0) of the image at texel (0, 0)). The image's header is checked
    against ``VSPLAM_MAX_IMAGE_PIXELS`` before it is decoded."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(path, f"texture image cannot be read ({exc.strerror})") from None
    check_image_size(data, path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(path, "texture image cannot be read (does not decode)")
    rows = np.arange(y0, y0 + height) % img.shape[0]
    cols = np.arange(x0, x0 + width) % img.shape[1]
    return np.ascontiguousarray(img[np.ix_(rows, cols)])


def mip_pyramid(texture: np.ndarray, min_size: int = 4, max_levels: int = 8) -> list[np.ndarray]:
    """Levels 0..L (L <= max_levels) of a texture, each half the size of the previous
    (cv2.pyrDown: level-l pixel x is centred on level-0 pixel x * 2^l)."""
    levels = [texture]
    while min(levels[-1].shape[:2]) >= 2 * min_size and len(levels) <= max_levels:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels
