"""The project's own protobuf schemas, built at import time from descriptors.

They live in package ``vsplam`` so Foxglove shows them by name. Arrays are packed repeated
fields (compact, and Foxglove's plot panel reads them). Field numbers are part of the format:
never renumber, only append.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_F = descriptor_pb2.FieldDescriptorProto
_TYPES = {
    "int64": _F.TYPE_INT64,
    "uint64": _F.TYPE_UINT64,
    "uint32": _F.TYPE_UINT32,
    "double": _F.TYPE_DOUBLE,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}

# message name -> [(field name, type, repeated)]
_MESSAGES: dict[str, list[tuple[str, str, bool]]] = {
    "TrackingStats": [
        ("timestamp_ns", "int64", False),
        ("frame_index", "uint64", False),
        ("attempted", "uint32", False),
        ("found", "uint32", False),
        ("attempted_per_level", "uint32", True),
        ("found_per_level", "uint32", True),
        ("quality", "string", False),  # good | poor | lost | initializing
        ("events", "string", True),  # initialized, keyframe, lost, relocalized, new_map, ...
        ("segment", "uint32", False),
        ("map_points", "uint32", False),
        ("keyframes", "uint32", False),
        ("stage_names", "string", True),
        ("stage_ms", "double", True),
    ],
    "FeatureTracks": [
        ("timestamp_ns", "int64", False),
        ("point_ids", "int64", True),
        ("u", "double", True),  # level-0 pixel where the point was found
        ("v", "double", True),
        ("level", "uint32", True),
    ],
    "MapSnapshot": [
        ("timestamp_ns", "int64", False),
        # The camera lives in the log's CameraCalibration messages (access.snapshot_camera),
        # so this is written empty, except for a camera no CameraCalibration holds exactly
        # (messages.calibration_is_exact). Read from every snapshot that carries it.
        ("camera_yaml", "string", False),
        ("image_topic", "string", False),
        ("keyframe_ids", "int64", True),
        ("keyframe_t_ns", "int64", True),
        ("keyframe_T_world_cam", "double", True),  # 16 per keyframe, row-major
        ("keyframe_segment", "int64", True),
        ("point_ids", "int64", True),
        ("point_xyz_world", "double", True),  # 3 per point
        ("point_source_keyframe", "int64", True),
        ("point_source_level", "int64", True),
        ("point_source_uv", "double", True),  # 2 per point
        ("point_rgb", "bytes", False),  # 3 bytes per point
        ("obs_point_ids", "int64", True),
        ("obs_keyframe_ids", "int64", True),
        ("obs_uv", "double", True),  # 2 per observation
        ("obs_level", "int64", True),
    ],
    "PlanProfile": [
        ("timestamp_ns", "int64", False),
        ("planner", "string", False),
        ("t", "double", True),  # seconds from the start of the path
        ("q", "double", True),  # path parameter
        ("x", "double", True),
        ("y", "double", True),
        ("theta", "double", True),
        ("v", "double", True),
        ("omega", "double", True),
        ("info_yaml", "string", False),
    ],
    "RobotCommand": [
        ("timestamp_ns", "int64", False),
        ("v", "double", False),  # m/s, negative reversing
        ("omega", "double", False),  # rad/s
        ("phase", "string", False),  # warmup | follow | settle | lost | stopped
        ("quality", "string", False),  # the frame's tracking quality
        ("plan_index", "int64", False),  # the plan followed (-1 none)
        ("reference_s", "double", False),  # time along that plan's profile (s)
    ],
    "PoseCovariances": [
        ("timestamp_ns", "int64", False),
        ("keyframe_ids", "int64", True),
        ("covariance", "double", True),  # 36 per keyframe, row-major, GTSAM tangent (rot, trans)
        ("frame_id", "string", False),
    ],
    "WorldDescription": [
        ("timestamp_ns", "int64", False),
        ("format", "string", False),
        ("yaml", "string", False),
    ],
    # The dense planar map (datasets/planes.py: DenseMap), exactly. Per-plane arrays are in
    # plane order; variable-length parts are flat with per-item counts.
    "PlaneMap": [
        ("timestamp_ns", "int64", False),
        ("segment", "int64", False),  # frame map<segment>
        ("metres_per_unit", "double", False),  # 0: unknown
        ("plane_ids", "int64", True),
        ("plane_normal", "double", True),  # 3 per plane
        ("plane_offset", "double", True),
        ("plane_origin", "double", True),  # 3 per plane
        ("plane_axes", "double", True),  # 6 per plane: (3, 2) row-major
        ("plane_rms", "double", True),
        ("plane_polygon_count", "uint32", True),  # polygons per plane
        ("polygon_vertex_count", "uint32", True),  # vertices per polygon
        ("polygon_uv", "double", True),  # 2 per vertex, in-plane coordinates
        ("plane_point_count", "uint32", True),  # supporting point ids per plane
        ("point_ids", "int64", True),
        ("plane_keyframe_count", "uint32", True),  # keyframe ids per plane
        ("keyframe_ids", "int64", True),
        ("raster_plane_id", "int64", True),
        ("raster_cell", "double", True),
        ("raster_uv0", "double", True),  # 2 per raster
        ("raster_height", "uint32", True),
        ("raster_width", "uint32", True),
        ("raster_color", "bytes", False),  # H*W*3 uint8 RGB per raster, row-major, concatenated
        ("raster_coverage", "bytes", False),  # H*W little-endian uint16 per raster, concatenated
        ("dense_xyz", "double", True),  # 3 per dense point
        ("dense_rgb", "bytes", False),  # 3 per dense point
        ("dense_plane", "int64", True),
    ],
}


def _build() -> dict[str, type]:
    fdp = descriptor_pb2.FileDescriptorProto(
        name="vsplam/schemas.proto", package="vsplam", syntax="proto3"
    )
    for name, fields in _MESSAGES.items():
        msg = fdp.message_type.add(name=name)
        for number, (fname, ftype, repeated) in enumerate(fields, start=1):
            msg.field.add(
                name=fname,
                number=number,
                type=_TYPES[ftype],
                label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL,
            )
    pool = descriptor_pool.Default()
    try:
        file_desc = pool.FindFileByName(fdp.name)
    except KeyError:
        file_desc = pool.Add(fdp) or pool.FindFileByName(fdp.name)
    return {
        name: message_factory.GetMessageClass(file_desc.message_types_by_name[name])
        for name in _MESSAGES
    }


_CLASSES = _build()
TrackingStats = _CLASSES["TrackingStats"]
FeatureTracks = _CLASSES["FeatureTracks"]
MapSnapshotMsg = _CLASSES["MapSnapshot"]
PlanProfile = _CLASSES["PlanProfile"]
WorldDescription = _CLASSES["WorldDescription"]
PoseCovariances = _CLASSES["PoseCovariances"]
RobotCommand = _CLASSES["RobotCommand"]
PlaneMap = _CLASSES["PlaneMap"]

__all__ = [
    "FeatureTracks",
    "MapSnapshotMsg",
    "PlanProfile",
    "PlaneMap",
    "PoseCovariances",
    "RobotCommand",
    "TrackingStats",
    "WorldDescription",
]
