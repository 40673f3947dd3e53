"""Pinhole camera model with plumb_bob (radial-tangential) or equidistant (fisheye) distortion.

Frames and units: points in the camera frame (x right, y down, z forward) in metres; pixels
(u, v) with the origin at the centre of the top-left pixel; "normalized" coordinates are
(x / z, y / z) before distortion.

Distortion models (the names used across vsplam; ROS and Foxglove names in brackets):

- ``none``: no distortion.
- ``plumb_bob`` [ROS plumb_bob, Foxglove plumb_bob, EuRoC radial-tangential, OpenCV]:
  coefficients (k1, k2, p1, p2, k3).
- ``equidistant`` [ROS equidistant, Foxglove kannala_brandt, EuRoC equidistant,
  OpenCV fisheye]: coefficients (k1, k2, k3, k4) on theta = atan(r).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from vsplam.datasets.errors import CalibrationError
from vsplam.datasets.limits import MAX_IMAGE_PIXELS, limit, over_limit

MIN_DEPTH = 1e-6
"""Points with z below this (metres, camera frame) are behind the camera and do not project."""

DISTORTION_MODELS = {"none": 0, "plumb_bob": 5, "equidistant": 4}
"""Model name -> number of coefficients."""

MAX_FOCAL_OVER_SIDE = 100.0
"""A focal length above this many times the larger image side (a field of view below 0.6
degrees) is taken for a broken calibration."""

PRINCIPAL_POINT_MARGIN = 1.0
"""The principal point may lie this many image widths (heights) outside the image."""

_UNDISTORT_ITERS = 30
_UNDISTORT_TOL = 1e-14


@dataclass(frozen=True)
class CameraModel:
    """An intrinsic camera calibration.

    Attributes:
        width, height: image size in pixels.
        fx, fy, cx, cy: pinhole intrinsics in pixels.
        distortion: one of ``DISTORTION_MODELS``.
        coeffs: distortion coefficients, as many as the model takes (zeros are allowed).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: str = "none"
    coeffs: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.distortion not in DISTORTION_MODELS:
            raise CalibrationError(
                None,
                f"unknown distortion model {self.distortion!r}; valid: {sorted(DISTORTION_MODELS)}",
            )
        n = DISTORTION_MODELS[self.distortion]
        coeffs = tuple(float(c) for c in self.coeffs)
        if len(coeffs) > n and any(coeffs[n:]):
            raise CalibrationError(
                None, f"{self.distortion} takes {n} coefficients, got {len(coeffs)}: {coeffs}"
            )
        if not all(np.isfinite(coeffs)):
            raise CalibrationError(None, f"distortion coefficients must be finite, got {coeffs}")
        object.__setattr__(self, "coeffs", (coeffs + (0.0,) * n)[:n])
        for name in ("width", "height"):
            object.__setattr__(self, name, _image_side(name, getattr(self, name)))
        for name in ("fx", "fy", "cx", "cy"):
            try:
                value = float(getattr(self, name))
            except (TypeError, ValueError):
                raise CalibrationError(
                    None, f"{name} must be a number, got {getattr(self, name)!r}"
                ) from None
            if not np.isfinite(value):
                raise CalibrationError(None, f"{name} is not finite")
            object.__setattr__(self, name, value)
        if self.fx <= 0 or self.fy <= 0:
            raise CalibrationError(
                None, f"focal lengths must be positive, got {self.fx}, {self.fy}"
            )
        pixels = self.width * self.height  # the images' limit holds for the calibration too
        if pixels > limit(MAX_IMAGE_PIXELS):
            raise CalibrationError(
                None,
                over_limit(
                    MAX_IMAGE_PIXELS, f"image is {self.width}x{self.height}", pixels, "pixels"
                ),
            )
        side = max(self.width, self.height)
        if max(self.fx, self.fy) > MAX_FOCAL_OVER_SIDE * side:
            raise CalibrationError(
                None,
                f"focal length {max(self.fx, self.fy):.6g} px is implausible for a "
                f"{self.width}x{self.height} image (at most {MAX_FOCAL_OVER_SIDE:g} x {side} px)",
            )
        for name, size in (("cx", self.width), ("cy", self.height)):
            value = getattr(self, name)
            if not -PRINCIPAL_POINT_MARGIN * size <= value <= (1 + PRINCIPAL_POINT_MARGIN) * size:
                raise CalibrationError(
                    None,
                    f"{name} = {value:.6g} px is far outside the {self.width}x{self.height} image "
                    f"(allowed: within {PRINCIPAL_POINT_MARGIN:g} image sizes of it)",
                )

    # ------------------------------------------------------------------ basics
    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def is_distorted(self) -> bool:
        return self.distortion != "none" and any(self.coeffs)

    def opencv_coeffs(self) -> np.ndarray:
        """Coefficients in OpenCV's order (plumb_bob: k1 k2 p1 p2 k3; fisheye: k1..k4)."""
        return np.array(self.coeffs, dtype=np.float64)

    def scaled(self, factor: float) -> CameraModel:
        """The same camera for an image resized by ``factor`` with pixel areas kept aligned
        (``cv2.resize``, INTER_AREA or INTER_LINEAR): u' = (u + 0.5) * factor - 0.5.

        Not for ``cv2.pyrDown`` levels, which centre pixel x on pixel 2x (u' = u / 2 per
        level; see ``vsplam.frontend.features.to_level``).
        """
        return replace(
            self,
            width=round(self.width * factor),
            height=round(self.height * factor),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
        )

    def without_distortion(self) -> CameraModel:
        """The pinhole camera that undistorted images (see :meth:`undistort_maps`) follow."""
        return replace(self, distortion="none", coeffs=())

    def in_image(self, uv: np.ndarray, border: float = 0.0) -> np.ndarray:
        """(N,) bool: pixels (N, 2) at least ``border`` pixels inside the image."""
        uv = np.asarray(uv, dtype=np.float64)
        return (
            (uv[:, 0] >= border - 0.5)
            & (uv[:, 1] >= border - 0.5)
            & (uv[:, 0] <= self.width - 0.5 - border)
            & (uv[:, 1] <= self.height - 0.5 - border)
        )

    # -------------------------------------------------------------- distortion
    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Distort normalized coordinates (N, 2) -> distorted normalized coordinates (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        if not self.is_distorted:
            return xy.copy()
        x, y = xy[:, 0], xy[:, 1]
        if self.distortion == "plumb_bob":
            k1, k2, p1, p2, k3 = self.coeffs
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            return np.stack([xd, yd], axis=-1)
        r = np.hypot(x, y)
        theta = np.arctan(r)
        theta_d = _fisheye_poly(theta, self.coeffs)
        scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
        return xy * scale[:, None]

    def undistort(self, xy_d: np.ndarray) -> np.ndarray:
        """Invert :meth:`distort` by Newton's method: distorted (N, 2) -> normalized (N, 2)."""
        xy_d = np.asarray(xy_d, dtype=np.float64)
        if not self.is_distorted:
            return xy_d.copy()
        if self.distortion == "plumb_bob":
            return self._undistort_plumb_bob(xy_d)
        r_d = np.hypot(xy_d[:, 0], xy_d[:, 1])  # equals theta_d
        theta = r_d.copy()
        for _ in range(_UNDISTORT_ITERS):
            f = _fisheye_poly(theta, self.coeffs) - r_d
            step = f / _fisheye_poly_deriv(theta, self.coeffs)
            theta -= step
            if np.all(np.abs(step) < _UNDISTORT_TOL):
                break
        theta = np.clip(theta, 0.0, np.pi / 2 - 1e-9)
        scale = np.where(r_d > 1e-12, np.tan(theta) / np.maximum(r_d, 1e-12), 1.0)
        return xy_d * scale[:, None]

    def _undistort_plumb_bob(self, xy_d: np.ndarray) -> np.ndarray:
        k1, k2, p1, p2, k3 = self.coeffs
        xy = xy_d.copy()
        for _ in range(_UNDISTORT_ITERS):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            d_radial_dr2 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
            fx_ = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xy_d[:, 0]
            fy_ = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - xy_d[:, 1]
            j11 = radial + 2.0 * x * x * d_radial_dr2 + 2.0 * p1 * y + 6.0 * p2 * x
            j12 = 2.0 * x * y * d_radial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
            j21 = 2.0 * x * y * d_radial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
            j22 = radial + 2.0 * y * y * d_radial_dr2 + 6.0 * p1 * y + 2.0 * p2 * x
            det = j11 * j22 - j12 * j21
            dx = (j22 * fx_ - j12 * fy_) / det
            dy = (-j21 * fx_ + j11 * fy_) / det
            xy[:, 0] -= dx
            xy[:, 1] -= dy
            if np.all(np.abs(dx) + np.abs(dy) < _UNDISTORT_TOL):
                break
        return xy

    # ------------------------------------------------------ project/unproject
    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project points (N, 3) in the camera frame to pixels.

        Returns:
            (uv (N, 2) float64, valid (N,) bool). Points with z <= MIN_DEPTH are not valid and
            their uv is NaN. Valid points may still fall outside the image (see in_image).
        """
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        valid = p[:, 2] > MIN_DEPTH
        z = np.where(valid, p[:, 2], np.nan)
        xy = self.distort(p[:, :2] / z[:, None])
        uv = np.empty_like(xy)
        uv[:, 0] = self.fx * xy[:, 0] + self.cx
        uv[:, 1] = self.fy * xy[:, 1] + self.cy
        return uv, valid

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> normalized coordinates (N, 2) (undistorted x/z, y/z)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        xy_d = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=-1)
        return self.undistort(xy_d)

    def unproject_rays(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> unit bearing vectors (N, 3) in the camera frame."""
        xy = self.unproject(uv)
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def unproject_depth(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) with z-depths (N,) in metres -> points (N, 3) in the camera frame."""
        xy = self.unproject(uv)
        depth = np.asarray(depth, dtype=np.float64).reshape(-1, 1)
        return np.concatenate([xy * depth, depth], axis=1)

    def undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap maps (H, W) float32 that produce the undistorted (pinhole) image.

        The output image uses the same K (see :meth:`without_distortion`).
        """
        vv, uu = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        xy = np.stack([(uu.ravel() - self.cx) / self.fx, (vv.ravel() - self.cy) / self.fy], -1)
        uv = self.project(np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1))[0]
        shape = (self.height, self.width)
        return uv[:, 0].reshape(shape).astype(np.float32), uv[:, 1].reshape(shape).astype(
            np.float32
        )

    # ----------------------------------------------------------- conversions
    def to_dict(self) -> dict[str, Any]:
        """The vsplam calibration form (also what ``load_calibration`` reads)."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "distortion": self.distortion,
            "coeffs": list(self.coeffs),
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> CameraModel:
        known = {"width", "height", "fx", "fy", "cx", "cy", "distortion", "coeffs"}
        unknown = set(d) - known
        if unknown:
            raise CalibrationError(None, f"unknown calibration keys {sorted(unknown)}")
        missing = {"width", "height", "fx", "fy", "cx", "cy"} - set(d)
        if missing:
            raise CalibrationError(None, f"calibration lacks {sorted(missing)}")
        return CameraModel(**{**d, "coeffs": tuple(d.get("coeffs", ()))})

    def ros_distortion(self) -> tuple[str, list[float]]:
        """ROS CameraInfo (distortion_model, D)."""
        if self.distortion == "equidistant":
            return "equidistant", list(self.coeffs)
        return "plumb_bob", list(self.coeffs) if self.distortion == "plumb_bob" else [0.0] * 5

    def projection_matrix(self) -> list[float]:
        """The ROS/Foxglove 3x4 P as 12 row-major values (monocular: [K | 0])."""
        return [self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0]

    @staticmethod
    def from_ros(width: int, height: int, K: Any, D: Any, distortion_model: str) -> CameraModel:
        """From ROS CameraInfo fields (K as 9 row-major values, D list, model name)."""
        K = np.asarray(K, dtype=np.float64).reshape(-1)
        if K.size != 9:
            raise CalibrationError(None, f"K must have 9 values, got {K.size}")
        if K[0] == 0 or K[4] == 0:
            raise CalibrationError(None, "camera is uncalibrated (K is zero)")
        D = () if D is None else tuple(np.asarray(D, dtype=np.float64).ravel())
        model = _distortion_name(distortion_model, D)
        return CameraModel(
            width, height, K[0], K[4], K[2], K[5], model, D if model != "none" else ()
        )

    @staticmethod
    def from_kitti_projection(P: np.ndarray, width: int, height: int) -> CameraModel:
        """From a KITTI calib.txt projection matrix P (3, 4) of a rectified camera."""
        P = np.asarray(P, dtype=np.float64).reshape(3, 4)
        return CameraModel(width, height, P[0, 0], P[1, 1], P[0, 2], P[1, 2])


def _image_side(name: str, value: Any) -> int:
    """An image width or height: a positive integer (640, 640.0 or "640"; not 640.9, nan or
    True)."""
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.number):
        raise CalibrationError(None, f"image {name} must be an integer, got {value!r}")
    if not isinstance(value, int | np.integer) and not (
        np.isfinite(value) and float(value).is_integer()
    ):
        raise CalibrationError(None, f"image {name} must be an integer, got {value!r}")
    if int(value) <= 0:
        raise CalibrationError(None, f"image {name} must be positive, got {value!r}")
    return int(value)


def _distortion_name(name: str, coeffs: Any) -> str:
    name = (name or "").strip().lower()
    coeffs = [] if coeffs is None else np.asarray(coeffs, dtype=np.float64).ravel().tolist()
    aliases = {
        "plumb_bob": "plumb_bob",
        "radial-tangential": "plumb_bob",
        "radtan": "plumb_bob",
        "pinhole": "plumb_bob",
        "equidistant": "equidistant",
        "kannala_brandt": "equidistant",
        "fisheye": "equidistant",
        "none": "none",
        "": "none",
    }
    if name not in aliases:
        raise CalibrationError(
            None, f"unsupported distortion model {name!r}; valid: {sorted(set(aliases) - {''})}"
        )
    model = aliases[name]
    if model == "plumb_bob" and not any(coeffs):
        return "none"
    return model


def _fisheye_poly(theta: np.ndarray, k: tuple[float, ...]) -> np.ndarray:
    t2 = theta * theta
    return theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _fisheye_poly_deriv(theta: np.ndarray, k: tuple[float, ...]) -> np.ndarray:
    t2 = theta * theta
    return 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
