"""TUM RGB-D benchmark sequences.

Layout: ``rgb.txt`` (``timestamp filename`` lines), ``groundtruth.txt`` (``timestamp tx ty tz
qx qy qz qw``, the colour camera's pose T_world_cam, quaternion x, y, z, w) and the images.
Ground truth (100 Hz) is interpolated at the image times (linear position, slerp rotation);
images outside its time range get none.

Intrinsics: the benchmark's published values for the Freiburg camera named in the sequence
(folder name or the ``# file:`` header of rgb.txt), or a calibration YAML.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from vsplam.datasets.calibration import load_calibration
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError, InputError
from vsplam.datasets.importers import require_dir
from vsplam.datasets.importers.common import (
    ImportReport,
    SourceFrame,
    check_pose_values,
    write_sequence,
)
from vsplam.datasets.poses import transform_from_xyz_quat_xyzw
from vsplam.datasets.textfile import read_text
from vsplam.datasets.trajectory import Trajectory

# TUM's published colour intrinsics (and plumb_bob distortion) per Freiburg camera.
FREIBURG = {
    "freiburg1": CameraModel(
        640,
        480,
        517.3,
        516.5,
        318.6,
        255.3,
        "plumb_bob",
        (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
    ),
    "freiburg2": CameraModel(
        640,
        480,
        520.9,
        521.0,
        325.1,
        249.7,
        "plumb_bob",
        (0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
    ),
    "freiburg3": CameraModel(640, 480, 535.4, 539.2, 320.1, 247.6),
}


def seconds_to_ns(text: str) -> int:
    """Exact integer nanoseconds from a decimal seconds string (no float rounding)."""
    whole, _, frac = text.strip().partition(".")
    if not whole.lstrip("-").isdigit() or (frac and not frac.isdigit()):
        raise ValueError(f"not a timestamp: {text!r}")
    return int(whole) * 1_000_000_000 + int((frac + "000000000")[:9])


def read_list(path: Path) -> list[tuple[int, str]]:
    """(t_ns, filename) rows of an rgb.txt-style list."""
    rows = []
    for lineno, line in enumerate(read_text(path, "image list").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        try:
            rows.append((seconds_to_ns(parts[0]), parts[1]))
        except (ValueError, IndexError):
            raise InputError(path, f"line {lineno}: expected 'timestamp filename'") from None
    return rows


def read_tum_trajectory(path: str | Path) -> Trajectory:
    """A TUM trajectory file (``t tx ty tz qx qy qz qw``); duplicate times keep the first.

    Quaternions are normalised (TUM prints them to 4 digits). A line with a non-finite value
    or a quaternion of (near) zero norm is an InputError naming the file and line: such a pose
    is not a measurement, and interpolating the ground truth across it would invent one.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "trajectory file not found")
    ts, xyz, quat = [], [], []
    for lineno, line in enumerate(read_text(path, "trajectory file").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        try:
            t = seconds_to_ns(parts[0])
            vals = [float(v) for v in parts[1:8]]
        except (ValueError, IndexError):
            raise InputError(path, f"line {lineno}: expected 't tx ty tz qx qy qz qw'") from None
        if len(vals) != 7:
            raise InputError(path, f"line {lineno}: expected 8 values, got {len(parts)}")
        check_pose_values(path, lineno, vals[:3], vals[3:])
        if ts and t <= ts[-1]:
            continue
        ts.append(t)
        xyz.append(vals[:3])
        quat.append(vals[3:])
    if not ts:
        return Trajectory.empty()
    q = np.array(quat)
    q /= np.linalg.norm(q, axis=1, keepdims=True)  # TUM quaternions are printed to 4 digits
    return Trajectory(np.array(ts), transform_from_xyz_quat_xyzw(np.array(xyz), q))


def _freiburg_camera(src: Path, rgb_list: Path) -> CameraModel:
    header = "\n".join(
        line for line in read_text(rgb_list, "image list").splitlines()[:5] if line.startswith("#")
    )
    for text in (src.name, header):
        m = re.search(r"freiburg([123])", text)
        if m:
            return FREIBURG[f"freiburg{m.group(1)}"]
    raise CalibrationError(
        src, "cannot tell the Freiburg camera from the sequence name; pass --calibration"
    )


def convert_tum(
    src: str | Path,
    output: str | Path,
    *,
    rgb_list: str | Path | None = None,
    groundtruth: str | Path | None = None,
    calibration: str | Path | None = None,
    overwrite: bool = False,
    recompress: str | None = None,
) -> ImportReport:
    """Convert a TUM RGB-D sequence folder.

    Args:
        rgb_list: image list (default ``SRC/rgb.txt``); file names are relative to SRC.
        groundtruth: trajectory (default ``SRC/groundtruth.txt`` if present).
        calibration: a calibration YAML instead of the published Freiburg intrinsics.
    """
    src = require_dir(src, "TUM sequence")
    rgb_list = Path(rgb_list) if rgb_list else src / "rgb.txt"
    if not rgb_list.is_file():
        raise InputError(rgb_list, "image list not found (pass --rgb-list)")
    rows = read_list(rgb_list)
    if not rows:
        raise InputError(rgb_list, "the image list is empty")
    camera = load_calibration(calibration) if calibration else _freiburg_camera(src, rgb_list)
    frames = []
    for t_ns, name in rows:
        path = src / name
        if not path.is_file():
            raise InputError(path, f"image listed in {rgb_list.name} not found")
        frames.append(SourceFrame(t_ns, path))
    gt_path = Path(groundtruth) if groundtruth else src / "groundtruth.txt"
    gt = read_tum_trajectory(gt_path) if (groundtruth or gt_path.is_file()) else None
    if gt is not None and len(gt) == 0:
        raise InputError(gt_path, "the ground-truth file has no poses")
    return write_sequence(
        output,
        camera,
        frames,
        ground_truth=gt,
        source={
            "kind": "tum",
            "path": str(src),
            "rgb_list": str(rgb_list),
            "groundtruth": str(gt_path),
        },
        overwrite=overwrite,
        recompress=recompress,
    )
