"""Dataset importers: turn a dataset folder (or file) into a vsplam log.

Every importer reads its source only, checks it before writing anything, and writes through
:func:`vsplam.datasets.importers.common.write_sequence`, so all logs share the same layout:
calibration first, then images, ground truth where known, and metadata naming the source.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from vsplam.datasets.errors import InputError

KINDS = ("tum", "euroc", "kitti", "7scenes", "images", "video", "ros2")


def importer(kind: str) -> Callable[..., Any]:
    """The ``convert_<kind>`` function for a dataset kind; unknown kinds list the valid ones."""
    from vsplam.datasets.importers import euroc, folder, kitti, ros2, sevenscenes, tum

    table = {
        "tum": tum.convert_tum,
        "euroc": euroc.convert_euroc,
        "kitti": kitti.convert_kitti,
        "7scenes": sevenscenes.convert_7scenes,
        "images": folder.convert_images,
        "video": folder.convert_video,
        "ros2": ros2.convert_ros2,
    }
    if kind not in table:
        raise InputError(None, f"unknown dataset kind {kind!r}; valid: {', '.join(KINDS)}")
    return table[kind]


def require_dir(path: str | Path, what: str) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, f"{what} folder not found")
    return path
