"""``vsplam export``: trajectories and maps of a log to ecosystem formats."""

from __future__ import annotations

from pathlib import Path

from vsplam.datasets import exporters
from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import check_output
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import (
    POSE_SCHEMAS,
    read_dense_map,
    read_map_snapshot,
    read_trajectory,
)
from vsplam.datasets.log.messages import xyz_from_point_cloud_msg
from vsplam.datasets.log.reader import LogReader

PLY_MAPS = ("auto", "sparse", "dense")
"""Which map ``--format ply`` writes: ``auto`` the dense planar map when the log has one
(``/slam/plane_map``), else the sparse map points; ``sparse`` the map points; ``dense`` the
dense planar map (an error for a log without one)."""


def export_log(
    log: str | Path,
    fmt: str,
    output: str | Path,
    *,
    topic: str | None = None,
    overwrite: bool = False,
    map_kind: str = "auto",
) -> Path:
    """Export a log's trajectory (tum, kitti) or map (colmap, ply) to ``output``; returns
    ``output`` (:func:`export_log_files` lists every file written)."""
    return export_log_files(log, fmt, output, topic=topic, overwrite=overwrite, map_kind=map_kind)[
        0
    ]


def export_log_files(
    log: str | Path,
    fmt: str,
    output: str | Path,
    *,
    topic: str | None = None,
    overwrite: bool = False,
    map_kind: str = "auto",
) -> tuple[Path, ...]:
    """Export a log's trajectory (tum, kitti) or map (colmap, ply) to ``output``; returns the
    files written, ``output`` first.

    ``ply`` writes the map ``map_kind`` names (:data:`PLY_MAPS`): the sparse map points as one
    point cloud at ``output``, or the dense planar map as a mesh at ``output`` and its dense
    points at ``<output stem>.cloud.ply`` (:func:`exporters.export_dense_ply`).

    The outputs are checked before the log is read: they may not be the log itself, and
    ``overwrite`` replaces a file with a file (a folder of vsplam's for colmap).
    """
    if map_kind not in PLY_MAPS:
        raise InputError(None, f"unknown map {map_kind!r} (one of {', '.join(PLY_MAPS)})")
    if map_kind == "dense" and fmt != "ply":
        raise InputError(None, f"the dense map exports as ply only, not {fmt}")
    with LogReader(log) as reader:
        check_output(output, overwrite, inputs=[log], folder=fmt == "colmap")
        if fmt == "kitti":
            check_output(Path(output).with_suffix(".times.txt"), overwrite, inputs=[log])
        if fmt in ("tum", "kitti"):
            name = topic or next(
                (
                    t
                    for t in (topics.SLAM_POSE, topics.GT_POSE)
                    if reader.schema_of(t) in POSE_SCHEMAS
                ),
                None,
            )
            if name is None:
                raise InputError(log, "log has no /slam/pose or /groundtruth/pose trajectory")
            traj = read_trajectory(reader, name)
            if len(traj) == 0:
                raise InputError(log, f"{name} holds no poses")
            if fmt == "tum":
                return (exporters.export_tum(traj, output, overwrite),)
            return (
                exporters.export_kitti(traj, output, overwrite),
                Path(output).with_suffix(".times.txt"),
            )
        if fmt == "ply" and map_kind != "sparse":
            has_dense = reader.schema_of(topics.SLAM_PLANE_MAP) is not None
            if map_kind == "dense" or has_dense:
                check_output(exporters.dense_cloud_path(output), overwrite, inputs=[log])
                dense = read_dense_map(reader)
                if dense is None:
                    raise InputError(
                        log,
                        f"log has no dense planar map ({topics.SLAM_PLANE_MAP}; "
                        "`vsplam dense` makes one from a run)",
                    )
                return exporters.export_dense_ply(dense, output, overwrite)
        snap = read_map_snapshot(reader)
        if fmt == "colmap":
            if snap is None:
                raise InputError(log, f"log has no map ({topics.SLAM_MAP_SNAPSHOT})")
            return (exporters.export_colmap(snap, output, overwrite),)
        if snap is not None:
            xyz, rgb = snap.points.xyz_world, snap.points.rgb
            return (exporters.export_ply(xyz, output, rgb, overwrite),)
        last = None
        for m in reader.messages([topics.SLAM_MAP]):
            last = m.message
        if last is None:
            raise InputError(log, "log has no map points (/slam/map or /slam/map_snapshot)")
        return (exporters.export_ply(xyz_from_point_cloud_msg(last), output, None, overwrite),)
