"""8x8 patch templates warped from their source keyframe, zero-mean SSD search at FAST
corners, and sub-pixel refinement. Everything is vectorised over points.

A patch samples offsets o in {-4, ..., 3}^2 around its point at its level, so a template and
an image patch at a corner compare the same neighbourhood.
"""

from __future__ import annotations

import cv2
import numpy as np

from vsplam.frontend.features import Level

PATCH = 8
_O = np.arange(PATCH, dtype=np.float64) - PATCH // 2  # -4 .. 3
OFFSETS = np.stack(np.meshgrid(_O, _O, indexing="xy"), axis=-1).reshape(-1, 2)  # (64, 2) x, y
MIN_HESSIAN_DET = 1e-6
"""A template whose gradient Hessian has a smaller determinant (a flat patch, or a single
edge) cannot be aligned in 2-D: sub-pixel refinement does not converge for it."""
CONVERGED_STEP_PX = 0.01
"""Sub-pixel refinement stops when every point's last step is below this (pixels)."""


def sample(image: np.ndarray, centers: np.ndarray, A: np.ndarray | None = None) -> np.ndarray:
    """Bilinear samples (N, 64) float32 of ``image`` at centers (N, 2) + A_i @ o.

    ``A`` (N, 2, 2) maps patch offsets to image displacements (identity if None).
    """
    if len(centers) == 0:
        return np.zeros((0, PATCH * PATCH), np.float32)
    ox, oy = OFFSETS[:, 0], OFFSETS[:, 1]
    if A is None:
        dx, dy = ox, oy
    else:
        dx = A[:, 0, 0, None] * ox + A[:, 0, 1, None] * oy  # (N, 64)
        dy = A[:, 1, 0, None] * ox + A[:, 1, 1, None] * oy
    mx = (centers[:, 0, None] + dx).astype(np.float32)  # (N, 64), one row per patch
    my = (centers[:, 1, None] + dy).astype(np.float32)
    out = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.astype(np.float32, copy=False)


def zero_mean(p: np.ndarray) -> np.ndarray:
    return p - p.mean(axis=1, keepdims=True)


def integer_patches(image: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Patches (M, 64) float32 at integer corner positions (no interpolation)."""
    xy = np.round(corners).astype(np.int64)
    off = OFFSETS.astype(np.int64)
    idx = (xy[:, None, 1] + off[None, :, 1]) * image.shape[1] + (xy[:, None, 0] + off[None, :, 0])
    return image.ravel()[idx].astype(np.float32)


def best_pairs(
    image: np.ndarray, corners: np.ndarray, q: np.ndarray, c: np.ndarray, templates_zm: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For candidate pairs (query q, corner c): the index of each query's lowest zero-mean SSD
    pair (ties: the first), and every pair's SSD."""
    uniq, inv = np.unique(c, return_inverse=True)
    patches = zero_mean(integer_patches(image, corners[uniq]))[inv]
    diff = patches - templates_zm[q]
    ssd = np.einsum("ij,ij->i", diff, diff)
    order = np.lexsort((ssd, q))
    first = np.concatenate([[True], q[order][1:] != q[order][:-1]])
    return order[first], ssd


def best_matches(
    level: Level,
    predictions: np.ndarray,
    radii: np.ndarray,
    templates_zm: np.ndarray,
    max_zssd: float,
) -> tuple[np.ndarray, np.ndarray]:
    """For each prediction the FAST corner within its radius with the lowest zero-mean SSD.

    Returns (corner position (N, 2), score (N,)); rows without an acceptable corner hold NaN.
    """
    n = len(predictions)
    pos = np.full((n, 2), np.nan)
    score = np.full(n, np.inf)
    q, c = level.corners_near(predictions, radii)
    if len(q) == 0:
        return pos, score
    best, ssd = best_pairs(level.image, level.corners, q, c, templates_zm)
    ok = ssd[best] < max_zssd
    rows = q[best][ok]
    pos[rows] = level.corners[c[best][ok]]
    score[rows] = ssd[best][ok]
    return pos, score


def _gradient(T: np.ndarray, axis: int) -> np.ndarray:
    """``np.gradient(T, axis=axis)`` of patches (N, 8, 8) along axis 1 or 2, computed the
    same way (central differences inside, one-sided at the edges) without its overhead."""
    g = np.empty_like(T)
    if axis == 2:
        g[:, :, 1:-1] = (T[:, :, 2:] - T[:, :, :-2]) / 2.0
        g[:, :, 0] = T[:, :, 1] - T[:, :, 0]
        g[:, :, -1] = T[:, :, -1] - T[:, :, -2]
    else:
        g[:, 1:-1] = (T[:, 2:] - T[:, :-2]) / 2.0
        g[:, 0] = T[:, 1] - T[:, 0]
        g[:, -1] = T[:, -1] - T[:, -2]
    return g


def refine_subpixel(
    image: np.ndarray,
    positions: np.ndarray,
    templates: np.ndarray,
    iterations: int,
    max_shift: float = 3.0,
    max_zssd: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-compositional translation alignment of templates (N, 64) at positions (N, 2).

    Mean brightness differences are compensated. Returns (refined positions, converged
    mask): a point converges if it moved less than ``max_shift`` pixels and its final
    zero-mean SSD is below ``max_zssd``.
    """
    n = len(positions)
    if n == 0:
        return positions, np.zeros(0, bool)
    T = templates.reshape(n, PATCH, PATCH).astype(np.float64)
    gx = _gradient(T, axis=2).reshape(n, -1)
    gy = _gradient(T, axis=1).reshape(n, -1)
    H = np.stack(
        [
            np.stack([(gx * gx).sum(1), (gx * gy).sum(1)], -1),
            np.stack([(gx * gy).sum(1), (gy * gy).sum(1)], -1),
        ],
        -2,
    )
    det = H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] ** 2
    ok = det > MIN_HESSIAN_DET
    Hinv = np.zeros_like(H)
    Hinv[ok, 0, 0], Hinv[ok, 1, 1] = H[ok, 1, 1] / det[ok], H[ok, 0, 0] / det[ok]
    Hinv[ok, 0, 1] = Hinv[ok, 1, 0] = -H[ok, 0, 1] / det[ok]
    start = positions.copy()
    pos = positions.copy()
    Tflat = templates.astype(np.float64)
    for _ in range(iterations):
        I = sample(image, pos).astype(np.float64)
        e = I - Tflat
        e -= e.mean(axis=1, keepdims=True)
        bx, by = (gx * e).sum(1), (gy * e).sum(1)
        step = np.empty_like(pos)
        step[:, 0] = Hinv[:, 0, 0] * bx + Hinv[:, 0, 1] * by
        step[:, 1] = Hinv[:, 1, 0] * bx + Hinv[:, 1, 1] * by
        pos = pos - step
        if np.all(np.abs(step) < CONVERGED_STEP_PX):
            break
    final = zero_mean(sample(image, pos)) - zero_mean(templates)
    residual = np.einsum("ij,ij->i", final, final)
    converged = ok & (np.linalg.norm(pos - start, axis=1) < max_shift) & (residual < max_zssd)
    return pos, converged
