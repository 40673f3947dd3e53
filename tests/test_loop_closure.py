"""Loop closure: the Sim(3) pose graph on a drifted circle of keyframes whose truth is
known, and place recognition with verification in the frontend."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import with_calibration
from vsplam.backend.backend import GtsamBackend
from vsplam.backend.config import BAConfig, Intrinsics
from vsplam.backend.posegraph import covisibility_edges, from_gtsam, optimize_loop, to_gtsam
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import read_camera, read_trajectory
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
from vsplam.datasets.metrics import ate
from vsplam.datasets.poses import Sim3, make_transform
from vsplam.datasets.sim.robot import Mount, pattern
from vsplam.datasets.sim.simulate import SimConfig, simulate
from vsplam.datasets.sim.world import Surface, World, demo_world
from vsplam.datasets.trajectory import Trajectory
from vsplam.frontend.config import FrontendConfig, LoopConfig
from vsplam.frontend.geometry import plausible_loop
from vsplam.tools.run import run_log


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _drifted_circle(n: int = 24, drift: float = 0.2):
    """Keyframes on a circle of radius 2 m looking outwards (truth), and the same map as a
    monocular SLAM would have it after scale drift: each keyframe's step grows by
    ``drift / n`` over the previous, and its points with it. Each keyframe hosts 30 points
    in front of it, and sees its own and its two neighbours' points."""
    rng = np.random.default_rng(0)
    look = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]).T  # cam z = world x
    true_T, est_T, X_true, X_est, host = [], [], [], [], []
    est = make_transform(np.eye(3), np.zeros(3))
    prev_true = None
    scale = 1.0
    for i in range(n):
        a = 2 * np.pi * i / n
        T = make_transform(_rot_z(a) @ look, 2.0 * np.array([np.cos(a), np.sin(a), 0.0]))
        if prev_true is None:
            est = T.copy()
        else:
            rel = np.linalg.inv(prev_true) @ T
            rel[:3, 3] *= scale
            est = est @ rel
        scale *= 1.0 + drift / n
        Xc = np.column_stack(
            [rng.uniform(-1, 1, 30), rng.uniform(-0.5, 0.5, 30), rng.uniform(2, 4, 30)]
        )
        X_true.append(Xc @ T[:3, :3].T + T[:3, 3])
        s_local = scale / (1.0 + drift / n)
        X_est.append((s_local * Xc) @ est[:3, :3].T + est[:3, 3])
        host += [i] * 30
        true_T.append(T)
        est_T.append(est.copy())
        prev_true = T
    pids = np.arange(30 * n)
    obs_p, obs_k = [], []
    for k in range(n):
        for j in (k - 1, k, k + 1):
            if 0 <= j < n:
                obs_p.append(pids[np.array(host) == j])
                obs_k.append(np.full(30, k))
    obs_p, obs_k = np.concatenate(obs_p), np.concatenate(obs_k)
    snap = MapSnapshot(
        0,
        CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0),
        Keyframes(np.arange(n), np.arange(n), np.stack(est_T), np.zeros(n, np.int64)),
        MapPoints(
            pids,
            np.concatenate(X_est),
            np.array(host),
            np.zeros(len(pids), np.int64),
            np.zeros((len(pids), 2)),
        ),
        Observations(obs_p, obs_k, np.zeros((len(obs_p), 2)), np.zeros(len(obs_p), np.int64)),
    )
    return snap, np.stack(true_T), np.concatenate(X_true)


def test_similarity3_conversion_round_trips() -> None:
    S = Sim3(1.7, _rot_z(0.4), np.array([0.3, -1.0, 2.0]))
    back = from_gtsam(to_gtsam(S))
    assert back.s == pytest.approx(S.s)
    np.testing.assert_allclose(back.R, S.R, atol=1e-12)
    np.testing.assert_allclose(back.t, S.t, atol=1e-12)
    p = np.array([0.5, 0.2, -0.1])
    np.testing.assert_allclose(to_gtsam(S).transformFrom(p), S.apply(p[None])[0], atol=1e-12)


def test_the_pose_graph_removes_scale_drift_around_a_loop() -> None:
    """24 keyframes around a 2 m circle with 20% scale drift: the last keyframe's position
    is 44 cm off. The loop between the last and the first, with the
    true similarity between where the map has the last keyframe and where it is, spreads the
    error over the loop: every keyframe ends within 11 cm of the truth (measured 9.8 cm;
    the drifted map's relative poses, taken at scale 1, are what keeps it from zero, and
    the global BA after the pose graph removes the rest) and the points with them."""
    snap, true_T, X_true = _drifted_circle()
    n = len(true_T)
    est = snap.keyframes.T_world_cam
    # the loop: keyframe n-1 seen from keyframe 0's map; the similarity that takes the
    # drifted map near n-1 to the true one (keyframe 0 is at its true pose)
    s = 1.0 / (1.0 + 0.2 / n) ** (n - 1)
    R = true_T[-1][:3, :3] @ est[-1][:3, :3].T
    S = Sim3(s, R, true_T[-1][:3, 3] - s * R @ est[-1][:3, 3])
    before = np.linalg.norm(est[:, :3, 3] - true_T[:, :3, 3], axis=1)
    res = optimize_loop(snap, 0, n - 1, S)
    after = np.linalg.norm(res.T_world_cam[:, :3, 3] - true_T[:, :3, 3], axis=1)
    assert before.max() > 0.4
    assert after.max() < 0.11, after
    assert res.final_error < 0.05 * res.initial_error
    err_before = np.linalg.norm(snap.points.xyz_world - X_true, axis=1).mean()
    err_after = np.linalg.norm(res.xyz_world - X_true, axis=1).mean()
    assert err_after < 0.3 * err_before, (err_before, err_after)
    assert res.scales[-1] == pytest.approx(s, rel=0.03)  # the loop keyframe's map shrinks


def test_covisibility_edges_connect_consecutive_keyframes() -> None:
    snap, _, _ = _drifted_circle(n=6)
    edges = covisibility_edges(snap, min_shared=20)
    assert {(i, i + 1) for i in range(5)} <= set(edges)
    assert (0, 2) in edges  # keyframes 0 and 2 both see keyframe 1's points
    assert (0, 3) not in edges


@pytest.mark.slow
def test_a_drive_around_the_room_closes_its_loop(tmp_path) -> None:
    """The demo room's circle (radius 1.8 m, 0.3 m/s) driven 1.1 times, with a focal length
    4% off and not refined: the map's scale drifts around the lap (by a factor of about 2),
    and back at the start the tracker does not find the first keyframes' points. With loop
    closure the keyframe there finds them, the pose graph and a global BA correct the
    segment, and the rest of the drive is tracked in the first lap's map.
    Measured (ATE after a Sim(3) alignment): 1 loop, 40 keyframes, ATE 21.0 cm refined
    (40.7 cm online); without loop closure 0 loops, 43 keyframes, 43.6 cm (43.7 cm)."""
    world = demo_world()
    traj = pattern("circle", (4.0, 3.0), 1.8, 0.3, laps=2).camera_trajectory(Mount())
    keep = traj.t_ns <= 42 * 10**9
    src = tmp_path / "sim.mcap"
    simulate(world, Trajectory(traj.t_ns[keep], traj.T_world_cam[keep]), src, config=SimConfig())
    with LogReader(src) as r:
        cam = read_camera(r)
        gt = read_trajectory(r, topics.GT_POSE)
    off = tmp_path / "off.mcap"
    with_calibration(src, off, replace(cam, fx=1.04 * cam.fx, fy=1.04 * cam.fy))
    fixed = BAConfig(refine_intrinsics=Intrinsics.NONE)
    results = {}
    for enabled in (True, False):
        out = tmp_path / f"loop_{enabled}.mcap"
        config = FrontendConfig(loop=LoopConfig(enabled=enabled))
        report = run_log(off, out, config=config, backend=GtsamBackend(fixed))
        with LogReader(out) as r:
            est = read_trajectory(r, topics.SLAM_POSE_REFINED)
            events = [m.message.events for m in r.messages([topics.SLAM_TRACKING])]
        closed = sum("loop_closed" in e for e in events)
        results[enabled] = (report, closed, ate(est, gt, "sim3").rmse)
    (on, closed_on, ate_on), (off_, closed_off, ate_off) = results[True], results[False]
    assert on.loops == closed_on == 1 and off_.loops == closed_off == 0
    assert on.segments == 1 and on.tracked > 0.95 * on.frames
    assert ate_on < 0.6 * ate_off, (ate_on, ate_off)
    assert on.keyframes < off_.keyframes  # the second lap is tracked in the first lap's map


def test_a_correction_drift_cannot_explain_is_not_a_loop() -> None:
    c = np.array([1.0, 2.0, 0.5])
    drift = Sim3(1.2, _rot_z(np.radians(5)), np.array([0.1, -0.2, 0.0]))
    half_turn = Sim3(1.0, _rot_z(np.pi), 2 * c * np.array([1, 1, 0]))
    bounds = (20.0, 0.25, 3.0)
    assert plausible_loop(drift, c, 10.0, *bounds) is None
    assert "turns" in plausible_loop(half_turn, c, 10.0, *bounds)
    assert "moves" in plausible_loop(drift, c, 1.0, *bounds)  # 0.4 m after 1 m of travel
    assert "scales" in plausible_loop(Sim3(0.2, np.eye(3), (1 - 0.2) * c), c, 10.0, *bounds)


@pytest.mark.slow
def test_a_symmetric_room_does_not_close_a_false_loop(tmp_path) -> None:
    """An empty 8 x 6 m room whose two end walls carry the same poster, each the other
    turned half round about the room's centre: half way round a circle about the centre,
    the camera sees the second poster as it saw the first at the start. That place passes
    the place recognition and the RANSAC (the trap is real: with the plausibility bounds
    off, two loops close, the map breaks and map 0's ATE is 142 cm); with them, the
    half-turn corrections are rejected and the run stays accurate (measured: no loop, one
    segment, ATE 0.53 cm)."""
    poster = dict(texture_seed=77)
    world = World(
        ((0.0, 0.0, 8.0, 6.0),),
        2.8,
        True,
        seed=3,
        kind="room",
        extra_surfaces=(
            Surface("poster_a", (0.01, 0.5, 0.0), (0.0, 5.0, 0.0), (0.0, 0.0, 2.8), **poster),
            Surface("poster_b", (7.99, 5.5, 0.0), (0.0, -5.0, 0.0), (0.0, 0.0, 2.8), **poster),
        ),
    )
    traj = pattern("circle", (4.0, 3.0), 1.8, 0.3).camera_trajectory(Mount())
    keep = traj.t_ns <= 30 * 10**9
    src = tmp_path / "sym.mcap"
    simulate(world, Trajectory(traj.t_ns[keep], traj.T_world_cam[keep]), src, config=SimConfig())
    with LogReader(src) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    off = LoopConfig(max_rotation_deg=180.0, max_shift_fraction=1e9, max_scale_change=1e9)
    found = {}
    for name, loop in (("bounded", LoopConfig()), ("unbounded", off)):
        out = tmp_path / f"{name}.mcap"
        report = run_log(src, out, config=FrontendConfig(loop=loop))
        with LogReader(out) as r:
            est = read_trajectory(r, topics.SLAM_POSE_REFINED)
        found[name] = (report, ate(est, gt, "sim3").rmse)
    (bounded, ate_bounded), (unbounded, _) = found["bounded"], found["unbounded"]
    assert unbounded.loops > 0  # the trap: without the bounds a false loop is taken
    assert bounded.loops == 0 and bounded.segments == 1
    assert ate_bounded < 0.01, ate_bounded
