"""The narrow interface between the frontend and a backend (bundle adjustment).

On every new keyframe the frontend hands the backend an immutable
:class:`~vsplam.datasets.mapdata.MapSnapshot` and gets back a :class:`MapUpdate` (or None),
which it applies in one step: the tracker never sees a half-updated map. At the end of a
run the backend's final refinement comes back as a :class:`FinalUpdate`: the map's update
and what only the final refinement estimates (the calibration, pose covariances).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.mapdata import MapSnapshot


@dataclass(frozen=True)
class MapUpdate:
    """Refined keyframe poses and point positions, and what to remove.

    Attributes:
        keyframe_ids: (K,) ids whose pose changes; T_world_cam (K, 4, 4) the new poses.
        point_ids: (N,) ids whose position changes; xyz_world (N, 3) the new positions.
        removed_points: ids of points to delete.
        removed_observations: (M, 2) (point id, keyframe id) observations to delete.
        camera: the refined calibration the new poses and points belong to, which the
            tracker goes on with (None: the calibration is unchanged).
    """

    keyframe_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    T_world_cam: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    xyz_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    removed_points: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    removed_observations: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    camera: CameraModel | None = None


@dataclass(frozen=True)
class FinalUpdate:
    """The outcome of a backend's final refinement.

    Attributes:
        map: the map's update (None: the map is unchanged).
        camera: the refined calibration the map now belongs to (None: not refined).
        covariances: keyframe id -> (6, 6) marginal covariance of its pose, in GTSAM's
            tangent order (rotation, translation) (None: not computed).
    """

    map: MapUpdate | None = None
    camera: CameraModel | None = None
    covariances: dict[int, np.ndarray] | None = None


@dataclass(frozen=True)
class LoopCorrection:
    """A loop closure's correction of one map segment (a backend's ``close_loop``).

    Attributes:
        map: the keyframes' poses and the points' positions after the Sim(3) pose graph.
        scales: keyframe id -> how much the map around that keyframe was scaled (the frames
            tracked against it scale their offsets from it alike).
    """

    map: MapUpdate
    scales: dict[int, float]


class PendingUpdate(Protocol):
    """A keyframe's update on its way (a backend's ``submit``, for BAs beside tracking)."""

    def result(self) -> MapUpdate | None:
        """Wait for the update and return it (None: nothing to apply)."""


class KeyframeSink(Protocol):
    """What a backend implements to refine the frontend's map."""

    def on_keyframe(self, snapshot: MapSnapshot, keyframe_id: int) -> MapUpdate | None:
        """Called after keyframe ``keyframe_id`` and its new points were added."""

    def on_finish(self, snapshot: MapSnapshot) -> FinalUpdate:
        """Called once at the end of a run (e.g. for a global bundle adjustment)."""


class NoBackend:
    """The frontend alone: no refinement."""

    def on_keyframe(self, snapshot: MapSnapshot, keyframe_id: int) -> MapUpdate | None:
        return None

    def on_finish(self, snapshot: MapSnapshot) -> FinalUpdate:
        return FinalUpdate()
