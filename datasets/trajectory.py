"""Timestamped pose sequences."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vsplam.datasets.poses import check_transform


@dataclass(frozen=True)
class Trajectory:
    """N timestamped poses.

    Attributes:
        t_ns: (N,) int64 strictly increasing times (ns).
        T_world_cam: (N, 4, 4) float64 camera-to-world poses (or any T_a_b named by context).
    """

    t_ns: np.ndarray
    T_world_cam: np.ndarray

    def __post_init__(self) -> None:
        t = np.array(self.t_ns, dtype=np.int64).reshape(-1)
        T = check_transform(np.array(self.T_world_cam, dtype=np.float64).reshape(-1, 4, 4))
        if len(t) != len(T):
            raise ValueError(f"{len(t)} times but {len(T)} poses")
        if np.any(np.diff(t) <= 0):
            raise ValueError("trajectory times must be strictly increasing")
        t.setflags(write=False)
        T.setflags(write=False)
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "T_world_cam", T)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame."""
        return self.T_world_cam[:, :3, 3]

    def path_length(self) -> float:
        """Sum of distances between consecutive positions (same unit as the poses)."""
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    @staticmethod
    def empty() -> Trajectory:
        return Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))
