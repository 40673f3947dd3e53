"""Small SE(3) helpers for the motion model (decoupled rotation vector and translation)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from vsplam.datasets.poses import invert_transform, make_transform


def delta(T_cw_new: np.ndarray, T_cw_old: np.ndarray) -> np.ndarray:
    """(6,) [rotvec, translation] of D with T_cw_new = D @ T_cw_old."""
    D = T_cw_new @ invert_transform(T_cw_old)
    return np.concatenate([Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]])


def apply(velocity: np.ndarray, T_cw: np.ndarray) -> np.ndarray:
    """exp(velocity) @ T_cw for a (6,) [rotvec, translation]."""
    D = make_transform(Rotation.from_rotvec(velocity[:3]).as_matrix(), velocity[3:])
    return D @ T_cw


def angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Rotation angle between two poses, degrees."""
    R = T_a[:3, :3].T @ T_b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
