"""Dense pixels on planes: keyframe images fused on each plane where they agree under the
plane's homography (issue 18; the paper's "dense mapping over planar segments").

Frames: everything is in the map frame of one segment (``map<k>``, map units: metres up to
the monocular scale); keyframe poses are ``T_world_cam`` (camera-to-map, 4x4); planes follow
:mod:`vsplam.datasets.planes` (``n . x + d = 0``, ``n`` towards the cameras, an in-plane
frame ``x = origin + axes @ (u, v)``). Pixels follow :mod:`vsplam.datasets.camera` (pixel
(0, 0) is the centre of the top-left pixel).

Method, for every plane:

1. *Which keyframes see it.* In each keyframe the plane's polygons are clipped in the camera
   frame to the view frustum (z > 0 and the four image sides), projected and filled with
   ``cv2.fillPoly``; of those pixels, the ones whose ray meets the plane in front of the
   camera at a viewing angle (between the ray and the normal) of at most
   ``max_angle_deg`` are the keyframe's *plane pixels*. A keyframe with fewer than
   ``min_plane_pixels`` of them does not see the plane. A plane seen by fewer than
   ``1 + min_agree`` keyframes gets no dense pixels and a warning.
2. *Photo-consistency.* Every keyframe that sees the plane is a reference in turn. Up to
   ``max_neighbours`` other keyframes that see the plane (those sharing most of the
   reference's plane pixels, at least ``min_overlap`` of them, with a baseline of at least
   ``min_baseline`` times the reference's median depth on the plane) are warped into the
   reference by the plane-induced homography (:func:`plane_homography`,
   ``cv2.warpPerspective``). The zero-mean normalised cross-correlation (ZNCC) of the
   reference and each warped image over a ``window`` x ``window`` window comes from box
   filters (``cv2.boxFilter``) of the images, their squares and their product. A neighbour
   *agrees* at a pixel where the window is inside both images, both windows have a grey-level
   standard deviation of at least ``min_std``, the plane point is in front of the neighbour at
   a viewing angle of at most ``max_angle_deg``, and the ZNCC is at least ``zncc_min``.
   A plane pixel with at least ``min_agree`` agreeing neighbours is *accepted*: under any
   other depth (an occluder in front of the plane, structure off the plane) the neighbours
   see other texture at the warped position and disagree. With ``planes_compete``, a
   reference pixel accepted on several planes goes to the one whose agreeing neighbours
   have the highest mean ZNCC (the first plane on a tie): near a corner or the foot of a
   wall, where two hypotheses differ by less than the window can tell at first, a pixel
   fits its own surface best.
3. *Fusion.* The plane carries a raster of square cells (:class:`PlaneRaster`) over the
   bounding box of its polygons in its in-plane frame. Each cell centre inside the polygons
   and in front of the reference is mapped into the reference by the plane-to-image
   homography (``cv2.warpPerspective`` of the accepted mask, nearest, and of the full-
   resolution colour image, bilinear); where it lands on an accepted pixel, the cell takes
   one observation: its colour is added and its coverage counted. A cell's colour is the
   mean over the keyframes that accepted it; its coverage the number of those keyframes.
   The dense points are the centres of the covered cells (map frame).

Photo-consistency runs on images shrunk by ``downsample`` (``cv2.resize``, INTER_AREA;
:meth:`CameraModel.scaled`); the colours come from the full-resolution images. A camera with
distortion ``none`` (or all-zero coefficients) is used exactly as it is. Images of a distorted
camera are first undistorted with ``cv2.remap`` onto a pinhole canvas with the same focal
lengths that holds the whole field of view (:func:`pinhole_canvas`, at most
``MAX_CANVAS_GROWTH`` times the image's sides); canvas pixels outside the image have no data
and are never used. Windows with less texture than ``min_std`` cannot be tested and are never
accepted, so uniform areas of a plane stay empty.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import ConfigError, InputError
from vsplam.datasets.planes import DenseMap, PlaneRaster, PlaneSegment, polygon_signed_area
from vsplam.datasets.poses import check_transform, invert_transform

log = logging.getLogger(__name__)

_FRUSTUM_MARGIN_PX = 2.0
"""Polygons are clipped this many pixels outside the image before they are filled."""
_OVERLAP_STRIDE = 4
"""Every this many-th plane pixel (in rows and columns) estimates a neighbour's overlap."""
_NEAR = 1e-9
"""Polygons are clipped to z >= this (map units) in the camera frame."""
MAX_CANVAS_GROWTH = 2.0
"""The undistorted (pinhole) canvas of a distorted camera is at most this many times the
image's width and height (:func:`pinhole_canvas`)."""


@dataclass(frozen=True)
class KeyframeImage:
    """One keyframe's image and pose.

    Attributes:
        id: keyframe id (unique among the keyframes passed to :func:`densify`).
        T_world_cam: (4, 4) float64 camera-to-map pose.
        image: (H, W, 3) uint8 RGB or (H, W) uint8 grey, as the camera took it (distorted
            if the camera is); copied and made read-only.
    """

    id: int
    T_world_cam: np.ndarray
    image: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "id", int(self.id))
        T = check_transform(np.array(self.T_world_cam, dtype=np.float64), f"keyframe {self.id}")
        if T.shape != (4, 4):
            raise ValueError(f"keyframe {self.id}: T_world_cam must be (4, 4), got {T.shape}")
        T.setflags(write=False)
        object.__setattr__(self, "T_world_cam", T)
        img = np.array(self.image)
        if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
            raise ValueError(
                f"keyframe {self.id}: image must be uint8 (H, W) or (H, W, 3), "
                f"got {img.dtype} {img.shape}"
            )
        img.setflags(write=False)
        object.__setattr__(self, "image", img)


@dataclass(frozen=True)
class DenseConfig:
    """Settings of :func:`densify` (see the module's method).

    Attributes:
        window: side of the ZNCC window, pixels of the working (downsampled) image; odd, >= 3.
        zncc_min: a neighbour agrees where the ZNCC is at least this (in [-1, 1]).
        min_agree: other keyframes that must agree for a pixel to be accepted (>= 2).
        min_std: grey levels (0..255); windows whose standard deviation is below this in the
            reference or the warped neighbour cannot be tested (ZNCC is noise there).
        max_angle_deg: degrees; largest angle between a viewing ray and the plane's normal,
            in the reference and in every agreeing neighbour.
        min_baseline: dimensionless; a neighbour's camera centre is at least this many times
            the reference's median depth on the plane away from the reference's (about the
            parallax in radians; smaller baselines cannot tell an occluder from the plane).
        max_neighbours: at most this many other keyframes are compared with each reference.
        min_overlap: fraction of the reference's plane pixels a neighbour must see.
        min_plane_pixels: pixels of the working image a keyframe must see of a plane to
            count as seeing it.
        downsample: factor (>= 1) the images are shrunk by for photo-consistency.
        cell: raster cell size, map units; 0 chooses ``cell_per_depth`` times the median depth
            (z along the optical axis) of the keyframes' plane pixels.
        cell_m: metres; the metric cell for a caller that knows the map's scale, who passes
            ``cell = cell_m / metres_per_unit`` (e.g. from ground truth or the camera height).
            ``densify`` itself reads only ``cell``.
        cell_per_depth: dimensionless; the automatic cell as a fraction of the median depth
            (0.005: 1.5 cm at 3 m, 1 cm at 2 m, about 1.2 pixel footprints of a 500 px focal
            length at ``downsample`` 2).
        max_raster_cells: a plane's raster has at most this many cells; a larger plane gets a
            coarser cell (and a warning).
        grow_passes: at most this many passes of region growing after the first
            (:func:`densify_grown`): each extends every plane's polygons
            ``grow_margin_cells`` beyond the cells fused so far and fuses again, so a plane
            reaches as far as its hypothesis holds in the images, not only as far as its map
            points.
        grow_margin_cells: raster cells a growing pass adds around the fused cells.
        grow_min_gain: growing stops after a pass that adds fewer dense points than this
            fraction of those before it (the planes have reached their surfaces' ends).
        grow_max_off: with the map points given to :func:`densify_grown`, a plane stops
            growing (and keeps the extent of its previous pass) once more than this share of
            the map points over the cells the pass added, within ``5 * grow_off_cells`` raster cells
            of the plane, lie more than ``grow_off_cells`` cells off it: the plane has grown
            over other structure that the photo-consistency could not tell from it.
        grow_off_cells: raster cells; see ``grow_max_off``.
        planes_compete: a reference pixel accepted on several planes is kept on the best
            of them only (see the module's method).
    """

    window: int = 7
    zncc_min: float = 0.7
    min_agree: int = 2
    min_std: float = 3.0
    max_angle_deg: float = 80.0
    min_baseline: float = 0.05
    max_neighbours: int = 4
    min_overlap: float = 0.2
    min_plane_pixels: int = 200
    downsample: float = 2.0
    cell: float = 0.0
    cell_m: float = 0.015
    cell_per_depth: float = 0.005
    max_raster_cells: int = 4_000_000
    grow_passes: int = 6
    grow_margin_cells: int = 20
    grow_min_gain: float = 0.01
    grow_max_off: float = 0.4
    grow_off_cells: float = 6.0
    planes_compete: bool = True

    def __post_init__(self) -> None:
        finite = all(math.isfinite(getattr(self, f)) for f in _FLOAT_FIELDS)
        checks = [
            ("window", self.window >= 3 and self.window % 2 == 1, "an odd integer >= 3"),
            ("zncc_min", -1.0 <= self.zncc_min <= 1.0, "in [-1, 1]"),
            ("min_agree", self.min_agree >= 2, ">= 2"),
            ("min_std", self.min_std >= 0.0, ">= 0"),
            ("max_angle_deg", 0.0 < self.max_angle_deg < 90.0, "in (0, 90)"),
            ("min_baseline", self.min_baseline >= 0.0, ">= 0"),
            ("max_neighbours", self.max_neighbours >= self.min_agree, ">= min_agree"),
            ("min_overlap", 0.0 <= self.min_overlap <= 1.0, "in [0, 1]"),
            ("min_plane_pixels", self.min_plane_pixels >= 1, ">= 1"),
            ("downsample", self.downsample >= 1.0, ">= 1"),
            ("cell", self.cell >= 0.0, ">= 0 (0: automatic)"),
            ("cell_m", self.cell_m > 0.0, "> 0"),
            ("cell_per_depth", self.cell_per_depth > 0.0, "> 0"),
            ("max_raster_cells", self.max_raster_cells >= 1, ">= 1"),
            ("grow_passes", self.grow_passes >= 0, ">= 0"),
            ("grow_margin_cells", self.grow_margin_cells >= 1, ">= 1"),
            ("grow_min_gain", self.grow_min_gain >= 0.0, ">= 0"),
            ("grow_max_off", 0.0 <= self.grow_max_off <= 1.0, "in [0, 1]"),
            ("grow_off_cells", self.grow_off_cells > 0.0, "> 0"),
        ]
        if not finite:
            bad = [f for f in _FLOAT_FIELDS if not math.isfinite(getattr(self, f))]
            raise ConfigError(f"dense.{bad[0]}: must be finite, got {getattr(self, bad[0])!r}")
        for name, ok, requirement in checks:
            if not ok:
                raise ConfigError(
                    f"dense.{name}: must be {requirement}, got {getattr(self, name)!r}"
                )


_FLOAT_FIELDS = (
    "zncc_min",
    "min_std",
    "max_angle_deg",
    "min_baseline",
    "min_overlap",
    "downsample",
    "cell",
    "cell_m",
    "cell_per_depth",
    "grow_min_gain",
    "grow_max_off",
    "grow_off_cells",
)


# ---------------------------------------------------------------------------- geometry
def plane_in_camera(
    T_world_cam: np.ndarray, normal: np.ndarray, offset: float
) -> tuple[np.ndarray, float]:
    """The plane ``n . x + d = 0`` (map frame) in a camera's frame: ``(n_c (3,), d_c)`` with
    ``n_c . X_c + d_c = 0``. ``n_c = R_world_cam^T n`` and ``d_c = n . c + d`` is the signed
    distance of the camera centre ``c`` from the plane (positive on the normal's side)."""
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    n = np.asarray(normal, dtype=np.float64)
    return R.T @ n, float(n @ c + offset)


def plane_homography(
    K: np.ndarray,
    T_world_ref: np.ndarray,
    T_world_other: np.ndarray,
    normal: np.ndarray,
    offset: float,
) -> np.ndarray:
    """(3, 3) homography that maps reference pixels to the other keyframe's pixels for points
    on the plane ``normal . x + offset = 0`` (map frame): ``p_other ~ H p_ref``.

    Derivation. Let ``T_other_ref = T_world_other^-1 T_world_ref = [R | t]`` (reference
    camera frame to the other's) and the plane in the reference frame ``n_r . X + d_r = 0``
    (:func:`plane_in_camera`; ``d_r > 0`` when the reference is on the normal's side). A point
    ``X_r`` on the plane has ``-n_r^T X_r / d_r = 1``, so
    ``X_o = R X_r + t = R X_r + t (-n_r^T X_r / d_r) = (R - t n_r^T / d_r) X_r``. With
    ``p_r = K X_r / z_r`` and ``p_o ~ K X_o``:
    ``H = K (R - t n_r^T / d_r) K^-1``. The third coordinate of ``H p_r`` (p_r = (u, v, 1))
    is ``z_o / z_r``: positive where the plane point is in front of both cameras.
    """
    n_r, d_r = plane_in_camera(T_world_ref, normal, offset)
    T_or = invert_transform(T_world_other) @ T_world_ref
    R, t = T_or[:3, :3], T_or[:3, 3]
    return K @ (R - np.outer(t, n_r) / d_r) @ np.linalg.inv(K)


def plane_to_image(K: np.ndarray, T_world_cam: np.ndarray, plane: PlaneSegment) -> np.ndarray:
    """(3, 3) homography from the plane's in-plane coordinates (u, v, 1) (map units) to a
    camera's pixels: ``p ~ K [R_cam_world axes | R_cam_world origin + t_cam_world] (u, v, 1)``.
    Its last row gives the z-depth of the plane point in the camera."""
    T_cw = invert_transform(T_world_cam)
    R, t = T_cw[:3, :3], T_cw[:3, 3]
    return K @ np.column_stack([R @ plane.axes, R @ plane.origin + t])


def _clip_halfspace(poly: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """Clip a polygon (N, 3) to ``a . X + b >= 0`` (Sutherland-Hodgman); (M, 3)."""
    if len(poly) == 0:
        return poly
    f = poly @ a + b
    if (f >= 0).all():
        return poly
    out = []
    n = len(poly)
    for i in range(n):
        j = (i + 1) % n
        if f[i] >= 0:
            out.append(poly[i])
        if (f[i] >= 0) != (f[j] >= 0):
            s = f[i] / (f[i] - f[j])
            out.append(poly[i] + s * (poly[j] - poly[i]))
    return np.array(out).reshape(-1, 3)


def _image_polygons(plane: PlaneSegment, T_world_cam: np.ndarray, cam: CameraModel) -> list:
    """The plane's polygons in a camera's pixels, clipped to the frustum (each (M, 2))."""
    T_cw = invert_transform(T_world_cam)
    m = _FRUSTUM_MARGIN_PX
    halfspaces = [
        (np.array([0.0, 0.0, 1.0]), -_NEAR),
        (np.array([cam.fx, 0.0, cam.cx + 0.5 + m]), 0.0),
        (np.array([-cam.fx, 0.0, cam.width - 0.5 + m - cam.cx]), 0.0),
        (np.array([0.0, cam.fy, cam.cy + 0.5 + m]), 0.0),
        (np.array([0.0, -cam.fy, cam.height - 0.5 + m - cam.cy]), 0.0),
    ]
    out = []
    for poly in plane.polygons:
        X = plane.to_map(poly) @ T_cw[:3, :3].T + T_cw[:3, 3]
        for a, b in halfspaces:
            X = _clip_halfspace(X, a, b)
        if len(X) >= 3:
            out.append(X[:, :2] / X[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy])
    return out


def _fill(shape: tuple[int, int], polygons: list) -> np.ndarray:
    """(H, W) uint8 mask (1 inside) of polygons in pixel coordinates (each filled alone)."""
    mask = np.zeros(shape, dtype=np.uint8)
    for p in polygons:
        cv2.fillPoly(mask, [np.round(p * 16.0).astype(np.int32)], 1, cv2.LINE_8, 4)
    return mask


# ------------------------------------------------------------------------------- views
@dataclass
class _View:
    """A keyframe prepared for matching."""

    id: int
    T_world_cam: np.ndarray  # (4, 4) camera-to-map
    grey: np.ndarray  # (h, w) uint8, working resolution, undistorted
    valid: np.ndarray  # (h, w) bool: the pixel has image data
    rgb: np.ndarray  # (H, W, 3) uint8, full resolution, undistorted

    @property
    def centre(self) -> np.ndarray:
        return self.T_world_cam[:3, 3]


@dataclass
class _Reference:
    """A reference keyframe's window statistics (working resolution, float32)."""

    a: np.ndarray  # (h, w) grey - 128
    mean: np.ndarray  # (h, w) window mean of a
    var: np.ndarray  # (h, w) window variance of a
    window_valid: np.ndarray  # (h, w) bool: the whole window has image data


class _Grid:
    """Normalised coordinates (x, y) = ((u - cx) / fx, (v - cy) / fy) of the working image's
    pixels, as a row (1, w) and a column (h, 1), float32."""

    def __init__(self, cam: CameraModel):
        self.x = ((np.arange(cam.width) - cam.cx) / cam.fx).astype(np.float32)[None, :]
        self.y = ((np.arange(cam.height) - cam.cy) / cam.fy).astype(np.float32)[:, None]
        self.ray_norm = np.sqrt(self.x * self.x + self.y * self.y + np.float32(1.0))

    def linear(self, a: np.ndarray) -> np.ndarray:
        """(h, w) float32 ``a . (x, y, 1)`` over the pixels, for a (3,)."""
        a = a.astype(np.float32)
        return a[0] * self.x + a[1] * self.y + a[2]


@dataclass(frozen=True)
class _Context:
    """What every step of one :func:`densify` call shares."""

    views: list[_View]
    pinhole: CameraModel  # full resolution, undistorted (the colours)
    work: CameraModel  # working resolution (photo-consistency)
    grid: _Grid
    config: DenseConfig
    cos_max: float  # cosine of max_angle_deg


@dataclass(frozen=True)
class _PlaneView:
    """What one keyframe sees of one plane (working resolution)."""

    view: int  # index into the views
    pixels: int  # number of plane pixels
    depth: float  # median z-depth of the plane pixels (map units)
    n_c: np.ndarray  # (3,) plane normal in the camera frame
    d_c: float  # camera-plane distance (map units)


def _box(x: np.ndarray, window: int) -> np.ndarray:
    return cv2.boxFilter(x, cv2.CV_32F, (window, window), borderType=cv2.BORDER_REFLECT_101)


def _prepare(
    kf: KeyframeImage,
    pinhole: CameraModel,
    work: CameraModel,
    maps: tuple[np.ndarray, np.ndarray] | None,
) -> _View:
    """Undistort (``maps``: onto the pinhole canvas) and shrink a keyframe's image."""
    img = kf.image
    rgb = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    valid = np.full(grey.shape, 255, dtype=np.uint8)
    if maps is not None:
        mx, my = maps
        rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        grey = cv2.remap(grey, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        valid = cv2.remap(valid, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    if (work.width, work.height) != (pinhole.width, pinhole.height):
        size = (work.width, work.height)
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
        valid = cv2.resize(valid, size, interpolation=cv2.INTER_AREA)
    return _View(kf.id, kf.T_world_cam, np.ascontiguousarray(grey), valid == 255, rgb)


def _reference(view: _View, window: int) -> _Reference:
    a = view.grey.astype(np.float32) - np.float32(128.0)
    mean = _box(a, window)
    var = _box(a * a, window) - mean * mean
    window_valid = _box(view.valid.astype(np.float32), window) > 1.0 - 1e-4
    return _Reference(a, mean, var, window_valid)


def _plane_pixels(
    plane: PlaneSegment, view: _View, ctx: _Context
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    """(mask (h, w) bool of the keyframe's plane pixels (the module's step 1), n_c . ray
    (h, w) float32, n_c (3,), d_c), or None when the camera is not on the plane's front side
    or no polygon is in view."""
    n_c, d_c = plane_in_camera(view.T_world_cam, plane.normal, plane.offset)
    if d_c <= 0.0:
        return None
    polygons = _image_polygons(plane, view.T_world_cam, ctx.work)
    if not polygons:
        return None
    inside = _fill((ctx.work.height, ctx.work.width), polygons).astype(bool)
    nr = ctx.grid.linear(n_c)  # n_c . ray; < 0 where the ray meets the plane in front
    mask = inside & view.valid & (-nr >= np.float32(ctx.cos_max) * ctx.grid.ray_norm)
    return mask, nr, n_c, d_c


def _plane_view(plane: PlaneSegment, k: int, ctx: _Context) -> _PlaneView | None:
    """Whether keyframe k sees the plane (at least ``min_plane_pixels`` plane pixels)."""
    found = _plane_pixels(plane, ctx.views[k], ctx)
    if found is None:
        return None
    mask, nr, n_c, d_c = found
    count = int(np.count_nonzero(mask))
    if count < ctx.config.min_plane_pixels:
        return None
    return _PlaneView(k, count, float(np.median(d_c / -nr[mask])), n_c, d_c)


# ------------------------------------------------------------------------ photo-consistency
def _neighbours(
    ref: _PlaneView,
    mask: np.ndarray,
    seen: list[_PlaneView],
    plane: PlaneSegment,
    ctx: _Context,
) -> list[_PlaneView]:
    """The other keyframes to compare with the reference (mask: its plane pixels), most
    overlapping first (ties: keyframe order)."""
    config, K = ctx.config, ctx.work.K
    rv = ctx.views[ref.view]
    rows, cols = np.nonzero(mask[::_OVERLAP_STRIDE, ::_OVERLAP_STRIDE])
    if len(rows) == 0:
        return []
    p = np.stack([cols, rows, np.ones_like(rows)]).astype(np.float64)
    p[:2] *= _OVERLAP_STRIDE
    K_inv = np.linalg.inv(K)
    z_r = ref.d_c / -(ref.n_c @ (K_inv @ p))  # z-depth of the sampled plane points
    scored = []
    for other in seen:
        ov = ctx.views[other.view]
        if other.view == ref.view or (
            np.linalg.norm(ov.centre - rv.centre) < config.min_baseline * ref.depth
        ):
            continue
        q = plane_homography(K, rv.T_world_cam, ov.T_world_cam, plane.normal, plane.offset) @ p
        front = q[2] > 1e-12
        in_img = front & ctx.work.in_image((q[:2] / np.where(front, q[2], 1.0)).T)
        # Viewing angle at the other camera: cos = d_o / |X_o|, X_o = z_r K^-1 H p.
        cos_o = other.d_c / (z_r * np.linalg.norm(K_inv @ q, axis=0))
        overlap = float(np.mean(in_img & (cos_o >= ctx.cos_max)))
        if overlap >= config.min_overlap:
            scored.append((-overlap, other.view, other))
    scored.sort(key=lambda s: (s[0], s[1]))
    return [s[2] for s in scored[: config.max_neighbours]]


def _agreement(
    ref: _PlaneView,
    stats: _Reference,
    other: _PlaneView,
    plane: PlaneSegment,
    ctx: _Context,
) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) bool: the neighbour agrees with the reference under the plane's homography;
    (h, w) float32: the ZNCC."""
    config, K, grid = ctx.config, ctx.work.K, ctx.grid
    rv, ov = ctx.views[ref.view], ctx.views[other.view]
    H = plane_homography(K, rv.T_world_cam, ov.T_world_cam, plane.normal, plane.offset)
    h, w = rv.grey.shape
    flags = cv2.WARP_INVERSE_MAP  # dst(p) = src(H p): reference pixel p, neighbour pixel H p
    b = cv2.warpPerspective(
        ov.grey.astype(np.float32) - np.float32(128.0),
        H,
        (w, h),
        flags=cv2.INTER_LINEAR | flags,
        borderMode=cv2.BORDER_CONSTANT,
    )
    valid = cv2.warpPerspective(
        ov.valid.astype(np.float32),
        H,
        (w, h),
        flags=cv2.INTER_NEAREST | flags,
        borderMode=cv2.BORDER_CONSTANT,
    )
    window = config.window
    window_valid = _box(valid, window) > 1.0 - 1e-4
    mb = _box(b, window)
    vb = _box(b * b, window) - mb * mb
    cov = _box(stats.a * b, window) - stats.mean * mb
    min_var = np.float32(config.min_std**2)
    textured = (stats.var >= min_var) & (vb >= min_var)
    zncc = cov / np.sqrt(np.maximum(stats.var * vb, np.float32(1e-12)))
    # Geometry at the other camera: X_o / z_r = M r, M = K^-1 H K = R - t n_r^T / d_r.
    M = np.linalg.inv(K) @ H @ K
    mx, my, mz = grid.linear(M[0]), grid.linear(M[1]), grid.linear(M[2])
    z_r = np.float32(ref.d_c) / np.maximum(-grid.linear(ref.n_c), np.float32(1e-12))
    dist_o = z_r * np.sqrt(mx * mx + my * my + mz * mz)
    seen = (mz > 0) & (np.float32(other.d_c) >= np.float32(ctx.cos_max) * dist_o)
    agree = seen & window_valid & stats.window_valid & textured
    return agree & (zncc >= np.float32(config.zncc_min)), zncc


def _accepted(
    ref: _PlaneView,
    mask: np.ndarray,
    stats: _Reference,
    neighbours: list[_PlaneView],
    plane: PlaneSegment,
    ctx: _Context,
) -> np.ndarray:
    """(h, w) bool: the reference's plane pixels at least ``min_agree`` neighbours agree on;
    (h, w) float32: the mean ZNCC of the agreeing neighbours there (-inf elsewhere)."""
    votes = np.zeros(mask.shape, dtype=np.uint8)
    total = np.zeros(mask.shape, dtype=np.float32)
    for other in neighbours:
        agree, zncc = _agreement(ref, stats, other, plane, ctx)
        votes += agree
        total += np.where(agree, zncc, np.float32(0.0))
    accepted = mask & (votes >= ctx.config.min_agree)
    score = np.full(mask.shape, -np.inf, np.float32)
    score[accepted] = total[accepted] / votes[accepted]
    return accepted, score


def _compete(scores: list[np.ndarray]) -> np.ndarray:
    """(h, w) int: for every pixel, the index of the best of the planes' scores (the first
    on a tie); meaningful where some score is finite."""
    return np.argmax(np.stack(scores), axis=0)


# ---------------------------------------------------------------------------------- fusion
@dataclass
class _Raster:
    """A plane's raster being accumulated: cell (j, i) has its centre at in-plane
    ``uv0 + cell * (j + 0.5, i + 0.5)``."""

    plane: PlaneSegment
    cell: float
    uv0: np.ndarray
    inside: np.ndarray  # (H, W) bool: the cell centre is inside the polygons
    color_sum: np.ndarray = field(init=False)  # (H, W, 3) float64
    coverage: np.ndarray = field(init=False)  # (H, W) int64

    def __post_init__(self) -> None:
        self.color_sum = np.zeros((*self.inside.shape, 3), dtype=np.float64)
        self.coverage = np.zeros(self.inside.shape, dtype=np.int64)

    def cell_to_plane(self, j0: int = 0, i0: int = 0) -> np.ndarray:
        """(3, 3) maps cell indices (j - j0, i - i0, 1) to in-plane (u, v, 1)."""
        c = self.cell
        return np.array(
            [
                [c, 0.0, self.uv0[0] + c * (j0 + 0.5)],
                [0.0, c, self.uv0[1] + c * (i0 + 0.5)],
                [0.0, 0.0, 1.0],
            ]
        )

    def result(self) -> PlaneRaster:
        n = np.maximum(self.coverage, 1)[..., None]
        color = np.where(self.coverage[..., None] > 0, np.round(self.color_sum / n), 0)
        return PlaneRaster(
            self.plane.id,
            self.cell,
            self.uv0,
            color.astype(np.uint8),
            np.minimum(self.coverage, np.iinfo(np.uint16).max).astype(np.uint16),
        )


def _make_raster(plane: PlaneSegment, cell: float, max_cells: int) -> _Raster:
    pts = np.concatenate(plane.polygons)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    size = np.maximum(hi - lo, 1e-12)
    cells = float(np.prod(np.ceil(size / cell)))
    if cells > max_cells:
        coarse = cell * math.sqrt(cells / max_cells) * 1.001
        log.warning(
            "plane %d: %.0f cells of %.4g map units exceed %d; using cells of %.4g",
            plane.id,
            cells,
            cell,
            max_cells,
            coarse,
        )
        cell = coarse
    w, h = (int(x) for x in np.maximum(np.ceil(size / cell), 1))
    filled = _fill((h, w), [(p - lo) / cell - 0.5 for p in plane.polygons])
    # fillPoly also takes the cells its outline touches: decide the band along the outline
    # exactly, so that every cell centre is inside the polygons.
    kernel = np.ones((3, 3), np.uint8)
    eroded = cv2.erode(filled, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    band = (cv2.dilate(filled, kernel) > 0) & (eroded == 0)
    inside = (filled > 0) & ~band
    i, j = np.nonzero(band)
    centres = lo + cell * (np.c_[j, i] + 0.5)
    inside[i, j] = _inside_polygons(centres, plane.polygons)
    return _Raster(plane, cell, lo, inside)


def _inside_polygons(points: np.ndarray, polygons: Sequence[np.ndarray]) -> np.ndarray:
    """(N,) bool: points (N, 2) inside any of the polygons (each (K, 2); even-odd rule,
    vectorised over points and edges)."""
    out = np.zeros(len(points), dtype=bool)
    x, y = points[:, :1], points[:, 1:]
    for poly in polygons:
        a, b = poly, np.roll(poly, -1, axis=0)  # edges a -> b, (K, 2) each
        crosses = (a[:, 1] > y) != (b[:, 1] > y)  # (N, K)
        dy = np.where(b[:, 1] == a[:, 1], 1.0, b[:, 1] - a[:, 1])
        x_cross = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / dy
        out |= (np.count_nonzero(crosses & (x < x_cross), axis=1) % 2) == 1
    return out


def _fuse(raster: _Raster, accepted: np.ndarray, view: _View, ctx: _Context) -> None:
    """Add the reference's accepted pixels to the raster (see the module's step 3)."""
    rows, cols = np.nonzero(accepted)
    if len(rows) == 0:
        return
    H_work = plane_to_image(ctx.work.K, view.T_world_cam, raster.plane)
    # The raster window the accepted pixels fall in (their rays meet the plane in front).
    q = np.linalg.solve(H_work, np.stack([cols, rows, np.ones_like(rows)]).astype(np.float64))
    uv = q[:2] / q[2]
    ji = (uv.T - raster.uv0) / raster.cell - 0.5
    h, w = raster.inside.shape
    j0, i0 = (max(0, math.floor(x) - 1) for x in ji.min(axis=0))
    j1, i1 = (math.ceil(x) + 2 for x in ji.max(axis=0))
    j1, i1 = min(j1, w), min(i1, h)
    if j1 <= j0 or i1 <= i0:
        return
    G = raster.cell_to_plane(j0, i0)
    size = (j1 - j0, i1 - i0)
    flags = cv2.WARP_INVERSE_MAP
    hit = cv2.warpPerspective(
        accepted.astype(np.uint8),
        H_work @ G,
        size,
        flags=cv2.INTER_NEAREST | flags,
        borderMode=cv2.BORDER_CONSTANT,
    )
    color = cv2.warpPerspective(
        view.rgb,
        plane_to_image(ctx.pinhole.K, view.T_world_cam, raster.plane) @ G,
        size,
        flags=cv2.INTER_LINEAR | flags,
        borderMode=cv2.BORDER_REPLICATE,
    )
    z = (H_work @ G)[2]  # z-depth of the cell centres in the camera: affine in (j, i)
    jj = np.arange(size[0], dtype=np.float64)[None, :]
    ii = np.arange(size[1], dtype=np.float64)[:, None]
    front = z[0] * jj + z[1] * ii + z[2] > 0
    take = (hit > 0) & front & raster.inside[i0:i1, j0:j1]
    raster.color_sum[i0:i1, j0:j1][take] += color[take]
    raster.coverage[i0:i1, j0:j1][take] += 1


# ------------------------------------------------------------------------------- the call
def _check_inputs(keyframes: Sequence[KeyframeImage], camera: CameraModel) -> None:
    ids = [kf.id for kf in keyframes]
    if len(set(ids)) != len(ids):
        raise ValueError("keyframe ids are not unique")
    for kf in keyframes:
        h, w = kf.image.shape[:2]
        if (w, h) != (camera.width, camera.height):
            raise InputError(
                None,
                f"keyframe {kf.id}: image is {w}x{h}, the camera {camera.width}x{camera.height}",
            )


def pinhole_canvas(
    camera: CameraModel, max_growth: float = MAX_CANVAS_GROWTH
) -> tuple[CameraModel, tuple[np.ndarray, np.ndarray] | None]:
    """The pinhole camera the images are matched in, and the ``cv2.remap`` maps (each
    (h, w) float32: canvas pixel -> pixel of the camera's image) that undistort an image onto
    it; None for a camera without distortion (which is its own pinhole camera).

    The canvas keeps the focal lengths and grows to hold the undistorted position of every
    image pixel, so no part of the field of view is cut off; its sides are at most
    ``max_growth`` times the image's (a wider field of view, a strong fisheye, is cropped
    around the principal point). Canvas pixels outside the image have no data.
    """
    pinhole = camera.without_distortion()
    if not camera.is_distorted:
        return pinhole, None
    w, h = camera.width, camera.height
    eu = np.linspace(-0.5, w - 0.5, 4 * w + 1)
    ev = np.linspace(-0.5, h - 0.5, 4 * h + 1)
    border = np.concatenate(
        [
            np.c_[eu, np.full_like(eu, -0.5)],
            np.c_[eu, np.full_like(eu, h - 0.5)],
            np.c_[np.full_like(ev, -0.5), ev],
            np.c_[np.full_like(ev, w - 0.5), ev],
        ]
    )
    xy = camera.unproject(border)
    lo = np.minimum(
        xy.min(axis=0), [(-0.5 - camera.cx) / camera.fx, (-0.5 - camera.cy) / camera.fy]
    )
    hi = np.maximum(
        xy.max(axis=0), [(w - 0.5 - camera.cx) / camera.fx, (h - 0.5 - camera.cy) / camera.fy]
    )
    f = np.array([camera.fx, camera.fy])
    span = f * (hi - lo)
    shrink = np.minimum(1.0, max_growth * np.array([w, h]) / span)
    lo, hi = lo * shrink, hi * shrink
    size = np.ceil(f * (hi - lo) - 1e-9).astype(int)
    cx, cy = -0.5 - f * lo
    canvas = CameraModel(int(size[0]), int(size[1]), camera.fx, camera.fy, cx, cy)
    vv, uu = np.mgrid[0 : canvas.height, 0 : canvas.width].astype(np.float64)
    rays = np.stack([(uu - cx) / camera.fx, (vv - cy) / camera.fy, np.ones_like(uu)], -1)
    uv = camera.project(rays.reshape(-1, 3))[0].reshape(canvas.height, canvas.width, 2)
    return canvas, (uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32))


def densify(
    planes: Sequence[PlaneSegment],
    keyframes: Sequence[KeyframeImage],
    camera: CameraModel,
    config: DenseConfig = DenseConfig(),
    segment: int = 0,
) -> DenseMap:
    """The dense pixels of keyframe images on planes (see the module's method).

    Args:
        planes: the map's planes (map frame).
        keyframes: keyframe images with their poses ``T_world_cam`` (map frame), taken by
            ``camera``.
        camera: the calibration of every image (distorted images are undistorted first).
        config: thresholds.
        segment: the map segment the planes and poses belong to.

    Returns:
        A DenseMap of the planes with one :class:`PlaneRaster` per plane that got dense
        pixels, and the dense points (N, 3) (map frame: centres of the covered cells), their
        colours (N, 3) uint8 RGB and plane ids (N,), plane by plane in the planes' order and
        cell by cell in row-major order within a raster. Deterministic. A plane seen by
        fewer than ``1 + config.min_agree`` keyframes (or without polygons) gets no dense
        pixels and a warning.
    """
    planes, keyframes = tuple(planes), tuple(keyframes)
    _check_inputs(keyframes, camera)
    pinhole, maps = pinhole_canvas(camera)
    work = pinhole if config.downsample == 1.0 else pinhole.scaled(1.0 / config.downsample)
    ctx = _Context(
        [_prepare(kf, pinhole, work, maps) for kf in keyframes],
        pinhole,
        work,
        _Grid(work),
        config,
        math.cos(math.radians(config.max_angle_deg)),
    )
    seen = [
        [pv for k in range(len(ctx.views)) if (pv := _plane_view(plane, k, ctx)) is not None]
        for plane in planes
    ]
    cell = config.cell or _auto_cell(seen, config)
    rasters = [_raster_or_warn(p, pv, cell, config) for p, pv in zip(planes, seen, strict=True)]
    # Reference by reference, so that one keyframe's window statistics live at a time.
    for k, view in enumerate(ctx.views):
        stats = None
        found: list[tuple[int, np.ndarray, np.ndarray]] = []  # plane index, accepted, score
        for i, plane in enumerate(planes):
            ref = next((pv for pv in seen[i] if pv.view == k), None)
            if rasters[i] is None or ref is None:
                continue
            mask = _plane_pixels(plane, view, ctx)[0]
            neighbours = _neighbours(ref, mask, seen[i], plane, ctx)
            if len(neighbours) < config.min_agree:
                log.debug(
                    "plane %d, keyframe %d: %d usable neighbours, %d needed",
                    plane.id,
                    view.id,
                    len(neighbours),
                    config.min_agree,
                )
                continue
            stats = stats or _reference(view, config.window)
            found.append((i, *_accepted(ref, mask, stats, neighbours, plane, ctx)))
        if config.planes_compete and len(found) > 1:
            best = _compete([score for _, _, score in found])
            found = [(i, acc & (best == j), score) for j, (i, acc, score) in enumerate(found)]
        for i, accepted, _ in found:
            _fuse(rasters[i], accepted, view, ctx)
    return _dense_map(segment, planes, rasters, seen, config)


def _auto_cell(seen: list[list[_PlaneView]], config: DenseConfig) -> float:
    """``cell_per_depth`` times the median over (plane, keyframe) of the median depth."""
    depths = [p.depth for pv in seen for p in pv]
    return config.cell_per_depth * (float(np.median(depths)) if depths else 1.0)


def _raster_or_warn(
    plane: PlaneSegment, seen: list[_PlaneView], cell: float, config: DenseConfig
) -> _Raster | None:
    """An empty raster for the plane, or None (and a warning) if it cannot get pixels."""
    if not any(len(p) >= 3 for p in plane.polygons):
        log.warning("plane %d: has no polygon; no dense pixels", plane.id)
        return None
    if len(seen) < 1 + config.min_agree:
        log.warning(
            "plane %d: seen by %d keyframe(s), %d needed for photo-consistency; no dense pixels",
            plane.id,
            len(seen),
            1 + config.min_agree,
        )
        return None
    return _make_raster(plane, cell, config.max_raster_cells)


def _dense_map(
    segment: int,
    planes: tuple[PlaneSegment, ...],
    rasters: list[_Raster | None],
    seen: list[list[_PlaneView]],
    config: DenseConfig,
) -> DenseMap:
    """The DenseMap of the accumulated rasters."""
    results, points, colors, ids = [], [], [], []
    for plane, raster, plane_views in zip(planes, rasters, seen, strict=True):
        if raster is None:
            continue
        covered = raster.coverage > 0
        if not covered.any():
            log.warning(
                "plane %d: seen by %d keyframes, but no pixel is photo-consistent in %d other "
                "keyframes with enough overlap and baseline; no dense pixels",
                plane.id,
                len(plane_views),
                config.min_agree,
            )
            continue
        result = raster.result()
        results.append(result)
        points.append(plane.to_map(result.cell_centres()[covered]))
        colors.append(result.color[covered])
        ids.append(np.full(int(covered.sum()), plane.id, dtype=np.int64))
    return DenseMap(
        segment,
        planes,
        tuple(results),
        np.concatenate(points) if points else np.zeros((0, 3)),
        np.concatenate(colors) if colors else np.zeros((0, 3), np.uint8),
        np.concatenate(ids) if ids else np.zeros(0, np.int64),
    )


def grown_planes(dense: DenseMap, margin_cells: int) -> tuple[PlaneSegment, ...]:
    """The planes of ``dense`` with polygons that reach ``margin_cells`` raster cells beyond
    the cells fused so far (and beyond their own polygons): the next pass of region growing,
    in which :func:`densify` tests the plane hypothesis on pixels next to those that held it.

    Each plane's new extent is the union of its polygons and its covered cells, dilated by
    ``margin_cells`` (a disc), traced by ``cv2.findContours`` (outer outlines, in-plane
    coordinates, counter-clockwise). A plane without a raster keeps its polygons."""
    rasters = {r.plane_id: r for r in dense.rasters}
    out = []
    for plane in dense.planes:
        r = rasters.get(plane.id)
        if r is None or not r.coverage.any() or margin_cells <= 0:
            out.append(plane)
            continue
        m = int(margin_cells)
        h, w = r.coverage.shape
        mask = np.zeros((h + 2 * m + 2, w + 2 * m + 2), np.uint8)
        origin = r.uv0 - r.cell * (m + 1)  # in-plane coordinates of mask cell (0, 0)'s corner
        mask[m + 1 : m + 1 + h, m + 1 : m + 1 + w] = r.coverage > 0
        polys = [(p - origin) / r.cell - 0.5 for p in plane.polygons]
        mask = np.maximum(mask, _fill(mask.shape, polys))
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * m + 1, 2 * m + 1))
        mask = cv2.dilate(mask, disc)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        polygons = []
        for c in contours:
            c = cv2.approxPolyDP(c, 1.0, True).reshape(-1, 2).astype(np.float64)
            if len(c) < 3:
                continue
            uv = origin + r.cell * (c + 0.5)
            if polygon_signed_area(uv) < 0:
                uv = uv[::-1]
            polygons.append(uv)
        out.append(dataclasses.replace(plane, polygons=tuple(polygons or plane.polygons)))
    return tuple(out)


def densify_grown(
    planes: Sequence[PlaneSegment],
    keyframes: Sequence[KeyframeImage],
    camera: CameraModel,
    config: DenseConfig = DenseConfig(),
    segment: int = 0,
    points: np.ndarray | None = None,
    point_ids: np.ndarray | None = None,
) -> DenseMap:
    """:func:`densify`, then up to ``config.grow_passes`` passes of region growing
    (:func:`grown_planes`): the planes' polygons become the extent their dense pixels reach.
    Growing stops after a pass that adds fewer than ``grow_min_gain`` times the dense points
    the growing planes had before it. With ``points`` (M, 3), the segment's map points (map
    frame), a plane whose covered cells hold too many map points off it
    (:func:`off_plane_share` over the cells the last pass added, above ``grow_max_off``)
    stops growing and keeps its previous extent; with their ``point_ids`` (M,) too, the points that support another plane do not
    count against a plane (where two planes meet, each one's points are near the other's
    border, and the planes compete for those pixels). The cell size of the first pass is
    kept for the later ones."""
    dense = densify(planes, keyframes, camera, config, segment)
    pts = None if points is None else np.asarray(points, float).reshape(-1, 3)
    ids = np.full(0 if pts is None else len(pts), -1, np.int64)
    if pts is not None and point_ids is not None:
        ids = np.asarray(point_ids, np.int64).reshape(len(pts))
    if pts is not None:
        finite = np.isfinite(pts).all(axis=1)
        pts, ids = pts[finite], ids[finite]
    support = {p.id: p.point_ids for p in planes}
    frozen: dict[int, PlaneSegment] = {}  # plane id -> the extent it keeps
    used = {p.id: p for p in dense.planes}  # the extents of the last pass
    previous = used  # and of the pass before it
    earlier: dict[int, PlaneRaster] = {}  # the rasters of the pass before the last
    for n in range(config.grow_passes):
        if not dense.rasters:
            break
        cell = dense.rasters[0].cell if config.cell == 0 else config.cell
        if pts is not None and n > 0:
            rasters = {r.plane_id: r for r in dense.rasters}
            for pid, plane in used.items():
                r = rasters.get(pid)
                if pid in frozen or r is None:
                    continue
                others = [v for k, v in support.items() if k != pid]
                mine = ~np.isin(ids, np.concatenate(others)) if others else np.ones(len(ids), bool)
                share = off_plane_share(
                    plane, r, pts[mine], config.grow_off_cells, earlier.get(pid)
                )
                if share > config.grow_max_off:
                    frozen[pid] = previous[pid]
                    log.debug("plane %d stops growing after pass %d", pid, n)
        grown = grown_planes(dense, config.grow_margin_cells)
        grown = tuple(frozen.get(p.id, p) for p in grown)
        previous, used = used, {p.id: p for p in grown}
        active = [p.id for p in grown if p.id not in frozen]
        if not active:
            break
        before = int(np.isin(dense.point_plane, active).sum())
        earlier = {r.plane_id: r for r in dense.rasters}
        dense = densify(grown, keyframes, camera, dataclasses.replace(config, cell=cell), segment)
        after = int(np.isin(dense.point_plane, active).sum())
        log.debug(
            "region growing pass %d: %d -> %d dense points on growing planes", n + 1, before, after
        )
        if after < (1.0 + config.grow_min_gain) * before:
            break
    return dense


def off_plane_share(
    plane: PlaneSegment,
    raster: PlaneRaster,
    points: np.ndarray,
    off_cells: float,
    before: PlaneRaster | None = None,
) -> float:
    """The share of the map points (M, 3) over the raster's covered cells (and, with
    ``before``, not over the cells covered there: the ring a growing pass added), within
    ``5 * off_cells`` cells of the plane, that lie more than ``off_cells`` cells off it (0
    when there is none)."""
    tol = off_cells * raster.cell
    s = points @ plane.normal + plane.offset
    near = np.abs(s) < 5.0 * tol
    uv = (points[near] - plane.origin) @ plane.axes
    over = _covered(raster, uv)
    if before is not None:
        over &= ~_covered(before, uv)
    if not over.any():
        return 0.0
    return float(np.mean(np.abs(s[near][over]) > tol))


def _covered(raster: PlaneRaster, uv: np.ndarray) -> np.ndarray:
    """(M,) bool: the in-plane points (M, 2) fall in covered cells of the raster."""
    j = np.floor((uv[:, 0] - raster.uv0[0]) / raster.cell).astype(np.int64)
    i = np.floor((uv[:, 1] - raster.uv0[1]) / raster.cell).astype(np.int64)
    h, w = raster.coverage.shape
    ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    out = np.zeros(len(uv), bool)
    out[ok] = raster.coverage[i[ok], j[ok]] > 0
    return out
