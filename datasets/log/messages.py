"""Conversions between vsplam objects and log messages (Foxglove and project schemas).

All functions are pure; times are integer nanoseconds; poses are T_a_b 4x4 float64 and
Foxglove quaternions are x, y, z, w.
"""

from __future__ import annotations

import numpy as np
import yaml
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError
from vsplam.datasets.log import schemas, topics
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
from vsplam.datasets.poses import (
    transform_from_xyz_quat_xyzw,
    xyz_quat_xyzw_from_transform,
)

RAW_ENCODING_CHANNELS = {
    "mono8": 1,
    "mono16": 1,
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
    "32FC1": 1,
}
RAW_ENCODING_BYTES = {
    "mono8": 1,
    "mono16": 2,
    "rgb8": 1,
    "bgr8": 1,
    "rgba8": 1,
    "bgra8": 1,
    "32FC1": 4,
}


def stamp(t_ns: int) -> Timestamp:
    """A protobuf Timestamp from integer nanoseconds."""
    t_ns = int(t_ns)
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def stamp_ns(ts: Timestamp) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


# ----------------------------------------------------------------------------- poses
def pose_msg(T: np.ndarray) -> Pose:
    """A foxglove.Pose from a 4x4 rigid transform."""
    xyz, q = xyz_quat_xyzw_from_transform(T)
    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in xyz)
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in q)
    return p


def transform_from_pose_msg(p: Pose) -> np.ndarray:
    """The 4x4 transform of a foxglove.Pose (or any message with position/orientation)."""
    xyz = [p.position.x, p.position.y, p.position.z]
    q = [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
    return transform_from_xyz_quat_xyzw(np.array(xyz), np.array(q))


def pose_in_frame(t_ns: int, T_frame_cam: np.ndarray, frame_id: str) -> PoseInFrame:
    return PoseInFrame(timestamp=stamp(t_ns), frame_id=frame_id, pose=pose_msg(T_frame_cam))


def poses_in_frame(t_ns: int, T: np.ndarray, frame_id: str) -> PosesInFrame:
    return PosesInFrame(
        timestamp=stamp(t_ns), frame_id=frame_id, poses=[pose_msg(Ti) for Ti in np.asarray(T)]
    )


# ------------------------------------------------------------------------ calibration
def calibration_msg(cam: CameraModel, t_ns: int = 0, frame_id: str = topics.CAMERA_FRAME):
    """foxglove.CameraCalibration of a camera (equidistant is Foxglove's kannala_brandt)."""
    model, D = cam.ros_distortion()
    return CameraCalibration(
        timestamp=stamp(t_ns),
        frame_id=frame_id,
        width=cam.width,
        height=cam.height,
        distortion_model="kannala_brandt" if model == "equidistant" else model,
        D=D,
        K=cam.K.ravel().tolist(),
        R=np.eye(3).ravel().tolist(),
        P=cam.projection_matrix(),
    )


def camera_from_calibration_msg(msg: CameraCalibration) -> CameraModel:
    """CameraModel of a foxglove.CameraCalibration (or a ROS CameraInfo with K/D fields)."""
    K = list(getattr(msg, "K", None) or getattr(msg, "k", []))
    D = list(getattr(msg, "D", None) or getattr(msg, "d", []))
    if len(K) != 9:
        raise CalibrationError(None, f"calibration message has {len(K)} K values, expected 9")
    return CameraModel.from_ros(msg.width, msg.height, K, D, msg.distortion_model)


# ------------------------------------------------------------------------------ images
def compressed_image_msg(t_ns: int, data: bytes, fmt: str) -> CompressedImage:
    return CompressedImage(
        timestamp=stamp(t_ns), frame_id=topics.CAMERA_FRAME, data=data, format=fmt
    )


def raw_image_msg(t_ns: int, image: np.ndarray, encoding: str) -> RawImage:
    """foxglove.RawImage from an (H, W) or (H, W, C) array with a ROS encoding name."""
    image = np.ascontiguousarray(image)
    if encoding == "mono16":
        image = image.astype("<u2", copy=False)
    elif encoding == "32FC1":
        image = image.astype("<f4", copy=False)
    h, w = image.shape[:2]
    return RawImage(
        timestamp=stamp(t_ns),
        frame_id=topics.CAMERA_FRAME,
        width=w,
        height=h,
        encoding=encoding,
        step=image.strides[0],
        data=image.tobytes(),
    )


def point_cloud_msg(t_ns: int, xyz: np.ndarray, rgb: np.ndarray | None, frame_id: str):
    """foxglove.PointCloud with float32 x, y, z and, if given, uint8 red, green, blue."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    fields = [
        PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32)
        for i, n in enumerate("xyz")
    ]
    if rgb is None:
        data, stride = xyz.tobytes(), 12
    else:
        rec = np.zeros(len(xyz), dtype=[("p", "<f4", 3), ("c", "u1", 4)])
        rec["p"] = xyz
        rec["c"][:, :3] = np.asarray(rgb, dtype=np.uint8)
        rec["c"][:, 3] = 255
        data, stride = rec.tobytes(), 16
        for i, n in enumerate(("red", "green", "blue", "alpha")):
            fields.append(PackedElementField(name=n, offset=12 + i, type=PackedElementField.UINT8))
    return PointCloud(
        timestamp=stamp(t_ns),
        frame_id=frame_id,
        pose=pose_msg(np.eye(4)),
        point_stride=stride,
        fields=fields,
        data=data,
    )


def xyz_from_point_cloud_msg(msg: PointCloud) -> np.ndarray:
    """(N, 3) float64 positions of a foxglove.PointCloud with float32 x, y, z fields."""
    offsets = {f.name: f.offset for f in msg.fields if f.type == PackedElementField.FLOAT32}
    if not {"x", "y", "z"} <= set(offsets) or msg.point_stride <= 0:
        raise ValueError("point cloud lacks float32 x, y, z fields")
    buf = np.frombuffer(msg.data, dtype=np.uint8).reshape(-1, msg.point_stride)
    cols = [buf[:, offsets[c] : offsets[c] + 4].copy().view("<f4")[:, 0] for c in "xyz"]
    return np.stack(cols, axis=-1).astype(np.float64)


# --------------------------------------------------------------------- map snapshots
def calibration_is_exact(cam: CameraModel) -> bool:
    """Whether :func:`calibration_msg` stores ``cam`` exactly: whether
    :func:`camera_from_calibration_msg` gives back an equal CameraModel. It does for every
    model (none, plumb_bob, equidistant), float for float; the one exception is a plumb_bob
    camera whose coefficients are all zero, which a CameraCalibration (like a ROS
    CameraInfo) cannot tell from an undistorted one and which reads back as ``none``."""
    try:
        return camera_from_calibration_msg(calibration_msg(cam)) == cam
    except CalibrationError:
        return False


def map_snapshot_msg(snap: MapSnapshot) -> schemas.MapSnapshotMsg:
    """The vsplam.MapSnapshot message of a map. The camera is not in it: it is in the log's
    calibration messages (see ``access.snapshot_camera``). Only a camera that a
    CameraCalibration cannot hold exactly (:func:`calibration_is_exact`) is also written, as
    ``camera_yaml``, so that the snapshot reads back with exactly its camera."""
    kf, pts, obs = snap.keyframes, snap.points, snap.observations
    camera_yaml = (
        ""
        if calibration_is_exact(snap.camera)
        else yaml.safe_dump(snap.camera.to_dict(), sort_keys=True)
    )
    return schemas.MapSnapshotMsg(
        timestamp_ns=snap.t_ns,
        camera_yaml=camera_yaml,
        image_topic=kf.image_topic,
        keyframe_ids=kf.ids.tolist(),
        keyframe_t_ns=kf.t_ns.tolist(),
        keyframe_T_world_cam=kf.T_world_cam.ravel().tolist(),
        keyframe_segment=kf.segment.tolist(),
        point_ids=pts.ids.tolist(),
        point_xyz_world=pts.xyz_world.ravel().tolist(),
        point_source_keyframe=pts.source_keyframe.tolist(),
        point_source_level=pts.source_level.tolist(),
        point_source_uv=pts.source_uv.ravel().tolist(),
        point_rgb=pts.rgb.tobytes(),
        obs_point_ids=obs.point_ids.tolist(),
        obs_keyframe_ids=obs.keyframe_ids.tolist(),
        obs_uv=obs.uv.ravel().tolist(),
        obs_level=obs.level.tolist(),
    )


def snapshot_msg_camera(msg: schemas.MapSnapshotMsg) -> CameraModel | None:
    """The camera a snapshot message carries itself (a non-empty ``camera_yaml``, e.g. a
    camera a CameraCalibration cannot hold exactly), or None when it carries none."""
    if not msg.camera_yaml:
        return None
    try:
        d = yaml.safe_load(msg.camera_yaml)
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0]
        raise CalibrationError(None, f"map snapshot camera_yaml is not YAML ({first})") from None
    if not isinstance(d, dict):
        raise CalibrationError(None, "map snapshot camera_yaml is not a calibration mapping")
    return CameraModel.from_dict(d)


def map_snapshot_from_msg(msg: schemas.MapSnapshotMsg, camera: CameraModel) -> MapSnapshot:
    """The map of a vsplam.MapSnapshot message in ``camera``, the calibration the snapshot is
    in. The message does not hold it: ``access.snapshot_camera`` finds it in the log (or in
    the message's own ``camera_yaml``, where there is one)."""
    n_pts = len(msg.point_ids)
    keyframes = Keyframes(
        ids=np.array(msg.keyframe_ids),
        t_ns=np.array(msg.keyframe_t_ns),
        T_world_cam=np.array(msg.keyframe_T_world_cam).reshape(-1, 4, 4),
        segment=np.array(msg.keyframe_segment),
        image_topic=msg.image_topic or topics.IMAGE,
    )
    points = MapPoints(
        ids=np.array(msg.point_ids),
        xyz_world=np.array(msg.point_xyz_world).reshape(-1, 3),
        source_keyframe=np.array(msg.point_source_keyframe),
        source_level=np.array(msg.point_source_level),
        source_uv=np.array(msg.point_source_uv).reshape(-1, 2),
        rgb=np.frombuffer(msg.point_rgb, dtype=np.uint8).reshape(n_pts, 3)
        if msg.point_rgb
        else None,
    )
    observations = Observations(
        point_ids=np.array(msg.obs_point_ids),
        keyframe_ids=np.array(msg.obs_keyframe_ids),
        uv=np.array(msg.obs_uv).reshape(-1, 2),
        level=np.array(msg.obs_level),
    )
    return MapSnapshot(msg.timestamp_ns, camera, keyframes, points, observations)
