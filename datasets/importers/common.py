"""Shared machinery of the importers: checking frames and writing a sequence log."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError, OutputExistsError
from vsplam.datasets.imagesize import check_image_size
from vsplam.datasets.log import messages, topics
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.trajectory import Trajectory

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff", ".webp")
_PASS_THROUGH = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".webp": "webp"}


@dataclass(frozen=True)
class SourceFrame:
    """One image to import: a file on disk (bytes read lazily) or bytes already in memory."""

    t_ns: int
    path: Path | None = None
    data: bytes | None = None
    format: str | None = None
    pixels: np.ndarray | None = None  # raw pixels, written as foxglove.RawImage
    encoding: str | None = None  # ROS encoding of ``pixels`` (mono8, mono16, rgb8, bgr8)

    @property
    def name(self) -> str:
        return str(self.path) if self.path else f"frame at t={self.t_ns} ns"


@dataclass
class ImportReport:
    """What an import did; printed by the CLI and stored as metadata."""

    output: Path
    frames: int = 0
    gt_poses: int = 0
    dropped_backwards: int = 0
    frames_without_gt: int = 0
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        parts = [f"{self.frames} frames", f"{self.gt_poses} ground-truth poses"]
        if self.dropped_backwards:
            parts.append(f"{self.dropped_backwards} frames dropped (timestamp not increasing)")
        if self.frames_without_gt:
            parts.append(f"{self.frames_without_gt} frames outside ground truth")
        return f"{self.output}: " + ", ".join(parts)


MIN_QUATERNION_NORM = 1e-6
"""Quaternions shorter than this cannot be normalised to a rotation."""


def check_pose_values(path: Path, lineno: int, xyz, quat) -> None:
    """Raise InputError naming ``path`` and ``lineno`` if a position or quaternion read from
    that line has a non-finite value, or the quaternion has (near) zero norm."""
    values = np.concatenate([np.asarray(xyz, np.float64), np.asarray(quat, np.float64)])
    if not np.all(np.isfinite(values)):
        raise InputError(path, f"line {lineno}: non-finite pose value (NaN or inf)")
    if np.linalg.norm(quat) < MIN_QUATERNION_NORM:
        raise InputError(path, f"line {lineno}: quaternion has zero norm (not a rotation)")


def encode_image(image: np.ndarray, fmt: str, jpeg_quality: int = 95) -> bytes:
    """Encode pixels as ``png`` (lossless) or ``jpeg``."""
    ext = {"png": ".png", "jpeg": ".jpg"}[fmt]
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise ValueError(f"could not encode image as {fmt}")
    return buf.tobytes()


def load_frame(frame: SourceFrame, recompress: str | None) -> tuple[bytes, str, tuple[int, int]]:
    """Bytes, format and (width, height) of a frame, checked to decode (and, before that, its
    header against ``VSPLAM_MAX_IMAGE_PIXELS``).

    Files in PNG/JPEG/WebP pass through byte for byte unless ``recompress`` names a format;
    other formats (PGM, TIFF, ...) are stored as PNG.
    """
    if frame.pixels is not None:
        pixels = frame.pixels
        if frame.encoding == "rgb8":
            pixels = cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)
        return (
            encode_image(pixels, recompress or "png"),
            recompress or "png",
            (pixels.shape[1], pixels.shape[0]),
        )
    if frame.data is not None:
        data, fmt = frame.data, frame.format or "png"
    else:
        assert frame.path is not None
        try:
            data = frame.path.read_bytes()
        except OSError as exc:
            raise InputError(frame.path, f"cannot read image ({exc.strerror})") from None
        fmt = _PASS_THROUGH.get(frame.path.suffix.lower(), "")
    check_image_size(data, str(frame.path or frame.name))
    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise InputError(frame.path or frame.name, "unreadable image (does not decode)")
    size = (pixels.shape[1], pixels.shape[0])
    if recompress or not fmt:
        target = recompress or "png"
        if pixels.dtype != np.uint8:
            pixels = (pixels.astype(np.uint32) >> 8).astype(np.uint8)
        data, fmt = encode_image(pixels, target), target
    return data, fmt, size


def _increasing(frames: Iterable[SourceFrame], report: ImportReport) -> Iterator[SourceFrame]:
    last = None
    for f in frames:
        if last is not None and f.t_ns <= last:
            report.dropped_backwards += 1
            log.warning(
                "%s: timestamp %d ns is not after %d ns; frame dropped", f.name, f.t_ns, last
            )
            continue
        last = f.t_ns
        yield f


def write_sequence(
    output: str | Path,
    camera: CameraModel,
    frames: Iterable[SourceFrame],
    *,
    ground_truth: Trajectory | None = None,
    gt_at_frames: bool = False,
    source: dict[str, str] | None = None,
    overwrite: bool = False,
    recompress: str | None = None,
    depth_frames: list[SourceFrame] | None = None,
    depth_camera: CameraModel | None = None,
    depth_scale: float = 0.001,
    approximate_calibration: str | None = None,
) -> ImportReport:
    """Write calibration, images and ground truth to a new log.

    Args:
        output: the log to create (refused if it exists unless ``overwrite``).
        camera: the calibration; every image must have its size.
        frames: images in time order; frames whose time does not increase are dropped with a
            warning and counted.
        ground_truth: T_world_cam poses. With ``gt_at_frames`` they are written as given
            (their times are frame times); otherwise they are interpolated at the image times.
        source: metadata describing the source (kind, path, ...).
        recompress: ``png`` or ``jpeg`` to re-encode every image; default passes bytes through.
        depth_frames: 16-bit PNG depth images (bytes passed through) for /camera/depth, with
            the depth camera's calibration on /camera/depth_calibration and ``depth_scale``
            (metres per unit) in the ``vsplam.depth`` metadata.
        approximate_calibration: why ``camera`` holds nominal intrinsics, not a calibration
            of this camera; marks the calibration approximate (``vsplam.calibration``
            metadata), and runs refine its focal length by default.
    """
    output = Path(output)
    if output.exists() and not overwrite:
        raise OutputExistsError(output)
    report = ImportReport(output)
    frame_times: list[int] = []
    meta = {
        topics.METADATA_SOURCE: {k: str(v) for k, v in (source or {}).items()},
        topics.METADATA_CALIBRATION: {
            "approximate": str(approximate_calibration is not None).lower(),
            "note": approximate_calibration or "",
        },
    }
    with LogWriter(output, overwrite=overwrite, metadata=meta) as writer:
        first = True
        for frame in _increasing(frames, report):
            if frame.pixels is not None and not recompress:
                data, fmt = b"", frame.encoding or "mono8"
                size = (frame.pixels.shape[1], frame.pixels.shape[0])
            else:
                data, fmt, size = load_frame(frame, recompress)
            if size != (camera.width, camera.height):
                problem = (
                    f"image is {size[0]}x{size[1]} but the calibration is for "
                    f"{camera.width}x{camera.height}"
                )
                if not first:
                    problem = f"image size changes mid-sequence: {problem}"
                raise InputError(frame.path or frame.name, problem)
            if first:
                writer.write(
                    topics.CALIBRATION, messages.calibration_msg(camera, frame.t_ns), frame.t_ns
                )
                first = False
            if frame.pixels is not None and not recompress:
                msg = messages.raw_image_msg(frame.t_ns, frame.pixels, fmt)
            else:
                msg = messages.compressed_image_msg(frame.t_ns, data, fmt)
            writer.write(topics.IMAGE, msg, frame.t_ns)
            frame_times.append(frame.t_ns)
            report.frames += 1
        if report.frames == 0:
            raise InputError(source.get("path") if source else None, "no images to import")
        if ground_truth is not None and len(ground_truth):
            _write_ground_truth(writer, ground_truth, np.array(frame_times), gt_at_frames, report)
        if depth_frames:
            cam = depth_camera or camera
            writer.write(
                topics.DEPTH_CALIBRATION,
                messages.calibration_msg(cam, depth_frames[0].t_ns),
                depth_frames[0].t_ns,
            )
            writer.add_metadata(
                "vsplam.depth", {"scale_m": str(depth_scale), "encoding": "16-bit png"}
            )
            for f in depth_frames:
                data = f.path.read_bytes()
                writer.write(
                    topics.DEPTH, messages.compressed_image_msg(f.t_ns, data, "png"), f.t_ns
                )
        writer.add_metadata(
            "vsplam.import",
            {
                "frames": str(report.frames),
                "gt_poses": str(report.gt_poses),
                "dropped_backwards": str(report.dropped_backwards),
            },
        )
    return report


def _write_ground_truth(
    writer: LogWriter, gt: Trajectory, frame_t: np.ndarray, at_frames: bool, report: ImportReport
) -> None:
    from vsplam.datasets.poses import interpolate_poses

    if at_frames:
        t, T = gt.t_ns, gt.T_world_cam
    elif len(gt) >= 2:
        T, inside = interpolate_poses(frame_t, gt.t_ns, gt.T_world_cam)
        t = frame_t[inside]
    else:
        t, T = gt.t_ns[:0], gt.T_world_cam[:0]
    for ti, Ti in zip(t, T, strict=True):
        writer.write(
            topics.GT_POSE, messages.pose_in_frame(int(ti), Ti, topics.WORLD_FRAME), int(ti)
        )
    report.gt_poses = len(t)
    report.frames_without_gt = len(frame_t) - len(np.intersect1d(frame_t, t))
    if report.frames_without_gt:
        log.warning(
            "%d frames have no ground truth (outside its time range)", report.frames_without_gt
        )
