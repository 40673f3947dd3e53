"""The PTAM-style frontend: per frame, track the map (coarse-to-fine patch search and robust
pose refinement), judge tracking quality, add keyframes by the paper's rules, create new
points, relocalise when lost, and start a new map segment when relocalisation keeps failing.

``Frontend.process(t_ns, gray)`` is the whole per-frame job and returns a :class:`FrameResult`.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.poses import Sim3, invert_transform
from vsplam.frontend import motion
from vsplam.frontend import rolling_shutter as rs
from vsplam.frontend.config import FrontendConfig
from vsplam.frontend.features import build_pyramid, detect_levels, to_level, to_level0
from vsplam.frontend.geometry import (
    patch_warps,
    plausible_loop,
    project_points,
    small_blurry_image,
    triangulate,
    view_similarity,
)
from vsplam.frontend.initializer import Initializer
from vsplam.frontend.interface import (
    FinalUpdate,
    KeyframeSink,
    MapUpdate,
    NoBackend,
    PendingUpdate,
)
from vsplam.frontend.mapping import new_points, partner_keyframe, view_overlap
from vsplam.frontend.mapstate import KeyframeData, MapState
from vsplam.frontend.patches import PATCH, best_matches, refine_subpixel, sample, zero_mean
from vsplam.frontend.pose import PoseSolver

log = logging.getLogger(__name__)


class TrackingState(enum.StrEnum):
    """What the frontend does with the next frame."""

    INITIALIZING = "initializing"
    TRACKING = "tracking"
    LOST = "lost"


class TrackingQuality(enum.StrEnum):
    """How well a frame was tracked (/slam/tracking's ``quality``)."""

    INITIALIZING = "initializing"
    GOOD = "good"
    POOR = "poor"
    LOST = "lost"


class TrackingEvent(enum.StrEnum):
    """What happened at a frame (/slam/tracking's ``events``)."""

    INITIALIZED = "initialized"
    KEYFRAME = "keyframe"
    LOST = "lost"
    RELOCALIZED = "relocalized"
    NEW_MAP = "new_map"
    MERGED = "merged"  # the segment was joined to an older one (Frontend.merges)
    LOOP_CLOSED = "loop_closed"  # the keyframe closed a loop (Frontend.loops)


@dataclass(frozen=True)
class FrameResult:
    """What the frontend made of one frame.

    ``T_world_cam`` is None while initialising or lost; ``segment`` names the map segment
    (its frame is ``map<segment>``). ``point_ids``/``uv``/``levels`` are the map points found
    in this frame (level-0 image positions; with a rolling shutter the geometry uses their
    global-shutter positions instead).
    """

    index: int
    t_ns: int
    T_world_cam: np.ndarray | None
    segment: int
    quality: TrackingQuality
    events: tuple[TrackingEvent, ...]
    attempted: int
    found: int
    attempted_per_level: tuple[int, ...]
    found_per_level: tuple[int, ...]
    point_ids: np.ndarray
    uv: np.ndarray
    levels: np.ndarray
    new_keyframe: int | None = None
    stage_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class _Tracked:
    T_cw: np.ndarray
    ids: np.ndarray
    uv: np.ndarray
    level: np.ndarray
    attempted: int
    attempted_per_level: np.ndarray
    found_per_level: np.ndarray
    # image positions of the found points (uv holds their global-shutter positions; the
    # same array without a rolling shutter)
    uv_image: np.ndarray


@dataclass(frozen=True)
class Merge:
    """A segment joined to an older one: at frame ``frame`` segment ``segment`` went into
    ``into``, its keyframes and points moved by ``S`` (X_into = S(X_segment))."""

    frame: int
    segment: int
    into: int
    S: Sim3


@dataclass(frozen=True)
class Loop:
    """A loop closed at frame ``frame``: keyframe ``keyframe`` saw the place of the older
    keyframe ``candidate`` (``found`` of that part of the map's points, RANSAC inliers);
    ``S`` took the map near the keyframe to where the older map has it (X_old = S(X)),
    before the pose graph spread the correction over the segment."""

    frame: int
    segment: int
    keyframe: int
    candidate: int
    found: int
    S: Sim3


@dataclass(frozen=True)
class _LoopMatch:
    """A verified loop candidate: keyframe ``candidate``'s part of the map, its points
    ``point_ids`` found at level-0 positions ``uv`` (global shutter) at pyramid ``level``
    in the new keyframe's image, and the similarity ``S`` (X_old = S(X_new))."""

    candidate: int
    S: Sim3
    point_ids: np.ndarray
    uv: np.ndarray
    level: np.ndarray


@dataclass(frozen=True)
class _Anchor:
    """A tracked frame for the trajectory after BA: its pose relative to the keyframe it
    was tracked against, and the map points (ids, level-0 pixels) it was tracked with."""

    t_ns: int
    segment: int
    keyframe: int
    T_kf_cam: np.ndarray
    point_ids: np.ndarray
    uv: np.ndarray


def _by_sbi(keyframes: list[KeyframeData], sbi: np.ndarray) -> np.ndarray:
    """Indices of ``keyframes``, nearest small blurry image to ``sbi`` first (SSD; ties in
    list order)."""
    return np.argsort([float(((k.sbi - sbi) ** 2).sum()) for k in keyframes], kind="stable")


def _scaled(a: _Anchor, s: float, segment: int | None = None) -> _Anchor:
    """Anchor ``a`` with its offset from its keyframe scaled by ``s`` (its keyframe's part of
    the map was), in ``segment`` if given."""
    T = a.T_kf_cam.copy()
    T[:3, 3] *= s
    return dataclasses.replace(a, T_kf_cam=T, segment=a.segment if segment is None else segment)


class Frontend:
    """Monocular PTAM-style tracking and mapping for one camera.

    Args:
        camera: the calibration of every frame.
        config: thresholds (see FrontendConfig).
        backend: receives map snapshots at keyframes (bundle adjustment).
    """

    def __init__(
        self,
        camera: CameraModel,
        config: FrontendConfig | None = None,
        backend: KeyframeSink | None = None,
    ):
        self.camera = camera
        self.config = config or FrontendConfig()
        self.backend = backend or NoBackend()
        self.map = MapState(camera)
        self.initializer = Initializer(camera, self.config.init, self.config.seed)
        t = self.config.tracking
        self.pose = PoseSolver(camera, t.pose_loss_scale_px, t.pose_iterations, self.config.seed)
        self.segment = 0
        self.state = TrackingState.INITIALIZING
        self.index = -1
        self.T_cw: np.ndarray | None = None
        self.velocity = np.zeros(6)
        self.frames_since_kf = 0
        self.lost_frames = 0
        self.good_streak = 0
        self._init_levels = None
        self._init_t = 0
        self.last_keyframe: int | None = None
        # Per tracked frame: its keyframe, pose relative to it and matches (for the
        # trajectory after BA, see refined_trajectory).
        self.anchors: list[_Anchor] = []
        self.merges: list[Merge] = []  # the segments joined to older ones
        self.loops: list[Loop] = []  # the loops closed
        # BAs under way in the backend's worker (mapping.ba_lag_frames): (the frame their
        # update is applied at, its keyframe, the update to come), oldest first
        self._pending: collections.deque[tuple[int, int, PendingUpdate]] = collections.deque()

    # ------------------------------------------------------------------ frames
    def process(self, t_ns: int, gray: np.ndarray) -> FrameResult:
        self.index += 1
        stages: dict[str, float] = {}
        if self._pending:
            # BA updates are applied at the frame they are due, and all of them before a merge
            t0 = time.perf_counter()
            self._apply_due(None if self._merge_due() else self.index)
            stages["ba_update"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        if gray.shape != (self.camera.height, self.camera.width):
            raise ValueError(
                f"frame {self.index} is {gray.shape[1]}x{gray.shape[0]}, calibration {self.camera.width}x{self.camera.height}"
            )
        cfg = self.config
        images = build_pyramid(gray, cfg.features.levels)
        levels = detect_levels(images, cfg.features, cfg.tracking.border)
        stages["features"] = (time.perf_counter() - t0) * 1e3
        if self.state == TrackingState.INITIALIZING:
            return self._initialize(t_ns, gray, levels, stages)
        t1 = time.perf_counter()
        events: list[TrackingEvent] = []
        if self.state == TrackingState.LOST:
            tracked = self._relocalize(gray, levels, events)
        else:
            twist = cfg.tracking.motion_decay * self.velocity
            tracked = self._track(levels, motion.apply(twist, self.T_cw), coarse=None, twist=twist)
        stages["tracking"] = (time.perf_counter() - t1) * 1e3
        quality = self._quality(tracked)
        new_kf = None
        recovering = False  # lost, and this frame does not end it
        lost = quality == TrackingQuality.LOST
        if not lost and self.state == TrackingState.LOST:
            # consecutive good frames end the lost state; a poor one starts the count again
            self.good_streak = self.good_streak + 1 if quality == TrackingQuality.GOOD else 0
            if self.good_streak >= cfg.reloc.good_frames_to_recover:
                events.append(TrackingEvent.RELOCALIZED)
                self.state = TrackingState.TRACKING
            else:
                recovering = True
        if lost or recovering:
            # Still lost. A poor frame does not end it: its pose (from a relocalisation
            # attempt on a map it barely sees) is not reported, and it counts towards the new
            # segment like a lost frame; otherwise a robot that keeps tracking a few points
            # poorly (say after turning on the spot towards an unmapped wall) would drive on
            # for hundreds of frames on a map that never grows, its scale lost, without a break.
            self.lost_frames += 1
            if lost:
                self.good_streak = 0
            else:
                # not reported, but the seed of the next relocalisation attempt and the pose
                # the velocity is taken from when the next frame ends the lost state
                self.T_cw = tracked.T_cw
            if self.state == TrackingState.TRACKING:
                events.append(TrackingEvent.LOST)
                self.state = TrackingState.LOST
                self.velocity = np.zeros(6)
            if self.lost_frames > cfg.reloc.max_reloc_frames:
                events.append(TrackingEvent.NEW_MAP)
                self._new_segment()
        else:  # tracking (again)
            self.lost_frames = 0
            T_prev = self.T_cw
            self.T_cw = tracked.T_cw
            self.velocity = (
                motion.delta(self.T_cw, T_prev)
                if self.state == TrackingState.TRACKING
                else np.zeros(6)
            )
            self._cull_bad_points()
            self.frames_since_kf += 1
            if (
                self.state == TrackingState.TRACKING
                and quality == TrackingQuality.GOOD
                and self._need_keyframe(tracked.ids)
            ):
                t2 = time.perf_counter()
                new_kf, closed = self._add_keyframe(t_ns, gray, levels, tracked)
                events.append(TrackingEvent.KEYFRAME)
                if closed:
                    events.append(TrackingEvent.LOOP_CLOSED)
                    tracked = dataclasses.replace(tracked, T_cw=self.T_cw)
                stages["mapping"] = (time.perf_counter() - t2) * 1e3
        if (
            not (lost or recovering)
            and self.state == TrackingState.TRACKING
            and quality == TrackingQuality.GOOD
            and self._merge_due()
        ):
            T_new = self._merge(gray, levels, tracked)
            if T_new is not None:
                events.append(TrackingEvent.MERGED)
                tracked = dataclasses.replace(tracked, T_cw=T_new)
        pose = None if tracked is None or lost or recovering else invert_transform(tracked.T_cw)
        if pose is not None:
            self._anchor(t_ns, pose, tracked.ids, tracked.uv)
        return self._result(t_ns, pose, quality, events, tracked, new_kf, stages)

    def _anchor(self, t_ns: int, T_world_cam: np.ndarray, ids: np.ndarray, uv: np.ndarray) -> None:
        if self.last_keyframe is not None and self.last_keyframe in self.map.keyframes:
            kf = self.map.keyframes[self.last_keyframe]
            self.anchors.append(
                _Anchor(
                    t_ns,
                    self.segment,
                    kf.id,
                    invert_transform(kf.T_world_cam) @ T_world_cam,
                    ids,
                    uv,
                )
            )

    def refined_trajectory(
        self, camera: CameraModel | None = None
    ) -> list[tuple[int, int, np.ndarray]]:
        """(t_ns, segment, T_world_cam) of every tracked frame after BA.

        Each frame is first re-expressed through the final pose of the keyframe it was
        tracked against; with ``tracking.refine_trajectory`` its pose is then re-solved
        (robustly, from there) from the matches it was tracked with against the final map
        points, so that frames tracked on points that BA later moved follow them.
        ``camera``: the calibration to re-solve with; by default the map's (after
        :meth:`finish`, the backend's refined one if it refined it).
        """
        t = self.config.tracking
        m = self.map
        camera = m.camera if camera is None else camera
        solver = (
            self.pose
            if camera == self.camera
            else PoseSolver(camera, t.pose_loss_scale_px, t.pose_iterations)
        )
        out = []
        for a in self.anchors:
            kf = m.keyframes.get(a.keyframe)
            if kf is None:
                continue
            T = kf.T_world_cam @ a.T_kf_cam
            if t.refine_trajectory and len(a.point_ids):
                live = m.alive[a.point_ids]
                if live.sum() >= t.min_found_for_pose:
                    T_cw = solver.refine(invert_transform(T), a.uv[live], m.xyz[a.point_ids[live]])
                    if T_cw is not None:
                        T = invert_transform(T_cw)
            out.append((a.t_ns, a.segment, T))
        return out

    def start_in(self, snapshot: MapSnapshot, images: dict[int, np.ndarray]) -> None:
        """Start in a saved map instead of initialising one: its keyframes (``images``:
        keyframe id -> grey image, for their patches), points and observations, tracked
        with the map's calibration. The first frames relocalise in the segment with the
        most keyframes; if that fails for ``reloc.max_reloc_frames`` frames a new segment
        is initialised (a place the map does not know)."""
        if self.index >= 0 or self.map.keyframes:
            raise ValueError("a saved map is loaded before the first frame")
        self.use_camera(snapshot.camera)
        cfg = self.config
        kfs = snapshot.keyframes
        loaded = []
        for k, kid in enumerate(kfs.ids.tolist()):
            gray = images[kid]
            loaded.append(
                KeyframeData(
                    kid,
                    int(kfs.t_ns[k]),
                    kfs.T_world_cam[k].copy(),
                    detect_levels(
                        build_pyramid(gray, cfg.features.levels), cfg.features, cfg.tracking.border
                    ),
                    small_blurry_image(gray, cfg.reloc.sbi_size, cfg.reloc.sbi_blur_sigma),
                    int(kfs.segment[k]),
                )
            )
        self.map.load(snapshot, loaded)
        counts = np.bincount(kfs.segment)
        self.segment = int(np.argmax(counts))
        self.last_keyframe = max(k.id for k in loaded if k.segment == self.segment)
        self.state = TrackingState.LOST

    def use_camera(self, camera: CameraModel) -> None:
        """Track, map and initialise with ``camera`` from now on (a calibration refined
        online, :attr:`MapUpdate.camera`); the map's poses and points already belong to it."""
        if (camera.width, camera.height) != (self.camera.width, self.camera.height):
            raise ValueError(
                f"a {camera.width}x{camera.height} calibration for "
                f"{self.camera.width}x{self.camera.height} images"
            )
        t = self.config.tracking
        self.camera = camera
        self.map.camera = camera
        self.pose = PoseSolver(camera, t.pose_loss_scale_px, t.pose_iterations, self.config.seed)
        self.initializer.set_camera(camera)

    def finish(self) -> FinalUpdate:
        """End of the run: let the backend do its final (global) refinement and apply it.
        A refined calibration becomes the map's (its snapshots carry it); the tracker's
        stays the one it last tracked with."""
        self._apply_due()
        final = self.backend.on_finish(self.map.snapshot(0)) or FinalUpdate()
        close = getattr(self.backend, "close", None)
        if close is not None:
            close()
        if final.map is not None:
            self.map.apply(final.map)
        if final.camera is not None:
            self.map.camera = final.camera
        return final

    # ---------------------------------------------------------- initialisation
    def _initialize(self, t_ns, gray, levels, stages) -> FrameResult:
        t1 = time.perf_counter()
        init = self.initializer
        fresh = init.ref_image is None
        res = init.track(gray, self.index, levels[0].corners)
        if init.ref_index == self.index or fresh:
            self._init_levels, self._init_t, self._init_gray = levels, t_ns, gray
        events: list[TrackingEvent] = []
        pose = None
        new_kf = None
        if res is not None:
            seg = self.segment
            sbi_cfg = self.config.reloc
            frames = max(1, self.index - init.ref_index)
            T_cw_cur, X, uv_ref, uv_cur, twist = self._init_global_shutter(res, frames)
            k0 = self.map.add_keyframe(
                self._init_t,
                invert_transform(res.T_cw_ref),
                self._init_levels,
                small_blurry_image(self._init_gray, sbi_cfg.sbi_size, sbi_cfg.sbi_blur_sigma),
                seg,
                twist,
            )
            k1 = self.map.add_keyframe(
                t_ns,
                invert_transform(T_cw_cur),
                levels,
                small_blurry_image(gray, sbi_cfg.sbi_size, sbi_cfg.sbi_blur_sigma),
                seg,
                twist,
            )
            ids = self.map.add_points(X, k0, np.zeros(len(X), np.int64), res.uv_ref, seg)
            self.map.add_observations(ids, k0, uv_ref, np.zeros(len(ids), np.int64))
            self.map.add_observations(ids, k1, uv_cur, np.zeros(len(ids), np.int64))
            self.T_cw = T_cw_cur
            self.velocity = twist
            self._map_new_points(k1, res.uv_cur)
            self._run_backend(k1)
            self.state = TrackingState.TRACKING
            self.frames_since_kf = 0
            events.append(TrackingEvent.INITIALIZED)
            new_kf = k1
            self.last_keyframe = k1
            pose = invert_transform(self.T_cw)
            self._anchor(t_ns, pose, ids, uv_cur)
            log.info("segment %d initialised at frame %d with %d points", seg, self.index, len(ids))
        stages["initialization"] = (time.perf_counter() - t1) * 1e3
        lv = self.config.features.levels
        if res is None:
            return self._result(t_ns, None, TrackingQuality.INITIALIZING, [], None, None, stages)
        n = len(ids)
        per_level = (n,) + (0,) * (lv - 1)
        return FrameResult(
            self.index,
            t_ns,
            pose,
            self.segment,
            TrackingQuality.GOOD,
            tuple(events),
            n,
            n,
            per_level,
            per_level,
            ids,
            res.uv_cur,
            np.zeros(n, np.int64),
            new_kf,
            stages,
        )

    def _init_global_shutter(self, res, frames: int):
        """(current pose, points, reference and current measurements, motion per frame) of
        a two-view initialisation ``frames`` apart, at global-shutter positions.

        The initialiser works on raw image tracks, so its pose and points absorb part of
        a rolling shutter; with one, the measurements are moved to global-shutter positions
        (both frames taken to move at the average motion between them) and the current
        pose and the points re-solved from them, a few times in turn."""
        r = self.config.tracking.rolling_shutter
        T_ref, T_cur, X = res.T_cw_ref, res.T_cw_cur, res.X
        twist = motion.delta(T_cur, T_ref) / frames
        uv_ref, uv_cur = res.uv_ref, res.uv_cur
        if r == 0.0:
            return T_cur, X, uv_ref, uv_cur, twist
        cam = self.camera
        for _ in range(3):
            uv_ref = rs.to_global(cam, res.uv_ref, rs.image_flow(cam, T_ref, twist, X), r)
            uv_cur = rs.to_global(cam, res.uv_cur, rs.image_flow(cam, T_cur, twist, X), r)
            T_new = self.pose.refine(T_cur, uv_cur, X)
            if T_new is None:
                break
            T_cur = T_new
            X_new, _, err = triangulate(cam, T_ref, T_cur, uv_ref, uv_cur)
            ok = np.isfinite(err) & (err < self.config.init.max_reprojection_px)
            X = np.where(ok[:, None], X_new, X)
            twist = motion.delta(T_cur, T_ref) / frames
        return T_cur, X, uv_ref, uv_cur, twist

    def _new_segment(self) -> None:
        self._apply_due()
        self.segment = 1 + max([self.segment, *(k.segment for k in self.map.keyframes.values())])
        self.state = TrackingState.INITIALIZING
        self.initializer.ref_image = None
        self.T_cw = None
        self.velocity = np.zeros(6)
        self.lost_frames = 0
        log.warning("tracking could not be recovered: starting map segment %d", self.segment)

    # ---------------------------------------------------------------- tracking
    def _visible(
        self, T_cw: np.ndarray, segment: int | None = None, only: np.ndarray | None = None
    ):
        m = self.map
        ids = m.live_ids(self.segment if segment is None else segment)
        if only is not None:  # a mask over point ids: the points that may be tracked
            ids = ids[only[ids]]
        if len(ids) == 0:
            return None
        X = m.xyz[ids]
        uv, z = project_points(self.camera, T_cw, X)
        vis = (
            (z > self.config.tracking.min_depth)
            & np.all(np.isfinite(uv), axis=1)
            & self.camera.in_image(np.nan_to_num(uv, nan=-1e9), self.config.tracking.border)
        )
        ids, X, uv = ids[vis], X[vis], uv[vis]
        if len(ids) == 0:
            return None
        # the source keyframes' T_cw, one inversion per keyframe
        src, which = np.unique(m.src_kf[ids], return_inverse=True)
        T_sw = np.stack([invert_transform(m.keyframes[k].T_world_cam) for k in src.tolist()])[which]
        J = patch_warps(self.camera, T_cw, T_sw, X, m.src_uv[ids])
        det = np.abs(J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0])
        ok = det > self.config.tracking.min_warp_determinant
        ids, X, uv, J, det = ids[ok], X[ok], uv[ok], J[ok], det[ok]
        Ls = m.src_level[ids]
        L = np.clip(np.round(Ls + 0.5 * np.log2(det)), 0, self.config.features.levels - 1).astype(
            np.int64
        )
        return ids, X, uv, J, Ls, L

    def _templates(self, ids, J, Ls, Lnat, L) -> np.ndarray:
        """Warped source patches (N, 64) for searching at levels L.

        A point whose natural search level is Lnat (where its warped patch has unit scale)
        is searched at L >= Lnat from source level Ls + (L - Lnat), so the template is
        always sampled about one source pixel per template pixel.
        """
        m = self.map
        n_levels = self.config.features.levels
        Lsrc = np.clip(Ls + (L - Lnat), 0, n_levels - 1)
        A = np.linalg.inv(J) * (2.0 ** (L - Lsrc))[:, None, None]  # level-L offsets -> source level
        centers = to_level(m.src_uv[ids], Lsrc)
        out = np.zeros((len(ids), PATCH * PATCH), np.float32)
        keys = m.src_kf[ids] * 16 + Lsrc
        for key in np.unique(keys):
            rows = np.flatnonzero(keys == key)
            kf, lvl = int(key // 16), int(key % 16)
            out[rows] = sample(m.keyframes[kf].levels[lvl].image, centers[rows], A[rows])
        return out

    def _search(self, levels, rows, uv_pred, L, templates, radius):
        t = self.config.tracking
        found_uv = np.full((len(rows), 2), np.nan)
        # A point without a finite prediction (behind the camera under the pose it is
        # searched from) cannot be found.
        finite = np.all(np.isfinite(uv_pred[rows]), axis=1)
        for lvl in np.unique(L[rows]):
            sel = rows[(L[rows] == lvl) & finite]
            if len(sel) == 0:
                continue
            pred = to_level(uv_pred[sel], lvl)
            r = np.full(len(sel), max(radius / 2.0**lvl, t.min_search_radius_level))
            pos, _ = best_matches(
                levels[lvl],
                pred,
                r,
                zero_mean(templates[sel]),
                t.max_zssd_per_pixel * PATCH * PATCH,
            )
            got = np.all(np.isfinite(pos), axis=1)
            if got.any():
                refined, conv = refine_subpixel(
                    levels[lvl].image,
                    pos[got],
                    templates[sel][got],
                    t.subpixel_iterations,
                    t.subpixel_max_shift,
                    t.max_zssd_per_pixel * PATCH * PATCH,
                )
                idx = np.flatnonzero(got)[conv]
                found_uv[np.searchsorted(rows, sel[idx])] = to_level0(refined[conv], lvl)
        return found_uv

    def _raw(self, T_cw: np.ndarray, twist: np.ndarray, X: np.ndarray, uv: np.ndarray):
        """Image positions (N, 2) of global-shutter projections uv (N, 2) of X (N, 3) in
        T_cw."""
        r = self.config.tracking.rolling_shutter
        if r == 0.0:
            return uv
        return rs.to_raw(self.camera, uv, rs.image_flow(self.camera, T_cw, twist, X, uv), r)

    def _global(self, T_cw: np.ndarray, twist: np.ndarray, X: np.ndarray, uv_image: np.ndarray):
        """Global-shutter positions (N, 2) of image measurements uv_image (N, 2) of X."""
        r = self.config.tracking.rolling_shutter
        if r == 0.0:
            return uv_image
        return rs.to_global(self.camera, uv_image, rs.image_flow(self.camera, T_cw, twist, X), r)

    def _track(
        self,
        levels,
        T_pred: np.ndarray,
        coarse: bool | None,
        coarse_radius: float | None = None,
        twist: np.ndarray | None = None,
        segment: int | None = None,
        count: bool = True,
        only: np.ndarray | None = None,
    ) -> _Tracked | None:
        """Track the map (``segment``, default the current one; ``only``: a mask over point
        ids, the points that may be tracked) from the predicted pose T_pred; ``twist``: the
        camera's motion per frame (for the rolling shutter; none when relocalising);
        ``count``: count the points' attempts and finds (for culling)."""
        t = self.config.tracking
        twist = np.zeros(6) if twist is None else twist
        vis = self._visible(T_pred, segment, only)
        if vis is None:
            return None
        ids, X, uv, J, Ls, L = vis
        uv_search = self._raw(T_pred, twist, X, uv)
        templates = self._templates(ids, J, Ls, L, L)
        T_cw = T_pred
        speed = (
            np.linalg.norm(self.velocity[:3]) * self.camera.fx
            + np.linalg.norm(self.velocity[3:]) * self.camera.fx
        )
        use_coarse = coarse if coarse is not None else speed > t.coarse_speed_px
        hypotheses = [(T_pred, uv, uv_search)]  # where the fine stage starts from
        if use_coarse:
            # Coarse stage: a few points searched at the top levels (any point can be: its
            # template comes from a coarser source level), with a large radius.
            top = max(t.coarse_levels)
            Lc = np.clip(np.maximum(L, min(t.coarse_levels)), 0, top)
            cand = np.flatnonzero(Lc >= min(t.coarse_levels))
            if len(cand) > t.coarse_max_points:
                cand = cand[np.linspace(0, len(cand) - 1, t.coarse_max_points).round().astype(int)]
            if len(cand) >= t.coarse_min_points:
                tc = self._templates(ids[cand], J[cand], Ls[cand], L[cand], Lc[cand])
                Lfull = L.copy()
                Lfull[cand] = Lc[cand]
                tfull = templates.copy()
                tfull[cand] = tc
                fu = self._search(
                    levels, cand, uv_search, Lfull, tfull, coarse_radius or t.coarse_radius
                )
                ok = np.all(np.isfinite(fu), axis=1)
                if ok.sum() >= t.coarse_min_points // 2:
                    Xc = X[cand[ok]]
                    T_new = self.pose.refine(T_cw, self._global(T_cw, twist, Xc, fu[ok]), Xc)
                    if T_new is not None:
                        uv_c, _ = project_points(self.camera, T_new, X)
                        coarse_start = (T_new, uv_c, self._raw(T_new, twist, X, uv_c))
                        # The coarse pose, from a few matches at 1/4-1/8 resolution, can be
                        # wrong: the fine stage from the prediction competes (more inliers
                        # wins).
                        hypotheses = [coarse_start, *hypotheses]
        radius = coarse_radius if coarse_radius and not use_coarse else t.fine_radius
        best = None
        for start in hypotheses:
            found = self._fine_stage(levels, X, L, templates, radius, twist, *start)
            if found is not None and (best is None or len(found[1]) > len(best[1])):
                best = found
        if best is None:  # too few matches for a pose
            good = self._fine_rows(hypotheses[0][1])
            return _Tracked(
                hypotheses[0][0],
                ids[:0],
                np.zeros((0, 2)),
                L[:0],
                len(good),
                np.bincount(L[good], minlength=len(levels)),
                np.zeros(len(levels), np.int64),
                np.zeros((0, 2)),
            )
        T_cw, rows, meas, raw, twist, good = best
        attempted_per_level = np.bincount(L[good], minlength=len(levels))
        found_per_level = np.bincount(L[rows], minlength=len(levels))
        m = self.map
        if count:
            m.attempts[ids[good]] += 1
            m.found[ids[rows]] += 1
        return _Tracked(
            T_cw,
            ids[rows],
            meas,
            L[rows],
            len(good),
            attempted_per_level,
            found_per_level,
            raw,
        )

    def _fine_rows(self, uv: np.ndarray) -> np.ndarray:
        """The visible points the fine stage searches (projections ``uv``): those in the
        image, spread over it if there are too many."""
        t = self.config.tracking
        good = np.flatnonzero(
            np.all(np.isfinite(uv), axis=1)
            & self.camera.in_image(np.nan_to_num(uv, nan=-1e9), t.border)
        )
        if len(good) > t.fine_max_points:
            good = good[np.linspace(0, len(good) - 1, t.fine_max_points).round().astype(int)]
        return good

    def _fine_stage(
        self,
        levels,
        X: np.ndarray,
        L: np.ndarray,
        templates: np.ndarray,
        radius: float,
        twist: np.ndarray,
        T_cw: np.ndarray,
        uv: np.ndarray,
        uv_search: np.ndarray,
    ):
        """The fine stage from pose ``T_cw`` (``uv``: the points' projections, ``uv_search``:
        where to search): every visible point searched, the robust pose, and while poor,
        passes that search again around the pose found. Then (pose, inlier rows, their
        global-shutter and image measurements, the motion per frame, the rows searched), or
        None with too few matches for a pose."""
        t = self.config.tracking
        good = self._fine_rows(uv)
        fu = self._search(levels, good, uv_search, L, templates, radius)
        ok = np.all(np.isfinite(fu), axis=1)
        if ok.sum() < t.min_found_for_pose:
            return None
        T_cw, rows, meas, raw, twist = self._fine_pose(T_cw, X, L, good[ok], fu[ok], twist)
        for _ in range(t.poor_fine_passes):
            if len(rows) >= t.quality_good * len(good):
                break
            # Poor: search again where the points project under the pose just found (the
            # prediction may have been too far off for the first search) and keep the
            # pass that finds more points.
            uv2, _ = project_points(self.camera, T_cw, X[good])
            uv_all = uv_search.copy()
            uv_all[good] = self._raw(T_cw, twist, X[good], uv2)
            fu2 = self._search(levels, good, uv_all, L, templates, t.fine_radius)
            ok2 = np.all(np.isfinite(fu2), axis=1)
            if ok2.sum() < t.min_found_for_pose:
                break
            found2 = self._fine_pose(T_cw, X, L, good[ok2], fu2[ok2], twist)
            if len(found2[1]) <= len(rows):
                break
            T_cw, rows, meas, raw, twist = found2
        return T_cw, rows, meas, raw, twist, good

    def _fine_pose(
        self,
        T_cw: np.ndarray,
        X: np.ndarray,
        L: np.ndarray,
        rows: np.ndarray,
        fu_image: np.ndarray,
        twist: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Robust pose from image matches ``fu_image`` of points ``rows``; then (pose, inlier
        rows, their global-shutter and image measurements, the motion per frame), outliers
        being beyond ``tracking.inlier_sigmas`` sigmas of their level.

        With a rolling shutter and a previous frame, the matches are moved to global-shutter
        positions twice: with the predicted motion ``twist``, then with the motion from the
        previous frame to the pose found."""
        t = self.config.tracking
        Xr = X[rows]
        passes = 2 if t.rolling_shutter != 0.0 and self.state == TrackingState.TRACKING else 1
        for k in range(passes):
            if k == 1:
                twist = motion.delta(T_cw, self.T_cw)
            fu = self._global(T_cw, twist, Xr, fu_image)
            T_new = self.pose.refine(T_cw, fu, Xr)
            if T_new is not None:
                T_cw = T_new
        proj, _ = project_points(self.camera, T_cw, Xr)
        err = np.linalg.norm(proj - fu, axis=1)
        inl = err < t.inlier_sigmas * 2.0 ** L[rows] * t.pose_loss_scale_px
        return T_cw, rows[inl], fu[inl], fu_image[inl], twist

    def _quality(self, tracked: _Tracked | None) -> TrackingQuality:
        t = self.config.tracking
        if tracked is None or tracked.attempted == 0 or len(tracked.ids) < t.min_found_for_pose:
            return TrackingQuality.LOST
        frac = len(tracked.ids) / tracked.attempted
        if frac < t.quality_lost:
            return TrackingQuality.LOST
        return TrackingQuality.GOOD if frac >= t.quality_good else TrackingQuality.POOR

    def _cull_bad_points(self) -> None:
        """PTAM's rule: points that keep failing to be found are deleted (see
        ``tracking.cull_min_attempts`` and ``tracking.cull_min_found_fraction``)."""
        m = self.map
        t = self.config.tracking
        bad = (m.attempts[: m.n] > t.cull_min_attempts) & (
            m.found[: m.n] < t.cull_min_found_fraction * m.attempts[: m.n]
        )
        m.alive[: m.n] &= ~bad

    # ------------------------------------------------------------------ merging
    def _merge_due(self) -> bool:
        every = self.config.reloc.merge_every
        return (
            every > 0
            and self.index % every == 0
            and any(k.segment != self.segment for k in self.map.keyframes.values())
        )

    def _merge(self, gray, levels, tracked: _Tracked) -> np.ndarray | None:
        """Relocalise the frame in the older segments (the keyframe whose small blurry image
        is nearest, as :meth:`_relocalize` does); where it is found well
        (``reloc.merge_min_found`` points and a good quality), join the current segment to
        that one through the Sim(3) of the two poses of this frame, its scale the ratio of
        the median depths of the points found in each. Returns the frame's T_cw in the
        joined segment, or None (no merge)."""
        cfg = self.config.reloc
        older = [k for k in self.map.keyframes.values() if k.segment != self.segment]
        sbi = small_blurry_image(gray, cfg.sbi_size, cfg.sbi_blur_sigma)
        best = older[int(_by_sbi(older, sbi)[0])]
        old = self._track(
            levels,
            invert_transform(best.T_world_cam),
            coarse=True,
            coarse_radius=cfg.search_radius_factor * self.config.tracking.coarse_radius,
            segment=best.segment,
            count=False,
        )
        if (
            self._quality(old) != TrackingQuality.GOOD
            or len(old.ids) < cfg.merge_min_found
            or len(tracked.ids) < cfg.merge_min_found
        ):
            return None
        m = self.map
        S = view_similarity(old.T_cw, m.xyz[old.ids], tracked.T_cw, m.xyz[tracked.ids])
        if S is None:
            return None
        s, T_cur = S.s, invert_transform(tracked.T_cw)
        joined, gone = best.segment, self.segment
        m.merge_segment(gone, joined, S)
        self.anchors = [_scaled(a, s, joined) if a.segment == gone else a for a in self.anchors]
        self._scale_velocity(s)
        self.segment = joined
        self.merges.append(Merge(self.index, gone, joined, S))
        log.info(
            "frame %d: map segment %d joined to segment %d (scale %.3f, %d and %d points found)",
            self.index,
            gone,
            joined,
            s,
            len(old.ids),
            len(tracked.ids),
        )
        self.T_cw = invert_transform(S.apply_to_poses(T_cur[None])[0])
        return self.T_cw

    def _scale_velocity(self, s: float) -> None:
        """The motion model in a map scaled by ``s`` around the camera."""
        self.velocity = np.concatenate([self.velocity[:3], s * self.velocity[3:]])

    # ------------------------------------------------------------ loop closure
    def _find_loop(self, kid: int, levels, tracked: _Tracked) -> _LoopMatch | None:
        """Whether new keyframe ``kid`` closes a loop (docs/slam.md, "Loop closure"). Not if
        it already measures ``loop.linked_points`` points of keyframes ``loop.min_age`` or
        more older (tracking linked it to the older map). Else the candidates are the
        segment's keyframes that old which observe none of the points it measures, nearest
        small blurry image first; the keyframe's image is tracked against the points of
        keyframes that old (those it does not measure yet), from the candidate's pose, and
        the matches are verified by a RANSAC pose (pycolmap); a correction that drift
        cannot explain (a half turn, a jump, :func:`plausible_loop`) is a place that only
        looks the same. The first candidate that passes makes the loop."""
        cfg = self.config.loop
        if not cfg.enabled or getattr(self.backend, "close_loop", None) is None:
            return None
        m = self.map
        horizon = kid - cfg.min_age
        old_src = m.src_kf[tracked.ids] <= horizon
        if old_src.sum() >= cfg.linked_points or (~old_src).sum() < cfg.linked_points:
            return None
        obs = m.observations()
        linked = set(np.unique(obs.keyframe_ids[np.isin(obs.point_ids, tracked.ids)]).tolist())
        kf = m.keyframes[kid]
        candidates = [
            k for k in m.segment_keyframes(self.segment) if k.id <= horizon and k.id not in linked
        ]
        if not candidates:
            return None
        only = m.src_kf[: m.n] <= horizon  # the older map's points ...
        only[tracked.ids] = False  # ... that the keyframe does not measure yet
        reloc = self.config.reloc
        for i in _by_sbi(candidates, kf.sbi)[: cfg.candidates].tolist():
            cand = candidates[i]
            old = self._track(
                levels,
                invert_transform(cand.T_world_cam),
                coarse=True,
                coarse_radius=reloc.search_radius_factor * self.config.tracking.coarse_radius,
                count=False,
                only=only,
            )
            if (
                old is None
                or self._quality(old) != TrackingQuality.GOOD
                or len(old.ids) < cfg.min_found
            ):
                continue
            est = self.pose.estimate(old.uv, m.xyz[old.ids], cfg.ransac_max_error_px)
            if est is None or est[1].mean() < cfg.min_inlier_fraction:
                continue
            T_old, inl = est
            new_ids = tracked.ids[~old_src]
            S = view_similarity(T_old, m.xyz[old.ids[inl]], tracked.T_cw, m.xyz[new_ids])
            if S is None:
                continue
            centers = np.array(
                [k.center for k in m.segment_keyframes(self.segment) if k.id >= cand.id]
            )
            path = float(np.linalg.norm(np.diff(centers, axis=0), axis=1).sum())
            why = plausible_loop(
                S,
                kf.center,
                path,
                cfg.max_rotation_deg,
                cfg.max_shift_fraction,
                cfg.max_scale_change,
            )
            if why is not None:
                log.info(
                    "frame %d: keyframe %d matches keyframe %d, but not as drift: %s",
                    self.index,
                    kid,
                    cand.id,
                    why,
                )
                continue
            return _LoopMatch(cand.id, S, old.ids[inl], old.uv[inl], old.level[inl])
        return None

    def _close_loop(self, kid: int, loop: _LoopMatch) -> None:
        """Close the loop at the newest keyframe: the backend's Sim(3) pose graph moves the
        segment's keyframes and points, the frames tracked so far follow their keyframes
        (their offsets scaled with them), the keyframe measures the older map's points it
        found, and a global BA refines the whole."""
        m = self.map
        cfg = self.config.loop
        center = m.keyframes[kid].center
        shift = float(np.linalg.norm(loop.S.apply(center[None])[0] - center))
        corr = self.backend.close_loop(
            m.snapshot(0, self.segment), loop.candidate, kid, loop.S, cfg.graph_min_shared
        )
        m.apply(corr.map)
        self.anchors = [
            _scaled(a, corr.scales[a.keyframe])
            if a.segment == self.segment and a.keyframe in corr.scales
            else a
            for a in self.anchors
        ]
        self._scale_velocity(corr.scales[kid])
        m.add_observations(loop.point_ids, kid, loop.uv, loop.level)
        self.T_cw = invert_transform(m.keyframes[kid].T_world_cam)
        refine = getattr(self.backend, "refine", None)
        if refine is not None:
            self._apply(kid, refine(m.snapshot(0, self.segment)), at_keyframe=True)
        self.loops.append(
            Loop(self.index, self.segment, kid, loop.candidate, len(loop.point_ids), loop.S)
        )
        log.info(
            "frame %d: keyframe %d closed a loop with keyframe %d (%d points; it moves "
            "%.3f m, its map scaled by %.3f)",
            self.index,
            kid,
            loop.candidate,
            len(loop.point_ids),
            shift,
            loop.S.s,
        )

    # ------------------------------------------------------------ relocalisation
    def _relocalize(self, gray, levels, events) -> _Tracked | None:
        cfg = self.config.reloc
        kfs = self.map.segment_keyframes(self.segment)
        if not kfs:
            return None
        sbi = small_blurry_image(gray, cfg.sbi_size, cfg.sbi_blur_sigma)
        best = kfs[int(_by_sbi(kfs, sbi)[0])]
        candidates = [invert_transform(best.T_world_cam)]
        if self.T_cw is not None:
            candidates.insert(0, self.T_cw)
        for T in candidates:
            tracked = self._track(
                levels,
                T,
                coarse=True,
                coarse_radius=cfg.search_radius_factor * self.config.tracking.coarse_radius,
            )
            if self._quality(tracked) != TrackingQuality.LOST:
                return tracked
        return None

    # --------------------------------------------------------------- keyframes
    def _need_keyframe(self, ids: np.ndarray | None = None) -> bool:
        """The paper's rules (at least ``min_frames_between`` frames since the last keyframe
        and a distance to the nearest one), and two that compare the view with what the
        keyframes see: one where the view has turned away from the last keyframe's
        (``keyframes.min_view_overlap``), one after ``max_frames_between`` frames unless
        an earlier pass mapped the place (``keyframes.revisit_overlap``,
        ``revisit_min_age``). The scene depth is that of
        the points measured in this frame (``ids``), not of the whole map."""
        k = self.config.keyframes
        if self.frames_since_kf < k.min_frames_between:
            return False
        kfs = self.map.segment_keyframes(self.segment)
        T_wc = invert_transform(self.T_cw)
        dist = np.array([np.linalg.norm(kf.center - T_wc[:3, 3]) for kf in kfs])
        stats = self.map.depth_stats(T_wc, self.segment, ids)
        if stats is None:
            return False
        if dist.min() / stats.median > k.min_distance_over_depth:
            return True
        if self.frames_since_kf >= k.max_frames_between:
            # a revisit: an earlier pass's keyframe near the camera sees the view
            newest = max(kf.id for kf in kfs)
            near = np.argsort(dist, kind="stable")[: k.near_keyframes]
            seen = max(
                (
                    view_overlap(self.camera, T_wc, kfs[i].T_world_cam, stats.median)
                    for i in near
                    if newest - kfs[i].id >= k.revisit_min_age
                ),
                default=0.0,
            )
            return seen < k.revisit_overlap
        last = (
            self.map.keyframes.get(self.last_keyframe) if self.last_keyframe is not None else None
        )
        return last is not None and (
            view_overlap(self.camera, T_wc, last.T_world_cam, stats.median) < k.min_view_overlap
        )

    def _add_keyframe(self, t_ns, gray, levels, tracked: _Tracked) -> tuple[int, bool]:
        """Add the frame as a keyframe: its id, and whether it closed a loop."""
        sbi_cfg = self.config.reloc
        T_wc = invert_transform(tracked.T_cw)
        kid = self.map.add_keyframe(
            t_ns,
            T_wc,
            levels,
            small_blurry_image(gray, sbi_cfg.sbi_size, sbi_cfg.sbi_blur_sigma),
            self.segment,
            self.velocity,
        )
        self.map.add_observations(tracked.ids, kid, tracked.uv, tracked.level)
        self._map_new_points(kid, tracked.uv_image, tracked.ids)
        self.frames_since_kf = 0
        loop = self._find_loop(kid, levels, tracked)
        if loop is None:
            self._run_backend(kid)
        else:
            self._close_loop(kid, loop)
        self.last_keyframe = kid
        return kid, loop is not None

    def _map_new_points(
        self, kid: int, existing_uv: np.ndarray, measured: np.ndarray | None = None
    ) -> None:
        """New points between keyframe ``kid`` and its partner (:func:`partner_keyframe`: the
        nearest keyframe that sees its scene from some baseline). The epipolar search
        starts at the nearest depth of ``measured`` (the map points found in the keyframe's
        image) and runs out to (in effect) infinity: the depths of the map as a whole can
        miss the scene in view entirely (after a turn away from a near wall, say), and a
        search that cannot reach a point's true depth accepts a wrong match inside its
        range instead, at a wrong depth and scale."""
        m = self.map
        kf = m.keyframes[kid]
        others = [k for k in m.segment_keyframes(self.segment) if k.id != kid]
        if not others:
            return
        mc = self.config.mapping
        if measured is not None:
            mature = measured[m.found[measured] >= mc.depth_range_min_found]
            measured = mature if len(mature) >= mc.depth_range_min_established else measured
        stats = m.depth_stats(kf.T_world_cam, self.segment, measured)
        if stats is None:
            return
        other = partner_keyframe(self.camera, kf, others, stats.median, mc)
        new = new_points(
            self.camera,
            kf,
            other,
            existing_uv,
            (stats.near, stats.far),
            self.config.mapping,
            self.config.tracking.rolling_shutter,
        )
        if len(new.xyz):
            ids = m.add_points(new.xyz, kid, new.level, new.uv_src, self.segment)
            m.add_observations(ids, kid, new.uv_new, new.level)
            m.add_observations(ids, other.id, new.uv_other, new.level)

    def _run_backend(self, kid: int) -> None:
        """Keyframe ``kid``'s BA: here and now, or with ``mapping.ba_lag_frames`` in the
        backend's worker while tracking goes on, its update applied at the start of the
        frame that many frames later (waiting for it if it is late), so that the run does
        not depend on how long the BA takes."""
        snapshot = self.map.snapshot(0, self.segment)
        lag = self.config.mapping.ba_lag_frames
        submit = getattr(self.backend, "submit", None)
        if lag > 0 and submit is not None:
            self._pending.append((self.index + lag, kid, submit(snapshot, kid)))
        else:
            self._apply(kid, self.backend.on_keyframe(snapshot, kid), at_keyframe=True)

    def _apply_due(self, frame: int | None = None) -> None:
        """Apply the pending BA updates due by ``frame`` (None: all of them), in order."""
        while self._pending and (frame is None or self._pending[0][0] <= frame):
            _, kid, pending = self._pending.popleft()
            self._apply(kid, pending.result(), at_keyframe=False)

    def _apply(self, kid: int, update: MapUpdate | None, at_keyframe: bool) -> None:
        """Apply keyframe ``kid``'s BA update; the current pose keeps its pose relative to
        the keyframe (``at_keyframe``: the current frame is the keyframe)."""
        if update is None:
            return
        before = self.map.keyframes[kid].T_world_cam.copy() if kid in self.map.keyframes else None
        self.map.apply(update)
        if update.camera is not None:
            self.use_camera(update.camera)
        if before is not None and self.T_cw is not None and len(update.keyframe_ids):
            after = self.map.keyframes[kid].T_world_cam
            if at_keyframe:
                self.T_cw = invert_transform(after)
            else:
                self.T_cw = self.T_cw @ before @ invert_transform(after)

    # ------------------------------------------------------------------ output
    def _result(self, t_ns, pose, quality, events, tracked, new_kf, stages) -> FrameResult:
        if tracked is None:  # nothing tracked: report zero counts and no features
            zeros = np.zeros(self.config.features.levels, np.int64)
            tracked = _Tracked(
                np.eye(4),
                np.zeros(0, np.int64),
                np.zeros((0, 2)),
                np.zeros(0, np.int64),
                0,
                zeros,
                zeros,
                np.zeros((0, 2)),
            )
        return FrameResult(
            self.index,
            t_ns,
            pose,
            self.segment,
            quality,
            tuple(events),
            tracked.attempted,
            len(tracked.ids),
            tuple(int(x) for x in tracked.attempted_per_level),
            tuple(int(x) for x in tracked.found_per_level),
            tracked.ids,
            tracked.uv_image,
            tracked.level,
            new_kf,
            stages,
        )
