"""``vsplam gtcheck``: the photometric fit recovers the simulator's exact relative motion, and a
reference whose local scale is wrong is flagged in the window where it is wrong."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import read_trajectory
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.sim.render import RenderConfig
from vsplam.datasets.sim.robot import Mount, pattern
from vsplam.datasets.sim.simulate import SimConfig, simulate
from vsplam.datasets.sim.world import Obstacle, World, demo_world
from vsplam.datasets.trajectory import Trajectory
from vsplam.tools.cli import main
from vsplam.tools.gtcheck import CheckConfig, check_ground_truth, textured_points

SMALL = CameraModel(320, 240, 250.0, 250.0, 159.5, 119.5)


@pytest.fixture(scope="module")
def depth_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    world = World(
        ((0.0, 0.0, 8.0, 6.0),), 2.8, True, (Obstacle("pillar", (4.0, 3.0), (0.4, 0.4)),), seed=2
    )
    full = pattern("circle", (4.0, 3.0), 2.0, 0.5).camera_trajectory(Mount())
    keep = full.t_ns <= full.t_ns[0] + 1_600_000_000
    traj = Trajectory(full.t_ns[keep], full.T_world_cam[keep])
    out = tmp_path_factory.mktemp("gtcheck") / "d.mcap"
    simulate(
        world,
        traj,
        out,
        camera=SMALL,
        config=SimConfig(fps=10, write_depth=True, image_format="png"),
    )
    return out


def _rescaled_after(traj: Trajectory, index: int, factor: float) -> Trajectory:
    """The trajectory with every step after pose ``index`` shortened by ``factor``."""
    T = traj.T_world_cam.copy()
    p = T[:, :3, 3]
    steps = np.diff(p, axis=0)
    steps[index:] *= factor
    T[1:, :3, 3] = p[0] + np.cumsum(steps, axis=0)
    return Trajectory(traj.t_ns, T)


def test_fit_recovers_exact_motion_and_flags_a_wrong_local_scale(depth_log: Path) -> None:
    with LogReader(depth_log) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    wrong = _rescaled_after(gt, 8, 0.8)  # the run's steps from frame 8 on are 20% short
    res = check_ground_truth(
        str(depth_log),
        runs={"wrong": {"map0": wrong}},
        config=CheckConfig(gap=2, window=8, length_starts=(0.75,)),
    )
    assert len(res.pairs) == 14
    assert sum(p.agree for p in res.pairs) >= 12  # the others are left out of the windows
    for p in (p for p in res.pairs if p.agree):  # exact images and depth: the true motion
        assert np.linalg.norm(p.t_photo - p.t_ref["gt"]) < 0.003  # of ~0.1 m
        assert p.residual_photo < 2.0 and p.residual_ref["gt"] < 2.0
    assert [w.start for w in res.windows] == [0, 8]
    for w in res.windows:
        assert abs(w.ratio["gt"] - 1.0) < 0.01
    s = res.run_scales["wrong"]
    first, second = (w.ratio["wrong"] for w in res.windows)
    assert abs(first - 1 / s) < 0.02  # the first window is only off by the run's global scale
    assert abs(second / first - 1 / 0.8) < 0.03  # the 20% short steps are seen
    assert res.windows[1].residual["wrong"] > 3 * res.windows[1].residual["gt"]


def test_cli_prints_windows_and_rejects_logs_without_depth(
    depth_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "fits.json"
    argv = ["gtcheck", str(depth_log), "--gap", "3", "--every", "6", "-o", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "3 frame pairs (gap 3)" in text and "local scale" in text and out.is_file()

    def no_nan(token: str) -> None:
        raise AssertionError(f"not strict JSON: {token}")

    doc = json.loads(out.read_text(), parse_constant=no_nan)
    assert [p["frame_a"] for p in doc["pairs"]] == [0, 6, 12]
    assert doc["overall"]["error_mm"]["gt"] < 3.0
    assert main(argv) == 2  # never overwrites without --overwrite
    assert "exists" in capsys.readouterr().err
    assert main(["gtcheck", str(depth_log), "--depth-offset", "1,2"]) == 2
    assert "X,Y,Z" in capsys.readouterr().err
    world = World(((0.0, 0.0, 8.0, 6.0),), 2.8, True, (), seed=1)
    plain = tmp_path / "plain.mcap"
    simulate(
        world,
        pattern("circle", (4.0, 3.0), 2.0, 0.5).camera_trajectory(Mount()),
        plain,
        camera=SMALL,
        config=SimConfig(fps=2),
    )
    with pytest.raises(InputError, match="no depth images"):
        check_ground_truth(str(plain))


@pytest.mark.slow  # 35 s: a rolling-shutter render at 640x480 with depth
def test_a_rolling_shutter_does_not_bias_the_fitted_lengths(tmp_path: Path) -> None:
    """The fit models a global shutter; two frames of a fast turn (0.8 rad/s) read out over a
    whole frame interval share their skew, so their relative motion is still measured (at
    640x480, as 7-Scenes; at 320x240 the lengths come out 1% short)."""
    full = pattern("circle", (4.0, 3.0), 1.5, 1.2).camera_trajectory(Mount())
    keep = full.t_ns <= full.t_ns[0] + 10**9
    log = tmp_path / "rs.mcap"
    render = RenderConfig(rolling_shutter=1.0, rolling_shutter_bands=13)
    simulate(
        demo_world(),
        Trajectory(full.t_ns[keep], full.T_world_cam[keep]),
        log,
        config=SimConfig(render=render, write_depth=True, image_format="png"),
    )
    res = check_ground_truth(str(log), config=CheckConfig(gap=3, every=6))
    assert all(p.agree for p in res.pairs)  # from 0.75 and 1.25 of the true length too
    # frame 0's upper rows fall before the trajectory starts and are rendered at its first pose
    pairs = [p for p in res.pairs if p.frame_a > 0]
    assert len(pairs) == 4
    fit = [float(np.linalg.norm(p.t_photo)) for p in pairs]
    ref = [float(np.linalg.norm(p.t_ref["gt"])) for p in pairs]
    np.testing.assert_allclose(fit, ref, rtol=0.01)
    assert abs(sum(fit) / sum(ref) - 1.0) < 0.005


def test_depth_is_looked_up_through_an_offset_depth_camera() -> None:
    """A tilted plane seen by a colour camera and by a depth camera 5 cm to its side, with
    other intrinsics: every textured colour pixel gets the plane's point on its own ray."""
    colour = CameraModel(320, 240, 260.0, 260.0, 160.0, 120.0)
    depth_cam = CameraModel(200, 150, 150.0, 150.0, 100.0, 75.0)
    b = np.array([0.05, -0.02, 0.01])  # colour centre in the depth frame
    n, c = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0]), 1.5  # n.X = c (depth)
    vv, uu = np.mgrid[0:150, 0:200]
    rays = np.c_[depth_cam.unproject(np.c_[uu.ravel(), vv.ravel()]), np.ones(uu.size)]
    depth = (c / (rays @ n)).reshape(150, 200)  # z of the plane along each depth ray
    gray = (np.random.default_rng(0).random((240, 320)) * 255).astype(np.float32)
    X, uv = textured_points(gray, depth, colour, depth_cam, CheckConfig(depth_offset=tuple(b)))
    assert len(X) > 1000
    np.testing.assert_allclose((X + b) @ n, c, atol=0.004)  # on the plane (nearest pixel)
    back, _ = colour.project(X)
    np.testing.assert_allclose(back, uv, atol=1e-9)  # on its own pixel's ray


def test_a_distorted_camera_gives_the_true_motion(tmp_path: Path) -> None:
    world = World(((0.0, 0.0, 8.0, 6.0),), 2.8, True, (), seed=4)
    full = pattern("circle", (4.0, 3.0), 2.0, 0.5).camera_trajectory(Mount())
    keep = full.t_ns <= full.t_ns[0] + 1_200_000_000
    cam = CameraModel(320, 240, 250.0, 250.0, 159.5, 119.5, "plumb_bob", (-0.25, 0.06, 0, 0, 0))
    log = tmp_path / "dist.mcap"
    simulate(
        world,
        Trajectory(full.t_ns[keep], full.T_world_cam[keep]),
        log,
        camera=cam,
        config=SimConfig(fps=10, write_depth=True, image_format="png"),
    )
    res = check_ground_truth(str(log), config=CheckConfig(gap=2, every=3, length_starts=(0.75,)))
    assert len(res.pairs) == 4 and all(p.agree for p in res.pairs)
    assert res.overall.error_mm["gt"] < 3.0
    assert abs(res.overall.ratio["gt"] - 1.0) < 0.01
