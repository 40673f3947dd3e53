"""Conversions between vsplam objects and log messages (Foxglove and project schemas).

All functions are pure; times are integer nanoseconds; poses are T_a_b 4x4 float64 and
Foxglove quaternions are x, y, z, w.
"""

from __future__ import annotations

import numpy as np
import yaml
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from google.protobuf.timestamp_pb2 import Timestamp

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError
from vsplam.datasets.log import schemas, topics
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
from vsplam.datasets.planes import DenseMap, PlaneRaster, PlaneSegment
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


# ------------------------------------------------------------------- dense planar map
PLANE_RGB = (160, 160, 160)
"""Colour of a plane's mesh where the plane has no dense pixels (no raster, no covered cell)."""
_MAX_EDGE_POINTS = 10_000  # subdivisions of one polygon edge at most


def plane_mesh(
    plane: PlaneSegment, raster: PlaneRaster | None
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The triangles of a plane's polygons, one ``(xyz, rgb, triangles)`` per polygon:
    xyz (V, 3) float64 map-frame vertices on the plane, rgb (V, 3) uint8 their colours,
    triangles (T, 3) int64 vertex indices, counter-clockwise seen from the normal's side.

    The vertices are the polygon's outline (its edges subdivided at the raster's cell size)
    and the centres of the covered raster cells inside it; the triangles are the Delaunay
    triangles of those points whose centroid is inside the polygon. A cell centre has its
    cell's colour, an outline vertex the colour of the nearest covered cell, so the mesh is
    the raster's texture interpolated between cell centres; a plane without covered cells
    is :data:`PLANE_RGB`. A polygon with fewer than 3 vertices or no area has no triangles.
    """
    from scipy.spatial import cKDTree

    centres = np.zeros((0, 2))
    colours = np.zeros((0, 3), np.uint8)
    if raster is not None:
        covered = raster.coverage > 0
        centres = raster.cell_centres()[covered]
        colours = raster.color[covered]
    tree = cKDTree(centres) if len(centres) else None
    out = []
    for poly in plane.polygons:
        uv, idx, tris = _polygon_triangles(poly, centres, raster.cell if raster else None)
        if tree is None:
            rgb = np.tile(np.array(PLANE_RGB, np.uint8), (len(uv), 1))
        else:
            nearest = tree.query(uv[idx < 0])[1] if np.any(idx < 0) else np.zeros(0, int)
            rgb = np.empty((len(uv), 3), np.uint8)
            rgb[idx >= 0] = colours[idx[idx >= 0]]
            rgb[idx < 0] = colours[nearest]
        out.append((plane.to_map(uv), rgb, tris))
    return out


def _polygon_triangles(
    poly: np.ndarray, centres: np.ndarray, step: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(uv (V, 2), source (V,) index into ``centres`` or -1 for an outline vertex,
    triangles (T, 3)) of one polygon (see :func:`plane_mesh`)."""
    from matplotlib.path import Path as PolygonPath
    from scipy.spatial import Delaunay, QhullError

    empty = (np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 3), np.int64))
    poly = np.asarray(poly, dtype=np.float64)
    nxt = np.roll(poly, -1, axis=0)
    cross = poly[:, 0] * nxt[:, 1] - poly[:, 1] * nxt[:, 0]
    if len(poly) < 3 or not np.isfinite(poly).all() or abs(cross.sum()) <= 0.0:
        return empty
    edge = np.linalg.norm(nxt - poly, axis=1)
    if step is None or not step > 0:
        step = edge.sum() / 64.0
    n_sub = np.clip(np.ceil(edge / step), 1, _MAX_EDGE_POINTS).astype(np.int64)
    k = np.repeat(np.arange(len(poly)), n_sub)
    first = np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
    frac = (np.arange(int(n_sub.sum())) - first) / np.repeat(n_sub, n_sub)
    outline = poly[k] + (nxt - poly)[k] * frac[:, None]
    path = PolygonPath(poly)
    inside = np.flatnonzero(path.contains_points(centres)) if len(centres) else np.zeros(0, int)
    uv = np.concatenate([outline, centres[inside]])
    source = np.concatenate([np.full(len(outline), -1, np.int64), inside.astype(np.int64)])
    try:
        simplices = Delaunay(uv).simplices.astype(np.int64)
    except (QhullError, ValueError):
        return empty
    a, b, c = uv[simplices[:, 0]], uv[simplices[:, 1]], uv[simplices[:, 2]]
    twice_area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (
        c[:, 0] - a[:, 0]
    )
    # Delaunay triangles of collinear points (along an edge, a row of cells) can be flat
    keep = path.contains_points((a + b + c) / 3.0) & (np.abs(twice_area) > 1e-9 * step**2)
    simplices = simplices[keep]
    flip = twice_area[keep] < 0
    simplices[flip] = simplices[flip][:, [0, 2, 1]]
    used, simplices = np.unique(simplices, return_inverse=True)
    return uv[used], source[used], simplices.reshape(-1, 3).astype(np.int64)


def dense_mesh(dense: DenseMap) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The whole dense map as one mesh (:func:`plane_mesh` of every plane): xyz (V, 3)
    float64 map frame, rgb (V, 3) uint8, triangles (T, 3) int64, plane (V,) int64 id of
    each vertex's plane."""
    rasters = {r.plane_id: r for r in dense.rasters}
    xyz, rgb, tris, plane = [np.zeros((0, 3))], [np.zeros((0, 3), np.uint8)], [], []
    tris.append(np.zeros((0, 3), np.int64))
    plane.append(np.zeros(0, np.int64))
    n = 0
    for p in dense.planes:
        for v, c, t in plane_mesh(p, rasters.get(p.id)):
            xyz.append(v)
            rgb.append(c)
            tris.append(t + n)
            plane.append(np.full(len(v), p.id, np.int64))
            n += len(v)
    return np.concatenate(xyz), np.concatenate(rgb), np.concatenate(tris), np.concatenate(plane)


def planes_scene_update(dense: DenseMap, t_ns: int, frame_id: str | None = None) -> SceneUpdate:
    """foxglove.SceneUpdate of the dense planar map (topic ``/slam/planes``): a deletion of
    every earlier entity, then one entity ``plane-<id>`` per plane, in frame ``frame_id``
    (default ``map<segment>``), with one triangle list per polygon (:func:`plane_mesh`,
    per-vertex colours) and the plane's area, RMS and support as metadata."""
    frame_id = frame_id or f"{topics.MAP_FRAME}{dense.segment}"
    rasters = {r.plane_id: r for r in dense.rasters}
    identity = pose_msg(np.eye(4))
    entities = []
    for p in dense.planes:
        prims = []
        for xyz, rgb, tris in plane_mesh(p, rasters.get(p.id)):
            if not len(tris):
                continue
            c = rgb / 255.0
            prims.append(
                TriangleListPrimitive(
                    pose=identity,
                    points=[Point3(x=x, y=y, z=z) for x, y, z in xyz.tolist()],
                    colors=[Color(r=r, g=g, b=b, a=1.0) for r, g, b in c.tolist()],
                    indices=tris.ravel().tolist(),
                )
            )
        meta = {
            "plane_id": str(p.id),
            "area": f"{p.area:.6g}",
            "rms": f"{p.rms:.6g}",
            "points": str(len(p.point_ids)),
            "keyframes": str(len(p.keyframe_ids)),
        }
        entities.append(
            SceneEntity(
                timestamp=stamp(t_ns),
                frame_id=frame_id,
                id=f"plane-{p.id}",
                triangles=prims,
                metadata=[KeyValuePair(key=k, value=v) for k, v in meta.items()],
            )
        )
    deletion = SceneEntityDeletion(timestamp=stamp(t_ns), type=SceneEntityDeletion.ALL)
    return SceneUpdate(deletions=[deletion], entities=entities)


def dense_cloud_msg(dense: DenseMap, t_ns: int, frame_id: str | None = None) -> PointCloud:
    """foxglove.PointCloud of the dense points (topic ``/slam/dense_cloud``): float32 x, y, z
    and uint8 red, green, blue, alpha (255), 16 bytes per point (:func:`point_cloud_msg`), in
    frame ``frame_id`` (default ``map<segment>``)."""
    frame_id = frame_id or f"{topics.MAP_FRAME}{dense.segment}"
    return point_cloud_msg(t_ns, dense.points, dense.colors, frame_id)


def _flat(arrays, dtype) -> list:
    return np.concatenate([np.asarray(a, dtype).ravel() for a in arrays]).tolist() if arrays else []


def plane_map_msg(dense: DenseMap, t_ns: int) -> schemas.PlaneMap:
    """The vsplam.PlaneMap message of a dense map (topic ``/slam/plane_map``): every array of
    the planes, rasters and dense points, exactly (:func:`dense_map_from_msg` reads it back)."""
    planes, rasters = dense.planes, dense.rasters
    polygons = [poly for p in planes for poly in p.polygons]
    return schemas.PlaneMap(
        timestamp_ns=int(t_ns),
        segment=int(dense.segment),
        metres_per_unit=0.0 if dense.metres_per_unit is None else float(dense.metres_per_unit),
        plane_ids=[int(p.id) for p in planes],
        plane_normal=_flat([p.normal for p in planes], np.float64),
        plane_offset=[float(p.offset) for p in planes],
        plane_origin=_flat([p.origin for p in planes], np.float64),
        plane_axes=_flat([p.axes for p in planes], np.float64),
        plane_rms=[float(p.rms) for p in planes],
        plane_polygon_count=[len(p.polygons) for p in planes],
        polygon_vertex_count=[len(poly) for poly in polygons],
        polygon_uv=_flat(polygons, np.float64),
        plane_point_count=[len(p.point_ids) for p in planes],
        point_ids=_flat([p.point_ids for p in planes], np.int64),
        plane_keyframe_count=[len(p.keyframe_ids) for p in planes],
        keyframe_ids=_flat([p.keyframe_ids for p in planes], np.int64),
        raster_plane_id=[int(r.plane_id) for r in rasters],
        raster_cell=[float(r.cell) for r in rasters],
        raster_uv0=_flat([r.uv0 for r in rasters], np.float64),
        raster_height=[r.coverage.shape[0] for r in rasters],
        raster_width=[r.coverage.shape[1] for r in rasters],
        raster_color=b"".join(np.ascontiguousarray(r.color).tobytes() for r in rasters),
        raster_coverage=b"".join(
            np.ascontiguousarray(r.coverage, dtype="<u2").tobytes() for r in rasters
        ),
        dense_xyz=dense.points.ravel().tolist(),
        dense_rgb=np.ascontiguousarray(dense.colors).tobytes(),
        dense_plane=dense.point_plane.tolist(),
    )


def _field(msg, name: str, dtype, count: int, per: int, what: str) -> np.ndarray:
    """A repeated field as an array, checked to hold ``per`` values for each of ``count``."""
    a = np.array(getattr(msg, name), dtype=dtype)
    if len(a) != count * per:
        each = f"{per} per {what}, " if per != 1 else ""
        raise ValueError(f"{name} holds {len(a)} values, expected {count * per} ({each}{count})")
    return a


def _split(a: np.ndarray, counts: np.ndarray) -> list[np.ndarray]:
    return np.split(a, np.cumsum(counts)[:-1]) if len(counts) else []


def dense_map_from_msg(msg: schemas.PlaneMap) -> DenseMap:
    """The dense map of a vsplam.PlaneMap message, exactly as :func:`plane_map_msg` wrote it
    (every array equal bit for bit). Raises ValueError naming the field when the message is
    inconsistent (a damaged or foreign message)."""
    n = len(msg.plane_ids)
    ids = np.array(msg.plane_ids, dtype=np.int64)
    normal = _field(msg, "plane_normal", np.float64, n, 3, "plane").reshape(n, 3)
    offset = _field(msg, "plane_offset", np.float64, n, 1, "plane")
    origin = _field(msg, "plane_origin", np.float64, n, 3, "plane").reshape(n, 3)
    axes = _field(msg, "plane_axes", np.float64, n, 6, "plane").reshape(n, 3, 2)
    rms = _field(msg, "plane_rms", np.float64, n, 1, "plane")
    n_poly = _field(msg, "plane_polygon_count", np.int64, n, 1, "plane")
    n_vert = _field(msg, "polygon_vertex_count", np.int64, int(n_poly.sum()), 1, "polygon")
    uv = _field(msg, "polygon_uv", np.float64, int(n_vert.sum()), 2, "vertex").reshape(-1, 2)
    n_pts = _field(msg, "plane_point_count", np.int64, n, 1, "plane")
    point_ids = _field(msg, "point_ids", np.int64, int(n_pts.sum()), 1, "point")
    n_kf = _field(msg, "plane_keyframe_count", np.int64, n, 1, "plane")
    keyframe_ids = _field(msg, "keyframe_ids", np.int64, int(n_kf.sum()), 1, "keyframe")
    norms = np.linalg.norm(normal, axis=1)
    bad = np.flatnonzero(~(np.abs(norms - 1.0) <= 1e-9))
    if len(bad):
        raise ValueError(f"plane {int(ids[bad[0]])}: the normal is not a unit vector")
    polygons = _split(uv, n_vert)
    per_plane = _split(np.arange(len(polygons)), n_poly)
    planes = []
    for i, (pts, kfs, rows) in enumerate(
        zip(_split(point_ids, n_pts), _split(keyframe_ids, n_kf), per_plane, strict=True)
    ):
        seg = PlaneSegment(
            id=int(ids[i]),
            normal=normal[i],
            offset=float(offset[i]),
            origin=origin[i],
            axes=axes[i],
            polygons=tuple(polygons[j] for j in rows),
            point_ids=pts,
            keyframe_ids=kfs,
            rms=float(rms[i]),
        )
        if not np.array_equal(seg.normal, normal[i]):
            # PlaneSegment normalises again, which can move the last bit: keep it as written.
            exact = normal[i].copy()
            exact.setflags(write=False)
            object.__setattr__(seg, "normal", exact)
        planes.append(seg)
    m = len(msg.raster_plane_id)
    cell = _field(msg, "raster_cell", np.float64, m, 1, "raster")
    uv0 = _field(msg, "raster_uv0", np.float64, m, 2, "raster").reshape(m, 2)
    height = _field(msg, "raster_height", np.int64, m, 1, "raster")
    width = _field(msg, "raster_width", np.int64, m, 1, "raster")
    cells = [int(h) * int(w) for h, w in zip(height, width, strict=True)]
    if len(msg.raster_color) != 3 * sum(cells):
        raise ValueError(
            f"raster_color holds {len(msg.raster_color)} bytes, expected {3 * sum(cells)} "
            "(3 per cell of the rasters' height x width)"
        )
    if len(msg.raster_coverage) != 2 * sum(cells):
        raise ValueError(
            f"raster_coverage holds {len(msg.raster_coverage)} bytes, expected "
            f"{2 * sum(cells)} (2 per cell of the rasters' height x width)"
        )
    color = np.frombuffer(msg.raster_color, dtype=np.uint8)
    coverage = np.frombuffer(msg.raster_coverage, dtype="<u2")
    rasters = []
    start = 0
    for j in range(m):
        h, w, c = int(height[j]), int(width[j]), cells[j]
        rasters.append(
            PlaneRaster(
                plane_id=int(msg.raster_plane_id[j]),
                cell=float(cell[j]),
                uv0=uv0[j],
                color=color[3 * start : 3 * (start + c)].reshape(h, w, 3),
                coverage=coverage[start : start + c].reshape(h, w),
            )
        )
        start += c
    k = len(msg.dense_plane)
    xyz = _field(msg, "dense_xyz", np.float64, k, 3, "dense point").reshape(k, 3)
    if len(msg.dense_rgb) != 3 * k:
        raise ValueError(
            f"dense_rgb holds {len(msg.dense_rgb)} bytes, expected {3 * k} (3 per point)"
        )
    return DenseMap(
        segment=int(msg.segment),
        planes=tuple(planes),
        rasters=tuple(rasters),
        points=xyz,
        colors=np.frombuffer(msg.dense_rgb, dtype=np.uint8).reshape(k, 3),
        point_plane=np.array(msg.dense_plane, dtype=np.int64),
        metres_per_unit=float(msg.metres_per_unit) if msg.metres_per_unit else None,
    )
