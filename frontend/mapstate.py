"""The frontend's working map: keyframes with their pyramids, map points with their source
patches, and observations. Mutable, owned by the frontend; others see it only through
:meth:`MapState.snapshot` (immutable) and change it only through :meth:`MapState.apply`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
from vsplam.datasets.poses import Sim3, invert_transform
from vsplam.frontend.features import Level
from vsplam.frontend.interface import MapUpdate


class DepthStats(NamedTuple):
    """Depths of map points in front of a camera: 2nd, 50th and 98th percentiles."""

    near: float
    median: float
    far: float


@dataclass
class KeyframeData:
    id: int
    t_ns: int
    T_world_cam: np.ndarray
    levels: list[Level]
    sbi: np.ndarray  # small blurry image, zero mean, float32
    segment: int
    # (6,) the camera's per-frame motion when the keyframe was taken (rolling shutter)
    twist: np.ndarray = field(default_factory=lambda: np.zeros(6))

    @property
    def center(self) -> np.ndarray:
        return self.T_world_cam[:3, 3]


class MapState:
    def __init__(self, camera: CameraModel, image_topic: str = "/camera/image"):
        self.camera = camera
        self.image_topic = image_topic
        self.keyframes: dict[int, KeyframeData] = {}
        self._next_kf = 0
        cap = 1024
        self.xyz = np.zeros((cap, 3))
        self.src_kf = np.zeros(cap, np.int64)
        self.src_level = np.zeros(cap, np.int64)
        self.src_uv = np.zeros((cap, 2))
        self.segment = np.zeros(cap, np.int64)
        self.alive = np.zeros(cap, bool)
        self.attempts = np.zeros(cap, np.int64)
        self.found = np.zeros(cap, np.int64)
        self.n = 0
        self._obs: list[
            tuple[np.ndarray, int, np.ndarray, np.ndarray]
        ] = []  # (pids, kf, uv, level)
        # removed (point id, keyframe id) observations as sorted keys (_obs_key)
        self._removed_obs = np.zeros(0, np.int64)

    # -------------------------------------------------------------- keyframes
    def add_keyframe(
        self,
        t_ns: int,
        T_world_cam: np.ndarray,
        levels: list[Level],
        sbi: np.ndarray,
        segment: int,
        twist: np.ndarray | None = None,
    ) -> int:
        kid = self._next_kf
        self._next_kf += 1
        self.keyframes[kid] = KeyframeData(
            kid,
            t_ns,
            T_world_cam.copy(),
            levels,
            sbi,
            segment,
            np.zeros(6) if twist is None else np.asarray(twist, float).copy(),
        )
        return kid

    def load(self, snapshot: MapSnapshot, keyframes: list[KeyframeData]) -> None:
        """Start from a saved map: ``keyframes`` (its keyframes with their images' pyramids,
        ids and poses as in ``snapshot``), its points (ids kept; each in its source
        keyframe's segment) and its observations. The map must be empty."""
        if self.keyframes or self.n:
            raise ValueError("a saved map loads into an empty map only")
        self.keyframes = {k.id: k for k in keyframes}
        self._next_kf = 1 + max(self.keyframes, default=-1)
        pts = snapshot.points
        segment_of = {k.id: k.segment for k in keyframes}
        keep = np.isin(pts.source_keyframe, list(segment_of))
        ids = pts.ids[keep]
        n = int(ids.max()) + 1 if len(ids) else 0
        while n > len(self.xyz):
            self._grow()
        self.xyz[ids] = pts.xyz_world[keep]
        self.src_kf[ids] = pts.source_keyframe[keep]
        self.src_level[ids] = pts.source_level[keep]
        self.src_uv[ids] = pts.source_uv[keep]
        self.segment[ids] = [segment_of[int(k)] for k in pts.source_keyframe[keep]]
        self.alive[ids] = True
        self.n = n
        obs = snapshot.observations
        ok = np.isin(obs.point_ids, ids) & np.isin(obs.keyframe_ids, list(segment_of))
        for kid in np.unique(obs.keyframe_ids[ok]).tolist():
            sel = ok & (obs.keyframe_ids == kid)
            self.add_observations(obs.point_ids[sel], kid, obs.uv[sel], obs.level[sel])

    def merge_segment(self, segment: int, into: int, S: Sim3) -> None:
        """Join ``segment`` to segment ``into``: its keyframes and points moved by ``S``
        (X_into = S(X_segment)) and relabelled."""
        for k in self.keyframes.values():
            if k.segment == segment:
                k.T_world_cam = S.apply_to_poses(k.T_world_cam[None])[0]
                k.segment = into
        ids = np.flatnonzero(self.segment[: self.n] == segment)
        self.xyz[ids] = S.apply(self.xyz[ids])
        self.segment[ids] = into

    def segment_keyframes(self, segment: int) -> list[KeyframeData]:
        return [k for k in self.keyframes.values() if k.segment == segment]

    # ----------------------------------------------------------------- points
    def add_points(
        self, xyz: np.ndarray, src_kf: int, src_level: np.ndarray, src_uv: np.ndarray, segment: int
    ) -> np.ndarray:
        m = len(xyz)
        while self.n + m > len(self.xyz):
            self._grow()
        ids = np.arange(self.n, self.n + m)
        self.xyz[ids] = xyz
        self.src_kf[ids] = src_kf
        self.src_level[ids] = src_level
        self.src_uv[ids] = src_uv
        self.segment[ids] = segment
        self.alive[ids] = True
        self.n += m
        return ids

    def _grow(self) -> None:
        for name in (
            "xyz",
            "src_kf",
            "src_level",
            "src_uv",
            "segment",
            "alive",
            "attempts",
            "found",
        ):
            a = getattr(self, name)
            b = np.zeros((2 * len(a), *a.shape[1:]), a.dtype)
            b[: len(a)] = a
            setattr(self, name, b)

    def size(self, segment: int) -> tuple[int, int]:
        """(live map points, keyframes) of a segment."""
        return len(self.live_ids(segment)), len(self.segment_keyframes(segment))

    def live_ids(self, segment: int) -> np.ndarray:
        return np.flatnonzero(self.alive[: self.n] & (self.segment[: self.n] == segment))

    def add_observations(
        self, pids: np.ndarray, kf: int, uv: np.ndarray, level: np.ndarray
    ) -> None:
        if len(pids):
            self._obs.append(
                (np.asarray(pids, np.int64), kf, np.asarray(uv, float), np.asarray(level, np.int64))
            )

    def observations(self) -> Observations:
        if not self._obs:
            return Observations.empty()
        pids = np.concatenate([o[0] for o in self._obs])
        kfs = np.concatenate([np.full(len(o[0]), o[1]) for o in self._obs])
        uv = np.concatenate([o[2] for o in self._obs])
        lv = np.concatenate([o[3] for o in self._obs])
        keep = self.alive[pids] & np.isin(kfs, list(self.keyframes))
        if len(self._removed_obs):
            keep &= ~np.isin(_obs_key(pids, kfs), self._removed_obs, assume_unique=False)
        return Observations(pids[keep], kfs[keep], uv[keep], lv[keep])

    # ------------------------------------------------------------------ depth
    def depth_stats(
        self,
        T_world_cam: np.ndarray,
        segment: int,
        ids: np.ndarray | None = None,
        min_points: int = 10,
    ) -> DepthStats | None:
        """Depths (2nd / 50th / 98th percentiles) of the points in front of a camera.

        With ``ids`` (the map points measured in that camera's image), of those points, as
        PTAM does: the whole segment's points in front of the camera also include points
        that are not in view (behind a wall, outside the field of view, the part of the map
        the camera just turned away from), whose depths have nothing to do with the scene
        the camera sees. Falls back to every live point in front of the camera when fewer
        than ``min_points`` of ``ids`` are usable.
        """
        T_cw = invert_transform(T_world_cam)
        if ids is not None and len(ids):
            ids = np.unique(np.asarray(ids, np.int64))
            ids = ids[self.alive[ids] & (self.segment[ids] == segment)]
            z = self.xyz[ids] @ T_cw[2, :3] + T_cw[2, 3]
            z = z[z > 0]
            if len(z) >= min_points:
                return _depth_percentiles(z)
        ids = self.live_ids(segment)
        if len(ids) == 0:
            return None
        z = self.xyz[ids] @ T_cw[2, :3] + T_cw[2, 3]
        z = z[z > 0]
        if len(z) < 5:
            return None
        return _depth_percentiles(z)

    # --------------------------------------------------------- snapshot/apply
    def snapshot(self, t_ns: int, segment: int | None = None) -> MapSnapshot:
        kfs = [k for k in self.keyframes.values() if segment is None or k.segment == segment]
        keyframes = Keyframes(
            np.array([k.id for k in kfs], np.int64),
            np.array([k.t_ns for k in kfs], np.int64),
            np.array([k.T_world_cam for k in kfs]).reshape(-1, 4, 4),
            np.array([k.segment for k in kfs], np.int64),
            self.image_topic,
        )
        ids = np.flatnonzero(self.alive[: self.n])
        if segment is not None:
            ids = ids[self.segment[ids] == segment]
        kf_set = {k.id for k in kfs}
        ids = ids[np.isin(self.src_kf[ids], list(kf_set))]
        points = MapPoints(
            ids, self.xyz[ids], self.src_kf[ids], self.src_level[ids], self.src_uv[ids]
        )
        obs = self.observations()
        keep = np.isin(obs.point_ids, ids) & np.isin(obs.keyframe_ids, list(kf_set))
        observations = Observations(
            obs.point_ids[keep], obs.keyframe_ids[keep], obs.uv[keep], obs.level[keep]
        )
        return MapSnapshot(t_ns, self.camera, keyframes, points, observations)

    def apply(self, update: MapUpdate) -> None:
        for kid, T in zip(update.keyframe_ids.tolist(), update.T_world_cam, strict=True):
            if kid in self.keyframes:
                self.keyframes[kid].T_world_cam = np.array(T)
        if len(update.point_ids):
            self.xyz[update.point_ids] = update.xyz_world
        if len(update.removed_points):
            self.alive[update.removed_points] = False
        if len(update.removed_observations):
            pk = np.asarray(update.removed_observations, np.int64)
            self._removed_obs = np.union1d(self._removed_obs, _obs_key(pk[:, 0], pk[:, 1]))


def _obs_key(point_ids: np.ndarray, keyframe_ids: np.ndarray) -> np.ndarray:
    """One int64 per (point id, keyframe id) pair (ids below 2^31)."""
    return (np.asarray(point_ids, np.int64) << 31) | np.asarray(keyframe_ids, np.int64)


def _depth_percentiles(z: np.ndarray) -> DepthStats:
    lo, mid, hi = np.percentile(z, (2, 50, 98))
    return DepthStats(float(lo), float(mid), float(hi))
