"""The renderer: exact perspective images and depth of a piecewise-planar world.

Each surface is cut into tiles of about ``tile_size`` metres with a texture of their own
(generated when first seen, cached). A frame is drawn tile by tile:

1. the tile's rectangle is moved to the camera frame, clipped to z > near and projected;
2. a mip level is chosen from the tile's texel footprint in pixels at its visible centre,
   so far or grazing surfaces are filtered instead of aliasing into false corners;
3. the level's texture is warped into the tile's bounding box by the plane's homography
   (``cv2.warpPerspective``, bilinear);
4. a z-buffer on inverse depth, which is affine in the pixel coordinates for a plane, keeps
   the nearest surface (``1/z = (n^T K^-1 [u v 1]^T) / d``).

Distorted cameras are rendered on a larger pinhole canvas and remapped with the camera
model, so a 3D point lands exactly where ``CameraModel.project`` puts it. Depth images hold
the z-depth (metres along the optical axis; 0 where no surface is seen).

Pixel convention (as everywhere in vsplam): pixel (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError
from vsplam.datasets.poses import invert_transform
from vsplam.datasets.sim.textures import mip_pyramid, photo_texture, procedural_texture
from vsplam.datasets.sim.world import Surface, World

_MAX_CANVAS_GROWTH = 3.0
_MIP_LEVELS = 8
_TILE_ALIGN = 1 << _MIP_LEVELS


@dataclass(frozen=True)
class RenderConfig:
    """How frames are rendered. Sensor effects are off by default (exact images).

    Attributes:
        color: BGR images (surface tints) instead of greyscale.
        tile_size: metres; surfaces are cut into tiles of at most this size.
        near: metres; geometry closer than this to the camera plane is clipped.
        mip_bias: added to the chosen mip level (positive blurs, negative sharpens).
        noise_sigma: Gaussian sensor noise, grey levels (0..255 scale).
        vignetting: strength in [0, 1]: intensity *= 1 - s + s * cos^4(angle off axis).
        gain_sigma: per-frame random-walk step of the log exposure gain (0 = constant).
        exposure_s: exposure time for motion blur, seconds (0 = no blur).
        blur_max_samples: upper bound on the sub-frames averaged for motion blur.
        background: grey level where no surface is seen.
        rolling_shutter: fraction of the frame interval that reading the rows top to bottom
            takes (0 = global shutter); the frame's pose is that of its middle row.
        rolling_shutter_bands: row bands rendered at their own pose (rolling shutter; odd,
            so that the middle band is centred on the frame time).
    """

    color: bool = False
    tile_size: float = 2.0
    near: float = 0.05
    mip_bias: float = 0.0
    noise_sigma: float = 0.0
    vignetting: float = 0.0
    gain_sigma: float = 0.0
    exposure_s: float = 0.0
    blur_max_samples: int = 8
    background: int = 0
    rolling_shutter: float = 0.0
    rolling_shutter_bands: int = 31


@dataclass
class _Tile:
    """Texels [c0, c1) x [r0, r1) of a surface's texture (texel size ``texel`` metres).
    Tile boundaries lie on multiples of 2^levels texels, so every mip level of a tile is
    aligned with the surface's texel grid."""

    surface: int
    corners: np.ndarray  # (4, 3) world frame, clipped to the surface
    c0: int
    r0: int
    texels: tuple[int, int]  # (columns, rows) at level 0
    texel: float
    pyramid: list[np.ndarray] | None = field(default=None, repr=False)


@dataclass(frozen=True)
class Frame:
    """A rendered frame: ``image`` (H, W) or (H, W, 3) uint8, ``depth`` (H, W) float32 z-depth."""

    image: np.ndarray
    depth: np.ndarray


class Renderer:
    """Renders a world through a camera. Textures are created lazily and cached."""

    def __init__(self, world: World, camera: CameraModel, config: RenderConfig | None = None):
        self.world = world
        self.camera = camera
        self.config = config or RenderConfig()
        self.surfaces: list[Surface] = world.surfaces()
        self._tiles = self._make_tiles()
        self._corners = np.stack([t.corners for t in self._tiles])  # (T, 4, 3)
        self._normals = np.stack([self.surfaces[t.surface].normal for t in self._tiles])
        self._canvas, self._remap = self._make_canvas()
        c = self._canvas
        self._K = c.K
        self._K_inv_T = np.linalg.inv(c.K).T
        vv, uu = np.mgrid[0 : c.height, 0 : c.width].astype(np.float32)
        self._U, self._V = uu, vv
        self._vignette = self._make_vignette()

    # ---------------------------------------------------------------- setup
    def _make_tiles(self) -> list[_Tile]:
        tiles = []
        for si, s in enumerate(self.surfaces):
            texel = s.photo_scale if s.photo else self.world.texel_size
            step = max(
                _TILE_ALIGN, round(self.config.tile_size / texel / _TILE_ALIGN) * _TILE_ALIGN
            )
            lu, lv = s.size
            u_hat, v_hat = np.asarray(s.u) / lu, np.asarray(s.v) / lv
            nu, nv = math.ceil(lu / texel - 1e-9), math.ceil(lv / texel - 1e-9)
            for c0 in range(0, nu, step):
                for r0 in range(0, nv, step):
                    c1, r1 = min(c0 + step, nu), min(r0 + step, nv)
                    a0, a1 = c0 * texel, min(c1 * texel, lu)
                    b0, b1 = r0 * texel, min(r1 * texel, lv)
                    o = np.asarray(s.origin, dtype=np.float64)
                    corners = np.array(
                        [
                            o + a0 * u_hat + b0 * v_hat,
                            o + a1 * u_hat + b0 * v_hat,
                            o + a1 * u_hat + b1 * v_hat,
                            o + a0 * u_hat + b1 * v_hat,
                        ]
                    )
                    tiles.append(_Tile(si, corners, c0, r0, (c1 - c0, r1 - r0), texel))
        return tiles

    def _pyramid(self, tile: _Tile) -> list[np.ndarray]:
        if tile.pyramid is None:
            s = self.surfaces[tile.surface]
            w, h = tile.texels
            if s.photo:
                tex = photo_texture(s.photo, w, h, tile.c0, tile.r0)
            else:
                tex = procedural_texture(s.texture_seed, w, h, tile.c0, tile.r0)
            if s.albedo != 1.0 or s.contrast != 1.0:
                lut = np.clip(s.albedo * (128.0 + s.contrast * (np.arange(256) - 128.0)), 0, 255)
                tex = lut.astype(np.uint8)[tex]
            if self.config.color:
                tint = np.array(s.tint[::-1], dtype=np.float32)  # BGR
                tex = np.clip(tex[:, :, None].astype(np.float32) * tint, 0, 255).astype(np.uint8)
            tile.pyramid = mip_pyramid(np.ascontiguousarray(tex), max_levels=_MIP_LEVELS)
        return tile.pyramid

    def _make_canvas(self) -> tuple[CameraModel, tuple[np.ndarray, np.ndarray] | None]:
        cam = self.camera
        if not cam.is_distorted:
            return cam, None
        # The pinhole canvas must hold the undistorted position of every image pixel.
        vv, uu = np.mgrid[0 : cam.height, 0 : cam.width]
        xy = cam.unproject(np.c_[uu.ravel(), vv.ravel()].astype(np.float64))
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        cx, cy = -lo[0] * cam.fx + 1.0, -lo[1] * cam.fy + 1.0
        w = math.ceil((hi[0] - lo[0]) * cam.fx) + 3
        h = math.ceil((hi[1] - lo[1]) * cam.fy) + 3
        if w > _MAX_CANVAS_GROWTH * cam.width or h > _MAX_CANVAS_GROWTH * cam.height:
            raise InputError(
                None, "camera distortion is too strong for the pinhole renderer (field of view)"
            )
        canvas = CameraModel(w, h, cam.fx, cam.fy, cx, cy)
        mapx = (xy[:, 0] * cam.fx + cx).reshape(cam.height, cam.width).astype(np.float32)
        mapy = (xy[:, 1] * cam.fy + cy).reshape(cam.height, cam.width).astype(np.float32)
        return canvas, (mapx, mapy)

    def _make_vignette(self) -> np.ndarray | None:
        s = self.config.vignetting
        if s <= 0:
            return None
        cam = self.camera
        vv, uu = np.mgrid[0 : cam.height, 0 : cam.width]
        rays = cam.unproject_rays(np.c_[uu.ravel(), vv.ravel()].astype(np.float64))
        cos4 = rays[:, 2] ** 4
        return (1.0 - s + s * cos4).reshape(cam.height, cam.width).astype(np.float32)

    # -------------------------------------------------------------- drawing
    def render(self, T_world_cam: np.ndarray) -> Frame:
        """The exact image (no sensor effects) and z-depth seen from T_world_cam (4, 4)."""
        image, invd = self._draw(np.asarray(T_world_cam, dtype=np.float64))
        depth = cv2.divide(1.0, invd)  # inf where nothing was drawn ...
        depth = cv2.threshold(depth, 1e9, 0.0, cv2.THRESH_TOZERO_INV)[1]  # ... which becomes 0
        if self._remap is not None:
            mapx, mapy = self._remap
            image = cv2.remap(image, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            depth = cv2.remap(depth, mapx, mapy, cv2.INTER_NEAREST)
        return Frame(image, depth)

    def render_exposure(self, poses: np.ndarray) -> np.ndarray:
        """Mean of frames rendered at poses (K, 4, 4) spread over an exposure, float32."""
        acc = None
        for T in poses:
            img = self.render(T).image.astype(np.float32)
            acc = img if acc is None else acc + img
        return acc / len(poses)

    def apply_sensor(self, image: np.ndarray, gain: float, rng: np.random.Generator) -> np.ndarray:
        """Exposure gain, vignetting and noise on a float or uint8 image -> uint8."""
        img = image.astype(np.float32) * np.float32(gain)
        if self._vignette is not None:
            img *= self._vignette if img.ndim == 2 else self._vignette[:, :, None]
        if self.config.noise_sigma > 0:
            noise = rng.standard_normal(img.shape, dtype=np.float32)
            img += noise * np.float32(self.config.noise_sigma)
        np.maximum(img, 0.0, out=img)
        return cv2.convertScaleAbs(img)  # round to nearest and saturate at 255

    def _draw(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self._canvas
        shape = (c.height, c.width, 3) if self.config.color else (c.height, c.width)
        image = np.full(shape, self.config.background, dtype=np.uint8)
        zbuf = np.zeros((c.height, c.width), dtype=np.float32)
        T_cw = invert_transform(T_world_cam)
        R, t = T_cw[:3, :3], T_cw[:3, 3]
        corners = self._corners @ R.T + t  # (T, 4, 3) camera frame
        normals = self._normals @ R.T
        d = np.einsum("ij,ij->i", normals, corners[:, 0])  # plane: n . X = d (camera frame)
        candidates = np.flatnonzero((d < 0) & self._in_frustum(corners))
        for k in candidates:
            self._draw_tile(k, corners[k], normals[k], d[k], R, t, image, zbuf)
        return image, zbuf

    def _in_frustum(self, corners: np.ndarray) -> np.ndarray:
        """(T,) bool: tiles (T, 4, 3) not entirely outside one plane of the view frustum."""
        c = self._canvas
        x, y, z = corners[..., 0], corners[..., 1], corners[..., 2]
        outside = (
            (z < self.config.near).all(axis=1)
            | (c.fx * x + (c.cx + 0.5) * z < 0).all(axis=1)  # left of u = -0.5
            | (c.fx * x + (c.cx - c.width + 0.5) * z > 0).all(axis=1)  # right of u = W - 0.5
            | (c.fy * y + (c.cy + 0.5) * z < 0).all(axis=1)
            | (c.fy * y + (c.cy - c.height + 0.5) * z > 0).all(axis=1)
        )
        return ~outside

    def _draw_tile(self, k, corners, n, d, R, t, image, zbuf) -> None:
        c = self._canvas
        poly = _clip_near(corners, self.config.near)
        if len(poly) < 3:
            return
        uv = poly[:, :2] / poly[:, 2:3] * [c.fx, c.fy] + [c.cx, c.cy]
        x0, y0 = max(0, math.floor(uv[:, 0].min())), max(0, math.floor(uv[:, 1].min()))
        x1, y1 = (
            min(c.width, math.ceil(uv[:, 0].max()) + 1),
            min(c.height, math.ceil(uv[:, 1].max()) + 1),
        )
        if x1 <= x0 or y1 <= y0:
            return
        tile = self._tiles[k]
        surface = self.surfaces[tile.surface]
        # Mip level from the texel footprint at the visible centre: a pixel at depth z covers
        # z / f metres across the ray, stretched by 1 / cos on the plane (geometric mean of
        # the two axes, a compromise between aliasing and blur at grazing angles).
        centre = poly.mean(axis=0)
        cos = abs(n @ centre) / np.linalg.norm(centre)
        footprint = centre[2] / (c.fx * math.sqrt(max(cos, 1e-3)))
        pyramid = self._pyramid(tile)
        ratio = max(footprint / tile.texel, 1e-9)
        level = int(np.clip(round(math.log2(ratio) + self.config.mip_bias), 0, len(pyramid) - 1))
        tex = pyramid[level]
        # Homography: level-l texel (x, y) is level-0 texel (c0 + x 2^l, r0 + y 2^l) (pyrDown
        # centres output pixel x on input pixel 2x), whose centre is at surface coordinates
        # ((c0 + 0.5 + x 2^l) t, (r0 + 0.5 + y 2^l) t); then camera frame, canvas pixel, and
        # the shift to the bounding box.
        u_hat, v_hat = (
            np.asarray(surface.u) / surface.size[0],
            np.asarray(surface.v) / surface.size[1],
        )
        o = (
            np.asarray(surface.origin)
            + (tile.c0 + 0.5) * tile.texel * u_hat
            + (tile.r0 + 0.5) * tile.texel * v_hat
        )
        scale = tile.texel * (1 << level)
        A = np.column_stack([R @ u_hat * scale, R @ v_hat * scale, R @ o + t])
        H = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]]) @ self._K @ A
        w, h = x1 - x0, y1 - y0
        warped = cv2.warpPerspective(
            tex, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        abc = (self._K_inv_T @ n) / d  # 1/z = a u + b v + c
        invd = cv2.addWeighted(
            self._U[y0:y1, x0:x1],
            float(abc[0]),
            self._V[y0:y1, x0:x1],
            float(abc[1]),
            float(abc[2]),
        )
        mask = np.zeros((h, w), dtype=np.uint8)
        cv2.fillConvexPoly(
            mask, np.round((uv - [x0, y0]) * 16).astype(np.int32), 255, cv2.LINE_8, 4
        )
        zroi = zbuf[y0:y1, x0:x1]
        closer = cv2.bitwise_and(cv2.compare(invd, zroi, cv2.CMP_GT), mask)
        cv2.copyTo(invd, closer, zroi)  # writes through the ROI views (np.copyto is 20x slower)
        cv2.copyTo(warped, closer, image[y0:y1, x0:x1])


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Clip a convex polygon (N, 3) in the camera frame to z >= near (Sutherland-Hodgman)."""
    if poly[:, 2].min() >= near:
        return poly
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out) if out else np.zeros((0, 3))
