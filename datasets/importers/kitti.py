"""KITTI odometry: ``sequences/NN/{image_0/*.png, calib.txt, times.txt}`` and
``poses/NN.txt``.

Images of ``image_0`` are rectified; the camera is the pinhole of ``P0`` in calib.txt. Poses
(12 values per line, row-major 3x4) are T_world_cam0 with the world at the first camera.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError, InputError
from vsplam.datasets.imagesize import check_image_size
from vsplam.datasets.importers import require_dir
from vsplam.datasets.importers.common import (
    IMAGE_SUFFIXES,
    ImportReport,
    SourceFrame,
    write_sequence,
)
from vsplam.datasets.poses import check_transform
from vsplam.datasets.textfile import read_text
from vsplam.datasets.trajectory import Trajectory


def read_kitti_calib(path: Path, key: str = "P0") -> np.ndarray:
    """The 3x4 projection matrix ``key`` of a KITTI calib.txt."""
    if not path.is_file():
        raise CalibrationError(path, "calib.txt not found")
    for line in read_text(path, "calib.txt", CalibrationError).splitlines():
        name, _, values = line.partition(":")
        if name.strip() == key:
            try:
                P = np.array([float(v) for v in values.split()])
            except ValueError:
                break
            if P.size == 12 and np.all(np.isfinite(P)):
                return P.reshape(3, 4)
            break
    raise CalibrationError(path, f"no valid {key} (12 finite values) in calib.txt")


def _number_rows(path: Path, what: str, columns: int) -> list[tuple[int, np.ndarray]]:
    """(line number, values) of each non-empty line of a whitespace-separated number file;
    every line must hold ``columns`` finite numbers (else an InputError naming the line)."""
    rows = []
    for lineno, line in enumerate(read_text(path, what).splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = np.array([float(v) for v in line.split()])
        except ValueError:
            raise InputError(path, f"line {lineno}: not a number in {line.strip()!r}") from None
        if vals.size != columns:
            raise InputError(path, f"line {lineno}: expected {columns} values, got {vals.size}")
        if not np.all(np.isfinite(vals)):
            raise InputError(path, f"line {lineno}: non-finite value (NaN or inf)")
        rows.append((lineno, vals))
    return rows


def read_kitti_poses(path: Path) -> np.ndarray:
    """(N, 4, 4) poses from a KITTI poses file. A line that is not 12 finite numbers of a
    rigid transform is an InputError naming the line."""
    rows = _number_rows(path, "poses file", 12)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, (lineno, vals) in enumerate(rows):
        T[i, :3, :] = vals.reshape(3, 4)
        try:
            check_transform(T[i], "pose")
        except ValueError as exc:
            raise InputError(path, f"line {lineno}: {exc}") from None
    return T


def read_kitti_times(path: Path) -> np.ndarray:
    """(N,) int64 nanoseconds from a KITTI times.txt (seconds, one per line, increasing)."""
    rows = _number_rows(path, "times file", 1)
    t_ns = np.array([round(float(v[0]) * 1e9) for _, v in rows], dtype=np.int64)
    bad = np.flatnonzero(np.diff(t_ns) <= 0)
    if bad.size:
        lineno = rows[bad[0] + 1][0]
        raise InputError(path, f"line {lineno}: time does not increase")
    return t_ns


def convert_kitti(
    src: str | Path,
    output: str | Path,
    *,
    poses: str | Path | None = None,
    image_dir: str = "image_0",
    overwrite: bool = False,
    recompress: str | None = None,
) -> ImportReport:
    """Convert a KITTI odometry sequence folder (``.../sequences/NN``).

    Args:
        poses: ground-truth file (default ``SRC/../../poses/NN.txt`` when present).
    """
    src = require_dir(src, "KITTI sequence")
    img_dir = require_dir(src / image_dir, f"KITTI {image_dir}")
    images = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise InputError(img_dir, "no images in the folder")
    P = read_kitti_calib(src / "calib.txt", "P" + image_dir[-1])
    size = check_image_size(images[0].read_bytes(), str(images[0]))
    if size is None:
        raise InputError(images[0], "cannot read the image size")
    camera = CameraModel.from_kitti_projection(P, *size)
    times_file = src / "times.txt"
    if times_file.is_file():
        t_ns = read_kitti_times(times_file)
        if len(t_ns) != len(images):
            raise InputError(times_file, f"{len(t_ns)} times for {len(images)} images")
    else:
        t_ns = np.arange(len(images), dtype=np.int64) * 100_000_000  # KITTI is 10 Hz
    frames = [SourceFrame(int(t), p) for t, p in zip(t_ns, images, strict=True)]
    poses_path = Path(poses) if poses else src.parent.parent / "poses" / f"{src.name}.txt"
    gt = None
    if poses or poses_path.is_file():
        T = read_kitti_poses(poses_path)
        n = min(len(T), len(t_ns))
        if len(T) != len(t_ns):
            raise InputError(poses_path, f"{len(T)} poses for {len(t_ns)} images")
        gt = Trajectory(t_ns[:n], T[:n])
    return write_sequence(
        output,
        camera,
        frames,
        ground_truth=gt,
        gt_at_frames=True,
        source={"kind": "kitti", "path": str(src), "poses": str(poses_path)},
        overwrite=overwrite,
        recompress=recompress,
    )
