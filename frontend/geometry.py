"""Pure geometric helpers of the frontend: projections, patch warps, triangulation."""

from __future__ import annotations

import cv2
import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.poses import Sim3, invert_transform


def project_points(
    camera: CameraModel, T_cw: np.ndarray, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and z-depths (N,) of world points (N, 3) in a camera T_cw (world->cam)."""
    Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv, valid = camera.project(Xc)
    z = Xc[:, 2]
    uv[~valid] = np.nan
    return uv, z


def patch_warps(
    camera: CameraModel,
    T_cw: np.ndarray,
    T_sw: np.ndarray,
    X: np.ndarray,
    src_uv: np.ndarray,
) -> np.ndarray:
    """Jacobians J (N, 2, 2): level-0 displacements in the source keyframe -> in the current
    image, for a patch on the plane through X at constant depth in the source camera (PTAM).

    Args:
        T_cw: (4, 4) current camera from world. T_sw: (N, 4, 4) source cameras from world.
        X: (N, 3) world points (their depths in the source cameras set the plane);
        src_uv: (N, 2) their source pixels.
    """
    Xs = np.einsum("nij,nj->ni", T_sw[:, :3, :3], X) + T_sw[:, :3, 3]
    z = Xs[:, 2:3]
    J = np.empty((len(X), 2, 2))
    R_ws = np.transpose(T_sw[:, :3, :3], (0, 2, 1))
    # Differences of projections of the source pixel and its neighbours, all at the point's
    # depth: the point itself need not project exactly onto its source pixel (after BA, or
    # at a rolling shutter's global-shutter position), and an offset must not enter J.
    proj = []
    for d in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)):
        xy = camera.unproject(src_uv + np.array(d))
        P_s = np.concatenate([xy * z, z], axis=1)
        P_w = np.einsum("nij,nj->ni", R_ws, P_s - T_sw[:, :3, 3])
        Pc = P_w @ T_cw[:3, :3].T + T_cw[:3, 3]
        proj.append(camera.project(Pc)[0])
    J[:, :, 0] = proj[1] - proj[0]
    J[:, :, 1] = proj[2] - proj[0]
    return J


def triangulate(
    camera: CameraModel, T1_cw: np.ndarray, T2_cw: np.ndarray, uv1: np.ndarray, uv2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DLT triangulation (cv2.triangulatePoints) of level-0 pixels seen in two cameras.

    Returns (X (N, 3) world, parallax angle (N,) degrees, max reprojection error (N,) px);
    points behind either camera get an infinite error.
    """
    x1 = camera.unproject(uv1)
    x2 = camera.unproject(uv2)
    Xh = cv2.triangulatePoints(
        T1_cw[:3], T2_cw[:3], x1.T.astype(np.float64), x2.T.astype(np.float64)
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (Xh[:3] / Xh[3]).T
    err = np.full(len(X), np.inf)
    ok = np.all(np.isfinite(X), axis=1)
    c1 = -T1_cw[:3, :3].T @ T1_cw[:3, 3]
    c2 = -T2_cw[:3, :3].T @ T2_cw[:3, 3]
    r1, r2 = X - c1, X - c2
    with np.errstate(invalid="ignore"):
        cosang = np.einsum("ij,ij->i", r1, r2) / (
            np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1)
        )
    angle = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    if ok.any():
        p1, z1 = project_points(camera, T1_cw, X[ok])
        p2, z2 = project_points(camera, T2_cw, X[ok])
        e = np.maximum(np.linalg.norm(p1 - uv1[ok], axis=1), np.linalg.norm(p2 - uv2[ok], axis=1))
        e[(z1 <= 0) | (z2 <= 0) | ~np.isfinite(e)] = np.inf
        err[ok] = e
    return X, np.nan_to_num(angle), err


def small_blurry_image(gray: np.ndarray, size: tuple[int, int], sigma: float) -> np.ndarray:
    """PTAM's relocalisation descriptor: a small, blurred, zero-mean image (float32)."""
    small = cv2.resize(gray, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    small = cv2.GaussianBlur(small, (0, 0), sigma)
    return small - small.mean()


def plausible_loop(
    S: Sim3,
    center: np.ndarray,
    path_m: float,
    max_rotation_deg: float,
    max_shift_fraction: float,
    max_scale_change: float,
) -> str | None:
    """Why a loop correction ``S`` of a keyframe at ``center`` (3,), after ``path_m`` metres
    of travel since the older keyframe, is not drift (None: it may be): a turn of more than
    ``max_rotation_deg``, a shift of more than ``max_shift_fraction`` of the path, or a
    scale change by more than ``max_scale_change`` either way."""
    angle = np.degrees(np.arccos(np.clip((np.trace(S.R) - 1.0) / 2.0, -1.0, 1.0)))
    shift = float(np.linalg.norm(S.apply(center[None])[0] - center))
    if angle > max_rotation_deg:
        return f"it turns the keyframe by {angle:.1f} deg"
    if shift > max_shift_fraction * path_m:
        return f"it moves the keyframe {shift:.2f} m after {path_m:.2f} m of travel"
    if max(S.s, 1.0 / S.s) > max_scale_change:
        return f"it scales the map by {S.s:.3f}"
    return None


def view_similarity(
    T_a_cw: np.ndarray, X_a: np.ndarray, T_b_cw: np.ndarray, X_b: np.ndarray
) -> Sim3 | None:
    """The similarity that takes map b into map a (X_a = S(X_b)) from one camera seen in
    both: its pose T_a_cw in map a, where it sees points X_a (N, 3), and T_b_cw in map b,
    where it sees X_b (M, 3). The scale is the ratio of the median depths of the two point
    sets in that camera. None if either median depth is not positive."""
    z_a = np.median(X_a @ T_a_cw[2, :3] + T_a_cw[2, 3])
    z_b = np.median(X_b @ T_b_cw[2, :3] + T_b_cw[2, 3])
    if not (z_a > 0 and z_b > 0):
        return None
    s = float(z_a / z_b)
    T_a, T_b = invert_transform(T_a_cw), invert_transform(T_b_cw)
    R = T_a[:3, :3] @ T_b[:3, :3].T
    return Sim3(s, R, T_a[:3, 3] - s * R @ T_b[:3, 3])
