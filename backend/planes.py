"""Planar segments of a sparse map: the planes of the paper's "dense mapping over planar
segments" (:class:`vsplam.datasets.planes.PlaneSegment`).

Frames and units: everything is in the map frame of one segment (``map<k>``, the frame of
:class:`~vsplam.datasets.mapdata.MapSnapshot` positions). A monocular map has an arbitrary
scale, so every distance threshold of :class:`PlaneConfig` is a fraction of the map's *scale*
``L``: the median depth (camera-frame z) of the segment's map points in the keyframes that
observe them. Areas are fractions of ``L**2``. The same map at another scale gives the same
planes, scaled.

Method (:func:`extract_planes`):

1. **Points.** The keyframes of the segment, the points they created or observe (finite
   positions only), and the observations between them; a point's source keyframe counts as
   one that observes it.
2. **Robust multi-plane fit.** Open3D's RANSAC (``PointCloud.segment_plane``, seeded through
   ``open3d.utility.random.seed``, with early termination off so that every iteration runs
   and the result does not depend on thread timing) on the points not yet explained, again
   and again. Each plane's inliers are refitted by least squares (SVD) and re-selected a few
   times, which makes the inlier set a fixed point independent of the RANSAC sample.
3. **Connected parts.** The inliers' in-plane coordinates are rasterised at ``cell_size``;
   cells closer than ``2 * connect_cells + 1`` cells (Chebyshev) are connected (the cells,
   dilated by ``connect_cells``, touch). Each connected part is a candidate segment: two
   coplanar walls far apart, or a table top and a box top at the same height, are separate
   unless their points connect.
4. **Merge.** Candidates from different rounds whose normals agree within
   ``merge_angle_deg``, whose offsets agree within ``merge_offset`` and whose cells touch are
   merged and refitted.
5. **Refine.** Every point observed by the keyframes that observe a plane's points is a
   candidate support of that plane if it lies within ``distance_threshold`` of it and inside
   its dilated footprint; a point goes to its nearest such plane. Each plane is refitted by
   SVD to its support (``refine_iterations`` times). Its normal points towards the mean
   camera centre of the keyframes that observe its points.
6. **Extent.** The support's in-plane coordinates are rasterised, closed morphologically
   (dilated by ``connect_cells``, eroded back: gaps between sparse points fill, the outline
   does not grow), and each outer contour (``cv2.findContours`` on the raster upsampled
   twice, so it runs a quarter cell inside the outer edges of the boundary cells) simplified
   by ``cv2.approxPolyDP`` to within ``polygon_tolerance`` cells. Holes are not kept. The
   area depends on the point density (docs/dense.md): sparse points leave the outline short
   of the surface's edge.
7. **Keep** the planes with at least ``min_points`` points, ``min_keyframes`` observing
   keyframes, a width of at least ``min_width * L``, an area of at least
   ``min_area * L**2``, a support fraction of at least ``min_support_fraction`` (supporting
   points over supporting plus unexplained points within ``support_band`` thresholds of the
   plane, inside its footprint) and an RMS of at most ``max_rms`` thresholds: a cloud of
   noisy points, such as a distant wall triangulated with little parallax, has many points
   near any plane through it, few on it, and fills the slab evenly.

A map without planes (too few points, a wall seen from too few keyframes, collinear points)
gives an empty tuple and one warning; degenerate input never raises.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass, fields, replace
from typing import Any

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from vsplam.datasets.errors import ConfigError, VsplamError
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.planes import PlaneSegment, plane_frame, polygon_signed_area

log = logging.getLogger(__name__)

MAX_RASTER_SIDE = 2048
"""Largest side of a polygon raster (cells); a larger part is rasterised at a coarser cell."""


@dataclass(frozen=True)
class PlaneConfig:
    """Plane extraction settings. ``L`` is the map's scale: the median depth of the segment's
    map points in their observing keyframes (map units), see :mod:`vsplam.backend.planes`.

    Attributes:
        distance_threshold: RANSAC inlier distance and support distance to a plane
            (fraction of L; 0.015 is 5 cm at a median depth of 3.5 m).
        ransac_iterations: RANSAC samples per plane (count).
        seed: Open3D's random seed for the RANSAC rounds (round k uses seed + k).
        max_rounds: RANSAC rounds at most (count).
        max_failures: stop after this many consecutive rounds that yield no candidate (count).
        cell_size: side of the in-plane raster cells (fraction of L; 0.04 is 14 cm at 3.5 m).
        connect_cells: dilation radius that connects a plane's points, and closes its
            outline (cells).
        polygon_tolerance: ``cv2.approxPolyDP`` tolerance of the outlines (cells).
        min_points: supporting points a plane needs (count).
        min_keyframes: keyframes that must observe a plane's points (count).
        min_area: area a plane's polygons need (fraction of L squared, i.e. map units
            squared divided by L**2; 0.02 is 0.25 m^2 at a median depth of 3.5 m).
        min_width: the support's width across its longest in-plane direction, sqrt(12)
            times its standard deviation there (the width of a uniformly sampled strip), must
            be at least this (fraction of L): points along a line span no plane.
        min_support_fraction: supporting points over supporting plus unexplained points
            within ``support_band`` of the plane in its footprint (fraction, 0..1); points of
            planes at more than ``junction_angle_deg`` to it (a wall meeting the floor) are
            explained.
        support_band: half-width of that band (multiples of ``distance_threshold``).
        junction_angle_deg: see ``min_support_fraction`` (degrees).
        max_rms: largest RMS distance of the support to its plane (fraction of
            ``distance_threshold``): a plane's points concentrate near it (RMS about
            0.33 of the threshold for Gaussian noise of a third of it), a slice through a
            cloud of noisy points fills the slab evenly (RMS 0.58 of it).
        merge_angle_deg: largest angle between the normals of planes that merge (degrees).
        merge_offset: largest distance of each plane's centroid to the other's plane for a
            merge (fraction of L).
        refine_iterations: support re-selection and SVD refits per plane (count).
        scale: the map's scale L (map units) to use instead of the median depth; 0:
            measured.
    """

    distance_threshold: float = 0.015
    ransac_iterations: int = 1000
    seed: int = 0
    max_rounds: int = 30
    max_failures: int = 3
    cell_size: float = 0.04
    connect_cells: int = 1
    polygon_tolerance: float = 0.5
    min_points: int = 20
    min_keyframes: int = 3
    min_area: float = 0.02
    min_width: float = 0.03
    min_support_fraction: float = 0.6
    support_band: float = 3.0
    junction_angle_deg: float = 30.0
    max_rms: float = 0.45
    merge_angle_deg: float = 3.0
    merge_offset: float = 0.015
    refine_iterations: int = 3
    scale: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"planes.{f.name}: must be a finite number, got {v!r}")
            if v < 0:
                raise ConfigError(f"planes.{f.name}: must be >= 0, got {v}")
            if isinstance(f.default, int):
                if v != int(v):
                    raise ConfigError(f"planes.{f.name}: must be an integer, got {v}")
                object.__setattr__(self, f.name, int(v))
        for name in ("distance_threshold", "cell_size", "ransac_iterations", "merge_offset"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"planes.{name}: must be > 0, got {getattr(self, name)}")
        if self.min_support_fraction > 1:
            raise ConfigError(
                f"planes.min_support_fraction: must be in [0, 1], got {self.min_support_fraction}"
            )


# ----------------------------------------------------------------------------- helpers
def _open3d() -> Any:
    """The open3d module, imported on first use."""
    try:
        import open3d
    except ImportError as exc:
        raise VsplamError(
            f"plane extraction needs Open3D ({exc}): pip install -e '.[dense]'"
        ) from None
    return open3d


def _fit(P: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Least-squares plane of points P (N, 3): (unit normal (3,), offset d of n.x + d = 0,
    centroid (3,), singular values (3,) descending)."""
    c = P.mean(axis=0)
    _, s, vt = np.linalg.svd(P - c, full_matrices=False)
    n = vt[-1]
    n = n / np.linalg.norm(n)
    if len(s) < 3:
        s = np.r_[s, np.zeros(3 - len(s))]
    return n, float(-n @ c), c, s


def _is_planar_patch(s: np.ndarray) -> bool:
    """The singular values (3,) of a point set span an area (not a line or a point)."""
    return bool(s[0] > 0 and s[1] > 1e-6 * s[0])


def _cells(uv: np.ndarray, cell: float) -> np.ndarray:
    """(N, 2) int64 cell indices (column, row) of in-plane coordinates uv (N, 2)."""
    return np.floor(uv / cell).astype(np.int64)


def _cell_components(cells: np.ndarray, reach: int) -> np.ndarray:
    """(N,) int64 component label of each cell (N, 2): cells within Chebyshev distance
    ``reach`` are connected. Labels are numbered in order of first appearance."""
    n = len(cells)
    if n == 0:
        return np.zeros(0, np.int64)
    uniq, inv = np.unique(cells, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    pairs = cKDTree(uniq).query_pairs(reach + 0.5, p=np.inf, output_type="ndarray")
    m = len(uniq)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(m, m))
    _, lab = connected_components(graph, directed=False)
    lab = lab[inv]
    # renumber by first appearance, so that labels do not depend on np.unique's order
    _, first = np.unique(lab, return_index=True)
    order = np.argsort(np.argsort(first))
    return order[lab].astype(np.int64)


def _in_footprint(cells: np.ndarray, query: np.ndarray, reach: int) -> np.ndarray:
    """(M,) bool: query cells (M, 2) within Chebyshev distance ``reach`` of a cell (N, 2)."""
    if len(cells) == 0 or len(query) == 0:
        return np.zeros(len(query), bool)
    d, _ = cKDTree(np.unique(cells, axis=0)).query(
        query, k=1, p=np.inf, distance_upper_bound=reach + 0.5
    )
    return np.isfinite(d)


def _polygons(uv: np.ndarray, cell: float, connect: int, tolerance: float) -> list[np.ndarray]:
    """Outlines of in-plane points uv (N, 2): each (K, 2) counter-clockwise, in-plane
    coordinates (largest first). The points' cells (side ``cell``) are closed morphologically
    by ``connect`` cells; each outer contour, traced on the raster upsampled twice, runs a
    quarter cell inside the outer edges of its boundary cells and is simplified to
    ``tolerance`` cells."""
    if len(uv) == 0:
        return []
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    span = float(np.max(hi - lo))
    if span / cell > MAX_RASTER_SIDE:
        cell = span / MAX_RASTER_SIDE
    pad = connect + 2
    c = _cells(uv, cell)
    c0 = c.min(axis=0) - pad
    ij = c - c0
    w, h = (ij.max(axis=0) + pad + 1).tolist()
    mask = np.zeros((h, w), np.uint8)
    mask[ij[:, 1], ij[:, 0]] = 255
    if connect > 0:
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * connect + 1, 2 * connect + 1))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    # fine pixel (row i, column j) has its centre at in-plane (c0 + ((j, i) + 0.5) / 2) * cell
    fine = np.repeat(np.repeat(mask, 2, axis=0), 2, axis=1)
    contours, _ = cv2.findContours(fine, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for ct in contours:
        ap = cv2.approxPolyDP(ct, 2 * tolerance, True).reshape(-1, 2).astype(np.float64)
        if len(ap) < 3:
            continue
        poly = ((ap + 0.5) / 2 + c0) * cell
        signed = polygon_signed_area(poly)
        if abs(signed) <= 1e-9 * cell * cell:
            continue
        out.append(poly if signed > 0 else poly[::-1].copy())
    # largest first, a stable order
    out.sort(key=lambda p: (-_area(p), float(p[0, 0]), float(p[0, 1])))
    return out


def _area(p: np.ndarray) -> float:
    return abs(polygon_signed_area(p))


@dataclass
class _Plane:
    """A working plane: support (indices into the segment's points) and its fit."""

    idx: np.ndarray
    n: np.ndarray
    d: float
    c: np.ndarray


def _make(P: np.ndarray, idx: np.ndarray) -> _Plane | None:
    idx = np.sort(np.asarray(idx, np.int64))
    if len(idx) < 3:
        return None
    n, d, c, s = _fit(P[idx])
    if not _is_planar_patch(s):
        return None
    return _Plane(idx, n, d, c)


@dataclass(frozen=True)
class _Segment:
    """The segment's points and what is known about them."""

    ids: np.ndarray  # (N,) point ids
    xyz: np.ndarray  # (N, 3) map frame
    obs_point: np.ndarray  # (M,) row in xyz of each observation (incl. source keyframes)
    obs_kf: np.ndarray  # (M,) keyframe id of each observation
    kf_ids: np.ndarray  # (K,) the segment's keyframe ids
    centres: np.ndarray  # (K, 3) their camera centres
    scale: float  # L, map units


def _segment_points(snap: MapSnapshot, segment: int, config: PlaneConfig) -> _Segment | str:
    """The segment's points, or why there is nothing to fit (a string)."""
    kf = snap.keyframes
    in_seg = kf.segment == segment
    kf_ids = kf.ids[in_seg]
    if len(kf_ids) == 0:
        return f"segment {segment} has no keyframes"
    T = kf.T_world_cam[in_seg]
    p, obs = snap.points, snap.observations
    o_in = np.isin(obs.keyframe_ids, kf_ids)
    keep = np.isin(p.source_keyframe, kf_ids) | np.isin(p.ids, obs.point_ids[o_in])
    keep &= np.isfinite(p.xyz_world).all(axis=1)
    ids, xyz, src = p.ids[keep], p.xyz_world[keep], p.source_keyframe[keep]
    if len(ids) == 0:
        return "no map points"
    order = np.argsort(ids, kind="stable")
    ids, xyz, src = ids[order], xyz[order], src[order]
    o_pid = obs.point_ids[o_in]
    o_kf = obs.keyframe_ids[o_in]
    known = np.isin(o_pid, ids)
    o_row = np.searchsorted(ids, o_pid[known])
    o_kf = o_kf[known]
    s_known = np.isin(src, kf_ids)
    rows = np.r_[o_row, np.flatnonzero(s_known)].astype(np.int64)
    kfs = np.r_[o_kf, src[s_known]].astype(np.int64)
    pair = np.unique(np.c_[rows, kfs], axis=0)
    rows, kfs = pair[:, 0], pair[:, 1]
    kf_order = np.argsort(kf_ids)
    kf_row = kf_order[np.searchsorted(kf_ids, kfs, sorter=kf_order)]
    R, C = T[kf_row, :3, :3], T[kf_row, :3, 3]
    z = np.einsum("ni,ni->n", R[:, :, 2], xyz[rows] - C)
    if config.scale > 0:
        scale = float(config.scale)
    else:
        z = z[np.isfinite(z) & (z > 0)]
        if len(z) == 0:
            return "no map point lies in front of a keyframe that observes it"
        scale = float(np.median(z))
        if not scale > 0:
            return "the map's scale (median point depth) is zero"
    return _Segment(ids, xyz, rows, kfs, kf_ids, T[:, :3, 3], scale)


# ----------------------------------------------------------------------------- main
def extract_planes(
    snapshot: MapSnapshot, segment: int, config: PlaneConfig = PlaneConfig()
) -> tuple[PlaneSegment, ...]:
    """The planar segments of one segment of a map.

    Args:
        snapshot: the map (keyframes, points, observations; map frame, arbitrary scale).
        segment: the map segment (``Keyframes.segment``) whose keyframes and points are used.
        config: thresholds (relative to the map's scale, see :class:`PlaneConfig`).

    Returns:
        The planes, ids 0, 1, ... in order of decreasing support; each with its unit normal
        towards the cameras that observe it, offset, in-plane frame (:func:`plane_frame`
        at the support's centroid), counter-clockwise polygons (in-plane coordinates, map
        units), supporting point ids (sorted), observing keyframe ids (sorted) and the RMS
        distance of its support (map units). Empty, with one warning, when the map has no
        plane.

    Raises:
        VsplamError: Open3D is not installed.
    """
    o3d = _open3d()
    seg = _segment_points(snapshot, segment, config)
    if isinstance(seg, str):
        return _none(segment, seg)
    c = config
    P, L = seg.xyz, seg.scale
    N = len(P)
    if N < max(c.min_points, 3):
        return _none(segment, f"{N} map points, at least {max(c.min_points, 3)} are needed")
    thr, cell, reach = c.distance_threshold * L, c.cell_size * L, 2 * c.connect_cells + 1

    # 2-3. RANSAC rounds on the unexplained points, split into connected parts
    candidates: list[_Plane] = []
    remaining = np.arange(N)
    failures = 0
    for k in range(c.max_rounds):
        if len(remaining) < max(c.min_points, 3) or failures >= c.max_failures:
            break
        inl = _ransac(o3d, P[remaining], thr, c.ransac_iterations, c.seed + k)
        if inl is None or len(inl) < c.min_points:
            break  # no plane of min_points points is left
        plane = _make(P, remaining[inl])
        if plane is not None:
            plane = _reselect(P, remaining, plane, thr, c.refine_iterations)
        taken = remaining[inl] if plane is None else plane.idx  # degenerate: drop the sample
        remaining = np.setdiff1d(remaining, taken, assume_unique=True)
        found = 0
        for part in _split(P, plane, cell, reach) if plane is not None else []:
            if len(part) >= c.min_points and (q := _make(P, part)) is not None:
                candidates.append(q)
                found += 1
        failures = 0 if found else failures + 1
    if not candidates:
        return _none(
            segment, f"no planar patch of at least {c.min_points} points among {N} map points"
        )

    # 4. merge coplanar touching candidates
    candidates = _merge(P, candidates, c, L)

    # 5. refine: support from the observing keyframes' points, nearest plane wins
    point_kf = _point_keyframes(seg)
    planes = candidates
    for _ in range(max(c.refine_iterations, 1)):
        planes = _reassign(P, planes, seg, point_kf, thr, cell, c.connect_cells)
        if not planes:
            break

    # 6-7. final connected parts, outlines, filters
    owner = np.full(N, -1, np.int64)
    for k, q in enumerate(planes):
        owner[q.idx] = k
    kf_order = np.argsort(seg.kf_ids)
    out: list[PlaneSegment] = []
    rejected: dict[str, int] = {}
    for q in planes:
        # points of planes at a junction with this one are explained; the others are not
        across = np.array([_angle_deg(q.n, o.n) > c.junction_angle_deg for o in planes] + [False])
        explained = across[owner]
        for part in _split(P, q, cell, reach):
            r = _make(P, part) if len(part) >= c.min_points else None
            if r is None:
                rejected["points"] = rejected.get("points", 0) + 1
                continue
            if _width(P[r.idx], r.n) < c.min_width * L:
                rejected["width"] = rejected.get("width", 0) + 1
                continue
            kfs = np.unique(seg.obs_kf[np.isin(seg.obs_point, r.idx)])
            if len(kfs) < c.min_keyframes:
                rejected["keyframes"] = rejected.get("keyframes", 0) + 1
                continue
            centres = seg.centres[kf_order[np.searchsorted(seg.kf_ids, kfs, sorter=kf_order)]]
            n, d = (r.n, r.d) if r.n @ centres.mean(axis=0) + r.d >= 0 else (-r.n, -r.d)
            origin, axes = plane_frame(n, r.c)
            polys = _polygons(
                (P[r.idx] - origin) @ axes, cell, c.connect_cells, c.polygon_tolerance
            )
            if sum(_area(p) for p in polys) < c.min_area * L * L:
                rejected["area"] = rejected.get("area", 0) + 1
                continue
            band = thr * c.support_band
            if _support_fraction(P, r, explained, band, cell, c.connect_cells) < (
                c.min_support_fraction
            ):
                rejected["support"] = rejected.get("support", 0) + 1
                continue
            dist = P[r.idx] @ n + d
            rms = float(np.sqrt(np.mean(dist**2)))
            if rms > c.max_rms * thr:
                rejected["rms"] = rejected.get("rms", 0) + 1
                continue
            out.append(
                PlaneSegment(
                    id=-1,
                    normal=n,
                    offset=d,
                    origin=origin,
                    axes=axes,
                    polygons=tuple(polys),
                    point_ids=seg.ids[r.idx],
                    keyframe_ids=kfs,
                    rms=rms,
                )
            )
    if not out:
        why = ", ".join(f"{v} {_REJECTED[k]}" for k, v in sorted(rejected.items()))
        return _none(
            segment,
            f"no plane with at least {c.min_points} points, {c.min_keyframes} keyframes and "
            f"area {c.min_area:g} L^2 (L = {L:.4g}) among {N} map points"
            + (f"; candidates rejected: {why}" if why else ""),
        )
    out.sort(key=lambda p: (-len(p.point_ids), int(p.point_ids[0])))
    result = [replace(p, id=i) for i, p in enumerate(out)]
    log.debug("segment %d: %d planes from %d points (L = %.4g)", segment, len(result), N, L)
    return tuple(result)


_REJECTED = {
    "area": "too small",
    "keyframes": "seen by too few keyframes",
    "points": "too few points",
    "rms": "too rough",
    "support": "too little support",
    "width": "too narrow",
}


def _none(segment: int, reason: str) -> tuple[PlaneSegment, ...]:
    warnings.warn(f"no planes in map segment {segment}: {reason}", stacklevel=3)
    return ()


def _ransac(o3d: Any, P: np.ndarray, thr: float, iterations: int, seed: int) -> np.ndarray | None:
    """(M,) sorted inlier rows of P (N, 3) of Open3D's RANSAC plane, or None if it fails."""
    if len(P) < 3:
        return None
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(P)))
    o3d.utility.random.seed(int(seed))
    try:
        # probability 1: no early termination, every sample is drawn whatever the threads do
        _, inl = pc.segment_plane(float(thr), 3, int(iterations), 1.0)
    except RuntimeError as exc:  # degenerate input (e.g. all points equal)
        log.debug("segment_plane failed: %s", exc)
        return None
    return np.sort(np.asarray(inl, np.int64))


def _reselect(
    P: np.ndarray, pool: np.ndarray, plane: _Plane, thr: float, iterations: int
) -> _Plane | None:
    """Refit a plane to the pool's points (rows of P) within ``thr`` of it, a few times."""
    for _ in range(max(iterations, 1)):
        sel = pool[np.abs(P[pool] @ plane.n + plane.d) < thr]
        if np.array_equal(sel, plane.idx):
            break
        q = _make(P, sel)
        if q is None:
            return None
        plane = q
    return plane


def _split(P: np.ndarray, plane: _Plane, cell: float, reach: int) -> list[np.ndarray]:
    """The plane's support split into spatially connected parts (rows of P), largest first."""
    origin, axes = plane_frame(plane.n, plane.c)
    lab = _cell_components(_cells((P[plane.idx] - origin) @ axes, cell), reach)
    parts = [plane.idx[lab == k] for k in range(int(lab.max()) + 1)] if len(lab) else []
    parts.sort(key=lambda a: (-len(a), int(a[0])))
    return parts


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def _merge(P: np.ndarray, planes: list[_Plane], c: PlaneConfig, L: float) -> list[_Plane]:
    """Merge planes with agreeing normals and offsets whose cells touch, until none do."""
    cell, reach = c.cell_size * L, 2 * c.connect_cells + 1
    planes = list(planes)
    changed = True
    while changed:
        changed = False
        for i in range(len(planes)):
            for j in range(i + 1, len(planes)):
                a, b = planes[i], planes[j]
                if _angle_deg(a.n, b.n) > c.merge_angle_deg:
                    continue
                if abs(b.c @ a.n + a.d) > c.merge_offset * L or (
                    abs(a.c @ b.n + b.d) > c.merge_offset * L
                ):
                    continue
                origin, axes = plane_frame(a.n, a.c)
                ca = _cells((P[a.idx] - origin) @ axes, cell)
                cb = _cells((P[b.idx] - origin) @ axes, cell)
                if not _in_footprint(ca, cb, reach).any():
                    continue
                m = _make(P, np.union1d(a.idx, b.idx))
                if m is None:
                    continue
                planes[i] = m
                del planes[j]
                changed = True
                break
            if changed:
                break
    return planes


def _point_keyframes(seg: _Segment) -> tuple[np.ndarray, np.ndarray]:
    """Observations sorted by point row: (point rows (M,), keyframe ids (M,))."""
    order = np.lexsort((seg.obs_kf, seg.obs_point))
    return seg.obs_point[order], seg.obs_kf[order]


def _reassign(
    P: np.ndarray,
    planes: list[_Plane],
    seg: _Segment,
    point_kf: tuple[np.ndarray, np.ndarray],
    thr: float,
    cell: float,
    connect: int,
) -> list[_Plane]:
    """Each point observed by a plane's keyframes, within ``thr`` of the plane and inside
    its footprint (its cells dilated by ``connect``) goes to the nearest such plane; then
    every plane is refitted to its points."""
    N = len(P)
    rows, kfs = point_kf
    best = np.full(N, np.inf)
    owner = np.full(N, -1, np.int64)
    for k, q in enumerate(planes):
        seen_by = np.unique(kfs[np.isin(rows, q.idx)])
        pool = np.unique(rows[np.isin(kfs, seen_by)])
        pool = np.union1d(pool, q.idx)
        dist = np.abs(P[pool] @ q.n + q.d)
        near = dist < thr
        pool, dist = pool[near], dist[near]
        origin, axes = plane_frame(q.n, q.c)
        inside = _in_footprint(
            _cells((P[q.idx] - origin) @ axes, cell),
            _cells((P[pool] - origin) @ axes, cell),
            connect,
        )
        pool, dist = pool[inside], dist[inside]
        better = dist < best[pool]
        best[pool[better]] = dist[better]
        owner[pool[better]] = k
    out = []
    for k in range(len(planes)):
        q = _make(P, np.flatnonzero(owner == k))
        if q is not None:
            out.append(q)
    return out


def _support_fraction(
    P: np.ndarray, q: _Plane, explained: np.ndarray, band: float, cell: float, connect: int
) -> float:
    """Supporting points over supporting plus unexplained points (not on the plane nor
    ``explained`` (N,)) within ``band`` of the plane, inside its footprint."""
    other = np.ones(len(P), bool)
    other[q.idx] = False
    cand = np.flatnonzero(other & ~explained & (np.abs(P @ q.n + q.d) < band))
    if len(cand):
        origin, axes = plane_frame(q.n, q.c)
        inside = _in_footprint(
            _cells((P[q.idx] - origin) @ axes, cell),
            _cells((P[cand] - origin) @ axes, cell),
            connect,
        )
        cand = cand[inside]
    return len(q.idx) / (len(q.idx) + len(cand))


def _width(X: np.ndarray, n: np.ndarray) -> float:
    """Width of points X (M, 3) across their longest direction in the plane of normal n:
    sqrt(12) times the standard deviation along the second in-plane principal axis."""
    origin, axes = plane_frame(n, X.mean(axis=0))
    uv = (X - origin) @ axes
    s = np.linalg.svd(uv - uv.mean(axis=0), compute_uv=False)
    return float(math.sqrt(12.0) * s[-1] / math.sqrt(len(X)))
