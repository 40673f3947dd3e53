"""The GTSAM backend behind the frontend's keyframe interface: a local bundle adjustment on
every new keyframe and a global one periodically and at the end of a run."""

from __future__ import annotations

import dataclasses
import enum
import logging

import numpy as np

from vsplam.backend.ba import BAResult, BAStatus, bundle_adjust
from vsplam.backend.config import BAConfig, Intrinsics
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.frontend.interface import FinalUpdate, MapUpdate

log = logging.getLogger(__name__)


def covisible(snap: MapSnapshot, keyframe: int) -> list[int]:
    """Other keyframes ordered by how many of ``keyframe``'s points they see (most first)."""
    obs = snap.observations
    pts = obs.point_ids[obs.keyframe_ids == keyframe]
    rows = np.isin(obs.point_ids, pts) & (obs.keyframe_ids != keyframe)
    ids, counts = np.unique(obs.keyframe_ids[rows], return_counts=True)
    order = np.lexsort((ids, -counts))
    return ids[order].tolist()


class BAKind(enum.StrEnum):
    """Which keyframes a bundle adjustment frees."""

    LOCAL = "local"  # the newest keyframe and its most covisible ones
    GLOBAL = "global"  # every keyframe but the first


class GtsamBackend:
    """Local and global bundle adjustment. ``results`` keeps every BAResult of the run."""

    def __init__(self, config: BAConfig | None = None):
        self.config = config or BAConfig()
        self.results: list[tuple[BAKind, BAResult]] = []
        self._keyframes = 0
        self.intrinsics = self.config.refine_intrinsics.resolved(approximate=False)
        self._calibrating = self.intrinsics != Intrinsics.NONE
        self._given: CameraModel | None = None  # the calibration the run started with

    def set_calibration_approximate(self, approximate: bool) -> None:
        """Whether the run's calibration is approximate (nominal intrinsics): with
        ``refine_intrinsics`` auto, it decides whether the focal length is refined. Called
        before the first keyframe."""
        self.intrinsics = self.config.refine_intrinsics.resolved(approximate)
        self._calibrating = self._keyframes == 0 and self.intrinsics != Intrinsics.NONE

    def on_keyframe(self, snapshot: MapSnapshot, keyframe_id: int) -> MapUpdate | None:
        self._keyframes += 1
        c = self.config
        if self._given is None:
            self._given = snapshot.camera
        if self._calibrating and self._keyframes > c.online_intrinsics_keyframes:
            self._calibrating = False
        if self._calibrating:
            return self._calibrate(snapshot)
        if c.global_every and self._keyframes % c.global_every == 0:
            res = self._global(snapshot)
            return None if res is None else res[0]
        return self._local(snapshot, keyframe_id)

    def on_finish(self, snapshot: MapSnapshot) -> FinalUpdate:
        """The final global BA, with the configured intrinsics and covariances."""
        c = self.config
        res = self._global(snapshot, self.intrinsics, c.covariance)
        if res is None:  # fewer than two keyframes
            return FinalUpdate()
        update, ba = res
        return FinalUpdate(update, ba.camera, ba.covariances)

    # -------------------------------------------------------------------------
    def _calibrate(self, snap: MapSnapshot) -> MapUpdate | None:
        """The online refinement of the calibration: a global BA that refines it, its
        estimate in the update (unless implausible); it ends once the focal length settles."""
        c = self.config
        res = self._global(snap, self.intrinsics)
        if res is None:
            return None
        update, ba = res
        cam = ba.camera
        if update is None or cam is None:
            return update
        given = self._given or snap.camera
        change = max(abs(cam.fx / given.fx - 1), abs(cam.fy / given.fy - 1))
        if change > c.max_intrinsics_change:
            log.warning(
                "online calibration rejected: fx %.1f, fy %.1f are more than %.0f%% from the "
                "given %.1f, %.1f; the calibration is kept",
                cam.fx,
                cam.fy,
                100 * c.max_intrinsics_change,
                given.fx,
                given.fy,
            )
            self._calibrating = False
            return dataclasses.replace(update, camera=None)
        step = max(abs(cam.fx / snap.camera.fx - 1), abs(cam.fy / snap.camera.fy - 1))
        if step < c.online_intrinsics_settle:
            self._calibrating = False
        log.debug("online calibration: fx %.2f fy %.2f (step %.4f)", cam.fx, cam.fy, step)
        return dataclasses.replace(update, camera=cam)

    def _local(self, snap: MapSnapshot, kid: int) -> MapUpdate | None:
        c = self.config
        free = [kid, *covisible(snap, kid)[: c.local_window - 1]]
        obs = snap.observations
        pts = np.unique(obs.point_ids[np.isin(obs.keyframe_ids, free)])
        seeing = np.unique(obs.keyframe_ids[np.isin(obs.point_ids, pts)]).tolist()
        fixed = [k for k in seeing if k not in free]
        order = sorted(snap.keyframes.ids.tolist())
        scale_pair = None
        if not fixed:  # a young map: hold the oldest keyframe and the scale
            oldest = order[0]
            free = [k for k in free if k != oldest]
            fixed = [oldest]
            if not free:
                return None
            scale_pair = (oldest, min(free))
        elif len(fixed) == 1:
            scale_pair = (fixed[0], min(free, key=lambda k: abs(k - fixed[0])))
        return self._run(BAKind.LOCAL, snap, free, fixed, c.local_iterations, scale_pair)[0]

    def _global(
        self,
        snap: MapSnapshot,
        intrinsics: Intrinsics = Intrinsics.NONE,
        covariance: bool = False,
    ) -> tuple[MapUpdate | None, BAResult] | None:
        order = sorted(snap.keyframes.ids.tolist())
        if len(order) < 2:
            return None
        return self._run(
            BAKind.GLOBAL,
            snap,
            order[1:],
            order[:1],
            self.config.global_iterations,
            (order[0], order[1]),
            intrinsics,
            covariance,
        )

    def _run(
        self,
        kind: BAKind,
        snap: MapSnapshot,
        free: list[int],
        fixed: list[int],
        iterations: int,
        scale_pair: tuple[int, int] | None,
        intrinsics: Intrinsics = Intrinsics.NONE,
        covariance: bool = False,
    ) -> tuple[MapUpdate | None, BAResult]:
        """The BA and the map's update from it (None if it failed)."""
        res = bundle_adjust(
            snap,
            np.array(free),
            np.array(fixed),
            self.config,
            iterations,
            scale_pair,
            intrinsics,
            covariance,
        )
        self.results.append((kind, res))
        log.debug(
            "%s BA: %d kf, %d obs, rms %.2f -> %.2f px, noise %.2f px, %.0f ms",
            kind,
            len(free),
            res.observations,
            res.initial_rms_px,
            res.final_rms_px,
            res.sigma_px,
            res.seconds * 1e3,
        )
        if res.status == BAStatus.FAILED:
            return None, res
        return self._update(snap, res), res

    def _update(self, snap: MapSnapshot, res: BAResult) -> MapUpdate:
        obs = snap.observations
        removed = res.outlier_observations
        if len(removed):
            key = obs.point_ids * 1_000_003 + obs.keyframe_ids
            gone = np.isin(key, removed[:, 0] * 1_000_003 + removed[:, 1])
        else:
            gone = np.zeros(len(obs), bool)
        remaining = np.bincount(
            np.searchsorted(np.sort(snap.points.ids), obs.point_ids[~gone]),
            minlength=len(snap.points),
        )
        ids_sorted = np.sort(snap.points.ids)
        weak = ids_sorted[remaining < self.config.min_observations]
        return MapUpdate(
            keyframe_ids=res.keyframe_ids,
            T_world_cam=res.T_world_cam,
            point_ids=res.point_ids,
            xyz_world=res.xyz_world,
            removed_points=weak,
            removed_observations=removed,
        )
