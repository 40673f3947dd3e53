"""Microsoft 7-Scenes sequences: ``frame-NNNNNN.color.{png,jpg}`` + ``frame-NNNNNN.pose.txt``.

Poses are 4x4 camera-to-world (T_world_cam) in metres. The sequences carry no timestamps;
frames are 1/fps apart (30 Hz).

Intrinsics: the colour camera defaults to fx = fy = 525, cx = 320, cy = 240
(:data:`COLOUR_INTRINSICS`), the focal length of the SfM pseudo ground truth of Brachmann et
al. (ICCV 2021, 525.5 px) and of the Kinect's colour camera. ``camera-intrinsics.txt`` in the
folder holds the *depth* camera's 585/320/240: it is used for the depth images only (several
works use it for colour too; at 585 px the colour images are about 11% off and tracking
breaks where it holds at 525). ``intrinsics`` overrides the colour camera's. Either is
nominal: the log marks its calibration approximate, and runs refine the focal length online.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError, InputError
from vsplam.datasets.importers import require_dir
from vsplam.datasets.importers.common import ImportReport, SourceFrame, write_sequence
from vsplam.datasets.poses import check_transform
from vsplam.datasets.trajectory import Trajectory

log = logging.getLogger(__name__)

COLOUR_INTRINSICS = (525.0, 525.0, 320.0, 240.0)
"""(fx, fy, cx, cy) of the colour images unless given."""
DEPTH_INTRINSICS = (585.0, 585.0, 320.0, 240.0)
"""(fx, fy, cx, cy) of the depth images without a ``camera-intrinsics.txt`` (SOURCE.md)."""
WIDTH, HEIGHT = 640, 480
APPROXIMATE = "7-Scenes publishes no calibration of its colour camera: nominal intrinsics"
"""Why the log's calibration is marked approximate, whether default or given: runs refine
its focal length by default."""
_FRAME = re.compile(r"frame-(\d+)\.color\.(png|jpg)$")


def read_intrinsics(path: Path) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from a 3x3 camera-intrinsics.txt."""
    try:
        K = np.loadtxt(path)
    except (OSError, ValueError) as exc:
        raise CalibrationError(path, f"cannot parse intrinsics ({exc})") from None
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(path, f"expected a 3x3 intrinsic matrix, got shape {K.shape}")
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def read_pose(path: Path) -> np.ndarray | None:
    """T_world_cam from a pose file; None for the invalid (inf/nan) poses 7-Scenes has."""
    try:
        T = np.loadtxt(path)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot parse pose ({exc})") from None
    if T.shape != (4, 4):
        raise InputError(path, f"expected a 4x4 pose, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        return None
    try:
        return check_transform(T, str(path))
    except ValueError as exc:
        raise InputError(path, str(exc)) from None


def convert_7scenes(
    src: str | Path,
    output: str | Path,
    *,
    fps: float = 30.0,
    intrinsics: tuple[float, float, float, float] | None = None,
    overwrite: bool = False,
    recompress: str | None = None,
) -> ImportReport:
    """Convert a 7-Scenes sequence folder to a log.

    Args:
        intrinsics: (fx, fy, cx, cy) of the colour images (default :data:`COLOUR_INTRINSICS`).
            The depth images take ``camera-intrinsics.txt`` (default :data:`DEPTH_INTRINSICS`).
    """
    src = require_dir(src, "7-Scenes sequence")
    frames = sorted((int(m.group(1)), p) for p in src.iterdir() if (m := _FRAME.search(p.name)))
    if not frames:
        raise InputError(src, "no frame-*.color.png/jpg images in the folder")
    camera = CameraModel(WIDTH, HEIGHT, *(intrinsics or COLOUR_INTRINSICS))
    kfile = src / "camera-intrinsics.txt"
    depth_intrinsics = read_intrinsics(kfile) if kfile.is_file() else DEPTH_INTRINSICS
    source_frames, gt_t, gt_T = [], [], []
    for index, path in frames:
        t_ns = round(index * 1e9 / fps)
        source_frames.append(SourceFrame(t_ns, path))
        pose_path = src / f"frame-{index:06d}.pose.txt"
        if pose_path.is_file():
            T = read_pose(pose_path)
            if T is not None:
                gt_t.append(t_ns)
                gt_T.append(T)
    gt = Trajectory(np.array(gt_t), np.array(gt_T)) if gt_t else None
    depth = [
        SourceFrame(round(index * 1e9 / fps), src / f"frame-{index:06d}.depth.png")
        for index, _ in frames
        if (src / f"frame-{index:06d}.depth.png").is_file()
    ]
    if depth and not kfile.is_file():
        log.warning(
            "%s: no camera-intrinsics.txt; the depth images take fx=fy=%g, cx=%g, cy=%g",
            src,
            *(DEPTH_INTRINSICS[i] for i in (0, 2, 3)),
        )
    return write_sequence(
        output,
        camera,
        source_frames,
        ground_truth=gt,
        gt_at_frames=True,
        source={"kind": "7scenes", "path": str(src), "fps": str(fps)},
        overwrite=overwrite,
        recompress=recompress,
        depth_frames=depth,
        depth_camera=CameraModel(WIDTH, HEIGHT, *depth_intrinsics),
        depth_scale=0.001,
        approximate_calibration=APPROXIMATE,
    )
