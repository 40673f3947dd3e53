"""The OpenCV odometry that ``vsplam bench run`` times vsplam against."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vsplam.datasets.log import topics
from vsplam.datasets.log.access import read_trajectory
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.metrics import ate
from vsplam.datasets.sim.specs import TrajectorySpec, simulate_from_specs
from vsplam.tools.vo_peer import VoConfig, opencv_odometry


def test_the_odometry_follows_a_simulated_drive(tmp_path: Path) -> None:
    """3 s of the demo circle: it starts once the corners have moved, has a pose for every
    later frame, and follows the truth (measured: 83 of 91 frames, ATE 0.26 cm over 0.9 m)."""
    log = tmp_path / "sim.mcap"
    simulate_from_specs("demo", TrajectorySpec("circle", radius=2.0, duration=3.0), log)
    res = opencv_odometry(log)
    assert res.stopped == "" and res.frames == 91 and res.tracked >= 75
    assert len(res.frame_ms) == res.frames and res.ms_per_frame > 0
    with LogReader(log) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    assert ate(res.trajectory, gt).rmse < 0.01
    # a start that needs more parallax than the drive gives: no pose, and no stop
    never = opencv_odometry(log, VoConfig(init_parallax_px=1e4), max_frames=30)
    assert never.frames == 30 and never.tracked == 0 and never.trajectory is None
    assert np.all(np.isfinite(never.frame_ms))
