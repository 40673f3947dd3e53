"""The map data model that frontend, backend and planning share.

A map is stored as structure-of-arrays (numpy), frozen and read-only, so a snapshot handed
from one subsystem to another can never be half-updated under its reader. Ids are integers
that stay stable across snapshots of the same run.

Frames: positions in the map ("world") frame in metres (up to the monocular scale);
poses T_world_cam (camera-to-world), see :mod:`vsplam.datasets.poses`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vsplam.datasets.camera import CameraModel


def _frozen(a: np.ndarray, dtype: type, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    a = np.array(a, dtype=dtype)  # copy: the snapshot owns its data
    if a.size == 0:
        a = a.reshape((0, *shape_tail))
    if a.shape[1:] != shape_tail:
        raise ValueError(
            f"{name}: expected shape (N, {', '.join(map(str, shape_tail))}), got {a.shape}"
        )
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Keyframes:
    """K keyframes.

    Attributes:
        ids: (K,) int64 keyframe ids.
        t_ns: (K,) int64 image timestamps (ns); with ``image_topic`` they reference the image.
        T_world_cam: (K, 4, 4) float64 camera-to-world poses.
        segment: (K,) int64 map segment (a new one starts after a trajectory break).
        image_topic: topic of the log the images come from.
    """

    ids: np.ndarray
    t_ns: np.ndarray
    T_world_cam: np.ndarray
    segment: np.ndarray
    image_topic: str = "/camera/image"

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", _frozen(self.ids, np.int64, (), "ids"))
        n = len(self.ids)
        object.__setattr__(self, "t_ns", _frozen(self.t_ns, np.int64, (), "t_ns"))
        object.__setattr__(
            self, "T_world_cam", _frozen(self.T_world_cam, np.float64, (4, 4), "T_world_cam")
        )
        object.__setattr__(self, "segment", _frozen(self.segment, np.int64, (), "segment"))
        if not (len(self.t_ns) == len(self.T_world_cam) == len(self.segment) == n):
            raise ValueError("keyframe arrays differ in length")
        if len(np.unique(self.ids)) != n:
            raise ValueError("keyframe ids are not unique")

    def __len__(self) -> int:
        return len(self.ids)

    @staticmethod
    def empty() -> Keyframes:
        return Keyframes(np.zeros(0), np.zeros(0), np.zeros((0, 4, 4)), np.zeros(0))


@dataclass(frozen=True)
class MapPoints:
    """N map points, each with the patch it was created from.

    Attributes:
        ids: (N,) int64 point ids.
        xyz_world: (N, 3) float64 positions, world frame.
        source_keyframe: (N,) int64 id of the keyframe whose image holds the source patch.
        source_level: (N,) int64 pyramid level of the source patch (0 = full resolution).
        source_uv: (N, 2) float64 level-0 pixel of the patch centre in the source keyframe.
        rgb: (N, 3) uint8 colour, or all zeros where unknown.
    """

    ids: np.ndarray
    xyz_world: np.ndarray
    source_keyframe: np.ndarray
    source_level: np.ndarray
    source_uv: np.ndarray
    rgb: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", _frozen(self.ids, np.int64, (), "ids"))
        n = len(self.ids)
        rgb = np.zeros((n, 3), np.uint8) if self.rgb is None else self.rgb
        for name, dtype, tail in (
            ("xyz_world", np.float64, (3,)),
            ("source_keyframe", np.int64, ()),
            ("source_level", np.int64, ()),
            ("source_uv", np.float64, (2,)),
        ):
            object.__setattr__(self, name, _frozen(getattr(self, name), dtype, tail, name))
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"map point array {name} has {len(getattr(self, name))} rows, ids {n}"
                )
        object.__setattr__(self, "rgb", _frozen(rgb, np.uint8, (3,), "rgb"))
        if len(np.unique(self.ids)) != n:
            raise ValueError("map point ids are not unique")

    def __len__(self) -> int:
        return len(self.ids)

    @staticmethod
    def empty() -> MapPoints:
        return MapPoints(np.zeros(0), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros((0, 2)))


@dataclass(frozen=True)
class Observations:
    """M observations of map points in keyframes.

    Attributes:
        point_ids: (M,) int64 observed point.
        keyframe_ids: (M,) int64 observing keyframe.
        uv: (M, 2) float64 measured level-0 pixel (distorted image coordinates).
        level: (M,) int64 pyramid level the measurement was made at.
    """

    point_ids: np.ndarray
    keyframe_ids: np.ndarray
    uv: np.ndarray
    level: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "point_ids", _frozen(self.point_ids, np.int64, (), "point_ids"))
        n = len(self.point_ids)
        object.__setattr__(
            self, "keyframe_ids", _frozen(self.keyframe_ids, np.int64, (), "keyframe_ids")
        )
        object.__setattr__(self, "uv", _frozen(self.uv, np.float64, (2,), "uv"))
        object.__setattr__(self, "level", _frozen(self.level, np.int64, (), "level"))
        if not (len(self.keyframe_ids) == len(self.uv) == len(self.level) == n):
            raise ValueError("observation arrays differ in length")

    def __len__(self) -> int:
        return len(self.point_ids)

    @staticmethod
    def empty() -> Observations:
        return Observations(np.zeros(0), np.zeros(0), np.zeros((0, 2)), np.zeros(0))


@dataclass(frozen=True)
class MapSnapshot:
    """A consistent map at one time: keyframes, points and the observations that tie them.

    ``check()`` verifies referential integrity (every observation names a known point and
    keyframe, every source keyframe exists).
    """

    t_ns: int
    camera: CameraModel
    keyframes: Keyframes = field(default_factory=Keyframes.empty)
    points: MapPoints = field(default_factory=MapPoints.empty)
    observations: Observations = field(default_factory=Observations.empty)

    def check(self) -> MapSnapshot:
        kf = set(self.keyframes.ids.tolist())
        pts = set(self.points.ids.tolist())
        if not set(self.observations.keyframe_ids.tolist()) <= kf:
            raise ValueError("an observation refers to an unknown keyframe")
        if not set(self.observations.point_ids.tolist()) <= pts:
            raise ValueError("an observation refers to an unknown map point")
        if not set(self.points.source_keyframe.tolist()) <= kf:
            raise ValueError("a map point's source keyframe is unknown")
        return self

    def largest_segment(self) -> int:
        """The map segment with the most keyframes (the lowest of equals); the map must have
        keyframes."""
        segs, counts = np.unique(self.keyframes.segment, return_counts=True)
        return int(segs[np.argmax(counts)])

    def segment_part(self, segment: int) -> MapSnapshot:
        """The part of the map seen from one segment's keyframes (:meth:`restricted`)."""
        return self.restricted(self.keyframes.ids[self.keyframes.segment == segment])

    def restricted(self, keyframe_ids: np.ndarray) -> MapSnapshot:
        """The part of the map seen from some keyframes: those keyframes, their observations,
        and the points they observe."""
        kf = self.keyframes
        keep_kf = np.isin(kf.ids, keyframe_ids)
        obs = self.observations
        keep_obs = np.isin(obs.keyframe_ids, kf.ids[keep_kf])
        keep_pts = np.isin(self.points.ids, obs.point_ids[keep_obs])
        p = self.points
        return MapSnapshot(
            self.t_ns,
            self.camera,
            Keyframes(
                kf.ids[keep_kf],
                kf.t_ns[keep_kf],
                kf.T_world_cam[keep_kf],
                kf.segment[keep_kf],
                kf.image_topic,
            ),
            MapPoints(
                p.ids[keep_pts],
                p.xyz_world[keep_pts],
                p.source_keyframe[keep_pts],
                p.source_level[keep_pts],
                p.source_uv[keep_pts],
                p.rgb[keep_pts],
            ),
            Observations(
                obs.point_ids[keep_obs],
                obs.keyframe_ids[keep_obs],
                obs.uv[keep_obs],
                obs.level[keep_obs],
            ),
        )

    def point_index(self, ids: np.ndarray) -> np.ndarray:
        """Row indices in ``points`` of the given point ids (all must exist)."""
        order = np.argsort(self.points.ids)
        pos = np.searchsorted(self.points.ids, ids, sorter=order)
        return order[pos]
