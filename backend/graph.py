"""Factor graphs of bundle adjustment problems (GTSAM).

Variables: ``X(k)`` Pose3 = T_world_cam of keyframe k (GTSAM poses are body-in-world, and
its projection factors take the camera-to-world pose); ``L(j)`` Point3 of map point j.
Projection factors use the camera's own model: Cal3_S2 (no distortion), Cal3DS2 (plumb_bob
with k3 = 0) or Cal3Fisheye (equidistant); a plumb_bob with k3 != 0, which Cal3DS2 cannot
express, is handled by undistorting the measurements to the pinhole camera (Cal3_S2). When
the distortion is to be refined (``refine_intrinsics="all"``) a camera without distortion
starts from a zero-coefficient Cal3DS2 (Cal3Fisheye if equidistant).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from vsplam.backend.config import BAConfig, Kernel
from vsplam.datasets.camera import CameraModel

FIXED_SIGMA = 1e-8


class CalModel(enum.StrEnum):
    """The GTSAM calibration a camera's projection factors use."""

    PINHOLE = "pinhole"  # Cal3_S2, no distortion
    RADTAN = "radtan"  # Cal3DS2
    FISHEYE = "fisheye"  # Cal3Fisheye
    UNDISTORTED = "undistorted"  # Cal3_S2 on undistorted measurements


@dataclass(frozen=True)
class Calibration:
    model: CalModel
    K: object
    factor: type

    def measurement(self, camera: CameraModel, uv: np.ndarray) -> np.ndarray:
        """Measurements in the form the factor expects (undistorted pixels if needed)."""
        if self.model != CalModel.UNDISTORTED:
            return uv
        xy = camera.unproject(uv)
        return np.c_[camera.fx * xy[:, 0] + camera.cx, camera.fy * xy[:, 1] + camera.cy]


def calibration(camera: CameraModel, with_distortion: bool = False) -> Calibration:
    """The GTSAM calibration of a camera. ``with_distortion`` gives a camera without
    distortion (or with all-zero coefficients) its model with zero coefficients so that they
    can be refined: radial-tangential (Cal3DS2), or Cal3Fisheye for an equidistant one."""
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    distorted = camera.is_distorted or with_distortion
    fisheye = camera.distortion == "equidistant"
    k = camera.coeffs if camera.is_distorted else (0.0,) * (4 if fisheye else 5)
    if distorted and fisheye:
        return Calibration(
            CalModel.FISHEYE,
            gtsam.Cal3Fisheye(fx, fy, 0.0, cx, cy, *k),
            gtsam.GenericProjectionFactorCal3Fisheye,
        )
    if distorted:  # plumb_bob (or none, to be refined from zero)
        if k[4] == 0.0:
            return Calibration(
                CalModel.RADTAN,
                gtsam.Cal3DS2(fx, fy, 0.0, cx, cy, *k[:4]),
                gtsam.GenericProjectionFactorCal3DS2,
            )
        return Calibration(
            CalModel.UNDISTORTED,
            gtsam.Cal3_S2(fx, fy, 0.0, cx, cy),
            gtsam.GenericProjectionFactorCal3_S2,
        )
    return Calibration(
        CalModel.PINHOLE, gtsam.Cal3_S2(fx, fy, 0.0, cx, cy), gtsam.GenericProjectionFactorCal3_S2
    )


def robust_noise(config: BAConfig, sigma: float) -> gtsam.noiseModel.Base:
    base = gtsam.noiseModel.Isotropic.Sigma(2, sigma)
    k = config.kernel_threshold
    if config.kernel == Kernel.NONE:
        return base
    est = {
        Kernel.HUBER: gtsam.noiseModel.mEstimator.Huber,
        Kernel.TUKEY: gtsam.noiseModel.mEstimator.Tukey,
        Kernel.CAUCHY: gtsam.noiseModel.mEstimator.Cauchy,
    }[config.kernel].Create(k)
    return gtsam.noiseModel.Robust.Create(est, base)


def distance_factor(
    key_a: int, key_b: int, distance: float, sigma: float = 1e-4
) -> gtsam.CustomFactor:
    """Fixes the distance between two poses' positions: the monocular scale."""

    def error(factor: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        pa, pb = values.atPose3(key_a), values.atPose3(key_b)
        d = pb.translation() - pa.translation()
        n = float(np.linalg.norm(d))
        if H is not None:
            u = d / max(n, 1e-12)
            # d(translation)/d(pose) in GTSAM's tangent (rotation, translation) is [0, R].
            H[0] = np.hstack([np.zeros((1, 3)), -(u @ pa.rotation().matrix())[None, :]])
            H[1] = np.hstack([np.zeros((1, 3)), (u @ pb.rotation().matrix())[None, :]])
        return np.array([n - distance])

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [key_a, key_b], error)


def pose_prior(key: int, T: np.ndarray) -> gtsam.PriorFactorPose3:
    return gtsam.PriorFactorPose3(
        key, gtsam.Pose3(T), gtsam.noiseModel.Isotropic.Sigma(6, FIXED_SIGMA)
    )


__all__ = [
    "CalModel",
    "Calibration",
    "L",
    "X",
    "calibration",
    "distance_factor",
    "pose_prior",
    "robust_noise",
]
