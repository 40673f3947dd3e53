"""Image dimensions from an encoded file's header, without decoding it, and the check of
``VSPLAM_MAX_IMAGE_PIXELS`` (:mod:`vsplam.datasets.limits`) made before every decode.

PNG (IHDR), JPEG (the SOF segment), WebP (VP8, VP8L, VP8X), BMP and PNM headers are parsed
here; other formats (TIFF, ...) are read with Pillow, which parses the header only. A header
that cannot be parsed gives no size (None): the decoder then decides.
"""

from __future__ import annotations

import io
import struct
import warnings
from pathlib import Path

from vsplam.datasets.errors import InputError
from vsplam.datasets.limits import MAX_IMAGE_PIXELS, limit, over_limit

_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (seg_len,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _JPEG_SOF:
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return w, h
        i += 2 + seg_len
    return None


def _webp_size(data: bytes) -> tuple[int, int] | None:
    chunk = data[12:16]
    if chunk == b"VP8 " and len(data) >= 30 and data[23:26] == b"\x9d\x01\x2a":
        w, h = struct.unpack("<HH", data[26:30])
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L" and len(data) >= 25 and data[20] == 0x2F:
        (bits,) = struct.unpack("<I", data[21:25])
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X" and len(data) >= 30:
        w = int.from_bytes(data[24:27], "little") + 1
        h = int.from_bytes(data[27:30], "little") + 1
        return w, h
    return None


def _pnm_size(data: bytes) -> tuple[int, int] | None:
    fields: list[int] = []
    for line in data[2:512].split(b"\n"):
        for token in line.split(b"#")[0].split():
            if not token.isdigit():
                return None
            fields.append(int(token))
            if len(fields) == 2:
                return fields[0], fields[1]
    return None


def _pillow_size(data: bytes) -> tuple[int, int] | None:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return None
    saved = Image.MAX_IMAGE_PIXELS
    try:
        Image.MAX_IMAGE_PIXELS = None  # the size is what is wanted here, however large
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(io.BytesIO(data)) as img:
                return tuple(img.size)  # type: ignore[return-value]
    except Exception:  # any header Pillow cannot read
        return None
    finally:
        Image.MAX_IMAGE_PIXELS = saved


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the header of an encoded image; None if it cannot be read."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if len(data) >= 24 and data[12:16] == b"IHDR":
            return struct.unpack(">II", data[16:24])
        return None
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return _webp_size(data)
    if data[:2] == b"BM" and len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return abs(w), abs(h)
    if data[:1] == b"P" and data[1:2] in b"123456" and len(data) > 2:
        return _pnm_size(data)
    return _pillow_size(data)


def check_pixels(width: int, height: int, source: str | Path) -> None:
    """Raise InputError (naming ``source``) if a ``width`` x ``height`` image is over the
    ``VSPLAM_MAX_IMAGE_PIXELS`` limit."""
    pixels = int(width) * int(height)
    if pixels > limit(MAX_IMAGE_PIXELS):
        raise InputError(
            source,
            over_limit(MAX_IMAGE_PIXELS, f"image is {width}x{height}", pixels, "pixels"),
        )


def check_image_size(data: bytes, source: str | Path) -> tuple[int, int] | None:
    """Check an encoded image's header against ``VSPLAM_MAX_IMAGE_PIXELS`` before it is
    decoded; returns its (width, height), or None when the header cannot be read."""
    size = image_size(data)
    if size is not None:
        check_pixels(size[0], size[1], source)
    return size
