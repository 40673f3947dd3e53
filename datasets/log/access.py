"""Typed access to the content of vsplam logs and ROS 2 bags in MCAP.

Images, calibration and poses are recognised by schema, so the same functions read a vsplam
log (Foxglove schemas) and a ROS 2 bag (sensor_msgs, geometry_msgs).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError, LogError, VsplamError
from vsplam.datasets.imagesize import check_image_size, check_pixels
from vsplam.datasets.log import topics
from vsplam.datasets.log.messages import (
    RAW_ENCODING_BYTES,
    RAW_ENCODING_CHANNELS,
    camera_from_calibration_msg,
    map_snapshot_from_msg,
    snapshot_msg_camera,
    stamp_ns,
    transform_from_pose_msg,
)
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.planes import DenseMap
from vsplam.datasets.trajectory import Trajectory

COMPRESSED_IMAGE_SCHEMAS = ("foxglove.CompressedImage", "sensor_msgs/msg/CompressedImage")
RAW_IMAGE_SCHEMAS = ("foxglove.RawImage", "sensor_msgs/msg/Image")
IMAGE_SCHEMAS = COMPRESSED_IMAGE_SCHEMAS + RAW_IMAGE_SCHEMAS
CALIBRATION_SCHEMAS = ("foxglove.CameraCalibration", "sensor_msgs/msg/CameraInfo")
POSE_SCHEMAS = ("foxglove.PoseInFrame", "geometry_msgs/msg/PoseStamped")


@dataclass(frozen=True)
class ImageFrame:
    """One camera image as stored in a log.

    Attributes:
        t_ns: image time (the message's log time).
        data: the stored bytes (JPEG/PNG for compressed images, pixels for raw ones).
        format: ``jpeg``/``png``/... for compressed images; the ROS encoding for raw ones.
        compressed: whether ``data`` is an encoded file.
        width, height, step: raw images only (0 for compressed).
    """

    t_ns: int
    data: bytes
    format: str
    compressed: bool
    width: int = 0
    height: int = 0
    step: int = 0
    big_endian: bool = False

    def decode_rgb(self, source: str | None = None) -> np.ndarray:
        """Pixels as the camera took them: (H, W, 3) uint8 RGB, or (H, W) uint8 for a grey
        image; contiguous. Errors as :meth:`decode`."""
        bgr = self.decode(gray=False, source=source)
        return np.ascontiguousarray(bgr[..., ::-1]) if bgr.ndim == 3 else bgr

    def decode(self, gray: bool = True, source: str | None = None) -> np.ndarray:
        """Pixels: (H, W) uint8 grayscale, or (H, W, 3) uint8 BGR with ``gray=False``.

        16-bit images are scaled to 8 bits. Raises ValueError if the bytes do not decode, and
        InputError (naming ``source``, default the image's time) before decoding an image over
        ``VSPLAM_MAX_IMAGE_PIXELS``.
        """
        source = source or f"image at t={self.t_ns} ns"
        if self.compressed:
            check_image_size(self.data, source)
            flag = cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR
            img = cv2.imdecode(np.frombuffer(self.data, np.uint8), flag)
            if img is None:
                raise ValueError(f"image at t={self.t_ns} ns does not decode as {self.format}")
            return img
        check_pixels(self.width, self.height, source)
        return _decode_raw(self, gray)


def _decode_raw(frame: ImageFrame, gray: bool) -> np.ndarray:
    enc = frame.format
    if enc not in RAW_ENCODING_CHANNELS:
        raise ValueError(f"unsupported raw image encoding {enc!r}")
    ch, nbytes = RAW_ENCODING_CHANNELS[enc], RAW_ENCODING_BYTES[enc]
    dtype = np.dtype(">u2" if frame.big_endian else "<u2") if nbytes == 2 else np.dtype(np.uint8)
    row = frame.width * ch * nbytes
    step = frame.step or row
    buf = np.frombuffer(frame.data, np.uint8)
    if buf.size < step * frame.height:
        raise ValueError(f"raw image at t={frame.t_ns} ns is short: {buf.size} bytes")
    rows = buf[: step * frame.height].reshape(frame.height, step)[:, :row]
    img = np.ascontiguousarray(rows).view(dtype).reshape(frame.height, frame.width, ch)
    if nbytes == 2:
        img = (img.astype(np.uint32) >> 8).astype(np.uint8)
    codes = {
        ("rgb8", True): cv2.COLOR_RGB2GRAY,
        ("bgr8", True): cv2.COLOR_BGR2GRAY,
        ("rgba8", True): cv2.COLOR_RGBA2GRAY,
        ("bgra8", True): cv2.COLOR_BGRA2GRAY,
        ("rgb8", False): cv2.COLOR_RGB2BGR,
        ("rgba8", False): cv2.COLOR_RGBA2BGR,
        ("bgra8", False): cv2.COLOR_BGRA2BGR,
    }
    if ch == 1:
        img = img[:, :, 0]
        return img if gray else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    code = codes.get((enc, gray))
    return img if code is None else cv2.cvtColor(img, code)


def find_topic(reader: LogReader, schemas: tuple[str, ...], preferred: str | None) -> str | None:
    """``preferred`` if the log has it with one of ``schemas``, else the first such topic."""
    found = reader.topics_with_schema(schemas)
    if preferred in found:
        return preferred
    return found[0] if found else None


def image_topic(reader: LogReader, topic: str | None = None) -> str:
    """The image topic to read (``/camera/image`` if present). Raises LogError if none."""
    found = find_topic(reader, IMAGE_SCHEMAS, topic or topics.IMAGE)
    if topic is not None and found != topic:
        raise LogError(
            reader.path,
            f"no image topic {topic} (image topics: {reader.topics_with_schema(IMAGE_SCHEMAS)})",
        )
    if found is None:
        raise LogError(reader.path, "log has no images (no CompressedImage or RawImage topic)")
    return found


def image_frame(schema_name: str, log_time_ns: int, msg: object) -> ImageFrame:
    """An ImageFrame from a decoded Foxglove or ROS 2 image message."""
    if schema_name == "foxglove.CompressedImage":
        return ImageFrame(log_time_ns, msg.data, msg.format, True)
    if schema_name == "sensor_msgs/msg/CompressedImage":
        fmt = "jpeg" if "jpeg" in msg.format.lower() or "jpg" in msg.format.lower() else "png"
        return ImageFrame(log_time_ns, bytes(msg.data), fmt, True)
    if schema_name == "foxglove.RawImage":
        return ImageFrame(
            log_time_ns, msg.data, msg.encoding, False, msg.width, msg.height, msg.step
        )
    if schema_name == "sensor_msgs/msg/Image":
        return ImageFrame(
            log_time_ns,
            bytes(msg.data),
            msg.encoding,
            False,
            msg.width,
            msg.height,
            msg.step,
            bool(msg.is_bigendian),
        )
    raise ValueError(f"not an image schema: {schema_name}")


def header_time_ns(msg: object, fallback: int) -> int:
    """A ROS 2 header stamp or a Foxglove timestamp in ns (``fallback`` if zero or absent)."""
    header = getattr(msg, "header", None)
    if header is not None:
        t = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
        return t or fallback
    ts = getattr(msg, "timestamp", None)
    if ts is not None and hasattr(ts, "seconds"):
        return stamp_ns(ts) or fallback
    return fallback


def iter_images(
    reader: LogReader,
    topic: str | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[ImageFrame]:
    """Images of a log in time order (``t_ns`` is the log time)."""
    topic = image_topic(reader, topic)
    for m in reader.messages([topic], start_ns, end_ns):
        yield image_frame(m.schema_name, m.log_time_ns, m.message)


def depth_scale_m(reader: LogReader) -> float:
    """Metres per unit of the log's 16-bit depth images (``vsplam.depth`` metadata; 1.0 when
    absent, as for the simulator's 32FC1 metres)."""
    return float(reader.metadata.get("vsplam.depth", {}).get("scale_m", 1.0))


def decode_depth(msg: object, scale_m: float) -> np.ndarray:
    """A depth message as (H, W) float64 z-depth in metres, 0 where there is no reading: a
    16-bit PNG (CompressedImage, units of ``scale_m``) or a raw 32FC1 image in metres.

    Raises ValueError if the bytes do not decode."""
    if hasattr(msg, "format"):
        check_image_size(msg.data, "depth image")
        img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2:
            raise ValueError(f"depth image does not decode as a one-channel {msg.format}")
        return img.astype(np.float64) * scale_m
    if msg.encoding != "32FC1":
        raise ValueError(f"unsupported raw depth encoding {msg.encoding!r} (want 32FC1)")
    d = np.frombuffer(msg.data, "<f4").reshape(msg.height, msg.width).astype(np.float64)
    return np.where(np.isfinite(d) & (d > 0), d, 0.0)


def read_camera(reader: LogReader, topic: str | None = None) -> CameraModel:
    """The camera of a log: the first CameraCalibration (or ROS CameraInfo) message."""
    found = find_topic(reader, CALIBRATION_SCHEMAS, topic or topics.CALIBRATION)
    if found is None:
        raise CalibrationError(reader.path, "log has no camera calibration")
    for m in reader.messages([found]):
        try:
            return camera_from_calibration_msg(m.message)
        except VsplamError as exc:
            raise CalibrationError(reader.path, f"calibration on {found}: {exc}") from None
    raise CalibrationError(reader.path, f"calibration topic {found} has no messages")


def calibration_approximate(reader: LogReader) -> bool:
    """Whether the log marks its calibration approximate (nominal intrinsics, the
    ``vsplam.calibration`` metadata an importer writes)."""
    meta = reader.metadata.get(topics.METADATA_CALIBRATION, {})
    return meta.get("approximate", "false").lower() == "true"


def refined_camera(reader: LogReader, end_ns: int | None = None) -> CameraModel | None:
    """A run output's last refined calibration (/slam/calibration: refined online, then by
    the final BA) before log time ``end_ns`` (default: the end), or None when the run did
    not refine it by then."""
    if reader.schema_of(topics.SLAM_CALIBRATION) not in CALIBRATION_SCHEMAS:
        return None
    last = None
    for m in reader.messages([topics.SLAM_CALIBRATION], end_ns=end_ns):
        last = m.message  # log-time order: the last one wins
    if last is None:
        return None
    try:
        return camera_from_calibration_msg(last)
    except VsplamError as exc:
        raise CalibrationError(
            reader.path, f"calibration on {topics.SLAM_CALIBRATION}: {exc}"
        ) from None


def valid_pose(pose: Any) -> np.ndarray | None:
    """The 4x4 transform of a Pose message, or None when its position is not finite or its
    quaternion is not finite or has zero norm (a pose no one can use)."""
    xyz = np.array([pose.position.x, pose.position.y, pose.position.z])
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w])
    if not (np.isfinite(xyz).all() and np.isfinite(q).all()) or np.linalg.norm(q) < 1e-9:
        return None
    return transform_from_pose_msg(pose)


def warn_dropped_poses(path: Path, topic: str, dropped: int) -> None:
    """The one warning for poses :func:`valid_pose` refused on a topic."""
    if dropped:
        warnings.warn(
            f"{path}: {topic}: {dropped} poses with non-finite values or a zero quaternion dropped",
            stacklevel=3,
        )


def read_trajectory(reader: LogReader, topic: str) -> Trajectory:
    """Poses on a PoseInFrame or PoseStamped topic as a Trajectory (header times).

    Repeated or backward timestamps are dropped (first one wins); so are unusable poses
    (:func:`valid_pose`), with a warning that counts them.
    """
    if reader.schema_of(topic) not in POSE_SCHEMAS:
        raise LogError(reader.path, f"no pose topic {topic}")
    ts, Ts = [], []
    dropped = 0
    for m in reader.messages([topic]):
        t = header_time_ns(m.message, m.log_time_ns)
        if ts and t <= ts[-1]:
            continue
        T = valid_pose(m.message.pose)
        if T is None:
            dropped += 1
            continue
        ts.append(t)
        Ts.append(T)
    warn_dropped_poses(reader.path, topic, dropped)
    if not ts:
        return Trajectory.empty()
    return Trajectory(np.array(ts), np.stack(Ts))


def snapshot_camera(reader: LogReader, t_ns: int, msg: Any = None) -> CameraModel:
    """The calibration of the map snapshot logged at log time ``t_ns`` (``msg``: its message).

    The one rule for where a snapshot's camera lives:

    1. a snapshot that carries its own camera (a non-empty ``camera_yaml``, e.g. a camera no
       CameraCalibration holds exactly) is in that camera;
    2. else the latest ``/slam/calibration`` (the backend's refined calibration) logged at or
       before ``t_ns``: ``vsplam run`` logs the final snapshot and then the refined
       calibration at the same log time, so the final snapshot is in the refined camera;
    3. else the first ``/camera/calibration``, the calibration the run tracked with.

    (A log whose last frame made a keyframe also holds the snapshot of that keyframe at the
    final log time; by rule 2 it reads in the refined camera too.)

    Raises CalibrationError naming the file when the log holds neither calibration.
    """
    try:
        own = None if msg is None else snapshot_msg_camera(msg)
    except CalibrationError as exc:
        raise CalibrationError(
            reader.path, f"map snapshot at log time {int(t_ns)} ns: {exc.problem}"
        ) from None
    if own is not None:
        return own
    refined = refined_camera(reader, int(t_ns) + 1)
    if refined is not None:
        return refined
    if reader.schema_of(topics.CALIBRATION) not in CALIBRATION_SCHEMAS:
        raise CalibrationError(
            reader.path,
            f"the map snapshot at log time {int(t_ns)} ns has no camera: the log has no "
            f"{topics.CALIBRATION}",
        )
    return read_camera(reader, topics.CALIBRATION)


def read_map_snapshot(reader: LogReader) -> MapSnapshot | None:
    """The last map snapshot of an output log, in its camera (:func:`snapshot_camera`), or
    None if it has none."""
    last = None
    for m in reader.messages([topics.SLAM_MAP_SNAPSHOT]):
        last = (m.log_time_ns, m.message)
    if last is None:
        return None
    t_ns, msg = last
    return map_snapshot_from_msg(msg, snapshot_camera(reader, t_ns, msg))


# ------------------------------------------------------------------- dense planar map
PLANE_MAP_SCHEMA = "vsplam.PlaneMap"


def read_dense_map(reader: LogReader) -> DenseMap | None:
    """The dense planar map of a log: its last ``/slam/plane_map`` message, exactly as it was
    written, or None if the log has none.

    Raises LogError naming the file when the topic has another schema or the message is
    damaged (it does not parse, or its arrays do not fit together)."""
    from google.protobuf.message import DecodeError

    from vsplam.datasets.log.messages import dense_map_from_msg
    from vsplam.datasets.log.schemas import PlaneMap

    topic = topics.SLAM_PLANE_MAP
    schema = reader.schema_of(topic)
    if schema is None:
        return None
    if schema != PLANE_MAP_SCHEMA:
        raise LogError(reader.path, f"{topic} has schema {schema}, not {PLANE_MAP_SCHEMA}")
    last = None
    for m in reader.messages([topic], decode=False):
        last = m
    if last is None:
        return None
    where = f"the plane map on {topic} at log time {last.log_time_ns} ns"
    try:
        msg = PlaneMap.FromString(bytes(last.data))
    except DecodeError as exc:
        raise LogError(reader.path, f"{where} does not parse ({exc})") from None
    try:
        return dense_map_from_msg(msg)
    except ValueError as exc:
        raise LogError(reader.path, f"{where} is damaged: {exc}") from None
