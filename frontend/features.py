"""Image pyramids and FAST corners per level, with a spatial index for radius queries.

Coordinates: level-l pixels, centre of the top-left pixel at (0, 0); a level-0 pixel u maps
to u / 2^l at level l: cv2.pyrDown centres its output pixel x on input pixel 2x (a 5-tap
Gaussian about every even pixel), not on the pixel area 2x + 0.5 that a box resize would
use (that convention put coarse-level measurements 0.5, 1.5 and 3.5 level-0 pixels off).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from vsplam.frontend.config import FeatureConfig


def to_level(uv0: np.ndarray, level: np.ndarray | int) -> np.ndarray:
    """Level-0 pixels (N, 2) to level-``level`` pixels."""
    s = np.power(2.0, np.asarray(level, dtype=np.float64))
    s = s[:, None] if np.ndim(s) else s
    return np.asarray(uv0, dtype=np.float64) / s


def to_level0(uv: np.ndarray, level: np.ndarray | int) -> np.ndarray:
    """Level-``level`` pixels (N, 2) to level-0 pixels."""
    s = np.power(2.0, np.asarray(level, dtype=np.float64))
    s = s[:, None] if np.ndim(s) else s
    return np.asarray(uv, dtype=np.float64) * s


@dataclass
class Level:
    """One pyramid level: the image, its FAST corners (M, 2) float64 and their index."""

    image: np.ndarray
    corners: np.ndarray
    tree: cKDTree | None

    def corners_near(self, centers: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All (query index, corner index) pairs with the corner within the radius."""
        if self.tree is None or len(centers) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        lists = self.tree.query_ball_point(centers, radii)
        counts = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
        if counts.sum() == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        q = np.repeat(np.arange(len(centers)), counts)
        c = np.fromiter(itertools.chain.from_iterable(lists), np.int64, count=int(counts.sum()))
        return q, c


def build_pyramid(gray: np.ndarray, levels: int) -> list[np.ndarray]:
    out = [gray]
    for _ in range(levels - 1):
        out.append(cv2.pyrDown(out[-1]))
    return out


def detect_levels(images: list[np.ndarray], config: FeatureConfig, border: int) -> list[Level]:
    """FAST corners (with non-maximum suppression) on every level, away from the border."""
    out = []
    for lvl, img in enumerate(images):
        thr = config.fast_thresholds[min(lvl, len(config.fast_thresholds) - 1)]
        fast = cv2.FastFeatureDetector_create(threshold=int(thr), nonmaxSuppression=True)
        kps = fast.detect(img)
        pts = (
            cv2.KeyPoint_convert(kps).astype(np.float64).reshape(-1, 2) if kps else np.zeros((0, 2))
        )
        if len(pts) > config.max_corners_per_level:
            response = np.array([k.response for k in kps])
            pts = pts[np.sort(np.argsort(-response, kind="stable")[: config.max_corners_per_level])]
        h, w = img.shape[:2]
        ok = (
            (pts[:, 0] >= border)
            & (pts[:, 1] >= border)
            & (pts[:, 0] < w - border)
            & (pts[:, 1] < h - border)
        )
        pts = pts[ok]
        out.append(Level(img, pts, cKDTree(pts) if len(pts) else None))
    return out


def shi_tomasi(image: np.ndarray, corners: np.ndarray, block: int = 3) -> np.ndarray:
    """Minimum-eigenvalue (Shi-Tomasi) score at integer corner positions, in the units of
    ``cv2.cornerMinEigenVal`` on an 8-bit image (gradients normalised by 255)."""
    eig = cv2.cornerMinEigenVal(image, block)
    xy = np.round(corners).astype(int)
    return eig[xy[:, 1], xy[:, 0]]


def grid_select(uv: np.ndarray, scores: np.ndarray, cell: float, max_count: int) -> np.ndarray:
    """Indices of at most one point per grid cell (the best scored), best first."""
    if len(uv) == 0:
        return np.zeros(0, np.int64)
    key = np.floor(uv[:, 1] / cell).astype(np.int64) * 100000 + np.floor(uv[:, 0] / cell).astype(
        np.int64
    )
    order = np.lexsort((-scores, key))
    first = np.concatenate([[True], key[order][1:] != key[order][:-1]])
    picked = order[first]
    picked = picked[np.argsort(-scores[picked], kind="stable")]
    return picked[:max_count]
