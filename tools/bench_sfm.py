"""``vsplam bench sfm``: the accuracy peer. COLMAP's incremental structure from motion
(pycolmap: SIFT, sequential matching, incremental mapping with global BA) on every
``step``-th frame of a log, and ``vsplam run`` on the whole log in the same process; both
trajectories against the log's ground truth (ATE after Sim(3) alignment), with wall times.

It answers "how close to this ground truth does a full offline SfM get with the same
calibration?", which bounds what a tracker can be expected to reach on a sequence.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.datasets.exporters import colmap_camera
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import image_topic, iter_images, read_camera, read_trajectory
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.metrics import ate
from vsplam.datasets.poses import invert_transform
from vsplam.datasets.trajectory import Trajectory


@dataclass(frozen=True)
class SfmBenchResult:
    log: Path
    images: int  # frames given to the SfM (every step-th)
    registered: int  # images in its largest model
    sfm_ate_m: float
    sfm_seconds: float
    sfm_camera: str  # the camera model and parameters after the SfM (COLMAP's convention)
    run_frames: int  # poses of vsplam run
    run_ate_m: float
    run_seconds: float


@contextlib.contextmanager
def _colmap_quiet():
    """COLMAP's own log (glog, on stderr) off but for fatal errors while the block runs: a
    failed reconstruction is reported once, by the InputError of :func:`colmap_sfm`, and a
    benchmark's figures are not lost in COLMAP's progress lines."""
    import pycolmap

    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(pycolmap.logging.Level.FATAL)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def colmap_sfm(
    src: Path, work: Path, step: int = 2, refine_focal: bool = False
) -> tuple[Trajectory, int, int, str]:
    """(T_world_cam trajectory of the registered images, images given, images registered,
    the camera after the SfM) of COLMAP's incremental SfM on every ``step``-th frame of
    ``src``, calibrated by the log (the focal length refined on request)."""
    import pycolmap

    with LogReader(src) as reader:
        camera = read_camera(reader)
        frames = list(iter_images(reader, image_topic(reader)))[::step]
    images = work / "images"
    images.mkdir(parents=True)
    for f in frames:
        cv2.imwrite(str(images / f"{f.t_ns:019d}.png"), f.decode(gray=False))
    pycolmap.set_random_seed(0)
    cam = colmap_camera(camera)
    reader_options = pycolmap.ImageReaderOptions()
    reader_options.camera_model = cam.model.name
    reader_options.camera_params = ",".join(f"{p:.9g}" for p in cam.params)
    db = work / "database.db"
    pycolmap.extract_features(
        db,
        images,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader_options,
        device=pycolmap.Device.cpu,
    )
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = 12
    pairing.loop_detection = False
    pycolmap.match_sequential(db, pairing_options=pairing, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = refine_focal
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    models = pycolmap.incremental_mapping(db, images, work / "sparse", options=options)
    if not models:
        raise InputError(src, "COLMAP registered no images (no model)")
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    posed = []
    for image in rec.images.values():
        if image.has_pose:
            T_cw = np.eye(4)
            T_cw[:3, :4] = image.cam_from_world().matrix()
            posed.append((int(Path(image.name).stem), invert_transform(T_cw)))
    posed.sort(key=lambda x: x[0])
    traj = Trajectory(np.array([t for t, _ in posed]), np.stack([T for _, T in posed]))
    cam_after = next(iter(rec.cameras.values()))
    desc = f"{cam_after.model.name} " + " ".join(f"{p:.2f}" for p in cam_after.params)
    return traj, len(frames), rec.num_reg_images(), desc


def run(
    log: Path | None = None,
    step: int = 2,
    refine_focal: bool = False,
    rolling_shutter: float = 0.0,
) -> SfmBenchResult:
    from vsplam.frontend.config import FrontendConfig
    from vsplam.tools.bench_run import default_log
    from vsplam.tools.run import run_log

    if step < 1:
        raise InputError(None, f"step must be at least 1, got {step}")
    with tempfile.TemporaryDirectory(prefix="vsplam-bench-sfm-") as tmp:
        tmp = Path(tmp)
        src = log or default_log(tmp)
        with LogReader(src) as reader:
            if topics.GT_POSE not in reader.topics():
                raise InputError(src, f"log has no ground truth ({topics.GT_POSE})")
            gt = read_trajectory(reader, topics.GT_POSE)
        t0 = time.perf_counter()
        with _colmap_quiet():
            sfm, n_images, n_reg, cam = colmap_sfm(src, tmp / "sfm", step, refine_focal)
        t1 = time.perf_counter()
        run_log(
            src, tmp / "run.mcap", config=FrontendConfig().with_rolling_shutter(rolling_shutter)
        )
        t2 = time.perf_counter()
        with LogReader(tmp / "run.mcap") as reader:
            est = read_trajectory(reader, topics.SLAM_POSE_REFINED)
        return SfmBenchResult(
            Path(log) if log else Path(src.name),
            n_images,
            n_reg,
            ate(sfm, gt).rmse,
            t1 - t0,
            cam,
            len(est),
            ate(est, gt).rmse,
            t2 - t1,
        )


def format_result(r: SfmBenchResult) -> str:
    return "\n".join(
        [
            f"bench sfm: {r.log}",
            f"  COLMAP SfM ({r.images} images, {r.registered} registered)"
            f"   ATE {r.sfm_ate_m * 100:.2f} cm   {r.sfm_seconds:.0f} s   camera {r.sfm_camera}",
            f"  vsplam run ({r.run_frames} poses)"
            f"             ATE {r.run_ate_m * 100:.2f} cm   {r.run_seconds:.0f} s",
            f"  ratio vsplam / COLMAP: ATE {r.run_ate_m / r.sfm_ate_m:.2f},"
            f" time {r.run_seconds / r.sfm_seconds:.2f}",
        ]
    )
