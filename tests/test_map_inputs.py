"""Planning inputs from a run's map (planning/map_inputs.py, planning/viewpoints.py).

The scene has a known answer: map points are the simulator's rendered depth from keyframes on
a circle around a pillar in a room (exact geometry, 5 mm noise), moved into a "map" frame by a
known similarity (scale 1/2.5, a tilt and a yaw), and written as a run's output log.
"""

from __future__ import annotations

import itertools
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
from vsplam.datasets.poses import Sim3
from vsplam.datasets.sim.render import RenderConfig, Renderer
from vsplam.datasets.sim.world import FORMAT, Obstacle, World
from vsplam.planning.flatness import PathConfig
from vsplam.planning.limits import RobotLimits, TrackerBudget
from vsplam.planning.map_inputs import (
    GridConfig,
    camera_pose_ground,
    depth_stats,
    fit_camera_plane,
    ground_frame_from_gt,
    ground_frame_from_height,
    load_run_map,
    map_inputs,
    occupancy_grid,
    plan_path_on_grid,
    well_observed,
)
from vsplam.planning.viewpoints import distance_band, find_viewpoints
from vsplam.planning.world_inputs import clearance, median_depth

WORLD = World(
    ((0.0, 0.0, 8.0, 6.0),),
    2.8,
    False,
    (Obstacle("pillar", (4.0, 3.0), (0.6, 0.6), 0.0, 2.8),),
    seed=5,
)
HEIGHT, PITCH = 0.6, 0.15
CAMERA = CameraModel(200, 150, 110.0, 110.0, 99.5, 74.5)
ROBOT_RADIUS = 0.25


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


# map -> world: the answer the inputs must recover
S_TRUE = Sim3(2.5, _rot(np.array([0.3, -1.0, 0.2]), 0.7), np.array([1.0, -2.0, 0.5]))


def _world_poses() -> tuple[np.ndarray, np.ndarray]:
    """(K,) times and (K, 4, 4) T_world_cam on a circle around the pillar: every other
    keyframe faces the pillar, the others look along the circle (at the walls)."""
    T, t = [], []
    for k, a in enumerate(np.linspace(0, 2 * np.pi, 24, endpoint=False)):
        x, y = 4.0 + 1.8 * math.cos(a), 3.0 + 1.8 * math.sin(a)
        theta = a + math.pi if k % 2 == 0 else a + math.pi / 2
        T.append(camera_pose_ground(x, y, theta, HEIGHT, PITCH))
        t.append(1_000_000_000 + k * 200_000_000)
    return np.array(t, np.int64), np.array(T)


@cache
def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns, T_world_cam, points_world (N, 3), source keyframe index (N,))."""
    t, T = _world_poses()
    renderer = Renderer(WORLD, CAMERA, RenderConfig())
    rng = np.random.default_rng(1)
    v, u = np.mgrid[2 : CAMERA.height : 6, 2 : CAMERA.width : 6]
    uv = np.c_[u.ravel(), v.ravel()].astype(float)
    pts, src = [], []
    for k, Tk in enumerate(T):
        depth = renderer.render(Tk).depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
        ok = depth > 0
        Pc = CAMERA.unproject_depth(uv[ok], depth[ok])
        pts.append(Pc @ Tk[:3, :3].T + Tk[:3, 3])
        src.append(np.full(ok.sum(), k))
    P = np.concatenate(pts)
    P = P + rng.normal(0, 0.005, P.shape)
    return t, T, P, np.concatenate(src)


def _snapshot(keep: np.ndarray | None = None) -> MapSnapshot:
    t, T, P, src = _scene()
    keep = np.ones(len(P), bool) if keep is None else keep
    inv = S_TRUE.inverse()
    P_map, src = inv.apply(P[keep]), src[keep]
    n = len(P_map)
    ids = np.arange(n)
    # every point is observed by its source keyframe and its two neighbours
    obs_pt = np.repeat(ids, 3)
    obs_kf = (np.repeat(src, 3) + np.tile([0, 1, 2], n)) % len(T)
    return MapSnapshot(
        int(t[-1]),
        CAMERA,
        Keyframes(np.arange(len(T)), t, inv.apply_to_poses(T), np.zeros(len(T))),
        MapPoints(ids, P_map, src, np.zeros(n), np.zeros((n, 2))),
        Observations(obs_pt, obs_kf, np.zeros((3 * n, 2)), np.zeros(3 * n)),
    ).check()


def _write_sim_log(path: Path) -> Path:
    t, T, _, _ = _scene()
    with LogWriter(path, metadata={topics.METADATA_SOURCE: {"kind": "sim"}}) as w:
        w.write(
            topics.SIM_WORLD_DESCRIPTION,
            schemas.WorldDescription(timestamp_ns=int(t[0]), format=FORMAT, yaml=WORLD.to_yaml()),
            int(t[0]),
        )
        for tk, Tk in zip(t, T, strict=True):
            w.write(
                topics.GT_POSE, messages.pose_in_frame(int(tk), Tk, topics.WORLD_FRAME), int(tk)
            )
    return path


def _write_run_log(
    path: Path,
    snap: MapSnapshot,
    source: Path | None = None,
    tracking: dict | None = None,
    fps: float = 30.0,
) -> Path:
    """A run output as `vsplam run` writes it, as far as planning reads it: the resolved
    config, the calibration, one /slam/tracking message per frame and the map snapshot."""
    from vsplam.frontend.config import FrontendConfig

    config = FrontendConfig.from_dict({"tracking": tracking or {}})
    meta = {
        topics.METADATA_SOURCE: {"kind": "run", "input": str(source or "missing.mcap")},
        topics.METADATA_CONFIG: {"yaml": config.to_yaml()},
    }
    with LogWriter(path, metadata=meta) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(snap.camera, 0), 0)
        for i in range(31):
            t = round(i * 1e9 / fps)
            w.write(topics.SLAM_TRACKING, schemas.TrackingStats(timestamp_ns=t), t)
        w.write(topics.SLAM_MAP_SNAPSHOT, messages.map_snapshot_msg(snap), snap.t_ns)
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("runmap")
    sim = _write_sim_log(d / "sim.mcap")
    return _write_run_log(d / "run.mcap", _snapshot(), sim), sim


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def test_plane_and_scale_from_the_camera_height(logs) -> None:
    run = load_run_map(logs[0])
    g = ground_frame_from_height(run, HEIGHT)
    assert g.method == "camera_height" and not g.plane.collinear
    up_world = S_TRUE.R @ g.plane.normal
    assert _angle_deg(up_world, np.array([0.0, 0.0, 1.0])) < 0.2
    assert g.scale == pytest.approx(S_TRUE.s, rel=0.02)
    assert g.camera_pitch_rad == pytest.approx(PITCH, abs=0.005)
    # the ground frame is the world up to a yaw and a shift in the floor plane
    P = g.to_ground(run.snapshot.points.xyz_world)
    _, _, Pw, _ = _scene()
    assert np.allclose(P[:, 2], Pw[:, 2], atol=0.03)
    assert np.median(np.abs(P[Pw[:, 2] < 0.01, 2])) < 0.01
    # a wrong height scales the map by the same factor
    assert ground_frame_from_height(run, 2 * HEIGHT).scale == pytest.approx(2 * g.scale)


def test_ground_truth_alignment_gives_the_world_frame(logs) -> None:
    run = load_run_map(logs[0], logs[1])
    assert run.gt is not None and run.gt_world_is_floor
    g = ground_frame_from_gt(run)
    assert g.method == "ground_truth"
    assert g.scale == pytest.approx(S_TRUE.s, rel=1e-6)
    _, _, Pw, _ = _scene()
    assert np.abs(g.to_ground(run.snapshot.points.xyz_world) - Pw).max() < 1e-6
    assert g.camera_height_m == pytest.approx(HEIGHT, abs=1e-6)


def test_collinear_keyframes_take_the_normal_from_the_cameras() -> None:
    T = np.array([camera_pose_ground(x, 1.0, 0.0, HEIGHT, 0.1) for x in np.linspace(0, 3, 10)])
    R = _rot(np.array([1.0, 2.0, 0.5]), 0.4)
    fit = fit_camera_plane(Sim3(1.0, R, np.zeros(3)).apply_to_poses(T))
    assert fit.collinear
    assert _angle_deg(R.T @ fit.normal, np.array([0.0, 0.0, 1.0])) < 1e-6


def test_occupancy_of_the_pillar_and_the_walls(logs) -> None:
    mi = map_inputs(load_run_map(logs[0], logs[1]), ROBOT_RADIUS)
    g = mi.grid
    c = g.cell_centres().reshape(-1, 2)
    # true footprint: the cells the (axis-aligned) pillar overlaps; the grid's: occupied or
    # enclosed cells near it
    half = 0.3 + 0.5 * g.resolution
    pillar = (np.abs(c[:, 0] - 4.0) < half) & (np.abs(c[:, 1] - 3.0) < half)
    near_pillar = np.hypot(c[:, 0] - 4.0, c[:, 1] - 3.0) < 1.0
    blocked = (g.occupied | g.enclosed).ravel() & near_pillar
    iou = (blocked & pillar).sum() / (blocked | pillar).sum()
    assert iou > 0.8, iou
    assert g.enclosed.ravel()[np.argmin(np.hypot(c[:, 0] - 4.0, c[:, 1] - 3.0))]
    # nothing occupied away from the true surfaces (the floor is not an obstacle)
    far = WORLD.inside_free_space(c, 0.2) & World(WORLD.rooms).inside_free_space(c, 0.2)
    assert not g.occupied.ravel()[far].any()
    # walls seen by the cameras are there: most wall cells inside the known region
    wall = ~World(WORLD.rooms).inside_free_space(c, 0.1) & World(WORLD.rooms).inside_free_space(
        c, -0.1
    )
    wall &= g.known.ravel()
    assert (g.clearance.ravel()[wall] <= g.resolution).mean() > 0.8
    # free-space queries
    assert g.inside_free_space(np.array([[4.0, 1.2]]))[0]  # on the camera circle
    assert not g.inside_free_space(np.array([[4.0, 3.0], [4.45, 3.0]])).any()  # pillar, too close
    assert not g.on_map(np.array([[40.0, 3.0]]))[0]
    q = np.array([[4.0, 1.2], [3.0, 3.0], [5.0, 4.0]])
    err = g.clearance_at(q) - clearance(WORLD, q)  # conservative, within the cell quantisation
    assert (err <= 0.5 * g.resolution).all() and (err >= -1.6 * g.resolution).all(), err


def test_min_points_per_cell_drops_isolated_points(logs) -> None:
    run = load_run_map(logs[0], logs[1])
    strict = map_inputs(run, ROBOT_RADIUS, config=GridConfig(min_points=10**6))
    assert not strict.grid.occupied.any()
    assert strict.grid.inside_free_space(np.array([[4.0, 3.0]]))[0]  # nothing seen: free


def test_depth_query_matches_the_simulator(logs) -> None:
    mi = map_inputs(load_run_map(logs[0], logs[1]), ROBOT_RADIUS)
    hfov = 2 * math.atan(CAMERA.width / 2 / CAMERA.fx)  # the ray cast over the same view
    rel = []
    for x, y, th in [(2.3, 3.0, 0.0), (4.0, 1.2, 1.0), (5.7, 3.2, 2.5), (4.1, 4.8, -2.0),
                     (2.5, 2.0, -0.5), (5.5, 4.5, 0.3)]:  # fmt: skip
        d = mi.depth((x, y, th), structure_only=True)
        assert d.count > 50 and d.min <= d.median
        rel.append(d.median / median_depth(WORLD, x, y, th, hfov) - 1)
    assert np.median(np.abs(rel)) < 0.12, rel
    assert np.max(np.abs(rel)) < 0.3, rel
    # facing the pillar from 1 m: the nearest structure is the pillar's face at ~0.7 m
    d = mi.depth((2.7, 3.0, 0.0), structure_only=True)
    assert d.min == pytest.approx(1.0, abs=0.1)
    # facing away from every point: nothing seen
    none = depth_stats(np.array([[0.0, 0.0, 1.0]]), CAMERA, (5.0, 0.0, 0.0), HEIGHT, PITCH)
    assert none.count == 0 and math.isinf(none.median)


def test_viewpoints_are_close_to_structure_and_face_it(logs) -> None:
    mi = map_inputs(load_run_map(logs[0], logs[1]), ROBOT_RADIUS)
    budget, robot = TrackerBudget(10.0, 30.0, CAMERA.fx), RobotLimits()
    near, far = distance_band(budget, robot, ROBOT_RADIUS, mi.grid.resolution)
    assert near < far
    views = find_viewpoints(mi, budget, robot)
    assert len(views) >= 5
    counts = [v.depth.count for v in views]
    assert counts == sorted(counts, reverse=True)
    xy = np.array([[v.x, v.y] for v in views])
    assert mi.grid.inside_free_space(xy).all()
    c = WORLD.obstacle_polygons()[0].mean(axis=0)
    for v in views:
        assert near - 1e-6 <= v.distance_m <= far + 1e-6
        # the true structure straight ahead is within the band (walls or the pillar)
        ahead = np.array([v.x, v.y]) + np.outer(
            np.linspace(0, far + 0.3, 40), [math.cos(v.theta), math.sin(v.theta)]
        )
        assert not WORLD.inside_free_space(ahead, 0.0).all()
        # turned around, the camera sees farther structure
        back = mi.depth((v.x, v.y, v.theta + math.pi), structure_only=True)
        assert back.count == 0 or back.min > v.depth.min
    assert any(math.hypot(v.x - c[0], v.y - c[1]) < 1.2 for v in views)  # one faces the pillar


def test_flatness_planner_avoids_grid_obstacles(logs) -> None:
    mi = map_inputs(load_run_map(logs[0], logs[1]), ROBOT_RADIUS)
    start, goal = (1.8, 3.1, 0.0), (6.2, 2.9, 0.0)  # the straight line crosses the pillar
    path, circles = plan_path_on_grid(start, goal, 1.0, mi.grid, PathConfig())
    assert path.success, path.message
    assert len(circles) >= 1
    s = path.sample()
    xy = np.c_[s["x"], s["y"]]
    assert (mi.grid.clearance_at(xy) >= ROBOT_RADIUS).all()
    assert WORLD.inside_free_space(xy, ROBOT_RADIUS - 0.1).all()


def test_the_flatness_planner_stays_on_a_small_map() -> None:
    """The map after a short straight drive: a wedge of floor ahead of the cameras, nothing
    on it. A turn back toward the start must stay inside the wedge: off the map counts as an
    obstacle for the planner's circles (without that, the turn leaves the map)."""
    rng = np.random.default_rng(0)
    x = rng.uniform(0.5, 5.0, 4000)
    y = rng.uniform(-1.0, 1.0, 4000) * 0.6 * (x - 0.3)
    cams = np.c_[np.linspace(0.0, 1.0, 10), np.zeros(10)]
    grid = occupancy_grid(np.c_[x, y, np.zeros_like(x)], cams, ROBOT_RADIUS, GridConfig())
    assert not grid.occupied.any()
    path, circles = plan_path_on_grid((1.0, 0.0, 0.0), (2.5, 0.0, math.pi), 1.5, grid)
    assert path.success, path.message
    assert circles
    s = path.sample()
    assert grid.inside_free_space(np.c_[s["x"], s["y"]]).all()
    # fewer circles allowed than the wedge's edges the first path crosses: the ones it meets
    # first are added, and the path round them stays inside
    few = len(circles) - 2
    path, circles = plan_path_on_grid(
        (1.0, 0.0, 0.0), (2.5, 0.0, math.pi), 1.5, grid, max_circles=few
    )
    assert path.success, path.message
    assert len(circles) == few
    s = path.sample()
    assert grid.inside_free_space(np.c_[s["x"], s["y"]]).all()


def test_rrt_on_the_grid(logs) -> None:
    pytest.importorskip("ompl")
    from vsplam.planning.rrt import rrt_waypoints

    mi = map_inputs(load_run_map(logs[0], logs[1]), ROBOT_RADIUS)
    wp = rrt_waypoints(mi.grid, (2.4, 3.1), (5.6, 2.9), ROBOT_RADIUS, seed=1)
    assert wp is not None
    dense = np.concatenate([np.linspace(a, b, 20) for a, b in itertools.pairwise(wp)])
    assert mi.grid.inside_free_space(dense).all()


# ----------------------------------------------------------------------------- bad input
def test_no_map_points(tmp_path: Path) -> None:
    snap = _snapshot(np.zeros(len(_scene()[2]), bool))
    path = _write_run_log(tmp_path / "empty.mcap", snap)
    with pytest.raises(InputError, match="no map points") as e:
        load_run_map(path)
    assert str(path) in str(e.value)


def test_not_a_run_log(tmp_path: Path, logs) -> None:
    with pytest.raises(InputError, match="not an output log of `vsplam run`"):
        load_run_map(logs[1])


def test_no_ground_plane(tmp_path: Path) -> None:
    # only points above the cameras: no floor below them
    Pw = _scene()[2]
    path = _write_run_log(tmp_path / "nofloor.mcap", _snapshot(Pw[:, 2] > HEIGHT + 0.1))
    with pytest.raises(InputError, match="no ground plane found") as e:
        map_inputs(load_run_map(path), ROBOT_RADIUS, camera_height_m=HEIGHT)
    assert str(path) in str(e.value)


def test_unknown_camera_height(tmp_path: Path) -> None:
    path = _write_run_log(tmp_path / "r.mcap", _snapshot())
    with pytest.raises(InputError, match="camera height is unknown"):
        map_inputs(load_run_map(path), ROBOT_RADIUS)


def test_budget_comes_from_the_run_log(tmp_path: Path) -> None:
    """b from the run's resolved config, F from its frames, f from its (refined) camera."""
    from vsplam.planning.budget import budget_from_run_log

    snap = _snapshot()
    run = _write_run_log(tmp_path / "r.mcap", snap, tracking={"fine_radius": 6.0}, fps=15.0)
    b = budget_from_run_log(run)
    assert b == TrackerBudget(6.0, pytest.approx(15.0, rel=1e-9), snap.camera.fx)
    assert budget_from_run_log(run, fps=30.0, focal_px=300.0) == TrackerBudget(6.0, 30.0, 300.0)
    assert b.rate_per_s == pytest.approx(6.0 * 15.0 / snap.camera.fx)
    with pytest.raises(InputError, match="not a run output"):
        budget_from_run_log(_write_sim_log(tmp_path / "s.mcap"))


def test_run_map_is_in_the_logged_calibration(tmp_path: Path) -> None:
    """The snapshot holds no camera: load_run_map takes it from the log, the refined
    /slam/calibration (logged after the final snapshot at the same time) where there is one."""
    from dataclasses import replace

    snap = _snapshot()
    path = _write_run_log(tmp_path / "plain.mcap", snap)
    assert load_run_map(path).camera == CAMERA
    refined = replace(CAMERA, fx=111.25, fy=109.5, cx=99.75)
    path = tmp_path / "refined.mcap"
    with LogWriter(path) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(CAMERA, 0), 0)
        w.write(topics.SLAM_MAP_SNAPSHOT, messages.map_snapshot_msg(snap), snap.t_ns)
        w.write(topics.SLAM_CALIBRATION, messages.calibration_msg(refined, snap.t_ns), snap.t_ns)
    run = load_run_map(path)
    assert run.camera == refined and run.snapshot.camera == refined
    assert len(run.snapshot.points) == len(snap.points)


def test_a_point_seen_twice_counts_when_its_rays_open_the_parallax() -> None:
    """Keyframes at x = 0, 0.35 and 0.07 m (ids 5, 9, 2; looking along z); points at 2 m depth
    in front of the first: seen by 5 and 9 the rays are 9.9 deg apart, by 5 and 2 2.0 deg,
    and one point is seen by all three."""
    T = np.repeat(np.eye(4)[None], 3, axis=0)
    T[:, 0, 3] = [0.0, 0.35, 0.07]
    kf = Keyframes(np.array([5, 9, 2]), np.array([0, 1, 2]), T, np.zeros(3, np.int64))
    P = np.array([[0.0, 0.0, 2.0], [0.0, 0.1, 2.0], [0.0, -0.1, 2.0], [0.0, 0.2, 2.0]])
    ids = np.array([30, 10, 20, 40])
    pts = MapPoints(ids, P, np.full(4, 5), np.zeros(4, np.int64), np.zeros((4, 2)))
    obs_pt = np.array([30, 10, 30, 10, 20, 20, 20, 40])
    obs_kf = np.array([9, 5, 5, 2, 5, 9, 2, 5])
    obs = Observations(obs_pt, obs_kf, np.zeros((8, 2)), np.zeros(8, np.int64))
    snap = MapSnapshot(3, CameraModel(640, 480, 500, 500, 320, 240), kf, pts, obs).check()
    assert well_observed(snap, 3).tolist() == [False, False, True, False]
    assert well_observed(snap, 3, 5.0).tolist() == [True, False, True, False]
    assert well_observed(snap, 3, 1.5).tolist() == [True, True, True, False]
    assert well_observed(snap, 2, None).tolist() == [True, True, True, False]


def test_the_visibility_test_skips_what_a_view_showed_and_answers_the_same() -> None:
    """Sight lines over a random occupancy: skipping the cells an earlier view showed (the
    ``unhidden`` and ``visible`` rules need nothing else) gives the same cells as testing
    every cell from every view."""
    from vsplam.datasets.poses import make_transform
    from vsplam.planning.map_inputs import FloorViews, _sighted

    rng = np.random.default_rng(3)
    h, w, res = 60, 80, 0.1
    lo = np.array([0.0, 0.0])
    top = np.full((h, w), -np.inf)
    blocks = rng.random((h, w)) < 0.03
    top[blocks] = rng.uniform(0.2, 1.5, blocks.sum())
    look = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]).T
    poses = []
    for yaw in rng.uniform(-np.pi, np.pi, 8):
        c, s = np.cos(yaw), np.sin(yaw)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        poses.append(make_transform(Rz @ look, np.r_[rng.uniform(1, 7), rng.uniform(1, 5), 0.6]))
    views = FloorViews(np.stack(poses), CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0))
    rows, cols = np.nonzero(np.isinf(top))
    cells = np.c_[(cols + 0.5) * res, (rows + 0.5) * res]
    for in_image in (False, True):
        every, _ = _sighted(cells, lo, res, top, views, 0.15, in_image, need_low=True)
        skipping, _ = _sighted(cells, lo, res, top, views, 0.15, in_image, need_low=False)
        assert 0.2 * len(cells) < every.sum() < len(cells)
        np.testing.assert_array_equal(every, skipping)
