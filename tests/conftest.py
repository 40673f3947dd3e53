"""Shared fixtures: paths to the real data in ../shared/data and small synthetic logs."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.log.writer import LogWriter, WriterConfig

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("VSPLAM_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared(sub: str) -> Path:
    """A folder of ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA / sub
    if not path.exists():
        pytest.skip(f"real data not available: {path} (see ../shared/data/README.md)")
    return path


def textured_image(rng: np.random.Generator, w: int = 640, h: int = 480) -> np.ndarray:
    img = cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.uint8), (0, 0), 2)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


def write_demo_log(
    path: Path,
    n: int = 60,
    seed: int = 0,
    config: WriterConfig | None = None,
    period_ns: int = 33_333_333,
) -> dict:
    """A log with calibration, JPEG images, GT poses and tracking stats; returns what it wrote."""
    rng = np.random.default_rng(seed)
    cam = CameraModel(640, 480, 500.0, 505.0, 319.5, 239.5)
    jpegs, poses, times = [], [], []
    with LogWriter(
        path, config=config or WriterConfig(image_chunk_bytes=200_000, other_chunk_bytes=2_000)
    ) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(cam), 0)
        for i in range(n):
            t = i * period_ns
            jpg = cv2.imencode(".jpg", textured_image(rng))[1].tobytes()
            T = np.eye(4)
            T[:3, 3] = [0.01 * i, 0.0, 0.002 * i]
            w.write(topics.IMAGE, messages.compressed_image_msg(t, jpg, "jpeg"), t)
            w.write(topics.GT_POSE, messages.pose_in_frame(t, T, topics.WORLD_FRAME), t)
            w.write(
                topics.SLAM_TRACKING,
                schemas.TrackingStats(timestamp_ns=t, attempted=100, found=i),
                t,
            )
            jpegs.append(jpg)
            poses.append(T)
            times.append(t)
    return {"camera": cam, "jpegs": jpegs, "poses": np.array(poses), "times": np.array(times)}


@pytest.fixture
def demo_log(tmp_path: Path) -> tuple[Path, dict]:
    path = tmp_path / "demo.mcap"
    return path, write_demo_log(path)


def with_calibration(src: Path, dst: Path, camera: CameraModel) -> None:
    """A copy of log ``src`` whose calibration is ``camera``, marked approximate."""
    with LogReader(src) as r:
        meta = {k: v for k, v in r.metadata.items() if k != topics.METADATA_VSPLAM}
        meta[topics.METADATA_CALIBRATION] = {"approximate": "true", "note": "a test"}
        with LogWriter(dst, metadata=meta) as w:
            for topic in r.topics():
                w.register_channel(topic, *r.channel_schema(topic))
            for m in r.messages():
                if m.topic == topics.CALIBRATION:
                    w.write(m.topic, messages.calibration_msg(camera, m.log_time_ns), m.log_time_ns)
                else:
                    w.write_raw(m.topic, bytes(m.data), m.log_time_ns)
