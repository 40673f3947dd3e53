"""Dense pixels on planes (backend/dense.py) against the simulator's ground truth, no SLAM.

The scene: a 6 x 5 m room with a box standing 0.85 m in front of the wall x = 6; six frames
from x = 2.3 m, spread over 1.8 m in y, all looking at the box, see the floor and that wall.
The planes are the true surfaces (map frame = world frame, scale 1), so the checks are about
which pixels the photo-consistency keeps: where the frames really see the plane (accuracy,
completeness) and not where the box hides it (occlusion).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial import cKDTree

from vsplam.backend.dense import (
    DenseConfig,
    KeyframeImage,
    densify,
    densify_grown,
    pinhole_canvas,
    plane_homography,
    plane_in_camera,
    plane_to_image,
)
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import ConfigError, InputError
from vsplam.datasets.planes import DenseMap, PlaneSegment, plane_frame
from vsplam.datasets.poses import invert_transform, make_transform, transform_points
from vsplam.datasets.sim.render import RenderConfig, Renderer
from vsplam.datasets.sim.world import Obstacle, Surface, World

PINHOLE = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5)
DISTORTED = CameraModel(
    640, 480, 480.0, 470.0, 322.0, 236.0, "plumb_bob", (-0.25, 0.08, 0.001, -0.0005, 0.0)
)
WORLD = World(
    ((0.0, 0.0, 6.0, 5.0),),
    2.5,
    True,
    (Obstacle("box", (4.9, 2.5), (0.5, 0.8), 0.0, 0.9),),
    seed=3,
)
FLOOR, WALL, BACK_WALL = 0, 1, 2  # plane ids of the surfaces floor0, wall1 (x = 6), wall3 (x = 0)

# Tolerances and targets (metres unless stated).
TAU = 0.02  # a surface point is seen where the rendered depth agrees within this
GT_STEP = 0.02  # ground-truth samples on a surface
MIN_VIEWS = 3  # completeness counts the samples seen by at least this many frames
ON_SURFACE = 1e-6  # dense points are cell centres on the true planes
OBSERVED_MEDIAN, OBSERVED_P90 = 0.002, 0.01  # distance to the surface the frames see there
MIN_COMPLETENESS = 0.8
MAX_SHADOW_FILL = 0.05  # fraction of the box's shadow on the wall with a dense point
SHADOW_RADIUS = 0.01  # ... within this distance
MAX_SECONDS_PER_KEYFRAME = 1.0


def look_at(position, target) -> np.ndarray:
    """T_world_cam of a camera at ``position`` looking at ``target`` (world z up)."""
    p, t = np.asarray(position, dtype=np.float64), np.asarray(target, dtype=np.float64)
    z = (t - p) / np.linalg.norm(t - p)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return make_transform(np.c_[x, np.cross(z, x), z], p)


def plane_of(surface: Surface, plane_id: int, keyframe_ids=()) -> PlaneSegment:
    """The PlaneSegment of a true surface: its plane, an in-plane frame (plane_frame) and its
    rectangle as the one counter-clockwise polygon."""
    n = surface.normal
    o = np.asarray(surface.origin, dtype=np.float64)
    origin, axes = plane_frame(n, o)
    poly = (surface.corners() - origin) @ axes
    x, y = poly[:, 0], poly[:, 1]
    if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) < 0:
        poly = poly[::-1]
    return PlaneSegment(plane_id, n, -n @ o, origin, axes, (poly,), [], list(keyframe_ids))


@dataclass(frozen=True)
class Scene:
    camera: CameraModel
    poses: list[np.ndarray]
    depths: list[np.ndarray]  # (H, W) rendered z-depth per frame
    keyframes: list[KeyframeImage]
    surfaces: dict[str, Surface]
    planes: list[PlaneSegment]  # floor and the wall behind the box


def render_scene(camera: CameraModel, n: int = 6) -> Scene:
    renderer = Renderer(WORLD, camera, RenderConfig(color=True))
    poses = [look_at((2.3, y, 1.3), (6.0, 2.5, 0.8)) for y in np.linspace(1.6, 3.4, n)]
    frames = [renderer.render(T) for T in poses]
    keyframes = [
        KeyframeImage(10 + i, T, f.image[..., ::-1])  # the renderer's BGR as RGB
        for i, (T, f) in enumerate(zip(poses, frames, strict=True))
    ]
    surfaces = {s.name: s for s in WORLD.surfaces()}
    planes = [plane_of(surfaces["floor0"], FLOOR), plane_of(surfaces["wall1"], WALL)]
    return Scene(camera, poses, [f.depth for f in frames], keyframes, surfaces, planes)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return render_scene(PINHOLE)


@pytest.fixture(scope="module")
def dense(scene: Scene) -> DenseMap:
    return densify(scene.planes, scene.keyframes, scene.camera)


# ------------------------------------------------------------------ ground-truth measures
def surface_samples(s: Surface, step: float = GT_STEP) -> np.ndarray:
    """(N, 3) points on a grid of about ``step`` over the rectangle."""
    (lu, lv), o = s.size, np.asarray(s.origin)
    a = (np.arange(round(lu / step)) + 0.5) / round(lu / step)
    b = (np.arange(round(lv / step)) + 0.5) / round(lv / step)
    aa, bb = (g.reshape(-1, 1) for g in np.meshgrid(a, b))
    return o + aa * np.asarray(s.u) + bb * np.asarray(s.v)


def rectangle_distance(points: np.ndarray, s: Surface) -> np.ndarray:
    o, u, v = (np.asarray(x, dtype=np.float64) for x in (s.origin, s.u, s.v))
    a = np.clip((points - o) @ u / (u @ u), 0, 1)[:, None]
    b = np.clip((points - o) @ v / (v @ v), 0, 1)[:, None]
    return np.linalg.norm(points - (o + a * u + b * v), axis=1)


def _depth_at(scene: Scene, k: int, points: np.ndarray):
    """Per point: in the image of frame k, its camera-frame position, the rendered depth."""
    X = transform_points(invert_transform(scene.poses[k]), points)
    uv, ok = scene.camera.project(X)
    ok &= scene.camera.in_image(uv)
    ij = np.round(np.nan_to_num(uv)).astype(int)
    ij[:, 0] = ij[:, 0].clip(0, scene.camera.width - 1)
    ij[:, 1] = ij[:, 1].clip(0, scene.camera.height - 1)
    return ok, X, scene.depths[k][ij[:, 1], ij[:, 0]]


def views(scene: Scene, points: np.ndarray, normal: np.ndarray, max_angle_deg: float = 75.0):
    """(in the field of view, actually seen) frame counts per point (N,) of a surface with
    ``normal``: in the image at a viewing angle below the limit, and not hidden (the rendered
    depth agrees within TAU)."""
    fov = np.zeros(len(points), dtype=int)
    seen = np.zeros(len(points), dtype=int)
    cos_max = np.cos(np.radians(max_angle_deg))
    for k, T in enumerate(scene.poses):
        ok, X, depth = _depth_at(scene, k, points)
        ray = points - T[:3, 3]
        ok &= -(ray @ normal) / np.linalg.norm(ray, axis=1) >= cos_max
        fov += ok
        seen += ok & (np.abs(depth - X[:, 2]) < TAU)
    return fov, seen


def observed_distance(scene: Scene, points: np.ndarray) -> np.ndarray:
    """(N,) distance of each point to the surface a frame sees along its ray (the smallest
    over the frames that hold it; inf if none does): large for a point hidden in all."""
    best = np.full(len(points), np.inf)
    for k in range(len(scene.poses)):
        ok, X, depth = _depth_at(scene, k, points)
        e = np.abs(depth - X[:, 2]) * np.linalg.norm(X, axis=1) / np.maximum(X[:, 2], 1e-9)
        best = np.where(ok, np.minimum(best, e), best)
    return best


def wall_figures(scene: Scene, dense: DenseMap) -> tuple[float, float]:
    """(completeness of the wall seen by >= MIN_VIEWS frames, fraction of the box's shadow on
    the wall with a dense wall point within SHADOW_RADIUS)."""
    wall = scene.surfaces["wall1"]
    G = surface_samples(wall)
    fov, seen = views(scene, G, wall.normal)
    tree = cKDTree(dense.points[dense.point_plane == WALL])
    dist = tree.query(G)[0]
    shadow = (fov >= 1) & (seen == 0)  # in view of a frame, hidden behind the box in all
    assert shadow.sum() > 500  # the scene has a shadow to test (about 0.4 m^2)
    return float(np.mean(dist[seen >= MIN_VIEWS] < TAU)), float(
        np.mean(dist[shadow] < SHADOW_RADIUS)
    )


# ---------------------------------------------------------------------------- geometry
def test_plane_homography_maps_plane_points_between_views():
    rng = np.random.default_rng(5)
    K = np.array([[410.0, 0.0, 300.0], [0.0, 455.0, 250.0], [0.0, 0.0, 1.0]])  # fx != fy
    T_ref = look_at((0.3, -0.2, 1.1), (4.0, 0.7, 0.2))
    T_other = look_at((0.1, 0.6, 1.4), (4.2, 0.1, 0.5))
    n = np.array([-0.9, 0.2, 0.3])
    n /= np.linalg.norm(n)
    d = -n @ np.array([4.0, 0.3, 0.4])  # a tilted plane through (4, 0.3, 0.4), facing the cameras
    origin, axes = plane_frame(n, np.array([4.0, 0.3, 0.4]))
    X = origin + rng.uniform(-1, 1, (50, 2)) @ axes.T  # (50, 3) on the plane
    X_r = transform_points(invert_transform(T_ref), X)
    X_o = transform_points(invert_transform(T_other), X)
    p_r = X_r @ K.T / X_r[:, 2:3]
    q = p_r @ plane_homography(K, T_ref, T_other, n, d).T
    np.testing.assert_allclose(q[:, :2] / q[:, 2:3], (X_o @ K.T / X_o[:, 2:3])[:, :2], atol=1e-8)
    np.testing.assert_allclose(q[:, 2], X_o[:, 2] / X_r[:, 2], rtol=1e-10)  # z_o / z_r
    n_c, d_c = plane_in_camera(T_ref, n, d)
    np.testing.assert_allclose(X_r @ n_c + d_c, 0.0, atol=1e-12)
    assert d_c > 0  # the camera is on the normal's side
    plane = PlaneSegment(0, n, d, origin, axes, (), [], [])
    uv = X @ axes - origin @ axes
    h = np.c_[uv, np.ones(len(uv))] @ plane_to_image(K, T_ref, plane).T
    np.testing.assert_allclose(h[:, :2] / h[:, 2:3], p_r[:, :2], atol=1e-8)
    np.testing.assert_allclose(h[:, 2], X_r[:, 2], rtol=1e-10)  # last row: z-depth


def test_pinhole_canvas_holds_the_distorted_field_of_view():
    assert pinhole_canvas(PINHOLE) == (PINHOLE, None)
    canvas, (mx, my) = pinhole_canvas(DISTORTED)
    assert canvas.distortion == "none" and (canvas.fx, canvas.fy) == (DISTORTED.fx, DISTORTED.fy)
    assert canvas.width > DISTORTED.width and canvas.height > DISTORTED.height  # barrel
    # A canvas pixel maps to the distorted pixel of the same ray.
    rng = np.random.default_rng(2)
    uv = rng.uniform([0, 0], [canvas.width - 1, canvas.height - 1], (20, 2)).round().astype(int)
    rays = np.c_[(uv - [canvas.cx, canvas.cy]) / [canvas.fx, canvas.fy], np.ones(20)]
    expected = DISTORTED.project(rays)[0]
    got = np.c_[mx[uv[:, 1], uv[:, 0]], my[uv[:, 1], uv[:, 0]]]
    np.testing.assert_allclose(got, expected, atol=1e-3)
    # Every image corner is inside the canvas.
    corners = np.array([[0, 0], [639, 0], [0, 479], [639, 479]], dtype=np.float64)
    xy = DISTORTED.unproject(corners)
    assert canvas.in_image(xy * [canvas.fx, canvas.fy] + [canvas.cx, canvas.cy]).all()


# ------------------------------------------------------------------------- the scene
def test_dense_points_lie_on_the_seen_surfaces(scene: Scene, dense: DenseMap):
    assert set(np.unique(dense.point_plane)) == {FLOOR, WALL}
    assert [r.plane_id for r in dense.rasters] == [FLOOR, WALL]
    for pid, name in ((FLOOR, "floor0"), (WALL, "wall1")):
        P = dense.points[dense.point_plane == pid]
        assert len(P) > 10_000
        assert rectangle_distance(P, scene.surfaces[name]).max() < ON_SURFACE
    e = observed_distance(scene, dense.points)
    median, p90 = np.median(e), np.percentile(e, 90)
    print(f"accuracy: median {median * 1e3:.2f} mm, p90 {p90 * 1e3:.2f} mm")
    assert median < OBSERVED_MEDIAN and p90 < OBSERVED_P90
    raster = dense.rasters[1]
    assert int(raster.coverage.max()) <= len(scene.keyframes)
    assert int((raster.coverage > 0).sum()) == int((dense.point_plane == WALL).sum())


def test_seen_wall_is_complete_and_its_hidden_part_rejected(scene: Scene, dense: DenseMap):
    completeness, shadow = wall_figures(scene, dense)
    print(f"wall: completeness {completeness:.3f}, shadow filled {shadow:.3f}")
    assert completeness >= MIN_COMPLETENESS
    assert shadow <= MAX_SHADOW_FILL


def test_without_photo_consistency_the_shadow_is_filled(scene: Scene):
    """The occlusion check above is meaningful: accepting every pixel (ZNCC >= -1) puts the
    box's texture on the wall behind it."""
    wall_only = densify(scene.planes[1:], scene.keyframes, scene.camera, DenseConfig(zncc_min=-1))
    assert wall_figures(scene, wall_only)[1] > 0.5


def test_plane_seen_by_one_keyframe_warns_and_yields_nothing(scene: Scene, caplog):
    renderer = Renderer(WORLD, PINHOLE, RenderConfig(color=True))
    T = look_at((3.0, 2.5, 1.3), (0.0, 2.5, 1.0))  # the only frame that sees wall3
    extra = KeyframeImage(99, T, renderer.render(T).image[..., ::-1])
    back = plane_of(scene.surfaces["wall3"], BACK_WALL)
    with caplog.at_level(logging.WARNING, logger="vsplam.backend.dense"):
        out = densify([scene.planes[1], back], [*scene.keyframes, extra], PINHOLE)
    assert f"plane {BACK_WALL}: seen by 1 keyframe" in caplog.text
    assert set(np.unique(out.point_plane)) == {WALL}
    assert [r.plane_id for r in out.rasters] == [WALL]
    assert [p.id for p in out.planes] == [WALL, BACK_WALL]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="vsplam.backend.dense"):
        alone = densify(scene.planes, scene.keyframes[:1], PINHOLE)
    assert len(alone.points) == 0 and alone.rasters == ()
    assert caplog.text.count("no dense pixels") == 2


def test_output_is_deterministic(scene: Scene):
    a = densify(scene.planes[1:], scene.keyframes[:4], scene.camera)
    b = densify(scene.planes[1:], scene.keyframes[:4], scene.camera)
    assert len(a.points) > 0
    for x, y in ((a.points, b.points), (a.colors, b.colors), (a.point_plane, b.point_plane)):
        assert x.tobytes() == y.tobytes()
    for ra, rb in zip(a.rasters, b.rasters, strict=True):
        assert ra.color.tobytes() == rb.color.tobytes()
        assert ra.coverage.tobytes() == rb.coverage.tobytes()


def test_grey_images_and_a_given_cell(scene: Scene):
    grey = [
        KeyframeImage(k.id, k.T_world_cam, k.image.mean(axis=2).astype(np.uint8))
        for k in scene.keyframes[:4]
    ]
    out = densify(scene.planes[1:], grey, scene.camera, DenseConfig(cell=0.03), segment=2)
    assert out.segment == 2 and out.rasters[0].cell == 0.03
    assert len(out.points) > 1000
    assert (out.colors[:, 0] == out.colors[:, 1]).all() and (
        out.colors[:, 1] == out.colors[:, 2]
    ).all()


def test_bad_inputs_are_errors(scene: Scene):
    for bad in (dict(min_agree=1), dict(window=4), dict(downsample=0.5), dict(zncc_min=1.5)):
        with pytest.raises(ConfigError):
            DenseConfig(**bad)
    small = KeyframeImage(1, np.eye(4), np.zeros((240, 320, 3), np.uint8))
    with pytest.raises(InputError, match="320x240"):
        densify(scene.planes, [small], PINHOLE)
    kf = scene.keyframes[0]
    with pytest.raises(ValueError, match="not unique"):
        densify(scene.planes, [kf, kf], PINHOLE)
    with pytest.raises(ValueError, match="uint8"):
        KeyframeImage(1, np.eye(4), np.zeros((480, 640), np.float32))
    assert len(densify([], scene.keyframes, PINHOLE).points) == 0
    assert len(densify(scene.planes, [], PINHOLE).points) == 0


def test_distorted_camera_is_undistorted_first():
    scene = render_scene(DISTORTED)
    dense = densify(scene.planes, scene.keyframes, DISTORTED)
    completeness, shadow = wall_figures(scene, dense)
    e = observed_distance(scene, dense.points)
    print(
        f"distorted: completeness {completeness:.3f}, shadow filled {shadow:.3f}, "
        f"accuracy median {np.median(e) * 1e3:.2f} mm, p90 {np.percentile(e, 90) * 1e3:.2f} mm"
    )
    assert completeness >= MIN_COMPLETENESS and shadow <= MAX_SHADOW_FILL
    assert np.median(e) < OBSERVED_MEDIAN and np.percentile(e, 90) < OBSERVED_P90


# ---------------------------------------------------------------------------- figures
@pytest.mark.slow
@pytest.mark.parametrize("downsample", [2.0, 1.0])
def test_figures_and_seconds_per_keyframe(downsample: float):
    """Accuracy, completeness, occlusion and speed on eight 640x480 frames (printed with -s)."""
    scene = render_scene(PINHOLE, n=8)
    config = DenseConfig(downsample=downsample)
    t0 = time.perf_counter()
    total = 0
    for i in range(10**7):
        total += i
    reference = time.perf_counter() - t0
    densify(scene.planes, scene.keyframes[:3], PINHOLE, config)  # warm-up (OpenCV, caches)
    t0 = time.perf_counter()
    dense = densify(scene.planes, scene.keyframes, PINHOLE, config)
    per_keyframe = (time.perf_counter() - t0) / len(scene.keyframes)
    every = [plane_of(s, i) for i, s in enumerate(scene.surfaces.values())]  # 11 surfaces
    t0 = time.perf_counter()
    densify(every, scene.keyframes, PINHOLE, config)
    per_keyframe_every = (time.perf_counter() - t0) / len(scene.keyframes)
    e = observed_distance(scene, dense.points)
    completeness, shadow = wall_figures(scene, dense)
    floor = scene.surfaces["floor0"]
    G = surface_samples(floor)
    _, seen = views(scene, G, floor.normal)
    near = cKDTree(dense.points[dense.point_plane == FLOOR]).query(G)[0] < TAU
    print(
        f"\ndownsample {downsample:g}: {len(dense.points)} points; accuracy median "
        f"{np.median(e) * 1e3:.2f} mm, p90 {np.percentile(e, 90) * 1e3:.2f} mm; wall "
        f"completeness {completeness:.3f}, floor {near[seen >= MIN_VIEWS].mean():.3f}; shadow "
        f"filled {shadow:.3f}; {per_keyframe:.3f} s per keyframe, {per_keyframe_every:.3f} s "
        f"with all {len(every)} surfaces as planes (10^7-addition loop: {reference:.2f} s)"
    )
    assert max(per_keyframe, per_keyframe_every) < MAX_SECONDS_PER_KEYFRAME
    assert completeness >= MIN_COMPLETENESS and shadow <= MAX_SHADOW_FILL


def test_planes_compete_for_a_pixel(scene: Scene):
    """A plane 10 cm in front of the wall passes the photo-consistency test on most of the
    wall's pixels on its own (a few tenths of a pixel of parallax here); competing, the wall's
    pixels go to the wall."""
    wall = scene.planes[1]
    fake = dataclasses.replace(wall, id=7, offset=wall.offset + 0.1)
    alone = densify([wall, fake], scene.keyframes, scene.camera, DenseConfig(planes_compete=False))
    both = densify([wall, fake], scene.keyframes, scene.camera)
    n_wall = int((both.point_plane == WALL).sum())
    assert (alone.point_plane == 7).sum() > 0.5 * n_wall
    assert (both.point_plane == 7).sum() < 0.01 * n_wall
    assert n_wall == pytest.approx((alone.point_plane == WALL).sum(), rel=0.01)


def test_growing_stops_where_map_points_leave_the_plane(scene: Scene):
    """The wall starts as its left half and grows over the rest; map points 20 cm in front of
    the wall over its right half (structure the images cannot tell from the wall) stop it."""
    wall = scene.planes[1]
    (poly,) = wall.polygons
    u0, u1 = poly[:, 0].min(), poly[:, 0].max()
    half = poly.copy()
    half[:, 0] = np.minimum(half[:, 0], 0.5 * (u0 + u1))
    start = dataclasses.replace(wall, polygons=(half,))
    config = DenseConfig(planes_compete=False)
    v = np.linspace(poly[:, 1].min(), poly[:, 1].max(), 8)
    u = np.linspace(0.5 * (u0 + u1), u1, 8)
    U, V = np.meshgrid(u, v)
    on = wall.origin + np.c_[U.ravel(), V.ravel()] @ wall.axes.T
    off = on + 0.2 * wall.normal  # towards the cameras
    free = densify_grown([start], scene.keyframes, scene.camera, config, points=on)
    stopped = densify_grown([start], scene.keyframes, scene.camera, config, points=off)
    first = densify([start], scene.keyframes, scene.camera, config)
    assert len(free.points) > 1.5 * len(first.points)  # grown over the right half
    assert len(first.points) <= len(stopped.points) < 0.8 * len(free.points)
    # points of another plane do not count against this one
    ids = np.arange(len(off))
    other = dataclasses.replace(scene.planes[0], point_ids=ids)
    both = densify_grown(
        [start, other], scene.keyframes, scene.camera, config, points=off, point_ids=ids
    )
    assert (both.point_plane == WALL).sum() == pytest.approx(
        (
            densify_grown([start, other], scene.keyframes, scene.camera, config).point_plane == WALL
        ).sum(),
        rel=0.01,
    )


def test_off_plane_share_known_answer():
    from vsplam.backend.dense import off_plane_share
    from vsplam.datasets.planes import PlaneRaster

    origin, axes = plane_frame([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    plane = PlaneSegment(0, [0, 0, 1], 0.0, origin, axes, (square,), [], [])
    cover = np.zeros((100, 100), np.uint16)
    cover[:, :50] = 1  # covered: in-plane u in [0, 0.5)
    raster = PlaneRaster(0, 0.01, (0.0, 0.0), np.zeros((100, 100, 3), np.uint8), cover)

    def inplane(u: float, v: float, z: float) -> np.ndarray:
        return origin + u * axes[:, 0] + v * axes[:, 1] + z * np.array([0.0, 0.0, 1.0])

    pts = np.array(
        [
            inplane(0.2, 0.5, 0.0),  # on the plane, over a covered cell
            inplane(0.3, 0.5, 0.03),  # 3 cm off (tol 6 cells = 6 cm): on
            inplane(0.4, 0.5, 0.1),  # 10 cm off: off
            inplane(0.1, 0.5, -0.2),  # 20 cm behind: off
            inplane(0.2, 0.5, 0.5),  # beyond the 30 cm slab: ignored
            inplane(0.8, 0.5, 0.1),  # over an uncovered cell: ignored
        ]
    )
    assert off_plane_share(plane, raster, pts, 6.0) == pytest.approx(2 / 4)
    assert off_plane_share(plane, raster, pts[:0], 6.0) == 0.0
