"""ROS 2 bags in MCAP storage: sensor_msgs/Image or CompressedImage, CameraInfo, and
geometry_msgs/PoseStamped as ground truth.

Raw images keep their pixels (foxglove.RawImage; mono16 is stored little-endian), compressed
ones their bytes. Times are header stamps (the bag's receive time where a stamp is zero).
The PoseStamped poses are taken as T_world_cam of the camera (frame of the header).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from vsplam.datasets.errors import InputError, LogError
from vsplam.datasets.importers.common import ImportReport, SourceFrame, write_sequence
from vsplam.datasets.log.access import (
    POSE_SCHEMAS,
    find_topic,
    header_time_ns,
    image_frame,
    image_topic,
    read_camera,
    read_trajectory,
)
from vsplam.datasets.log.messages import RAW_ENCODING_BYTES, RAW_ENCODING_CHANNELS
from vsplam.datasets.log.reader import LogReader

log = logging.getLogger(__name__)


def bag_file(src: Path) -> Path:
    """The .mcap file of a bag folder (or the file itself)."""
    if src.is_file():
        return src
    if src.is_dir():
        files = sorted(src.glob("*.mcap"))
        if len(files) == 1:
            return files[0]
        if len(files) > 1:
            raise InputError(src, f"bag has {len(files)} .mcap files; split bags are not supported")
        raise InputError(src, "no .mcap file in the bag folder (only MCAP storage is supported)")
    raise InputError(src, "bag not found")


def _frames(reader: LogReader, topic: str) -> Iterator[SourceFrame]:
    for m in reader.messages([topic]):
        t = header_time_ns(m.message, m.log_time_ns)
        frame = image_frame(m.schema_name, t, m.message)
        if frame.compressed:
            yield SourceFrame(t, data=frame.data, format=frame.format)
            continue
        enc = frame.format
        if enc not in ("mono8", "mono16", "rgb8", "bgr8"):
            raise InputError(reader.path, f"image encoding {enc!r} on {topic} is not supported")
        dtype = (
            np.dtype(">u2" if frame.big_endian else "<u2")
            if RAW_ENCODING_BYTES[enc] == 2
            else np.uint8
        )
        ch = RAW_ENCODING_CHANNELS[enc]
        row = frame.width * ch * dtype.itemsize
        buf = np.frombuffer(frame.data, np.uint8)
        if buf.size < frame.step * frame.height or frame.step < row:
            raise InputError(reader.path, f"image on {topic} at t={t} ns is truncated")
        rows = buf[: frame.step * frame.height].reshape(frame.height, frame.step)[:, :row]
        pixels = np.ascontiguousarray(rows).view(dtype).reshape(frame.height, frame.width, ch)
        pixels = pixels[:, :, 0] if ch == 1 else pixels
        yield SourceFrame(t, pixels=pixels.astype(dtype.newbyteorder("<")), encoding=enc)


def convert_ros2(
    src: str | Path,
    output: str | Path,
    *,
    image_topic_name: str | None = None,
    gt_topic: str | None = None,
    overwrite: bool = False,
    recompress: str | None = None,
) -> ImportReport:
    """Convert a ROS 2 bag (folder or .mcap file) to a vsplam log."""
    path = bag_file(Path(src))
    with LogReader(path) as reader:
        try:
            topic = image_topic(reader, image_topic_name)
        except LogError as exc:
            raise InputError(path, exc.problem) from None
        camera = read_camera(reader)
        gt_name = find_topic(reader, POSE_SCHEMAS, gt_topic)
        if gt_topic and gt_name != gt_topic:
            raise InputError(path, f"no PoseStamped topic {gt_topic}")
        gt = read_trajectory(reader, gt_name) if gt_name else None
        return write_sequence(
            output,
            camera,
            _frames(reader, topic),
            ground_truth=gt,
            gt_at_frames=True,
            source={
                "kind": "ros2",
                "path": str(path),
                "image_topic": topic,
                "gt_topic": gt_name or "",
            },
            overwrite=overwrite,
            recompress=recompress,
        )
