"""``vsplam export``: trajectories and maps of a log to ecosystem formats."""

from __future__ import annotations

from pathlib import Path

from vsplam.datasets import exporters
from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import check_output
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import POSE_SCHEMAS, read_map_snapshot, read_trajectory
from vsplam.datasets.log.messages import xyz_from_point_cloud_msg
from vsplam.datasets.log.reader import LogReader


def export_log(
    log: str | Path,
    fmt: str,
    output: str | Path,
    *,
    topic: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Export a log's trajectory (tum, kitti) or map (colmap, ply) to ``output``.

    The output is checked before the log is read: it may not be the log itself, and
    ``overwrite`` replaces a file with a file (a folder of vsplam's for colmap).
    """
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
                return exporters.export_tum(traj, output, overwrite)
            return exporters.export_kitti(traj, output, overwrite)
        snap = read_map_snapshot(reader)
        if fmt == "colmap":
            if snap is None:
                raise InputError(log, f"log has no map ({topics.SLAM_MAP_SNAPSHOT})")
            return exporters.export_colmap(snap, output, overwrite)
        if snap is not None:
            return exporters.export_ply(snap.points.xyz_world, output, snap.points.rgb, overwrite)
        last = None
        for m in reader.messages([topics.SLAM_MAP]):
            last = m.message
        if last is None:
            raise InputError(log, "log has no map points (/slam/map or /slam/map_snapshot)")
        return exporters.export_ply(xyz_from_point_cloud_msg(last), output, None, overwrite)
