"""The first-order rolling-shutter model against the exact row-by-row projection, and the
patch warp's independence of where a point projects in its source keyframe."""

from __future__ import annotations

import numpy as np
import pytest

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import image_topic, iter_images, read_trajectory
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.metrics import ate
from vsplam.datasets.poses import invert_transform, make_transform
from vsplam.datasets.sim.render import RenderConfig
from vsplam.datasets.sim.robot import Mount, pattern
from vsplam.datasets.sim.simulate import SimConfig, simulate
from vsplam.datasets.sim.world import demo_world
from vsplam.datasets.trajectory import Trajectory
from vsplam.frontend import motion
from vsplam.frontend import rolling_shutter as rs
from vsplam.frontend.config import FrontendConfig
from vsplam.frontend.geometry import patch_warps, project_points
from vsplam.frontend.pose import PoseSolver
from vsplam.tools.run import run_log

CAM = CameraModel(640, 480, 525.0, 525.0, 320.0, 240.0)
# A hand-held camera's motion per frame (30 Hz): 1.6 deg about a tilted axis, 1.5 cm.
TWIST = np.array([0.008, 0.025, 0.004, 0.012, -0.004, 0.008])


def _scene(seed: int = 0, n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    """A pose T_cw and points X (n, 3) 1-4 m in front of it, spread over the image."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([20, 20], [620, 460], (n, 2))
    z = rng.uniform(1.0, 4.0, n)
    Xc = np.c_[CAM.unproject(uv) * z[:, None], z]
    T_cw = make_transform(np.eye(3), np.array([0.1, -0.05, 0.2]))
    return T_cw, (Xc - T_cw[:3, 3]) @ T_cw[:3, :3]


def _exact_raw(T_cw: np.ndarray, X: np.ndarray, twist: np.ndarray, readout: float) -> np.ndarray:
    """Where each point is imaged when row v is read at readout * (v - mid) / H frames:
    the fixed point of v -> row of the projection from the pose at that row's time."""
    uv, _ = project_points(CAM, T_cw, X)
    for _ in range(20):
        s = rs.row_offset(CAM, uv[:, 1], readout)
        uv = np.stack(
            [
                project_points(CAM, motion.apply(si * twist, T_cw), x[None])[0][0]
                for si, x in zip(s, X, strict=True)
            ]
        )
    return uv


def test_to_raw_inverts_to_global() -> None:
    rng = np.random.default_rng(1)
    uv = rng.uniform([0, 0], [640, 480], (50, 2))
    flow = rng.normal(0, 15, (50, 2))
    for readout in (0.9, 0.3, -0.6):
        back = rs.to_global(CAM, rs.to_raw(CAM, uv, flow, readout), flow, readout)
        np.testing.assert_allclose(back, uv, atol=1e-9)
    assert rs.to_raw(CAM, uv, flow, 0.0) is uv


def test_first_order_model_matches_the_exact_rolling_shutter() -> None:
    T_cw, X = _scene()
    readout = 0.8
    exact = _exact_raw(T_cw, X, TWIST, readout)
    gs, _ = project_points(CAM, T_cw, X)
    flow = rs.image_flow(CAM, T_cw, TWIST, X)
    model = rs.to_raw(CAM, gs, flow, readout)
    assert np.median(np.linalg.norm(exact - gs, axis=1)) > 2.0  # the effect is pixels ...
    err = np.linalg.norm(model - exact, axis=1)  # ... the model's (linear in time) is not
    assert np.median(err) < 0.03 and np.max(err) < 0.2


def test_global_shutter_positions_give_the_frames_pose() -> None:
    """A pose refined from rolling-shutter measurements is off by millimetres and a tenth
    of a degree; from their global-shutter positions it is exact."""
    T_cw, X = _scene(2)
    raw = _exact_raw(T_cw, X, TWIST, 0.8)
    solver = PoseSolver(CAM, 2.0, 30, 0)
    start = motion.apply(0.3 * TWIST, T_cw)

    def error(T: np.ndarray) -> tuple[float, float]:
        D = T @ invert_transform(T_cw)
        return float(np.linalg.norm(invert_transform(D)[:3, 3])), motion.angle_deg(T, T_cw)

    t_raw, a_raw = error(solver.refine(start, raw, X))
    corrected = rs.to_global(CAM, raw, rs.image_flow(CAM, start, TWIST, X), 0.8)
    t_gs, a_gs = error(solver.refine(start, corrected, X))
    assert t_raw > 0.003 and a_raw > 0.05
    assert t_gs < 0.1 * t_raw and a_gs < 0.1 * a_raw


def test_patch_warp_ignores_where_the_point_projects_in_its_source() -> None:
    """J maps source-pixel displacements on the fronto-parallel plane at the point's depth;
    a point a few pixels off its source pixel's ray (after BA, or at a rolling shutter's
    global-shutter position) must not add that offset to J."""
    T_sw = np.eye(4)[None]
    T_cw = make_transform(
        motion.apply(np.array([0.02, -0.05, 0.03, 0, 0, 0]), np.eye(4))[:3, :3],
        np.array([0.08, 0.01, -0.1]),
    )
    src_uv = np.array([[250.0, 190.0]])
    z = 2.0
    on_ray = np.c_[CAM.unproject(src_uv) * z, [[z]]]
    off_ray = np.c_[CAM.unproject(src_uv + np.array([3.0, -2.0])) * z, [[z]]]
    J_on = patch_warps(CAM, T_cw, T_sw, on_ray, src_uv)
    J_off = patch_warps(CAM, T_cw, T_sw, off_ray, src_uv)
    np.testing.assert_allclose(J_off, J_on, atol=1e-9)

    # against central differences of the plane's mapping source pixel -> current pixel
    def to_current(uv: np.ndarray) -> np.ndarray:
        P = np.c_[CAM.unproject(uv) * z, np.full((len(uv), 1), z)]
        return project_points(CAM, T_cw, P)[0]

    h = 0.5
    num = np.stack(
        [
            (to_current(src_uv + np.array([h, 0])) - to_current(src_uv - np.array([h, 0])))[0]
            / (2 * h),
            (to_current(src_uv + np.array([0, h])) - to_current(src_uv - np.array([0, h])))[0]
            / (2 * h),
        ],
        axis=1,
    )
    np.testing.assert_allclose(J_on[0], num, atol=0.01)
    assert abs(np.linalg.det(J_on[0]) - 1.0) > 0.02  # a real warp, not the identity


@pytest.fixture(scope="module")
def fast_turn(tmp_path_factory) -> dict:
    """A ground robot turning fast (1.2 m/s on a 1.5 m circle: 0.8 rad/s, about 13 px of
    image motion per frame), recorded with a rolling shutter (readout 1.0) and a global one."""
    tmp = tmp_path_factory.mktemp("rolling")
    traj = pattern("circle", (4.0, 3.0), 1.5, 1.2).camera_trajectory(Mount())
    keep = traj.t_ns <= 6 * 10**9
    traj = Trajectory(traj.t_ns[keep], traj.T_world_cam[keep])
    logs = {}
    for name, readout in (("rolling", 1.0), ("global", 0.0)):
        cfg = SimConfig(render=RenderConfig(rolling_shutter=readout, rolling_shutter_bands=13))
        logs[name] = tmp / f"{name}.mcap"
        simulate(demo_world(), traj, logs[name], config=cfg)
    return {"tmp": tmp, **logs}


def _ate(src, out, readout: float) -> float:
    cfg = FrontendConfig()
    run_log(src, out, config=cfg.with_rolling_shutter(readout))
    with LogReader(out) as r:
        est = read_trajectory(r, topics.SLAM_POSE_REFINED)
    with LogReader(src) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    return ate(est, gt).rmse


@pytest.mark.slow
def test_rolling_shutter_frames_rows_at_their_own_times(fast_turn) -> None:
    """The middle rows of a rolling-shutter frame are those of the global-shutter frame at
    the same time; the top and bottom rows are not."""
    imgs = {}
    for name in ("rolling", "global"):
        with LogReader(fast_turn[name]) as r:
            frames = list(iter_images(r, image_topic(r)))
        imgs[name] = frames[30].decode(gray=True).astype(float)
    d = np.abs(imgs["rolling"] - imgs["global"])
    assert d[225:255].mean() < 2.0
    assert d[:40].mean() > 4 * d[225:255].mean() and d[-40:].mean() > 4 * d[225:255].mean()


@pytest.mark.slow
def test_rolling_shutter_model_removes_most_of_its_error(fast_turn) -> None:
    """Tracked as a global shutter, the rolling-shutter log has a clearly larger ATE than
    with the sensor's readout modelled, which removes most of the excess over the
    global-shutter log of the same drive (measured: 2.0 cm as global shutter, 1.1 cm with
    the model, 0.55 cm for the global-shutter log: 62% of the excess removed). The
    first-order model and the simulator's 13 bands of rows leave the rest."""
    tmp = fast_turn["tmp"]
    as_global = _ate(fast_turn["rolling"], tmp / "rg.mcap", 0.0)
    modelled = _ate(fast_turn["rolling"], tmp / "rr.mcap", 1.0)
    reference = _ate(fast_turn["global"], tmp / "gg.mcap", 0.0)
    assert modelled < 0.8 * as_global
    assert (as_global - modelled) > 0.5 * (as_global - reference)
    # 4.0 cm when coarse-level measurements were off by the pyramid's pixel convention
    assert reference < 0.015


def test_readouts_out_of_range_are_clear_errors() -> None:
    from vsplam.datasets.errors import ConfigError, InputError
    from vsplam.frontend.config import TrackingConfig

    with pytest.raises(ConfigError, match="rolling_shutter"):
        TrackingConfig(rolling_shutter=1.5)
    with pytest.raises(InputError, match="rolling-shutter"):
        SimConfig(render=RenderConfig(rolling_shutter=float("nan")))
    with pytest.raises(InputError, match="bands"):
        SimConfig(render=RenderConfig(rolling_shutter=0.5, rolling_shutter_bands=0))
