"""The GTSAM backend behind the frontend's keyframe interface: a local bundle adjustment on
every new keyframe, a global one periodically and at the end of a run, and loop closure (a
Sim(3) pose graph, :mod:`vsplam.backend.posegraph`, then a global BA).

The keyframe BAs run in the calling process (:meth:`GtsamBackend.on_keyframe`) or in a
worker process beside it (:meth:`GtsamBackend.submit`, the frontend's
``mapping.ba_lag_frames``): the BA is a pure function of the snapshot, so where it runs
does not change its result, and the frontend applies it at a frame fixed by the keyframe's.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import enum
import logging
import multiprocessing
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vsplam.backend.ba import BAResult, BAStatus, bundle_adjust
from vsplam.backend.config import BAConfig, Intrinsics
from vsplam.backend.posegraph import optimize_loop
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.poses import Sim3
from vsplam.frontend.interface import FinalUpdate, LoopCorrection, MapUpdate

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


@dataclass(frozen=True)
class _Job:
    """One keyframe BA: the keyframes it frees and holds, and how it runs."""

    kind: BAKind
    free: tuple[int, ...]
    fixed: tuple[int, ...]
    iterations: int
    scale_pair: tuple[int, int] | None


class PendingUpdate:
    """A keyframe BA under way (:meth:`GtsamBackend.submit`): :meth:`result` waits for it
    and returns its update (None: nothing to apply)."""

    def __init__(self, result: Callable[[], MapUpdate | None]):
        self._result = result
        self._done = False
        self._value: MapUpdate | None = None

    def result(self) -> MapUpdate | None:
        if not self._done:
            self._value = self._result()
            self._done = True
        return self._value


def _warm() -> None:
    """The worker's first job: its imports (GTSAM) before the first BA is due."""
    import vsplam.backend.ba  # noqa: F401


class GtsamBackend:
    """Local and global bundle adjustment. ``results`` keeps every BAResult of the run (in
    the order of the keyframes, wherever the BAs ran)."""

    def __init__(self, config: BAConfig | None = None):
        self.config = config or BAConfig()
        self.results: list[tuple[BAKind, BAResult]] = []
        self._keyframes = 0
        self.intrinsics = self.config.refine_intrinsics.resolved(approximate=False)
        self._calibrating = self.intrinsics != Intrinsics.NONE
        self._given: CameraModel | None = None  # the calibration the run started with
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None

    def set_calibration_approximate(self, approximate: bool) -> None:
        """Whether the run's calibration is approximate (nominal intrinsics): with
        ``refine_intrinsics`` auto, it decides whether the focal length is refined. Called
        before the first keyframe."""
        self.intrinsics = self.config.refine_intrinsics.resolved(approximate)
        self._calibrating = self._keyframes == 0 and self.intrinsics != Intrinsics.NONE

    def on_keyframe(self, snapshot: MapSnapshot, keyframe_id: int) -> MapUpdate | None:
        """The keyframe's BA, here and now."""
        return self.submit(snapshot, keyframe_id, worker=False).result()

    def submit(self, snapshot: MapSnapshot, keyframe_id: int, worker: bool = True) -> PendingUpdate:
        """The keyframe's BA, in the worker process (``worker``) or at once. The BAs that
        refine the calibration online run at once: the tracker goes on with their estimate.
        Submissions are taken in order, and their results are to be taken in the same order
        (:attr:`results` keeps them in it)."""
        self._keyframes += 1
        c = self.config
        if self._given is None:
            self._given = snapshot.camera
        if self._calibrating and self._keyframes > c.online_intrinsics_keyframes:
            self._calibrating = False
        if worker:
            self._start_worker()
        if self._calibrating:
            update = self._calibrate(snapshot)
            return PendingUpdate(lambda: update)
        job = self._job(snapshot, keyframe_id)
        if job is None:
            return PendingUpdate(lambda: None)
        if not worker:
            update, _ = self._run(snapshot, job)
            return PendingUpdate(lambda: update)
        part = snapshot.restricted(np.array(job.free + job.fixed, np.int64))
        future = self._pool.submit(
            bundle_adjust,
            part,
            np.array(job.free, np.int64),
            np.array(job.fixed, np.int64),
            self.config,
            job.iterations,
            job.scale_pair,
        )
        return PendingUpdate(lambda: self._finish(snapshot, job, future.result()))

    def close(self) -> None:
        """Stop the worker process (if one was started)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _start_worker(self) -> None:
        if self._pool is None:
            # spawn: a forked copy of a process that runs OpenCV's and GTSAM's threads may
            # inherit a held lock
            ctx = multiprocessing.get_context("spawn")
            self._pool = concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx)
            self._pool.submit(_warm)

    def close_loop(
        self, snapshot: MapSnapshot, old: int, new: int, S: Sim3, min_shared: int
    ) -> LoopCorrection:
        """Correct ``snapshot`` (one segment) for a loop: keyframe ``new`` belongs at ``S``
        applied to its pose (X_old = S(X_new) near it), in the frame of keyframe ``old``'s
        part of the map. The Sim(3) pose graph over the keyframes (edges: pairs sharing
        ``min_shared`` points); the points move with their source keyframes."""
        res = optimize_loop(snapshot, old, new, S, min_shared)
        log.info(
            "loop %d -> %d: pose graph of %d keyframes, %d edges, error %.3g -> %.3g",
            new,
            old,
            len(res.keyframe_ids),
            res.edges,
            res.initial_error,
            res.final_error,
        )
        update = MapUpdate(
            keyframe_ids=res.keyframe_ids,
            T_world_cam=res.T_world_cam,
            point_ids=res.point_ids,
            xyz_world=res.xyz_world,
        )
        scales = dict(zip(res.keyframe_ids.tolist(), res.scales.tolist(), strict=True))
        return LoopCorrection(update, scales)

    def refine(self, snapshot: MapSnapshot) -> MapUpdate | None:
        """A global BA of ``snapshot``, here and now (None: fewer than two keyframes, or it
        failed)."""
        res = self._global(snapshot)
        return None if res is None else res[0]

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

    def _job(self, snap: MapSnapshot, kid: int) -> _Job | None:
        """The BA of keyframe ``kid``: a global one every ``global_every`` keyframes, else a
        local one (None: nothing to adjust)."""
        c = self.config
        if c.global_every and self._keyframes % c.global_every == 0:
            return self._global_job(snap)
        order = sorted(snap.keyframes.ids.tolist())
        free = [kid, *covisible(snap, kid)[: c.local_window - 1]]
        obs = snap.observations
        pts = np.unique(obs.point_ids[np.isin(obs.keyframe_ids, free)])
        seeing = np.unique(obs.keyframe_ids[np.isin(obs.point_ids, pts)]).tolist()
        fixed = [k for k in seeing if k not in free]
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
        return _Job(BAKind.LOCAL, tuple(free), tuple(fixed), c.local_iterations, scale_pair)

    def _global_job(self, snap: MapSnapshot) -> _Job | None:
        """A global BA: every keyframe free but the oldest, the scale held by the two oldest
        (None: fewer than two keyframes)."""
        order = sorted(snap.keyframes.ids.tolist())
        if len(order) < 2:
            return None
        c = self.config
        return _Job(
            BAKind.GLOBAL,
            tuple(order[1:]),
            tuple(order[:1]),
            c.global_iterations,
            (order[0], order[1]),
        )

    def _finish(self, snap: MapSnapshot, job: _Job, res: BAResult) -> MapUpdate | None:
        """Record a BA's result; the map's update from it (None if it failed)."""
        self.results.append((job.kind, res))
        log.debug(
            "%s BA: %d kf, %d obs, rms %.2f -> %.2f px, noise %.2f px, %.0f ms",
            job.kind,
            len(job.free),
            res.observations,
            res.initial_rms_px,
            res.final_rms_px,
            res.sigma_px,
            res.seconds * 1e3,
        )
        if res.status == BAStatus.FAILED:
            return None
        return self._update(snap, res)

    def _global(
        self,
        snap: MapSnapshot,
        intrinsics: Intrinsics = Intrinsics.NONE,
        covariance: bool = False,
    ) -> tuple[MapUpdate | None, BAResult] | None:
        job = self._global_job(snap)
        return None if job is None else self._run(snap, job, intrinsics, covariance)

    def _run(
        self,
        snap: MapSnapshot,
        job: _Job,
        intrinsics: Intrinsics = Intrinsics.NONE,
        covariance: bool = False,
    ) -> tuple[MapUpdate | None, BAResult]:
        """The BA here and now, and the map's update from it (None if it failed)."""
        res = bundle_adjust(
            snap,
            np.array(job.free),
            np.array(job.fixed),
            self.config,
            job.iterations,
            job.scale_pair,
            intrinsics,
            covariance,
        )
        return self._finish(snap, job, res), res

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
