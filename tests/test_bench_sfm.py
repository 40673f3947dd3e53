"""The SfM accuracy peer (``vsplam bench sfm``): COLMAP's poses come back in vsplam's
convention and time stamps (exact on a simulated log), and a log without ground truth is a
clear error before any work."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError
from vsplam.datasets.log import messages, topics
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.sim.robot import Mount, pattern
from vsplam.datasets.sim.simulate import simulate
from vsplam.datasets.sim.world import demo_world
from vsplam.datasets.trajectory import Trajectory
from vsplam.tools import bench_sfm


def test_log_without_ground_truth_is_a_clear_error(tmp_path: Path) -> None:
    log = tmp_path / "nogt.mcap"
    cam = CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5)
    png = cv2.imencode(".png", np.zeros((48, 64), np.uint8))[1].tobytes()
    with LogWriter(log) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(cam, 0), 0)
        for i in range(3):
            w.write(topics.IMAGE, messages.compressed_image_msg(i, png, "png"), i)
    with pytest.raises(InputError, match="no ground truth"):
        bench_sfm.run(log)


@pytest.mark.slow
def test_colmap_sfm_recovers_a_simulated_trajectory(tmp_path: Path) -> None:
    """About 70 s: a fast circle (1.2 m/s), every fourth frame; COLMAP registers them all and
    its trajectory matches the ground truth to well under a centimetre (measured 0.05 cm)."""
    traj = pattern("circle", (4.0, 3.0), 1.5, 1.2).camera_trajectory(Mount())
    keep = traj.t_ns <= 6 * 10**9
    log = tmp_path / "sim.mcap"
    simulate(demo_world(), Trajectory(traj.t_ns[keep], traj.T_world_cam[keep]), log)
    r = bench_sfm.run(log, step=4)
    assert r.registered >= 0.9 * r.images
    assert r.sfm_ate_m < 0.01
    assert np.isfinite(r.run_ate_m)
    assert "ATE" in bench_sfm.format_result(r)
