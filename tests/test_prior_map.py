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


def test_merge_segment_moves_a_segment_by_its_sim3() -> None:
    from vsplam.datasets.camera import CameraModel
    from vsplam.datasets.poses import Sim3, make_transform
    from vsplam.frontend.mapstate import KeyframeData, MapState

    m = MapState(CameraModel(64, 48, 50.0, 50.0, 32.0, 24.0))
    for seg in (0, 1):
        m.keyframes[seg] = KeyframeData(
            seg, seg, make_transform(np.eye(3), [seg, 0, 0]), [], np.zeros(1), seg
        )
        m.add_points(np.array([[seg, 1.0, 2.0]]), seg, np.zeros(1, np.int64), np.zeros((1, 2)), seg)
    c, s = np.cos(0.3), np.sin(0.3)
    S = Sim3(2.0, np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), np.array([0.5, 0.0, 1.0]))
    m.merge_segment(1, 0, S)
    assert {k.segment for k in m.keyframes.values()} == {0}
    np.testing.assert_allclose(
        m.keyframes[1].T_world_cam[:3, 3], S.apply(np.array([[1.0, 0, 0]]))[0]
    )
    np.testing.assert_allclose(m.keyframes[1].T_world_cam[:3, :3], S.R)
    np.testing.assert_allclose(m.xyz[1], S.apply(np.array([[1.0, 1.0, 2.0]]))[0])
    np.testing.assert_allclose(m.xyz[0], [0.0, 1.0, 2.0])  # the older segment stays
    assert list(m.live_ids(0)) == [0, 1]


@pytest.mark.slow
@pytest.mark.parametrize("lag", [0, 3])
def test_a_new_segment_is_joined_to_the_old_one_where_it_sees_its_place(
    tmp_path: Path, lag: int
) -> None:
    """A camera sliding sideways along the room and back, covered for 0.5 s on the way back
    (and a tracker that starts a new map after 5 lost frames): the new map initialises
    after the cover, relocalises in the old one where the views meet again and is joined
    to it. Measured: lost at frame 150, new map 155, initialised 180, joined at 195; every
    refined pose in map0, ATE 0.05 cm. The same with the BAs beside tracking
    (``mapping.ba_lag_frames``: their updates land before the new map and the merge)."""
    import cv2

    from vsplam.datasets.log import messages
    from vsplam.datasets.log.writer import LogWriter
    from vsplam.datasets.sim.robot import Mount, RobotPath
    from vsplam.datasets.sim.simulate import SimConfig, simulate
    from vsplam.datasets.sim.world import demo_world
    from vsplam.frontend.config import FrontendConfig

    t = np.arange(0, 8.0, 0.01)
    x = np.where(t < 4, 2.5 + 0.3 * t, 3.7 - 0.3 * (t - 4))
    path = RobotPath(
        (t * 1e9).astype(np.int64), np.c_[x, np.full_like(x, 3.0)], np.full_like(x, np.pi / 2)
    )
    clear, covered = tmp_path / "clear.mcap", tmp_path / "covered.mcap"
    simulate(demo_world(), path.camera_trajectory(Mount()), clear, config=SimConfig())
    black = cv2.imencode(".png", np.zeros((480, 640), np.uint8))[1].tobytes()
    with LogReader(clear) as r, LogWriter(covered, metadata=dict(r.metadata)) as w:
        for topic in r.topics():
            w.register_channel(topic, *r.channel_schema(topic))
        for m in r.messages():
            if m.topic == topics.IMAGE and 5.0e9 <= m.log_time_ns < 5.5e9:
                w.write(
                    m.topic,
                    messages.compressed_image_msg(m.log_time_ns, black, "png"),
                    m.log_time_ns,
                )
            else:
                w.write_raw(m.topic, bytes(m.data), m.log_time_ns)
    cfg = FrontendConfig.from_dict(
        {"reloc": {"max_reloc_frames": 5}, "mapping": {"ba_lag_frames": lag}}
    )
    out = tmp_path / "run.mcap"
    report = run_log(covered, out, config=cfg)
    assert report.segments == 2 and report.merges == 1
    with LogReader(out) as r:
        events = [e for m in r.messages([topics.SLAM_TRACKING]) for e in m.message.events]
        frames = {m.message.frame_id for m in r.messages([topics.SLAM_POSE_REFINED])}
        refined = read_trajectory(r, topics.SLAM_POSE_REFINED)
    assert events.count("new_map") == 1 and events.count("merged") == 1
    assert frames == {f"{topics.MAP_FRAME}0"}  # one trajectory in the old map's frame
    with LogReader(clear) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    assert len(refined.t_ns) >= 180 and ate(refined, gt).rmse < 0.01
