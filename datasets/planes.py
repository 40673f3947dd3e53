"""The dense planar map's data model, shared by the backend (which builds it), the planner
(which avoids it) and the tools (which write, export and evaluate it).

Frames: everything is in the map frame of one segment of a run (``map<k>``, the frame of
:class:`vsplam.datasets.mapdata.MapSnapshot` positions; metres up to the monocular scale).
A plane is ``n . x + d = 0`` with ``n`` a unit normal pointing towards the cameras that see it.
Each plane has an in-plane frame: a point ``x`` on the plane has coordinates
``(u, v) = ((x - origin) . axes[:, 0], (x - origin) . axes[:, 1])``, and
``x = origin + axes @ (u, v)``; ``axes`` (3, 2) are orthonormal and orthogonal to ``n``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vsplam.datasets.mapdata import _frozen


@dataclass(frozen=True)
class PlaneSegment:
    """One plane of the map.

    Attributes:
        id: stable id within its map.
        normal: (3,) unit normal (map frame), towards the cameras that see the plane.
        offset: d of ``n . x + d = 0`` (map units).
        origin: (3,) a point on the plane, the origin of its in-plane frame.
        axes: (3, 2) orthonormal in-plane axes.
        polygons: the plane's extent, one or more simple polygons, each (K, 2) in-plane
            coordinates (map units), counter-clockwise.
        point_ids: (M,) ids of the map points that support the plane.
        keyframe_ids: (L,) ids of the keyframes that observe those points.
        rms: RMS distance of the supporting points to the plane (map units).
    """

    id: int
    normal: np.ndarray
    offset: float
    origin: np.ndarray
    axes: np.ndarray
    polygons: tuple[np.ndarray, ...]
    point_ids: np.ndarray
    keyframe_ids: np.ndarray
    rms: float = 0.0

    def __post_init__(self) -> None:
        n = np.array(self.normal, dtype=np.float64).reshape(3)
        norm = float(np.linalg.norm(n))
        if not np.isfinite(norm) or norm < 1e-9:
            raise ValueError(f"plane {self.id}: normal must be a finite non-zero vector")
        n = n / norm
        n.setflags(write=False)
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "offset", float(self.offset))
        origin = np.array(self.origin, dtype=np.float64).reshape(3)
        origin.setflags(write=False)
        object.__setattr__(self, "origin", origin)
        axes = np.array(self.axes, dtype=np.float64).reshape(3, 2)
        axes.setflags(write=False)
        object.__setattr__(self, "axes", axes)
        polys = tuple(_frozen(p, np.float64, (2,), "polygon") for p in self.polygons)
        object.__setattr__(self, "polygons", polys)
        object.__setattr__(self, "point_ids", _frozen(self.point_ids, np.int64, (), "point_ids"))
        object.__setattr__(
            self, "keyframe_ids", _frozen(self.keyframe_ids, np.int64, (), "keyframe_ids")
        )

    def to_plane(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 2) in-plane coordinates of points (N, 3) (projected onto the plane)."""
        return (np.asarray(xyz, dtype=np.float64) - self.origin) @ self.axes

    def to_map(self, uv: np.ndarray) -> np.ndarray:
        """(N, 3) map-frame points of in-plane coordinates (N, 2)."""
        return self.origin + np.asarray(uv, dtype=np.float64) @ self.axes.T

    def distance(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) signed distances of points (N, 3) to the plane (positive on the normal's side)."""
        return np.asarray(xyz, dtype=np.float64) @ self.normal + self.offset

    @property
    def area(self) -> float:
        """Area of the plane's polygons (map units squared)."""
        return float(sum(abs(polygon_signed_area(p)) for p in self.polygons))


def polygon_signed_area(p: np.ndarray) -> float:
    """Signed area of a simple polygon (K, 2) (shoelace): positive when counter-clockwise."""
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def plane_frame(normal: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), axes (3, 2)) of an in-plane frame: the origin ``point`` projected onto
    the plane through it, the first axis the horizontal-most direction in the plane (the
    one closest to the map's x-z plane for a camera map whose y points down), the second
    ``n x axis0``."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    ref = np.array([0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    a0 = np.cross(ref, n)
    a0 /= np.linalg.norm(a0)
    a1 = np.cross(n, a0)
    return np.asarray(point, dtype=np.float64).copy(), np.c_[a0, a1]


@dataclass(frozen=True)
class PlaneRaster:
    """The dense pixels fused on one plane: a grid of square cells over the plane's in-plane
    frame.

    Attributes:
        plane_id: the plane's id.
        cell: cell size (map units).
        uv0: (2,) in-plane coordinates of the lower-left corner of cell (0, 0).
        color: (H, W, 3) uint8 RGB, mean of the photo-consistent observations (0 where none).
        coverage: (H, W) uint16 number of keyframe observations fused into each cell.
    """

    plane_id: int
    cell: float
    uv0: np.ndarray
    color: np.ndarray
    coverage: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "uv0", np.array(self.uv0, dtype=np.float64).reshape(2))
        color = np.array(self.color, dtype=np.uint8)
        coverage = np.array(self.coverage, dtype=np.uint16)
        if color.ndim != 3 or color.shape[2] != 3 or color.shape[:2] != coverage.shape:
            raise ValueError(
                f"plane {self.plane_id}: color (H, W, 3) and coverage (H, W) differ: "
                f"{color.shape} and {coverage.shape}"
            )
        color.setflags(write=False)
        coverage.setflags(write=False)
        object.__setattr__(self, "color", color)
        object.__setattr__(self, "coverage", coverage)

    def cell_centres(self) -> np.ndarray:
        """(H, W, 2) in-plane coordinates of the cell centres."""
        h, w = self.coverage.shape
        j, i = np.meshgrid(np.arange(w), np.arange(h))
        return self.uv0 + self.cell * (np.stack([j, i], axis=-1) + 0.5)


@dataclass(frozen=True)
class DenseMap:
    """The dense planar map of one segment of a run.

    Attributes:
        segment: the run's map segment (frame ``map<segment>``).
        planes: the plane segments.
        rasters: one raster per plane that has dense pixels (same order as the planes they
            belong to; a plane without any has none).
        points: (N, 3) float64 dense points (map frame): the centres of covered cells.
        colors: (N, 3) uint8 RGB of the points.
        point_plane: (N,) int64 id of the plane each point lies on.
        metres_per_unit: metric scale of the map frame when known (from ground truth or the
            camera height), else None.
    """

    segment: int
    planes: tuple[PlaneSegment, ...]
    rasters: tuple[PlaneRaster, ...] = ()
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    point_plane: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    metres_per_unit: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "planes", tuple(self.planes))
        object.__setattr__(self, "rasters", tuple(self.rasters))
        object.__setattr__(self, "points", _frozen(self.points, np.float64, (3,), "points"))
        object.__setattr__(self, "colors", _frozen(self.colors, np.uint8, (3,), "colors"))
        object.__setattr__(
            self, "point_plane", _frozen(self.point_plane, np.int64, (), "point_plane")
        )
        if not (len(self.points) == len(self.colors) == len(self.point_plane)):
            raise ValueError("dense points, colors and point_plane differ in length")
        ids = [p.id for p in self.planes]
        if len(set(ids)) != len(ids):
            raise ValueError("plane ids are not unique")
        missing = {r.plane_id for r in self.rasters} - set(ids)
        if missing:
            raise ValueError(f"rasters of unknown planes {sorted(missing)}")

    def plane(self, plane_id: int) -> PlaneSegment:
        for p in self.planes:
            if p.id == plane_id:
                return p
        raise KeyError(plane_id)
