"""Piecewise-planar indoor worlds.

Frames: the world frame has z up and the floor at z = 0, in metres. Every surface is a
rectangle ``origin + a * u + b * v`` for a, b in [0, 1]; ``u`` and ``v`` are orthogonal edge
vectors and ``normal = unit(u x v)`` points to the side it is seen from (into the free space).

A world is described by its *layout* (free-space polygon made of axis-aligned rectangles,
wall height, ceiling, obstacles) and a seed; the surfaces, textures and 2D footprint all
follow from it deterministically, so the YAML description is small and round-trips exactly.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vsplam.datasets.errors import InputError
from vsplam.datasets.limits import MAX_WORLD_TEXELS, limit, over_limit
from vsplam.datasets.textfile import read_text

FORMAT = "vsplam.world/1"
MAX_COORDINATE_M = 1e9
"""Coordinates and lengths of a world description are at most this large (metres)."""
MIN_TEXEL_M = 1e-9
"""Texel sizes (``texel_size``, ``photo_scale``) are at least this large (metres)."""
WORLD_KINDS = ("room", "corridor", "open")


@dataclass(frozen=True)
class Surface:
    """A textured rectangle. ``texture_seed`` picks its procedural texture;
    ``photo`` (optional) is an image file tiled over it at ``photo_scale`` metres per pixel."""

    name: str
    origin: tuple[float, float, float]
    u: tuple[float, float, float]
    v: tuple[float, float, float]
    texture_seed: int
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    photo: str | None = None
    photo_scale: float = 0.005
    albedo: float = 1.0
    contrast: float = 1.0

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    @property
    def size(self) -> tuple[float, float]:
        return float(np.linalg.norm(self.u)), float(np.linalg.norm(self.v))

    def corners(self) -> np.ndarray:
        """(4, 3) corners: origin, +u, +u+v, +v."""
        o, u, v = (np.asarray(x, dtype=np.float64) for x in (self.origin, self.u, self.v))
        return np.array([o, o + u, o + u + v, o + v])


@dataclass(frozen=True)
class Obstacle:
    """A box (``kind="box"``) or a pillar (``kind="pillar"``: a box reaching the ceiling).

    Attributes:
        center: (x, y) of the footprint centre, metres.
        size: (length along its yaw axis, width), metres.
        yaw: rotation of the footprint about z, radians.
        height: metres (pillars use the wall height).
    """

    kind: str
    center: tuple[float, float]
    size: tuple[float, float]
    yaw: float = 0.0
    height: float = 1.0

    def footprint(self) -> np.ndarray:
        """(4, 2) corners of the footprint, counter-clockwise."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        hx, hy = self.size[0] / 2, self.size[1] / 2
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        return local @ np.array([[c, s], [-s, c]]) + np.asarray(self.center)


@dataclass(frozen=True)
class World:
    """An indoor world.

    Attributes:
        rooms: axis-aligned rectangles (xmin, ymin, xmax, ymax) whose union is the free space;
            they must share edges where they join (a corridor's turn).
        wall_height: metres.
        ceiling: whether there is a ceiling (at ``wall_height``).
        obstacles: boxes and pillars standing on the floor.
        seed: picks every texture.
        texel_size: metres per texel of the procedural textures.
        kind: what ``World.random`` made it as (informational).
    """

    rooms: tuple[tuple[float, float, float, float], ...]
    wall_height: float = 3.0
    ceiling: bool = True
    obstacles: tuple[Obstacle, ...] = ()
    seed: int = 0
    texel_size: float = 0.004
    kind: str = "custom"
    extra_surfaces: tuple[Surface, ...] = field(default=())

    # ------------------------------------------------------------ geometry
    def boundary(self) -> np.ndarray:
        """(M, 2) vertices of the free-space outline, counter-clockwise."""
        return _union_outline(self.rooms)

    def surfaces(self) -> list[Surface]:
        """Every surface: floor and ceiling pieces, walls, obstacle faces, extras."""
        rng = np.random.default_rng(self.seed)
        out: list[Surface] = []

        def seed() -> int:
            return int(rng.integers(0, 2**31 - 1))

        def tint() -> tuple[float, float, float]:
            return tuple(round(float(x), 3) for x in rng.uniform(0.6, 1.0, 3))

        def look(lo: float, hi: float, contrast: float) -> dict[str, float]:
            return {"albedo": round(float(rng.uniform(lo, hi)), 3), "contrast": contrast}

        h = self.wall_height
        for i, (x0, y0, x1, y1) in enumerate(self.rooms):
            out.append(
                Surface(
                    f"floor{i}",
                    (x0, y0, 0.0),
                    (x1 - x0, 0, 0),
                    (0, y1 - y0, 0),
                    seed(),
                    tint(),
                    **look(0.5, 0.7, 0.8),
                )
            )
            if self.ceiling:
                out.append(
                    Surface(
                        f"ceiling{i}",
                        (x0, y0, h),
                        (0, y1 - y0, 0),
                        (x1 - x0, 0, 0),
                        seed(),
                        tint(),
                        **look(0.95, 1.1, 0.5),
                    )
                )
        outline = self.boundary()
        for i in range(len(outline)):
            a, b = outline[i], outline[(i + 1) % len(outline)]
            # CCW outline: the interior is on the left of d = b - a, and (0, 0, h) x d points
            # there, so the wall faces the free space.
            d = b - a
            out.append(
                Surface(
                    f"wall{i}",
                    (a[0], a[1], 0.0),
                    (0, 0, h),
                    (d[0], d[1], 0.0),
                    seed(),
                    tint(),
                    **look(0.8, 1.05, 0.7),
                )
            )
        for k, ob in enumerate(self.obstacles):
            top = h if ob.kind == "pillar" else ob.height
            fp = ob.footprint()
            obj = look(0.55, 0.95, 0.9)
            for i in range(4):
                a, b = fp[i], fp[(i + 1) % 4]
                # CCW footprint: the outside is on the right of d = b - a, where d x z points.
                d = b - a
                out.append(
                    Surface(
                        f"{ob.kind}{k}_side{i}",
                        (a[0], a[1], 0.0),
                        (d[0], d[1], 0.0),
                        (0, 0, top),
                        seed(),
                        tint(),
                        **obj,
                    )
                )
            if ob.kind == "box":
                e1, e2 = fp[1] - fp[0], fp[3] - fp[0]
                out.append(
                    Surface(
                        f"box{k}_top",
                        (fp[0][0], fp[0][1], top),
                        (e1[0], e1[1], 0),
                        (e2[0], e2[1], 0),
                        seed(),
                        tint(),
                        **obj,
                    )
                )
        out.extend(self.extra_surfaces)
        return out

    def inside_free_space(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: points (N, 2) inside the rooms, at least ``margin`` from every wall
        and from every obstacle footprint (each footprint grown by ``margin`` along its
        edge normals)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        inside = self._inside_union(xy)
        if margin > 0:
            inside &= self._distance_to_outline(xy) >= margin
        if self.obstacles:
            a, n = self._obstacle_edges
            # (N, K, 4): signed distances to the edge lines, outward positive
            side = np.einsum("nkec,kec->nke", xy[:, None, None, :] - a[None], n)
            inside &= ~np.all(side <= margin, axis=2).any(axis=1)
        return inside

    def _inside_union(self, xy: np.ndarray) -> np.ndarray:
        inside = np.zeros(len(xy), dtype=bool)
        for x0, y0, x1, y1 in self.rooms:
            inside |= (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
        return inside

    def _distance_to_outline(self, xy: np.ndarray) -> np.ndarray:
        """(N,) distance of each point to the nearest edge of the outline."""
        a, ab = self._outline_edges
        d = xy[:, None, :] - a[None]  # (N, M, 2)
        t = np.clip(np.einsum("nmc,mc->nm", d, ab) / np.einsum("mc,mc->m", ab, ab), 0.0, 1.0)
        return np.min(np.linalg.norm(d - t[:, :, None] * ab[None], axis=2), axis=1)

    @functools.cached_property
    def floor_segments(self) -> np.ndarray:
        """(S, 2, 2) wall and obstacle edges in the floor plane: the outline's, then each
        footprint's (end points, metres)."""
        a = self._outline_edges[0]
        segs = [np.stack([a, np.roll(a, -1, axis=0)], axis=1)]
        segs += [np.stack([fp, np.roll(fp, -1, axis=0)], axis=1) for fp in self.obstacle_polygons()]
        return np.concatenate(segs)

    @functools.cached_property
    def _outline_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(M, 2) start points and (M, 2) vectors of the outline's edges."""
        poly = self.boundary()
        return poly, np.roll(poly, -1, axis=0) - poly

    @functools.cached_property
    def _obstacle_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, 4, 2) start points and (K, 4, 2) outward unit normals of the footprints' edges
        (counter-clockwise footprints)."""
        a = np.array([ob.footprint() for ob in self.obstacles])
        e = np.roll(a, -1, axis=1) - a
        n = np.stack([e[..., 1], -e[..., 0]], axis=-1)
        return a, n / np.linalg.norm(n, axis=-1, keepdims=True)

    def obstacle_polygons(self) -> list[np.ndarray]:
        """Footprints (4, 2) of the obstacles, for the planner."""
        return [ob.footprint() for ob in self.obstacles]

    def bounds(self) -> tuple[float, float, float, float]:
        r = np.array(self.rooms)
        return (
            float(r[:, 0].min()),
            float(r[:, 1].min()),
            float(r[:, 2].max()),
            float(r[:, 3].max()),
        )

    # ----------------------------------------------------------- description
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "kind": self.kind,
            "seed": self.seed,
            "wall_height": self.wall_height,
            "ceiling": self.ceiling,
            "texel_size": self.texel_size,
            "rooms": [list(r) for r in self.rooms],
            "obstacles": [
                {
                    "kind": o.kind,
                    "center": list(o.center),
                    "size": list(o.size),
                    "yaw": o.yaw,
                    "height": o.height,
                }
                for o in self.obstacles
            ],
            "extra_surfaces": [
                {
                    "name": s.name,
                    "origin": list(s.origin),
                    "u": list(s.u),
                    "v": list(s.v),
                    "texture_seed": s.texture_seed,
                    "tint": list(s.tint),
                    "photo": s.photo,
                    "photo_scale": s.photo_scale,
                    "albedo": s.albedo,
                    "contrast": s.contrast,
                }
                for s in self.extra_surfaces
            ],
        }

    @staticmethod
    def from_dict(d: dict[str, Any], source: str | Path | None = None) -> World:
        try:
            if d.get("format") != FORMAT:
                raise ValueError(f"format must be {FORMAT!r}, got {d.get('format')!r}")
            known = set(World(((0, 0, 1, 1),)).to_dict())
            unknown = set(d) - known
            if unknown:
                raise ValueError(f"unknown keys {sorted(unknown)}")
            world = World(
                rooms=tuple(tuple(float(x) for x in r) for r in d["rooms"]),
                wall_height=float(d.get("wall_height", 3.0)),
                ceiling=bool(d.get("ceiling", True)),
                obstacles=tuple(
                    Obstacle(
                        o["kind"],
                        tuple(map(float, o["center"])),
                        tuple(map(float, o["size"])),
                        float(o.get("yaw", 0.0)),
                        float(o.get("height", 1.0)),
                    )
                    for o in d.get("obstacles", [])
                ),
                seed=int(d.get("seed", 0)),
                texel_size=float(d.get("texel_size", 0.004)),
                kind=str(d.get("kind", "custom")),
                extra_surfaces=tuple(
                    Surface(
                        s["name"],
                        tuple(s["origin"]),
                        tuple(s["u"]),
                        tuple(s["v"]),
                        int(s["texture_seed"]),
                        tuple(s.get("tint", (1, 1, 1))),
                        s.get("photo"),
                        float(s.get("photo_scale", 0.005)),
                        float(s.get("albedo", 1.0)),
                        float(s.get("contrast", 1.0)),
                    )
                    for s in d.get("extra_surfaces", [])
                ),
            )
            world.check()
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise InputError(
                source, f"invalid world description ({type(exc).__name__}: {exc})"
            ) from None
        except InputError as exc:
            if exc.path is None and source is not None:
                raise InputError(source, exc.problem) from None
            raise
        return world

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @staticmethod
    def from_yaml(text: str, source: str | Path | None = None) -> World:
        try:
            d = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise InputError(source, f"not valid YAML ({str(exc).splitlines()[0]})") from None
        if not isinstance(d, dict):
            raise InputError(source, "a world description is a YAML mapping")
        return World.from_dict(d, source)

    @staticmethod
    def load(path: str | Path) -> World:
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "world file not found")
        return World.from_yaml(read_text(path, "world description"), path)

    def check(self) -> World:
        """Raise ValueError for a malformed world (a non-finite number, an empty room, ...) and
        InputError when its textures would exceed ``VSPLAM_MAX_WORLD_TEXELS``
        (:mod:`vsplam.datasets.limits`); returns the world."""
        if not self.rooms:
            raise ValueError("a world needs at least one room")
        for r in self.rooms:
            if len(r) != 4 or not all(_number(x) for x in r):
                raise ValueError(
                    f"room {r} is not 4 numbers (xmin, ymin, xmax, ymax) within "
                    f"{MAX_COORDINATE_M:g} m"
                )
            if r[2] <= r[0] or r[3] <= r[1]:
                raise ValueError(f"room {r} is empty")
        if not all(_number(x) for x in (self.wall_height, self.texel_size)):
            raise ValueError(
                f"wall height and texel size must be numbers within {MAX_COORDINATE_M:g} m"
            )
        if self.wall_height <= 0 or self.texel_size < MIN_TEXEL_M:
            raise ValueError(
                f"wall height must be positive and texel size at least {MIN_TEXEL_M:g} m"
            )
        for o in self.obstacles:
            if o.kind not in ("box", "pillar"):
                raise ValueError(f"obstacle kind must be box or pillar, got {o.kind!r}")
            numbers = (*o.center, *o.size, o.yaw, o.height)
            if len(o.center) != 2 or len(o.size) != 2 or not all(map(_number, numbers)):
                raise ValueError(
                    f"obstacle {o} must have a center (x, y), size (l, w), yaw and height "
                    f"within {MAX_COORDINATE_M:g}"
                )
            if min(o.size) <= 0 or o.height <= 0:
                raise ValueError(f"obstacle {o} must have a positive size and height")
        for s in self.extra_surfaces:
            vectors = (s.origin, s.u, s.v)
            if any(len(x) != 3 for x in vectors) or not all(
                _number(float(c)) for x in vectors for c in x
            ):
                raise ValueError(
                    f"surface {s.name!r}: origin, u and v must be 3 numbers within "
                    f"{MAX_COORDINATE_M:g} m"
                )
            if not (_number(s.photo_scale) and s.photo_scale >= MIN_TEXEL_M):
                raise ValueError(
                    f"surface {s.name!r}: photo_scale must be at least {MIN_TEXEL_M:g} m"
                )
            if float(np.linalg.norm(s.u)) == 0 or float(np.linalg.norm(s.v)) == 0:
                raise ValueError(f"surface {s.name!r}: u and v must not be zero")
        _union_outline(self.rooms)
        texels = self.texel_count()
        if texels > limit(MAX_WORLD_TEXELS):
            raise InputError(
                None,
                over_limit(
                    MAX_WORLD_TEXELS,
                    f"the world's textures at texel_size {self.texel_size:g} m are too large",
                    texels,
                    "texels",
                    "use a larger texel_size or a smaller world",
                ),
            )
        return self

    def texel_count(self) -> float:
        """Texels of every surface's texture at level 0 (area / texel size^2, each surface
        rounded up to whole texels as the renderer tiles it)."""
        total = 0.0
        for s in self.surfaces():
            texel = s.photo_scale if s.photo else self.texel_size
            lu, lv = s.size
            with np.errstate(over="ignore"):
                total += float(np.ceil(lu / texel - 1e-9) * np.ceil(lv / texel - 1e-9))
        return total

    # -------------------------------------------------------------- random
    @staticmethod
    def random(rng: np.random.Generator, kind: str = "room") -> World:
        """A random world of a kind: ``room`` (a room with obstacles), ``corridor`` (a
        corridor with a 90-degree turn), ``open`` (a large open area with clutter)."""
        if kind not in WORLD_KINDS:
            raise InputError(None, f"unknown world kind {kind!r}; valid: {', '.join(WORLD_KINDS)}")
        seed = int(rng.integers(0, 2**31 - 1))
        if kind == "room":
            w, d = rng.uniform(6, 10), rng.uniform(5, 8)
            rooms = ((0.0, 0.0, round(w, 2), round(d, 2)),)
            obstacles = _random_obstacles(rng, rooms[0], int(rng.integers(2, 5)), margin=1.2)
            return World(
                rooms, float(round(rng.uniform(2.6, 3.2), 2)), True, obstacles, seed, kind=kind
            )
        if kind == "corridor":
            width, l1, l2 = rng.uniform(2.0, 2.8), rng.uniform(8, 12), rng.uniform(6, 10)
            r1 = (0.0, 0.0, round(l1, 2), round(width, 2))
            r2 = (round(l1 - width, 2), round(width, 2), round(l1, 2), round(width + l2, 2))
            obstacles = _random_obstacles(
                rng,
                (0.0, 0.0, r1[2] - width, r1[3]),
                int(rng.integers(0, 2)),
                margin=0.8,
                max_size=0.5,
            )
            return World(
                (r1, r2), float(round(rng.uniform(2.5, 3.0), 2)), True, obstacles, seed, kind=kind
            )
        side = rng.uniform(14, 20)
        rooms = ((0.0, 0.0, round(side, 2), round(side, 2)),)
        obstacles = _random_obstacles(rng, rooms[0], int(rng.integers(8, 14)), margin=1.5)
        return World(rooms, 4.0, False, obstacles, seed, kind=kind)

    def with_obstacles(self, obstacles: tuple[Obstacle, ...]) -> World:
        return replace(self, obstacles=obstacles)


def _number(x: float) -> bool:
    """Whether ``x`` is a finite number within MAX_COORDINATE_M of zero."""
    return math.isfinite(x) and abs(x) <= MAX_COORDINATE_M


def _random_obstacles(
    rng: np.random.Generator,
    room: tuple[float, float, float, float],
    n: int,
    margin: float,
    max_size: float = 1.2,
) -> tuple[Obstacle, ...]:
    x0, y0, x1, y1 = room
    placed: list[Obstacle] = []
    for _ in range(200):
        if len(placed) == n:
            break
        kind = "pillar" if rng.random() < 0.3 else "box"
        size = (
            (round(rng.uniform(0.3, 0.5), 2),) * 2
            if kind == "pillar"
            else (round(rng.uniform(0.4, max_size), 2), round(rng.uniform(0.4, max_size), 2))
        )
        c = (
            round(rng.uniform(x0 + margin, x1 - margin), 2),
            round(rng.uniform(y0 + margin, y1 - margin), 2),
        )
        ob = Obstacle(
            kind,
            c,
            size,
            round(float(rng.uniform(0, np.pi / 2)), 3),
            round(float(rng.uniform(0.5, 1.2)), 2),
        )
        r = np.hypot(*size) / 2
        if all(
            np.hypot(c[0] - o.center[0], c[1] - o.center[1]) > r + np.hypot(*o.size) / 2 + 1.0
            for o in placed
        ):
            placed.append(ob)
    return tuple(placed)


def _union_outline(rooms: tuple[tuple[float, float, float, float], ...]) -> np.ndarray:
    """CCW outline of a union of axis-aligned rectangles (a simple polygon).

    Computed on the grid of all rectangle coordinates: a grid edge is on the outline when
    exactly one of its two cells is inside; edges are chained and collinear runs merged.
    """
    xs = sorted({float(v) for r in rooms for v in (r[0], r[2])})
    ys = sorted({float(v) for r in rooms for v in (r[1], r[3])})
    inside = np.zeros((len(xs) - 1, len(ys) - 1), dtype=bool)
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            cx, cy = (xs[i] + xs[i + 1]) / 2, (ys[j] + ys[j + 1]) / 2
            inside[i, j] = any(r[0] < cx < r[2] and r[1] < cy < r[3] for r in rooms)

    def cell(i: int, j: int) -> bool:
        return 0 <= i < inside.shape[0] and 0 <= j < inside.shape[1] and bool(inside[i, j])

    edges: dict[tuple[float, float], tuple[float, float]] = {}
    for i in range(len(xs)):
        for j in range(len(ys) - 1):  # vertical grid edges x = xs[i]
            left, right = cell(i - 1, j), cell(i, j)
            if left != right:  # directed so that the interior is on its left
                if right:
                    a, b = (xs[i], ys[j + 1]), (xs[i], ys[j])
                else:
                    a, b = (xs[i], ys[j]), (xs[i], ys[j + 1])
                edges[a] = b
    for j in range(len(ys)):
        for i in range(len(xs) - 1):  # horizontal grid edges y = ys[j]
            below, above = cell(i, j - 1), cell(i, j)
            if below != above:
                a, b = (
                    ((xs[i], ys[j]), (xs[i + 1], ys[j]))
                    if above
                    else ((xs[i + 1], ys[j]), (xs[i], ys[j]))
                )
                edges[a] = b
    if not edges:
        raise ValueError("rooms enclose no area")
    start = min(edges)
    loop = [start]
    while True:
        nxt = edges.pop(loop[-1])
        if nxt == start:
            break
        loop.append(nxt)
    if edges:
        raise ValueError("rooms must form one connected region without holes")
    pts = np.array(loop)
    keep = []
    for k in range(len(pts)):
        p, c, n = pts[k - 1], pts[k], pts[(k + 1) % len(pts)]
        e1, e2 = c - p, n - c
        if abs(e1[0] * e2[1] - e1[1] * e2[0]) > 1e-12:
            keep.append(c)
    return np.array(keep)


def demo_world() -> World:
    """The built-in default: an 8 x 6 m room with a pillar and two boxes in the middle,
    which a camera circling the centre at 1.5 to 2.5 m passes without touching."""
    obstacles = (
        Obstacle("pillar", (4.0, 3.0), (0.4, 0.4), 0.3),
        Obstacle("box", (3.3, 2.6), (0.6, 0.5), 0.5, 0.7),
        Obstacle("box", (4.8, 3.4), (0.5, 0.8), 1.0, 0.9),
    )
    return World(((0.0, 0.0, 8.0, 6.0),), 2.8, True, obstacles, seed=7, kind="room")


def world_from_spec(spec: str) -> World:
    """A world from a YAML file path, ``demo``, or ``KIND[:SEED]`` (room, corridor, open)."""
    if spec == "demo":
        return demo_world()
    kind, _, seed = spec.partition(":")
    if kind in WORLD_KINDS and not Path(spec).exists():
        try:
            rng = np.random.default_rng(int(seed or 0))
        except ValueError:
            raise InputError(None, f"world seed must be an integer, got {seed!r}") from None
        return World.random(rng, kind)
    return World.load(spec)
