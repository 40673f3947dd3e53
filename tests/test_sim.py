"""The simulator: geometry against exact answers, filtering, determinism, bad trajectories."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import iter_images, read_camera, read_trajectory
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.poses import invert_transform, make_transform, transform_points
from vsplam.datasets.sim.render import RenderConfig, Renderer
from vsplam.datasets.sim.robot import Mount, RobotPath, pattern
from vsplam.datasets.sim.simulate import SimConfig, simulate
from vsplam.datasets.sim.world import WORLD_KINDS, Obstacle, Surface, World

PINHOLE = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5)
PX_TOL = 0.5  # pixels: where a textured point must land


def look(position, yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """T_world_cam for a camera at ``position`` looking along +x rotated by yaw (about z),
    pitch (down positive) and roll."""
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    cz, sz = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]])
    cp, sp = np.cos(pitch), np.sin(pitch)
    Rx = np.array([[1.0, 0, 0], [0, cp, -sp], [0, sp, cp]])
    cr, sr = np.cos(roll), np.sin(roll)
    Rr = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1.0]])
    return make_transform(Rz @ base @ Rx @ Rr, position)


def checkerboard_world(tmp_path: Path, x: float) -> tuple[World, np.ndarray]:
    """A room with a 9x7 checkerboard panel (40 px squares at 5 mm/px) on the plane x = ``x``,
    facing -x; returns the world and the (48, 3) world positions of its inner corners."""
    board = np.kron(
        (np.add.outer(np.arange(7), np.arange(9)) % 2) * 200 + 30, np.ones((40, 40))
    ).astype(np.uint8)
    path = tmp_path / "board.png"
    cv2.imwrite(str(path), board.T.copy())  # texture columns run along u (up), rows along v
    scale = 0.005
    origin = np.array([x, -0.9, 0.3])
    u, v = np.array([0.0, 0.0, 280 * scale]), np.array([0.0, 360 * scale, 0.0])
    panel = Surface(
        "board", tuple(origin), tuple(u), tuple(v), 0, photo=str(path), photo_scale=scale
    )
    world = World(((-2.0, -4.0, x + 2.0, 4.0),), 3.0, True, seed=3, extra_surfaces=(panel,))
    corners = [
        origin + (40 * j * scale) * u / np.linalg.norm(u) + (40 * i * scale) * v / np.linalg.norm(v)
        for j in range(1, 7)
        for i in range(1, 9)
    ]
    return world, np.array(corners)


def detected_corner_errors(image: np.ndarray, expected_uv: np.ndarray) -> np.ndarray:
    """Distance from each expected corner to the image corner that cornerSubPix finds when
    started there: a misplaced rendering moves the refined corner away from the start."""
    found, _ = cv2.findChessboardCorners(image, (8, 6))
    assert found, "the rendered checkerboard was not found"
    start = np.ascontiguousarray(expected_uv, dtype=np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-5)
    refined = cv2.cornerSubPix(image, start.copy(), (5, 5), (-1, -1), criteria).reshape(-1, 2)
    return np.linalg.norm(refined - expected_uv, axis=1)


@pytest.mark.parametrize(
    ("distance", "camera"),
    [
        (2.5, PINHOLE),
        (6.0, PINHOLE),  # far enough for mip level 1
        (
            2.5,
            CameraModel(
                640,
                480,
                480.0,
                470.0,
                325.3,
                236.1,
                "plumb_bob",
                (-0.25, 0.07, 0.0005, -0.0003, 0.0),
            ),
        ),
        (
            2.5,
            CameraModel(
                640, 480, 300.0, 305.0, 318.2, 242.7, "equidistant", (0.05, -0.01, 0.002, -0.0005)
            ),
        ),
    ],
    ids=["near", "far-mip", "plumb_bob", "equidistant"],
)
def test_textured_points_land_where_the_camera_projects_them(
    tmp_path: Path, distance: float, camera: CameraModel
) -> None:
    world, corners = checkerboard_world(tmp_path, distance)
    T = look((0.0, 0.05, 1.05), yaw=0.03, pitch=0.02, roll=0.04)
    frame = Renderer(world, camera).render(T)
    uv, valid = camera.project(transform_points(invert_transform(T), corners))
    assert valid.all() and camera.in_image(uv, 10).all()
    errors = detected_corner_errors(frame.image, uv)
    assert errors.max() < PX_TOL, f"corner misplacement up to {errors.max():.3f} px"


def _ray_cast(
    world: World, T_world_cam: np.ndarray, camera: CameraModel, uv: np.ndarray
) -> np.ndarray:
    """Exact z-depth of the nearest surface along each pixel's ray (brute force)."""
    rays = camera.unproject_rays(uv) @ T_world_cam[:3, :3].T
    C = T_world_cam[:3, 3]
    best = np.full(len(uv), np.inf)
    for s in world.surfaces():
        n = s.normal
        o, u, v = (np.asarray(a, float) for a in (s.origin, s.u, s.v))
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((o - C) @ n) / denom
        P = C + t[:, None] * rays
        a, b = (P - o) @ u / (u @ u), (P - o) @ v / (v @ v)
        hit = (t > 0) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (denom < 0)
        best = np.where(hit & (t < best), t, best)
    z_ray = camera.unproject_rays(uv)[:, 2]
    return best * z_ray


def test_depth_equals_ray_surface_distance() -> None:
    world = World.random(np.random.default_rng(4), "room")
    x0, y0, x1, y1 = world.rooms[0]
    free = np.array(
        [
            [x, y]
            for x in np.linspace(x0 + 0.6, x1 - 0.6, 9)
            for y in np.linspace(y0 + 0.6, y1 - 0.6, 9)
        ]
    )
    free = free[world.inside_free_space(free, 0.5)]
    rng = np.random.default_rng(5)
    renderer = Renderer(world, PINHOLE)
    for k in range(3):
        T = look((*free[k * 7 % len(free)], 1.2), yaw=float(rng.uniform(0, 2 * np.pi)), pitch=0.2)
        depth = renderer.render(T).depth
        uv = np.c_[rng.integers(0, 640, 400), rng.integers(0, 480, 400)].astype(float)
        truth = _ray_cast(world, T, PINHOLE, uv)
        got = depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
        ok = np.isclose(got, truth, rtol=1e-4)
        # Pixels on an edge between two surfaces may take either; they are rare.
        assert ok.mean() > 0.99, f"depth differs at {np.sum(~ok)} of {len(ok)} pixels"


def test_nearer_surface_occludes() -> None:
    wall_only = World(((0.0, -3.0, 6.0, 3.0),), 3.0, True, seed=1)
    with_box = wall_only.with_obstacles((Obstacle("box", (3.0, 0.0), (0.6, 0.6), 0.0, 1.5),))
    T = look((0.5, 0.0, 1.0))
    a = Renderer(wall_only, PINHOLE).render(T)
    b = Renderer(with_box, PINHOLE).render(T)
    c = b.depth[240, 320]
    assert abs(a.depth[240, 320] - 5.5) < 1e-3  # the far wall at x = 6
    assert abs(c - 2.2) < 1e-3  # the box's front face at x = 2.7
    behind = b.depth > 0
    assert np.all(b.depth[behind] <= a.depth[behind] + 1e-4), "a farther surface was drawn on top"
    assert not np.array_equal(a.image[200:280, 280:360], b.image[200:280, 280:360])


def test_fast_finds_corners_at_every_level_from_half_a_metre_to_ten() -> None:
    world = World(((-1.0, -6.0, 10.6, 6.0),), 4.0, False, seed=11)
    renderer = Renderer(world, PINHOLE)
    fast = cv2.FastFeatureDetector_create(threshold=10, nonmaxSuppression=True)
    for d in (0.5, 1.0, 2.0, 5.0, 10.0):
        img = renderer.render(look((10.6 - d, 0.0, 2.0))).image
        for level in range(4):
            n = len(fast.detect(img))
            assert n >= 40, f"only {n} FAST corners at level {level} at {d} m"
            img = cv2.pyrDown(img)


def test_far_surfaces_are_filtered_not_aliased() -> None:
    """Filtering keeps a far wall's image close to a supersampled reference."""
    world = World(((-1.0, -6.0, 12.0, 6.0),), 4.0, False, seed=12)
    T = look((2.0, 0.0, 2.0), yaw=0.5)
    cam2 = PINHOLE.scaled(4.0)
    exact = cv2.resize(
        Renderer(world, cam2, RenderConfig(mip_bias=-8)).render(T).image,
        (640, 480),
        interpolation=cv2.INTER_AREA,
    )
    filtered = Renderer(world, PINHOLE).render(T).image
    aliased = Renderer(world, PINHOLE, RenderConfig(mip_bias=-8)).render(T).image
    err_f = np.abs(filtered.astype(float) - exact).mean()
    err_a = np.abs(aliased.astype(float) - exact).mean()
    assert err_f < 0.8 * err_a, (err_f, err_a)


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    world = World.random(np.random.default_rng(8), "corridor")
    x0, y0, _x1, y1 = world.rooms[0]
    path = RobotPath(
        np.array([0, 10**9]),
        np.array([[x0 + 1.0, (y0 + y1) / 2], [x0 + 1.3, (y0 + y1) / 2]]),
        np.zeros(2),
    )
    traj = path.camera_trajectory(Mount())
    cfg = SimConfig(
        render=RenderConfig(noise_sigma=2.0, vignetting=0.3, gain_sigma=0.02, exposure_s=0.01),
        seed=4,
    )
    digests = []
    for name in ("a.mcap", "b.mcap"):
        simulate(world, traj, tmp_path / name, config=cfg)
        digests.append(hashlib.sha256((tmp_path / name).read_bytes()).hexdigest())
    assert digests[0] == digests[1]


def test_log_holds_images_poses_calibration_world_and_depth(tmp_path: Path) -> None:
    world = World(
        ((0.0, 0.0, 8.0, 6.0),), 2.8, True, (Obstacle("pillar", (4.0, 3.0), (0.4, 0.4)),), seed=2
    )
    traj = pattern("circle", (4.0, 3.0), 2.0, 0.5).camera_trajectory(Mount())
    out = tmp_path / "s.mcap"
    report = simulate(
        world, traj, out, config=SimConfig(fps=10, write_depth=True, image_format="png")
    )
    assert report.frames == int(2 * np.pi * 2.0 / 0.5 * 10) + 1
    with LogReader(out) as r:
        assert read_camera(r) == PINHOLE
        gt = read_trajectory(r, topics.GT_POSE)
        frames = list(iter_images(r))
        desc = next(r.messages([topics.SIM_WORLD_DESCRIPTION])).message
        depth = next(r.messages([topics.DEPTH])).message
        assert r.schema_of(topics.SIM_WORLD) == "foxglove.SceneUpdate"
    assert len(gt) == len(frames) == report.frames
    assert World.from_yaml(desc.yaml) == world
    d = np.frombuffer(depth.data, "<f4").reshape(480, 640)
    assert d.min() > 0 and d.max() < 10


@pytest.mark.parametrize("kind", WORLD_KINDS)
def test_world_description_round_trips(kind: str, tmp_path: Path) -> None:
    world = World.random(np.random.default_rng(3), kind)
    (tmp_path / "w.yaml").write_text(world.to_yaml())
    assert World.load(tmp_path / "w.yaml") == world
    assert World.random(np.random.default_rng(3), kind) == world  # deterministic
    assert world.surfaces() == World.load(tmp_path / "w.yaml").surfaces()


def test_bad_world_descriptions(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="format"):
        World.from_yaml("rooms: [[0, 0, 1, 1]]\n")
    with pytest.raises(InputError, match="unknown keys"):
        World.from_yaml("format: vsplam.world/1\nrooms: [[0, 0, 1, 1]]\ncolour: red\n")
    with pytest.raises(InputError, match="not found"):
        World.load(tmp_path / "none.yaml")


def test_trajectory_leaving_the_world_is_reported(tmp_path: Path) -> None:
    world = World(((0.0, 0.0, 5.0, 5.0),), 3.0, True, (Obstacle("box", (2.5, 4.0), (0.8, 0.8)),))
    out = tmp_path / "x.mcap"
    leave = RobotPath(np.array([0, 2 * 10**9]), np.array([[2.5, 1.0], [7.0, 1.0]]), np.zeros(2))
    with pytest.raises(
        InputError, match=r"leaves the free space at frame \d+ .* outside the rooms"
    ):
        simulate(world, leave.camera_trajectory(Mount()), out)
    into = RobotPath(
        np.array([0, 2 * 10**9]), np.array([[2.5, 1.0], [2.5, 4.0]]), np.full(2, np.pi / 2)
    )
    with pytest.raises(InputError, match="obstacle 0 \\(box"):
        simulate(world, into.camera_trajectory(Mount()), out)
    low = RobotPath(np.array([0, 10**9]), np.array([[1.0, 1.0], [2.0, 1.0]]), np.zeros(2))
    with pytest.raises(InputError, match="below the floor"):
        simulate(world, low.camera_trajectory(Mount(height=-0.2)), out)
    assert not out.exists()


def test_patterns_and_mount() -> None:
    for name in ("circle", "figure8", "line-turn"):
        path = pattern(name, (0.0, 0.0), 2.0, 0.4)
        assert np.all(np.diff(path.t_ns) > 0)
        traj = path.camera_trajectory(Mount())
        assert np.allclose(traj.positions[:, 2], 0.6)
    T = Mount(height=1.0, pitch=0.0, forward=0.0).T_base_cam()
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)  # optical axis = forward
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # image down = world down
    # pitch is down positive, yaw left positive
    T = Mount(pitch=0.1, forward=0.0).T_base_cam()
    np.testing.assert_allclose(T[:3, 2], [np.cos(0.1), 0, -np.sin(0.1)], atol=1e-12)
    T = Mount(pitch=0.0, yaw=0.2, forward=0.0).T_base_cam()
    np.testing.assert_allclose(T[:3, 2], [np.cos(0.2), np.sin(0.2), 0], atol=1e-12)
    with pytest.raises(InputError, match="unknown trajectory pattern"):
        pattern("spiral", (0, 0), 1.0)


@pytest.mark.parametrize("name", ["circle", "figure8"])
def test_laps_drive_a_closed_pattern_again_without_stopping(name: str) -> None:
    one, three = pattern(name, (1.0, 2.0), 2.0, 0.4), pattern(name, (1.0, 2.0), 2.0, 0.4, laps=3)
    assert three.t_ns[-1] == pytest.approx(3 * one.t_ns[-1], rel=1e-3)
    np.testing.assert_allclose(three.xy[-1], one.xy[0], atol=1e-9)  # back where it started
    speed = np.linalg.norm(np.diff(three.xy, axis=0), axis=1) / (np.diff(three.t_ns) * 1e-9)
    np.testing.assert_allclose(speed, 0.4, rtol=1e-3)  # no stop between laps
    half = three.t_ns <= one.t_ns[-1]  # the first lap is the one-lap pattern
    np.testing.assert_allclose(three.xy[half][-1], one.xy[-1], atol=1e-2)  # a sample apart
    with pytest.raises(InputError, match="laps"):
        pattern(name, (0, 0), 1.0, laps=0)
    with pytest.raises(InputError, match="not a closed pattern"):
        pattern("line-turn", (0, 0), 1.0, laps=2)


def test_colour_rendering_uses_surface_tints() -> None:
    world = World(((0.0, -3.0, 6.0, 3.0),), 3.0, True, seed=1)
    T = look((1.0, 0.0, 1.5))
    grey = Renderer(world, PINHOLE).render(T).image
    colour = Renderer(world, PINHOLE, RenderConfig(color=True)).render(T).image
    assert colour.shape == (480, 640, 3) and grey.shape == (480, 640)
    wall = next(s for s in world.surfaces() if s.name.startswith("wall") and s.normal[0] < -0.5)
    block = (slice(220, 260), slice(300, 340))
    b, g, r = colour[block].reshape(-1, 3).mean(axis=0) / grey[block].mean()
    # the far wall's tint (r, g, b) shows in the channel ratios (BGR image)
    assert np.argmax([r, g, b]) == int(np.argmax(wall.tint))
