"""Pose conventions and SE(3) / Sim(3) helpers.

Conventions (fixed for the whole project, see DESIGN.md):

- ``T_a_b`` is a 4x4 float64 homogeneous matrix that maps points in frame b to frame a:
  ``p_a = T_a_b @ p_b``. ``T_world_cam`` is therefore camera-to-world.
- Camera frame: x right, y down, z forward (optical axis).
- Quaternions are Hamilton and unit; every function says its order in its name
  (``quat_xyzw`` or ``quat_wxyz``).
- Times are integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

ORTHONORMAL_TOL = 1e-3
"""Tolerance on |R^T R - I| accepted for a rotation block (real datasets reach 4e-4)."""


def check_transform(T: np.ndarray, name: str = "T") -> np.ndarray:
    """Return ``T`` as float64 of shape (..., 4, 4) after checking it is a rigid transform.

    Raises ValueError with the offending shape or the orthonormality error.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected shape (..., 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains non-finite values")
    R = T[..., :3, :3]
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() if T.size else 0.0
    if err > ORTHONORMAL_TOL:
        raise ValueError(f"{name}: rotation block is not orthonormal (max |R^T R - I| = {err:.2e})")
    if np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0) > 1e-9:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1]")
    return T


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build T (..., 4, 4) from rotations R (..., 3, 3) and translations t (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms T (..., 4, 4): T_b_a from T_a_b."""
    T = np.asarray(T, dtype=np.float64)
    R_inv = np.swapaxes(T[..., :3, :3], -1, -2)
    t_inv = -(R_inv @ T[..., :3, 3:4])[..., 0]
    return make_transform(R_inv, t_inv)


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map points (N, 3) in frame b to frame a with one transform T_a_b (4, 4)."""
    points_b = np.asarray(points_b, dtype=np.float64)
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def quat_xyzw_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in x, y, z, w order from rotation matrices (..., 3, 3).

    The sign is canonical (w >= 0) so that the same rotation always gives the same bytes.
    """
    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(*R.shape[:-2], 4)


def matrix_from_quat_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) in x, y, z, w order.

    Raises ValueError for a quaternion whose norm is far from 1 (a likely order mix-up is
    not detectable; a zero or garbage quaternion is).
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    norms = np.linalg.norm(q, axis=-1)
    if np.any(np.abs(norms - 1.0) > 1e-2):
        raise ValueError(f"quaternion norm must be ~1, got {norms.ravel()[:3]}")
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(*q.shape[:-1], 3, 3)


def quat_wxyz_from_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Reorder quaternions (..., 4) from x, y, z, w to w, x, y, z."""
    return np.roll(np.asarray(q_xyzw, dtype=np.float64), 1, axis=-1)


def quat_xyzw_from_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorder quaternions (..., 4) from w, x, y, z to x, y, z, w."""
    return np.roll(np.asarray(q_wxyz, dtype=np.float64), -1, axis=-1)


def transform_from_xyz_quat_xyzw(xyz: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """T (..., 4, 4) from translations (..., 3) and quaternions (..., 4) in x, y, z, w order."""
    return make_transform(matrix_from_quat_xyzw(q_xyzw), xyz)


def xyz_quat_xyzw_from_transform(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split T (..., 4, 4) into translations (..., 3) and quaternions (..., 4), x, y, z, w."""
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, 3].copy(), quat_xyzw_from_matrix(T[..., :3, :3])


def interpolate_poses(
    t_query_ns: np.ndarray, t_ns: np.ndarray, T: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate poses at query times: linear in translation, slerp in rotation.

    Args:
        t_query_ns: (M,) int64 query times in nanoseconds.
        t_ns: (N,) int64 strictly increasing sample times, N >= 2.
        T: (N, 4, 4) poses at ``t_ns`` (any frames T_a_b; the result has the same frames).

    Returns:
        (T_query (K, 4, 4), index (K,)) for the K queries inside [t_ns[0], t_ns[-1]];
        ``index`` says which query each result belongs to. Queries outside are dropped, not
        extrapolated.
    """
    t_query_ns = np.asarray(t_query_ns, dtype=np.int64)
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if t_ns.size < 2 or np.any(np.diff(t_ns) <= 0):
        raise ValueError("sample times must be strictly increasing with at least two samples")
    inside = np.flatnonzero((t_query_ns >= t_ns[0]) & (t_query_ns <= t_ns[-1]))
    # Work in seconds relative to the first sample so float64 keeps sub-microsecond precision.
    ts = (t_ns - t_ns[0]).astype(np.float64) * 1e-9
    tq = (t_query_ns[inside] - t_ns[0]).astype(np.float64) * 1e-9
    slerp = Slerp(ts, Rotation.from_matrix(T[:, :3, :3]))
    R = slerp(tq).as_matrix() if tq.size else np.zeros((0, 3, 3))
    xyz = np.stack([np.interp(tq, ts, T[:, i, 3]) for i in range(3)], axis=-1)
    return make_transform(R, xyz), inside


@dataclass(frozen=True)
class Sim3:
    """A similarity transform ``p_a = s * R @ p_b + t`` (frames as in T_a_b).

    Attributes:
        s: scale (> 0).
        R: (3, 3) rotation.
        t: (3,) translation.
    """

    s: float
    R: np.ndarray
    t: np.ndarray

    @staticmethod
    def identity() -> Sim3:
        return Sim3(1.0, np.eye(3), np.zeros(3))

    def matrix(self) -> np.ndarray:
        """The 4x4 matrix [[s R, t], [0, 1]]."""
        M = make_transform(self.s * self.R, self.t)
        return M

    def apply(self, points_b: np.ndarray) -> np.ndarray:
        """Map points (N, 3) from frame b to frame a."""
        return self.s * (np.asarray(points_b, dtype=np.float64) @ self.R.T) + self.t

    def apply_to_poses(self, T_b_x: np.ndarray) -> np.ndarray:
        """Map rigid poses T_b_x (..., 4, 4) to T_a_x; the scale moves positions only."""
        T_b_x = np.asarray(T_b_x, dtype=np.float64)
        R = self.R @ T_b_x[..., :3, :3]
        t = self.s * (T_b_x[..., :3, 3] @ self.R.T) + self.t
        return make_transform(R, t)

    def inverse(self) -> Sim3:
        R_inv = self.R.T
        return Sim3(1.0 / self.s, R_inv, -(R_inv @ self.t) / self.s)

    def compose(self, other: Sim3) -> Sim3:
        """self * other: first ``other`` (c -> b), then ``self`` (b -> a)."""
        return Sim3(self.s * other.s, self.R @ other.R, self.s * (self.R @ other.t) + self.t)
