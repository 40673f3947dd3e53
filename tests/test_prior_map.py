"""Saved maps: a run that starts in an earlier run's map (``vsplam run --map``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from vsplam.datasets.errors import InputError
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import read_trajectory
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.metrics import ate
from vsplam.datasets.trajectory import Trajectory
from vsplam.tools.run import load_prior_map, run_log


def test_a_prior_map_of_another_camera_or_without_its_images_is_refused(tmp_path: Path) -> None:
    from test_map_inputs import _snapshot, _write_run_log, _write_sim_log

    sim = _write_sim_log(tmp_path / "sim.mcap")
    snap = _snapshot()
    cam = snap.camera
    other = dataclasses.replace(snap, camera=dataclasses.replace(cam, fx=1.1 * cam.fx))
    prior = _write_run_log(tmp_path / "other.mcap", other, sim)
    with pytest.raises(InputError, match="a map of another camera") as info:
        load_prior_map(prior, cam)
    assert str(prior) in str(info.value)
    lost = _write_run_log(tmp_path / "lost.mcap", snap, tmp_path / "gone.mcap")
    with pytest.raises(InputError, match=r"input log .* is not found"):
        load_prior_map(lost, cam)
    with pytest.raises(InputError, match="no map"):
        load_prior_map(sim, cam)


def _halves(tmp: Path) -> tuple[Path, Path]:
    """Two logs of the demo room: the first and the second 5 s of the default circle."""
    from vsplam.datasets.sim.robot import Mount, pattern
    from vsplam.datasets.sim.simulate import SimConfig, simulate
    from vsplam.datasets.sim.world import demo_world

    traj = pattern("circle", (4.0, 3.0), 2.0, 0.3).camera_trajectory(Mount())
    out = []
    for name, keep in (("a", traj.t_ns <= 5e9), ("b", (traj.t_ns >= 5e9) & (traj.t_ns <= 10e9))):
        path = tmp / f"{name}.mcap"
        simulate(
            demo_world(),
            Trajectory(traj.t_ns[keep], traj.T_world_cam[keep]),
            path,
            config=SimConfig(),
        )
        out.append(path)
    return out[0], out[1]


def _poses(paths: list[Path], topic: str) -> Trajectory:
    """The poses of several logs as one trajectory (time order, one pose per time)."""
    trajs = []
    for p in paths:
        with LogReader(p) as r:
            trajs.append(read_trajectory(r, topic))
    t = np.concatenate([x.t_ns for x in trajs])
    T = np.concatenate([x.T_world_cam for x in trajs])
    _, first = np.unique(t, return_index=True)
    return Trajectory(t[first], T[first])


@pytest.mark.slow
def test_the_second_half_of_a_drive_runs_in_the_map_of_the_first(tmp_path: Path) -> None:
    """The map of the first 5 s, then the next 5 s run in it: localised from its second
    frame (measured: 149 of 150 frames with a pose), one map frame for both runs (ATE under
    one alignment 0.18 cm; 0.22 and 0.12 cm apart); a log of another room does not
    relocalise in it and initialises its own map."""
    a, b = _halves(tmp_path)
    ra = tmp_path / "ra.mcap"
    run_log(a, ra)
    report = run_log(b, tmp_path / "rb.mcap", prior_map=ra)
    assert report.localised_at is not None and report.localised_at <= 5
    assert report.tracked >= 0.95 * report.frames and report.segments == 1
    assert "in the prior map" in report.summary()
    est = _poses([ra, tmp_path / "rb.mcap"], topics.SLAM_POSE)
    gt = _poses([a, b], topics.GT_POSE)
    assert ate(est, gt).rmse < 0.005

    from vsplam.datasets.sim.specs import TrajectorySpec, simulate_from_specs

    elsewhere = tmp_path / "room.mcap"
    simulate_from_specs("room:3", TrajectorySpec("circle", radius=1.0, duration=4.0), elsewhere)
    other = run_log(elsewhere, tmp_path / "relse.mcap", prior_map=ra)
    assert other.localised_at is None and other.tracked > 0
    assert "not localised" in other.summary()
