"""Planes from the map (backend/planes.py).

The synthetic scene has a known answer: map points sampled on rectangles (a floor, two walls,
a box's top and two of its sides, and a second box top at the same height as the first, far
from it) with 5 mm noise and 5% outliers in the room's volume, keyframes looking at them,
and observations of each point in the keyframes that see its front side. The map is moved
into a "map" frame by a known similarity (scale, rotation, translation), as a monocular map
would be.
"""

from __future__ import annotations

import importlib.util
import math
import warnings
from dataclasses import dataclass, replace
from functools import cache

import numpy as np
import pytest

from vsplam.backend.planes import PlaneConfig, extract_planes
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import ConfigError
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
from vsplam.datasets.planes import PlaneSegment
from vsplam.datasets.poses import Sim3

CAMERA = CameraModel(640, 480, 320.0, 320.0, 319.5, 239.5)


def _open3d_problem() -> str | None:
    """Why Open3D cannot be used here (not installed, or its libraries do not load), or None."""
    if importlib.util.find_spec("open3d") is None:
        return "open3d is not installed (pip install -e '.[dense]')"
    try:
        import open3d  # noqa: F401
    except (ImportError, OSError) as exc:
        return f"open3d does not import: {exc}"
    return None


_PROBLEM = _open3d_problem()
needs_open3d = pytest.mark.skipif(_PROBLEM is not None, reason=_PROBLEM or "")


@dataclass(frozen=True)
class Rect:
    """A sampled rectangle ``origin + a u + b v``, a, b in [0, 1]; normal unit(u x v) faces
    the side it is seen from."""

    name: str
    origin: tuple[float, float, float]
    u: tuple[float, float, float]
    v: tuple[float, float, float]

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    @property
    def area(self) -> float:
        return float(np.linalg.norm(np.cross(self.u, self.v)))


# world frame: z up, metres
RECTS = (
    Rect("floor", (0, 0, 0), (6, 0, 0), (0, 5, 0)),
    Rect("wall_x0", (0, 0, 0), (0, 5, 0), (0, 0, 2.5)),
    Rect("wall_y5", (0, 5, 0), (6, 0, 0), (0, 0, 2.5)),
    Rect("box_top", (2, 2, 0.8), (1, 0, 0), (0, 1, 0)),
    Rect("box_side_x3", (3, 2, 0), (0, 1, 0), (0, 0, 0.8)),
    Rect("box_side_y2", (2, 2, 0), (1, 0, 0), (0, 0, 0.8)),
    Rect("box2_top", (0.5, 3.7, 0.8), (1.0, 0, 0), (0, 0.9, 0)),
)
DENSITY = 80.0  # points per m^2
NOISE = 0.005  # m
OUTLIERS = 0.05  # fraction of the inliers


def _look_at(c: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_cam (4, 4) of a camera at c looking at target, image x to the right, y down."""
    z = target - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.c_[x, y, z]
    T[:3, 3] = c
    return T


def _poses() -> np.ndarray:
    """(8, 4, 4) T_world_cam: cameras at 1.4 m on a line across the room, looking at the
    corner of the walls and at the boxes."""
    out = []
    for t in np.linspace(0, 1, 8):
        c = np.array([5.5 - 2.0 * t, 0.6 + 0.6 * t, 1.4])
        target = np.array([1.0 + 1.5 * t, 3.5 - 0.5 * t, 0.5])
        out.append(_look_at(c, target))
    return np.array(out)


@dataclass(frozen=True)
class Scene:
    snapshot: MapSnapshot
    truth: dict[str, np.ndarray]  # rect name -> ids of the points sampled on it (and kept)
    visible_area: dict[str, float]  # rect name -> area of its part in view, m^2
    S: Sim3  # world -> map


def _snapshot(xyz: np.ndarray, T: np.ndarray, sides: np.ndarray | None) -> MapSnapshot:
    """A snapshot of world points xyz (N, 3) seen from T_world_cam (K, 4, 4): a point is
    observed where it projects into the image in front of the camera and (for points with a
    surface normal, ``sides`` (N, 3)) the camera is on its front side; points observed by
    fewer than two keyframes are dropped."""
    pid, kid, uvs = [], [], []
    for k, Tk in enumerate(T):
        R, c = Tk[:3, :3], Tk[:3, 3]
        pc = (xyz - c) @ R
        uv, ok = CAMERA.project(pc)
        ok &= CAMERA.in_image(np.nan_to_num(uv, nan=-1.0))
        if sides is not None:
            ok &= np.einsum("ij,ij->i", sides, c - xyz) > 0
        pid.append(np.flatnonzero(ok))
        kid.append(np.full(int(ok.sum()), k))
        uvs.append(uv[ok])
    pid, kid, uv = np.concatenate(pid), np.concatenate(kid), np.concatenate(uvs)
    ids, counts = np.unique(pid, return_counts=True)
    keep_pts = ids[counts >= 2]
    keep = np.isin(pid, keep_pts)
    pid, kid, uv = pid[keep], kid[keep], uv[keep]
    first = np.array([kid[pid == i].min() for i in keep_pts], np.int64)
    return MapSnapshot(
        0,
        CAMERA,
        Keyframes(np.arange(len(T)), np.arange(len(T)) * 10**8, T, np.zeros(len(T))),
        MapPoints(
            keep_pts,
            xyz[keep_pts],
            first,
            np.zeros(len(keep_pts)),
            np.zeros((len(keep_pts), 2)),
        ),
        Observations(pid, kid, uv, np.zeros(len(pid))),
    )


def _transform(snap: MapSnapshot, S: Sim3) -> MapSnapshot:
    """The snapshot with its points and keyframe poses moved by S (world -> map)."""
    T = snap.keyframes.T_world_cam.copy()
    T[:, :3, :3] = S.R @ T[:, :3, :3]
    T[:, :3, 3] = S.apply(T[:, :3, 3])
    kf, p = snap.keyframes, snap.points
    return MapSnapshot(
        snap.t_ns,
        snap.camera,
        Keyframes(kf.ids, kf.t_ns, T, kf.segment),
        MapPoints(p.ids, S.apply(p.xyz_world), p.source_keyframe, p.source_level, p.source_uv),
        snap.observations,
    )


def _rot(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


MAP_FROM_WORLD = Sim3(0.37, _rot([0.3, -1.0, 0.2], 0.9), np.array([0.5, -1.2, 2.0]))


@cache
def _scene(seed: int = 3) -> Scene:
    rng = np.random.default_rng(seed)
    xyz, sides, truth, sampled = [], [], {}, {}
    start = 0
    for r in RECTS:
        n = round(DENSITY * r.area)
        ab = rng.random((n, 2))
        p = np.asarray(r.origin) + ab[:, :1] * np.asarray(r.u) + ab[:, 1:] * np.asarray(r.v)
        p = p + rng.normal(0, NOISE, p.shape)
        xyz.append(p)
        sides.append(np.broadcast_to(r.normal, p.shape))
        truth[r.name] = np.arange(start, start + len(p))
        sampled[r.name] = len(p)
        start += len(p)
    m = int(OUTLIERS * start)
    xyz.append(rng.random((m, 3)) * [6, 5, 2.5])
    sides.append(np.full((m, 3), np.nan))
    xyz, sides = np.concatenate(xyz), np.concatenate(sides)
    T = _poses()
    # outliers face the mean camera: no back-face test
    outl = np.isnan(sides[:, 0])[:, None]
    snap = _snapshot(xyz, T, np.where(outl, T[:, :3, 3].mean(0) - xyz, sides))
    kept = set(snap.points.ids.tolist())
    truth = {k: np.array(sorted(set(v.tolist()) & kept), np.int64) for k, v in truth.items()}
    # Monte Carlo: the part in view is the fraction of uniform samples kept
    visible = {r.name: r.area * len(truth[r.name]) / sampled[r.name] for r in RECTS}
    S = MAP_FROM_WORLD
    return Scene(_transform(snap, S), truth, visible, S)


def _match(planes: tuple[PlaneSegment, ...], scene: Scene) -> dict[str, PlaneSegment]:
    """Each true rectangle's plane: the one sharing most of its point ids."""
    out = {}
    for r in RECTS:
        ids = scene.truth[r.name]
        best = max(planes, key=lambda p: len(np.intersect1d(p.point_ids, ids)))
        if len(np.intersect1d(best.point_ids, ids)) > 0.5 * len(ids):
            out[r.name] = best
    return out


def _rect_distance(r: Rect, X: np.ndarray) -> np.ndarray:
    """(N,) distances (m) of world points X (N, 3) to a rectangle."""
    u, v = np.asarray(r.u, float), np.asarray(r.v, float)
    d = X - np.asarray(r.origin, float)
    a = np.clip(d @ u / (u @ u), 0, 1)
    b = np.clip(d @ v / (v @ v), 0, 1)
    return np.linalg.norm(d - a[:, None] * u - b[:, None] * v, axis=1)


def _errors(p: PlaneSegment, r: Rect, S: Sim3) -> tuple[float, float]:
    """(normal error (deg), offset error (m)) of a plane (map frame) against a rectangle:
    the angle between the normals and the distance from the plane of its support's centroid
    projected onto the rectangle's plane (where the plane is, not at the map's origin)."""
    n = S.R @ r.normal
    x0 = S.apply(np.asarray(r.origin, float)[None])[0]
    c = p.origin - ((p.origin - x0) @ n) * n
    return _angle_deg(p.normal, n), abs(float(p.distance(c[None])[0])) / S.s


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip(float(a @ b), -1.0, 1.0)))


# ----------------------------------------------------------------------------- synthetic
@pytest.fixture(scope="module")
def found() -> tuple[Scene, tuple[PlaneSegment, ...]]:
    scene = _scene()
    return scene, extract_planes(scene.snapshot, 0)


@needs_open3d
def test_every_plane_is_found_with_its_geometry(found) -> None:
    scene, planes = found
    match = _match(planes, scene)
    assert set(match) == {r.name for r in RECTS}
    assert len({id(p) for p in match.values()}) == len(RECTS)  # the box tops are separate
    assert len(planes) == len(RECTS)
    s = scene.S.s
    for r in RECTS:
        p = match[r.name]
        normal_deg, offset_m = _errors(p, r, scene.S)
        assert normal_deg < 1.0, r.name  # same sign: towards the cameras
        assert offset_m < 0.005, r.name
        assert p.rms < 2 * NOISE * s, r.name
        np.testing.assert_allclose(p.distance(p.origin[None]), 0.0, atol=1e-9)


@needs_open3d
def test_polygons_cover_the_sampled_area(found) -> None:
    scene, planes = found
    match = _match(planes, scene)
    s2 = scene.S.s**2
    for r in RECTS:
        p = match[r.name]
        area = p.area / s2  # m^2
        assert area == pytest.approx(scene.visible_area[r.name], rel=0.1), r.name
        for poly in p.polygons:  # counter-clockwise
            x, y = poly[:, 0], poly[:, 1]
            assert np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) > 0
        # the polygon lies over the rectangle: its vertices are within two cells of it
        corners = scene.S.apply(
            np.asarray(r.origin) + np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) @ np.c_[r.u, r.v].T
        )
        uv = p.to_plane(corners)
        lo, hi = uv.min(0), uv.max(0)
        cell = PlaneConfig().cell_size * _median_depth(scene.snapshot)
        for poly in p.polygons:
            assert (poly >= lo - 2 * cell).all() and (poly <= hi + 2 * cell).all(), r.name


def _median_depth(snap: MapSnapshot) -> float:
    obs = snap.observations
    T = snap.keyframes.T_world_cam[obs.keyframe_ids]
    X = snap.points.xyz_world[snap.point_index(obs.point_ids)]
    return float(np.median(np.einsum("ni,ni->n", T[:, :3, 2], X - T[:, :3, 3])))


@needs_open3d
def test_point_and_keyframe_ids(found) -> None:
    scene, planes = found
    match = _match(planes, scene)
    obs = scene.snapshot.observations
    outliers = np.setdiff1d(scene.snapshot.points.ids, np.concatenate(list(scene.truth.values())))
    for r in RECTS:
        p = match[r.name]
        ids = scene.truth[r.name]
        common = len(np.intersect1d(p.point_ids, ids))
        # recall and precision; points within noise of two rectangles (at an edge) may go
        # to either, and outliers that happen to lie on a plane count as on it
        assert common >= 0.95 * len(ids), r.name
        foreign = np.setdiff1d(p.point_ids, np.r_[ids, outliers])
        X = scene.S.inverse().apply(
            scene.snapshot.points.xyz_world[scene.snapshot.point_index(foreign)]
        )
        at_edge = _rect_distance(r, X) < 3 * math.sqrt(3) * NOISE
        assert at_edge.sum() >= len(foreign) - 0.01 * len(p.point_ids), r.name
        assert np.array_equal(p.point_ids, np.unique(p.point_ids))
        seen = np.unique(obs.keyframe_ids[np.isin(obs.point_ids, p.point_ids)])
        np.testing.assert_array_equal(p.keyframe_ids, seen)
        assert len(p.keyframe_ids) >= 3
    # no point supports two planes
    all_ids = np.concatenate([p.point_ids for p in planes])
    assert len(all_ids) == len(np.unique(all_ids))
    assert [p.id for p in planes] == list(range(len(planes)))


@needs_open3d
def test_deterministic(found) -> None:
    scene, planes = found
    again = extract_planes(scene.snapshot, 0)
    assert len(again) == len(planes)
    for a, b in zip(planes, again, strict=True):
        assert a.id == b.id
        np.testing.assert_array_equal(a.normal, b.normal)
        assert a.offset == b.offset
        np.testing.assert_array_equal(a.point_ids, b.point_ids)
        np.testing.assert_array_equal(a.keyframe_ids, b.keyframe_ids)
        assert len(a.polygons) == len(b.polygons)
        for pa, pb in zip(a.polygons, b.polygons, strict=True):
            np.testing.assert_array_equal(pa, pb)


@needs_open3d
def test_scale_invariant(found) -> None:
    """The same map at another scale gives the same planes, scaled."""
    scene, planes = found
    k = 7.5
    scaled = extract_planes(_transform(scene.snapshot, Sim3(k, np.eye(3), np.zeros(3))), 0)
    assert len(scaled) == len(planes)
    for a, b in zip(planes, scaled, strict=True):
        np.testing.assert_array_equal(a.point_ids, b.point_ids)
        assert _angle_deg(a.normal, b.normal) < 1e-6
        assert b.area == pytest.approx(k * k * a.area, rel=0.05)


@needs_open3d
def test_coplanar_parts_that_touch_are_one_plane() -> None:
    """Two halves of a wall sampled apart but touching merge; a gap splits them."""
    rng = np.random.default_rng(5)
    T = np.array([_look_at(np.array([x, 0.0, 1.2]), np.array([x, 3.0, 1.0])) for x in (0, 1, 2)])
    T = np.r_[T, [_look_at(np.array([1.0, -1.0, 1.2]), np.array([1.0, 3.0, 1.0]))]]

    def wall(x0: float, x1: float, n: int) -> np.ndarray:
        p = np.c_[rng.uniform(x0, x1, n), np.full(n, 3.0), rng.uniform(0, 2, n)]
        return p + rng.normal(0, 0.003, p.shape)

    joined = np.r_[wall(-1.5, 1.0, 300), wall(1.0, 3.5, 300)]
    planes = extract_planes(_snapshot(joined, T, None), 0)
    assert len(planes) == 1
    apart = np.r_[wall(-1.5, 0.3, 250), wall(1.7, 3.5, 250)]
    planes = extract_planes(_snapshot(apart, T, None), 0)
    assert len(planes) == 2
    assert _angle_deg(planes[0].normal, planes[1].normal) < 1.0
    assert all(p.normal @ [0, -1, 0] > 0.99 for p in planes)  # towards the cameras


# ----------------------------------------------------------------------------- bad input
def _warns_empty(snap: MapSnapshot, segment: int = 0, config: PlaneConfig | None = None) -> str:
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        assert extract_planes(snap, segment, config or PlaneConfig()) == ()
    assert len(w) == 1, [str(x.message) for x in w]
    msg = str(w[0].message)
    assert "\n" not in msg and msg.startswith("no planes")
    return msg


@needs_open3d
def test_empty_map() -> None:
    _warns_empty(MapSnapshot(0, CAMERA))
    _warns_empty(_scene().snapshot, segment=5)  # no such segment


@needs_open3d
def test_too_few_points() -> None:
    snap = _scene().snapshot
    few = snap.restricted(snap.keyframes.ids)  # the whole map ...
    p, obs = few.points, few.observations
    keep = np.isin(obs.point_ids, p.ids[:10])  # ... but only its first 10 points
    few = MapSnapshot(
        0,
        CAMERA,
        few.keyframes,
        MapPoints(
            p.ids[:10], p.xyz_world[:10], p.source_keyframe[:10], np.zeros(10), np.zeros((10, 2))
        ),
        Observations(obs.point_ids[keep], obs.keyframe_ids[keep], obs.uv[keep], obs.level[keep]),
    )
    assert "10 map points" in _warns_empty(few.check())


@needs_open3d
def test_collinear_points() -> None:
    rng = np.random.default_rng(2)
    t = rng.uniform(-2, 2, 400)
    line = np.c_[t, np.full_like(t, 3.0), 1.0 + 0.3 * t] + rng.normal(0, 1e-4, (400, 3))
    T = np.array([_look_at(np.array([x, 0.0, 1.2]), np.array([x, 3.0, 1.0])) for x in (-1, 0, 1)])
    _warns_empty(_snapshot(line, T, None))


@needs_open3d
def test_distant_noisy_wall() -> None:
    """A distant wall seen with little parallax: its points scatter in depth by 3% and no
    plane explains them."""
    rng = np.random.default_rng(4)
    n = 800
    p = np.c_[rng.uniform(-20, 20, n), np.full(n, 30.0), rng.uniform(0, 15, n)]
    T = np.array(
        [_look_at(np.array([x, 0.0, 1.2]), np.array([x, 30.0, 6.0])) for x in (-0.1, 0, 0.1)]
    )
    c = T[1, :3, 3]
    p = c + (p - c) * rng.normal(1.0, 0.03, (n, 1))
    _warns_empty(_snapshot(p, T, None))


@needs_open3d
def test_wall_seen_by_two_keyframes() -> None:
    rng = np.random.default_rng(6)
    p = np.c_[rng.uniform(-1, 1, 400), np.full(400, 3.0), rng.uniform(0, 2, 400)]
    T = np.array([_look_at(np.array([x, 0.0, 1.0]), np.array([x, 3.0, 1.0])) for x in (0, 0.2)])
    assert "keyframes" in _warns_empty(_snapshot(p, T, None))


@needs_open3d
def test_non_finite_points_are_ignored(found) -> None:
    scene, planes = found
    snap = scene.snapshot
    p = snap.points
    xyz = p.xyz_world.copy()
    xyz[::50] = np.nan
    bad = MapSnapshot(
        0,
        CAMERA,
        snap.keyframes,
        MapPoints(p.ids, xyz, p.source_keyframe, p.source_level, p.source_uv),
        snap.observations,
    )
    again = extract_planes(bad, 0)
    assert len(again) == len(planes)
    assert not np.isin(p.ids[::50], np.concatenate([q.point_ids for q in again])).any()


def test_config_checks() -> None:
    with pytest.raises(ConfigError, match="distance_threshold"):
        PlaneConfig(distance_threshold=0)
    with pytest.raises(ConfigError, match="min_points"):
        PlaneConfig(min_points=-1)
    with pytest.raises(ConfigError, match="scale"):
        PlaneConfig(scale=-1.0)
    with pytest.raises(ConfigError, match="connect_cells: must be an integer"):
        PlaneConfig(connect_cells=1.5)
    assert PlaneConfig(ransac_iterations=500.0).ransac_iterations == 500
    from vsplam.datasets.config_io import from_dict

    assert from_dict(PlaneConfig, {"min_keyframes": 4}, "planes").min_keyframes == 4
    with pytest.raises(ConfigError, match="unknown keys"):
        from_dict(PlaneConfig, {"min_keyframe": 4}, "planes")
    assert replace(PlaneConfig(), min_keyframes=2).min_keyframes == 2


def test_without_open3d(monkeypatch) -> None:
    import builtins

    from vsplam.datasets.errors import VsplamError

    real = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "open3d" or name.startswith("open3d."):
            raise ImportError("No module named 'open3d'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(VsplamError, match=r"pip install -e '\.\[dense\]'"):
        extract_planes(_scene().snapshot, 0)


# ----------------------------------------------------------------------------- demo run
def _surface_views(world, camera: CameraModel, T_world_cam: np.ndarray, step: float = 0.02):
    """For each surface of the world: (samples (M, 3) on a grid of ``step`` metres, number
    of the poses T_world_cam (K, 4, 4) that see each sample (M,), area per sample). A sample
    is seen where it projects into the image at the rendered depth (not occluded)."""
    from vsplam.datasets.poses import invert_transform
    from vsplam.datasets.sim.render import Renderer

    out = []
    for s in world.surfaces():
        lu, lv = s.size
        nu, nv = max(1, int(lu / step)), max(1, int(lv / step))
        a, b = np.meshgrid((np.arange(nu) + 0.5) / nu, (np.arange(nv) + 0.5) / nv)
        X = (
            np.asarray(s.origin)
            + a.reshape(-1, 1) * np.asarray(s.u)
            + b.reshape(-1, 1) * np.asarray(s.v)
        )
        out.append((s, X, np.zeros(len(X), np.int64), lu * lv / len(X)))
    renderer = Renderer(world, camera)
    for T in T_world_cam:
        depth = renderer.render(T).depth
        T_cw = invert_transform(T)
        for _, X, count, _ in out:
            pc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
            uv, ok = camera.project(pc)
            uv = np.nan_to_num(uv, nan=-1.0)
            ok &= camera.in_image(uv)
            u = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, camera.width - 1)
            v = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, camera.height - 1)
            z = depth[v, u]
            count += ok & (z > 0) & (np.abs(pc[:, 2] - z) < 0.01 + 0.01 * z)
    return out


def _compare_with_world(
    planes: tuple[PlaneSegment, ...], snap: MapSnapshot, S: Sim3, views
) -> tuple[list[dict], list[str]]:
    """Per true surface of at least 0.5 m^2 seen (by area) by at least 3 keyframes: the
    plane that matches it (normal within 15 deg, most of its points within 10 cm of the
    surface, the most such points), its normal error (deg) and offset error (m: the
    distance of the plane from the surface point under its support's centroid), in the
    world frame after the map-to-world similarity S. Also a line per unmatched plane."""
    world_planes = []
    for p in planes:
        X = S.apply(snap.points.xyz_world[snap.point_index(p.point_ids)])
        n = S.R @ p.normal
        world_planes.append((p, X, n, -float(n @ S.apply(p.origin[None])[0])))
    rows, used = [], set()
    for s, _, count, cell_area in views:
        seen = float((count >= 3).sum() * cell_area)
        if s.size[0] * s.size[1] < 0.5 or seen < 0.5:
            continue
        r = Rect(s.name, s.origin, s.u, s.v)
        row = {"surface": s.name, "area_m2": s.size[0] * s.size[1], "seen_m2": seen}
        best = None
        for p, X, n, d in world_planes:
            if _angle_deg(n, s.normal) > 15:
                continue
            on = _rect_distance(r, X) < 0.10
            if on.sum() > 0.5 * len(X) and (best is None or on.sum() > best[1].sum()):
                best = (p, on, n, d, X)
        if best is not None:
            p, on, n, d, X = best
            used.add(p.id)
            c = X[on].mean(axis=0)
            c = c - ((c - np.asarray(s.origin)) @ s.normal) * s.normal
            row |= {
                "plane": p.id,
                "points": len(p.point_ids),
                "normal_deg": _angle_deg(n, s.normal),
                "offset_m": float(n @ c + d),
                "plane_m2": p.area * S.s**2,
            }
        rows.append(row)
    extra = [
        f"plane {p.id}: {len(p.point_ids)} points, {p.area * S.s**2:.2f} m^2, matches no surface"
        for p, *_ in world_planes
        if p.id not in used
    ]
    return rows, extra


def _format_rows(rows: list[dict]) -> str:
    lines = [
        "| surface | area m^2 | seen by >= 3 KF m^2 | plane | points | normal err deg | "
        "offset err cm | plane area m^2 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "plane" not in r:
            lines.append(f"| {r['surface']} | {r['area_m2']:.1f} | {r['seen_m2']:.1f} | none |||||")
            continue
        lines.append(
            f"| {r['surface']} | {r['area_m2']:.1f} | {r['seen_m2']:.1f} | {r['plane']} | "
            f"{r['points']} | {r['normal_deg']:.2f} | {100 * r['offset_m']:+.2f} | "
            f"{r['plane_m2']:.1f} |"
        )
    return "\n".join(lines)


SIM_RUNS = {
    "demo": ["--demo"],
    "circle": [
        "demo",
        "--trajectory",
        "circle",
        "--radius",
        "2.0",
        "--mount-pitch",
        "0.3",
        "--duration",
        "15",
    ],
}


@needs_open3d
@pytest.mark.slow
@pytest.mark.parametrize("name", list(SIM_RUNS))
def test_planes_of_a_simulator_run(tmp_path, name: str) -> None:
    """`vsplam sim` (the demo; a 15 s circle of radius 2 m in the demo world, camera pitched
    down 0.3 rad) then `vsplam run`: the planes of the final map against the simulator
    world's surfaces (20-60 s each). Prints the table (run with -s)."""
    from vsplam.datasets.log.access import read_camera
    from vsplam.datasets.log.reader import LogReader
    from vsplam.datasets.metrics import associate
    from vsplam.planning.map_inputs import ground_frame_from_gt, load_run_map
    from vsplam.planning.space import load_world
    from vsplam.tools.cli import main

    sim, out = tmp_path / "D.mcap", tmp_path / "R.mcap"
    assert main(["sim", *SIM_RUNS[name], "-o", str(sim)]) == 0
    assert main(["run", str(sim), "-o", str(out)]) == 0
    run = load_run_map(out, sim)
    S = ground_frame_from_gt(run).sim3  # map -> world (the simulator's: z up, floor z = 0)
    world = load_world(sim)
    with LogReader(sim) as r:
        camera = read_camera(r)
    kf = run.snapshot.keyframes
    i, j = associate(kf.t_ns, run.gt.t_ns)
    assert len(i) == len(kf)
    views = _surface_views(world, camera, run.gt.T_world_cam[j])
    planes = extract_planes(run.snapshot, run.segment)
    rows, extra = _compare_with_world(planes, run.snapshot, S, views)
    print(
        f"\n{name}: {len(planes)} planes from {len(run.snapshot.points)} map points, {len(kf)} "
        f"keyframes; scale {S.s:.3f} m per map unit\n" + _format_rows(rows)
    )
    for line in extra:
        print(line)
    assert rows, "no surface of the demo world is seen"
    assert all("plane" in r for r in rows), _format_rows(rows)
    assert np.median([r["normal_deg"] for r in rows]) <= 2.0
    assert max(abs(r["offset_m"]) for r in rows) <= 0.02
