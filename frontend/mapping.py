"""New map points when a keyframe is added (the paper's Sec. II-A.2 rules, as PTAM does):

1. candidates: FAST corners of the new keyframe, every level, with a Shi-Tomasi score above
   a threshold, one per grid cell (non-maximum suppression), away from existing points;
2. search along the epipolar line in the nearest keyframe that sees the same scene from
   some baseline (:func:`partner_keyframe`), from the nearest depth the points
   in view allow (min / f) out to (in effect) infinity, at FAST corners near the segment;
3. accept the lowest zero-mean SSD below a threshold (absolute, as PTAM, and relative to the
   template's own contrast), refine it to sub-pixel;
4. triangulate; reject low-parallax points and points behind a camera or badly reprojected.

With a rolling shutter the search runs on the images' raw positions; both measurements are
then moved to their global-shutter positions (each keyframe's own motion, the point's
first triangulated depth) and triangulated again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.poses import invert_transform
from vsplam.frontend import rolling_shutter as rs
from vsplam.frontend.config import MappingConfig
from vsplam.frontend.features import grid_select, shi_tomasi, to_level, to_level0
from vsplam.frontend.geometry import project_points, triangulate
from vsplam.frontend.mapstate import KeyframeData
from vsplam.frontend.patches import PATCH, best_pairs, integer_patches, refine_subpixel, zero_mean


@dataclass(frozen=True)
class NewPoints:
    xyz: np.ndarray  # (N, 3) world
    level: np.ndarray  # (N,) level of the source patch
    uv_new: np.ndarray  # (N, 2) level-0 pixel in the new keyframe (global shutter)
    uv_other: np.ndarray  # (N, 2) level-0 pixel in the other keyframe (global shutter)
    uv_src: np.ndarray  # (N, 2) level-0 image position of the source patch in the new keyframe


VIEW_GRID = (6, 4)
"""Columns and rows of the grid over a keyframe's image whose rays measure view overlap."""


def view_overlap(
    camera: CameraModel, T_world_a: np.ndarray, T_world_b: np.ndarray, depth: float
) -> float:
    """The fraction of camera a's view that camera b sees (both (4, 4) camera-to-world): of
    a grid of rays over a's image (:data:`VIEW_GRID`, cell centres), placed at ``depth`` (m,
    along a's optical axis), those in front of b and inside its image."""
    nu, nv = VIEW_GRID
    u, v = np.meshgrid(
        (np.arange(nu) + 0.5) * camera.width / nu, (np.arange(nv) + 0.5) * camera.height / nv
    )
    xy = camera.unproject(np.c_[u.ravel(), v.ravel()])
    X = (np.c_[xy, np.ones(len(xy))] * depth) @ T_world_a[:3, :3].T + T_world_a[:3, 3]
    uv, z = project_points(camera, invert_transform(T_world_b), X)
    inside = (
        (z > 0)
        & np.all(np.isfinite(uv), axis=1)
        & (uv[:, 0] >= 0)
        & (uv[:, 0] < camera.width)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] < camera.height)
    )
    return float(inside.mean())


def partner_keyframe(
    camera: CameraModel,
    kf: KeyframeData,
    others: list[KeyframeData],
    depth: float,
    config: MappingConfig,
) -> KeyframeData:
    """The keyframe whose epipolar lines new points of ``kf`` are searched along: the
    nearest of ``others`` that sees ``config.partner_min_overlap`` of ``kf``'s view
    (:func:`view_overlap` at the median scene depth ``depth``) from a baseline of at least
    ``config.partner_min_baseline`` times that depth; without one, the one with that
    baseline that sees most of it; without any, the nearest."""
    bases = [float(np.linalg.norm(k.center - kf.center)) for k in others]
    order = sorted(range(len(others)), key=bases.__getitem__)
    best, best_overlap = others[order[0]], 0.0
    for i in order:
        other = others[i]
        if bases[i] < config.partner_min_baseline * depth:
            continue
        overlap = view_overlap(camera, kf.T_world_cam, other.T_world_cam, depth)
        if overlap >= config.partner_min_overlap:
            return other
        if overlap > best_overlap:
            best, best_overlap = other, overlap
    return best


def _segment_pairs(
    level, a: np.ndarray, b: np.ndarray, band: float
) -> tuple[np.ndarray, np.ndarray]:
    """(query, corner) pairs with the corner within ``band`` of the segment a-b (level px)."""
    mid = (a + b) / 2
    half = np.linalg.norm(b - a, axis=1) / 2 + band
    q, c = level.corners_near(mid, half)
    if len(q) == 0:
        return q, c
    p = level.corners[c]
    d = b[q] - a[q]
    L2 = np.maximum((d * d).sum(1), 1e-12)
    t = np.clip(((p - a[q]) * d).sum(1) / L2, 0.0, 1.0)
    dist = np.linalg.norm(p - (a[q] + t[:, None] * d), axis=1)
    keep = dist <= band
    return q[keep], c[keep]


def new_points(
    camera: CameraModel,
    kf: KeyframeData,
    other: KeyframeData,
    existing_uv: np.ndarray,
    depth_range: tuple[float, float],
    config: MappingConfig,
    readout: float = 0.0,
) -> NewPoints:
    """Triangulated new points between keyframe ``kf`` (their source) and ``other``.

    ``existing_uv``: image positions of the points already measured in ``kf`` (level 0);
    ``readout``: the rolling shutter (see :mod:`vsplam.frontend.rolling_shutter`).
    """
    T1 = invert_transform(kf.T_world_cam)
    T2 = invert_transform(other.T_world_cam)
    dmin, dmax = (
        depth_range[0] / config.depth_range_factor,
        depth_range[1] * config.max_depth_factor,
    )
    out = []
    for lvl, level in enumerate(kf.levels):
        if len(level.corners) == 0 or lvl >= len(other.levels):
            continue
        scores = shi_tomasi(level.image, level.corners)
        cand = np.flatnonzero(scores >= config.shi_tomasi_min)
        if len(cand) == 0:
            continue
        uv0 = to_level0(level.corners[cand], lvl)
        if len(existing_uv):
            from scipy.spatial import cKDTree

            d, _ = cKDTree(existing_uv).query(uv0)
            keep = d >= config.min_distance_to_existing_px * max(1, 2**lvl) / 2
            cand, uv0 = cand[keep], uv0[keep]
        pick = grid_select(
            level.corners[cand], scores[cand], 2 * PATCH, config.max_candidates_per_level
        )
        cand, uv0 = cand[pick], uv0[pick]
        if len(cand) == 0:
            continue
        xy = camera.unproject(uv0)
        rays = np.c_[xy, np.ones(len(xy))]
        R_wc, c_w = kf.T_world_cam[:3, :3], kf.T_world_cam[:3, 3]
        near = (rays * dmin) @ R_wc.T + c_w
        far = (rays * dmax) @ R_wc.T + c_w
        e_near, z_near = project_points(camera, T2, near)
        e_far, z_far = project_points(camera, T2, far)
        ok = (
            np.all(np.isfinite(e_near), axis=1)
            & np.all(np.isfinite(e_far), axis=1)
            & (z_near > 0)
            & (z_far > 0)
        )
        if not ok.any():
            continue
        idx = np.flatnonzero(ok)
        a, b = to_level(e_near[idx], lvl), to_level(e_far[idx], lvl)
        target = other.levels[lvl]
        q, c = _segment_pairs(target, a, b, config.epipolar_band_px)
        if len(q) == 0:
            continue
        templates = integer_patches(level.image, level.corners[cand[idx]])
        zm = zero_mean(templates)
        best, ssd = best_pairs(target.image, target.corners, q, c, zm)
        energy = np.einsum("ij,ij->i", zm, zm)  # the template's own zero-mean SSD to a flat patch
        relative = (
            config.max_relative_zssd * energy[q[best]]
            if np.isfinite(config.max_relative_zssd)
            else np.inf  # off (inf * 0 would refuse a flat template)
        )
        best = best[
            (ssd[best] < config.max_zssd_per_pixel * PATCH * PATCH) & (ssd[best] < relative)
        ]
        if len(best) == 0:
            continue
        rows = q[best]
        pos, conv = refine_subpixel(
            target.image,
            target.corners[c[best]],
            templates[rows],
            config.subpixel_iterations,
            config.subpixel_max_shift,
        )
        rows, pos = rows[conv], pos[conv]
        if len(rows) == 0:
            continue
        uv_src = uv0[idx[rows]]
        uv_new, uv_other = uv_src, to_level0(pos, lvl)
        X, angle, err = triangulate(camera, T1, T2, uv_new, uv_other)
        if readout != 0.0:
            X0 = np.nan_to_num(X)
            uv_new = rs.to_global(camera, uv_new, rs.image_flow(camera, T1, kf.twist, X0), readout)
            uv_other = rs.to_global(
                camera, uv_other, rs.image_flow(camera, T2, other.twist, X0), readout
            )
            X, angle, err = triangulate(camera, T1, T2, uv_new, uv_other)
        good = (angle >= config.min_parallax_deg) & (err <= config.max_reprojection_px * 2**lvl)
        if good.any():
            out.append(
                NewPoints(
                    X[good], np.full(good.sum(), lvl), uv_new[good], uv_other[good], uv_src[good]
                )
            )
    if not out:
        return NewPoints(
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
            np.zeros((0, 2)),
            np.zeros((0, 2)),
            np.zeros((0, 2)),
        )
    return NewPoints(
        *(
            np.concatenate([getattr(p, f) for p in out])
            for f in ("xyz", "level", "uv_new", "uv_other", "uv_src")
        )
    )
