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
from vsplam.datasets.importers import require_dir
from vsplam.datasets.importers.common import (
    IMAGE_SUFFIXES,
    ImportReport,
    SourceFrame,
    image_size,
    write_sequence,
)
from vsplam.datasets.poses import check_transform
from vsplam.datasets.trajectory import Trajectory


def read_kitti_calib(path: Path, key: str = "P0") -> np.ndarray:
    """The 3x4 projection matrix ``key`` of a KITTI calib.txt."""
    if not path.is_file():
        raise CalibrationError(path, "calib.txt not found")
    for line in path.read_text().splitlines():
        name, _, values = line.partition(":")
        if name.strip() == key:
            try:
                P = np.array([float(v) for v in values.split()])
            except ValueError:
                break
            if P.size == 12:
                return P.reshape(3, 4)
            break
    raise CalibrationError(path, f"no valid {key} (12 values) in calib.txt")


def read_kitti_poses(path: Path) -> np.ndarray:
    """(N, 4, 4) poses from a KITTI poses file."""
    try:
        vals = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot parse poses ({exc})") from None
    if vals.shape[1] != 12:
        raise InputError(path, f"expected 12 values per line, got {vals.shape[1]}")
    T = np.tile(np.eye(4), (len(vals), 1, 1))
    T[:, :3, :] = vals.reshape(-1, 3, 4)
    try:
        return check_transform(T, str(path))
    except ValueError as exc:
        raise InputError(path, str(exc)) from None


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
    size = image_size(images[0].read_bytes())
    if size is None:
        raise InputError(images[0], "cannot read the image size")
    camera = CameraModel.from_kitti_projection(P, *size)
    times_file = src / "times.txt"
    if times_file.is_file():
        secs = np.loadtxt(times_file, ndmin=1)
        if len(secs) != len(images):
            raise InputError(times_file, f"{len(secs)} times for {len(images)} images")
        t_ns = np.round(secs * 1e9).astype(np.int64)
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
