"""A folder of images or a video file, with a calibration YAML."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2

from vsplam.datasets.calibration import load_calibration
from vsplam.datasets.errors import InputError
from vsplam.datasets.imagesize import check_pixels
from vsplam.datasets.importers import require_dir
from vsplam.datasets.importers.common import (
    IMAGE_SUFFIXES,
    ImportReport,
    SourceFrame,
    encode_image,
    write_sequence,
)


def convert_images(
    src: str | Path,
    output: str | Path,
    *,
    calibration: str | Path,
    fps: float = 30.0,
    overwrite: bool = False,
    recompress: str | None = None,
) -> ImportReport:
    """Images of a folder in name order, 1/fps apart, with a calibration YAML."""
    src = require_dir(src, "image")
    if calibration is None:
        raise InputError(src, "a calibration is required (--calibration FILE)")
    camera = load_calibration(calibration)
    if fps <= 0:
        raise InputError(None, f"frame rate must be positive, got {fps}")
    images = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise InputError(src, f"no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
    period = 1e9 / fps
    frames = [SourceFrame(round(i * period), p) for i, p in enumerate(images)]
    return write_sequence(
        output,
        camera,
        frames,
        source={
            "kind": "images",
            "path": str(src),
            "calibration": str(calibration),
            "fps": str(fps),
        },
        overwrite=overwrite,
        recompress=recompress,
    )


def _video_frames(path: Path, fmt: str, quality: int, fps: float | None) -> Iterator[SourceFrame]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(path, "OpenCV cannot open the video")
    try:
        check_pixels(
            int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), path
        )
        rate = fps or cap.get(cv2.CAP_PROP_FPS) or 30.0
        index = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            yield SourceFrame(
                round(index * 1e9 / rate), data=encode_image(frame, fmt, quality), format=fmt
            )
            index += 1
    finally:
        cap.release()


def convert_video(
    src: str | Path,
    output: str | Path,
    *,
    calibration: str | Path,
    fps: float | None = None,
    image_format: str = "png",
    jpeg_quality: int = 95,
    overwrite: bool = False,
) -> ImportReport:
    """Frames of an OpenCV-readable video, stored as PNG (lossless) or JPEG.

    Frame times are index / fps, with the video's own frame rate unless ``fps`` is given.
    """
    src = Path(src)
    if not src.is_file():
        raise InputError(src, "video file not found")
    if calibration is None:
        raise InputError(src, "a calibration is required (--calibration FILE)")
    if image_format not in ("png", "jpeg"):
        raise InputError(None, f"image format must be png or jpeg, got {image_format!r}")
    camera = load_calibration(calibration)
    return write_sequence(
        output,
        camera,
        _video_frames(src, image_format, jpeg_quality, fps),
        source={"kind": "video", "path": str(src), "calibration": str(calibration)},
        overwrite=overwrite,
    )
