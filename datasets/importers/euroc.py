"""EuRoC MAV (ASL layout): ``mav0/cam0/{data.csv,data/*.png,sensor.yaml}`` and
``mav0/state_groundtruth_estimate0/data.csv``.

Ground truth is the body pose T_world_body (position, quaternion **w, x, y, z**); the camera
pose is T_world_cam = T_world_body @ T_BS with T_BS (camera -> body) from the camera's
sensor.yaml, interpolated at the image times.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from vsplam.datasets.calibration import euroc_sensor
from vsplam.datasets.errors import InputError
from vsplam.datasets.importers import require_dir
from vsplam.datasets.importers.common import (
    ImportReport,
    SourceFrame,
    check_pose_values,
    write_sequence,
)
from vsplam.datasets.poses import quat_xyzw_from_wxyz, transform_from_xyz_quat_xyzw
from vsplam.datasets.textfile import read_text
from vsplam.datasets.trajectory import Trajectory

log = logging.getLogger(__name__)


def _csv_rows(path: Path, min_cols: int) -> list[tuple[int, list[str]]]:
    """(line number, columns) of each data line of a EuRoC CSV file."""
    rows = []
    for lineno, line in enumerate(read_text(path, "CSV file").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < min_cols:
            raise InputError(path, f"line {lineno}: expected at least {min_cols} columns")
        rows.append((lineno, parts))
    return rows


def read_euroc_groundtruth(path: Path, T_B_S: np.ndarray) -> Trajectory:
    """Camera poses T_world_cam from a state_groundtruth_estimate0/data.csv.

    A line with a non-numeric or non-finite value, or a quaternion of (near) zero norm, is
    an InputError naming the file and line (the pose would otherwise be interpolated into
    the ground truth of the images around it)."""
    rows = _csv_rows(path, 8)
    t = np.zeros(len(rows), dtype=np.int64)
    vals = np.zeros((len(rows), 7))
    for i, (lineno, r) in enumerate(rows):
        try:
            t[i] = int(r[0])
            vals[i] = [float(v) for v in r[1:8]]
        except (ValueError, OverflowError):
            raise InputError(path, f"line {lineno}: non-numeric ground-truth values") from None
        check_pose_values(path, lineno, vals[i, :3], vals[i, 3:7])
    keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    q = quat_xyzw_from_wxyz(vals[keep, 3:7])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    T_world_body = transform_from_xyz_quat_xyzw(vals[keep, :3], q)
    return Trajectory(t[keep], T_world_body @ T_B_S)


def convert_euroc(
    src: str | Path,
    output: str | Path,
    *,
    camera: str = "cam0",
    overwrite: bool = False,
    recompress: str | None = None,
) -> ImportReport:
    """Convert a EuRoC sequence (the folder holding ``mav0``, or ``mav0`` itself)."""
    src = require_dir(src, "EuRoC sequence")
    mav0 = src / "mav0" if (src / "mav0").is_dir() else src
    cam_dir = require_dir(mav0 / camera, f"EuRoC {camera}")
    cam, T_B_S = euroc_sensor(cam_dir / "sensor.yaml")
    csv = cam_dir / "data.csv"
    if not csv.is_file():
        raise InputError(csv, "image list not found")
    frames = []
    for lineno, r in _csv_rows(csv, 2):
        try:
            t_ns = int(r[0])
        except ValueError:
            raise InputError(csv, f"line {lineno}: bad timestamp {r[0]!r}") from None
        path = cam_dir / "data" / r[1]
        if not path.is_file():
            raise InputError(path, "image listed in data.csv not found")
        frames.append(SourceFrame(t_ns, path))
    gt_csv = mav0 / "state_groundtruth_estimate0" / "data.csv"
    gt = None
    if gt_csv.is_file():
        gt = read_euroc_groundtruth(gt_csv, T_B_S)
    else:
        log.warning("%s: no ground truth (state_groundtruth_estimate0/data.csv missing)", src)
    return write_sequence(
        output,
        cam,
        frames,
        ground_truth=gt,
        source={
            "kind": "euroc",
            "path": str(src),
            "camera": camera,
            "T_BS": " ".join(map(str, T_B_S.ravel())),
        },
        overwrite=overwrite,
        recompress=recompress,
    )
