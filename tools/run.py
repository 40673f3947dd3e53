"""``vsplam run``: a camera log through the frontend (and backend), results to a new log.

Per frame: /slam/pose (T_map_cam; frame ``map<segment>``), /slam/tracking (statistics and
events), /slam/feature_tracks (found points, for Q1-Q3), /slam/features (ImageAnnotations).
At every keyframe: /slam/keyframes, /slam/map (PointCloud) and /slam/map_snapshot (the
whole map with observations); /slam/calibration at the frame whose keyframe BA refined the
calibration online (the snapshots from then on are in it). At the end, after the backend's final refinement: the final
map (its snapshot with the refined calibration, if there is one), /slam/calibration (the
refined calibration), /slam/keyframe_covariance (if computed) and /slam/pose_refined (every
tracked frame re-solved against the final map). Everything computed is in the log even if
the run stops early.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError, VsplamError
from vsplam.datasets.fileio import check_output
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.access import (
    calibration_approximate,
    image_topic,
    iter_images,
    read_camera,
    read_map_snapshot,
)
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.mapdata import Keyframes, MapSnapshot
from vsplam.datasets.planes import DenseMap
from vsplam.frontend.config import FrontendConfig
from vsplam.frontend.interface import KeyframeSink
from vsplam.frontend.tracker import FrameResult, Frontend

log = logging.getLogger(__name__)


@dataclass
class RunReport:
    output: Path
    frames: int = 0
    tracked: int = 0
    keyframes: int = 0
    points: int = 0
    segments: int = 0
    seconds: float = 0.0
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    decode_ms: list[float] = field(default_factory=list)
    refined_camera: CameraModel | None = None  # the backend's calibration, if it refined it
    dense: DenseMap | None = None  # the dense planar map (``run_log(dense=True)``)
    merges: int = 0  # segments joined to an older one (Frontend.merges)
    loops: int = 0  # loops closed (Frontend.loops)
    prior_map: Path | None = None  # the saved map the run started in (``run_log(prior_map=)``)
    prior_segment: int = 0  # the prior map's segment it relocalised in
    localised_at: int | None = None  # first frame with a pose in that segment (None: never)

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds else 0.0

    def summary(self) -> str:
        line = (
            f"{self.output}: {self.frames} frames, {self.tracked} tracked, {self.keyframes} keyframes, "
            f"{self.points} map points, {self.segments} segment(s)"
            + (f" ({self.merges} joined to an older one)" if self.merges else "")
            + (f", {self.loops} loop(s) closed" if self.loops else "")
            + f", {self.fps:.1f} frames/s"
        )
        if self.dense is not None:
            line += f"; {len(self.dense.planes)} planes, {len(self.dense.points)} dense points"
        if self.prior_map is not None:
            line += f"\nin the prior map {self.prior_map}: " + (
                f"localised from frame {self.localised_at}, {self.frames - self.tracked} "
                "frames without a pose"
                if self.localised_at is not None
                else "not localised (another place?): the run initialised a map of its own"
            )
        return line


@dataclass(frozen=True)
class PriorMap:
    """A saved map to start a run in: a run output's final map and its keyframes' grey
    images (from that run's input log)."""

    path: Path
    snapshot: MapSnapshot
    images: dict[int, np.ndarray]  # keyframe id -> (H, W) uint8


def load_prior_map(path: str | Path, camera: CameraModel) -> PriorMap:
    """The final map of run output ``path``, for a log whose calibration is ``camera``.

    Raises InputError naming the file when it holds no map, when its run tracked another
    camera (another calibration or image size), or when its input log (the keyframe
    images) is not found; keyframes whose image is missing are left out with a warning."""
    from vsplam.planning.map_inputs import input_log_of

    path = Path(path)
    with LogReader(path) as r:
        snap = read_map_snapshot(r)
        if snap is None or len(snap.keyframes) == 0:
            raise InputError(path, "no map (/slam/map_snapshot): not a vsplam run output")
        given = read_camera(r)  # the calibration the run was given
    if given != camera:
        raise InputError(
            path,
            f"a map of another camera: {given.width}x{given.height} fx {given.fx:g} fy "
            f"{given.fy:g} cx {given.cx:g} cy {given.cy:g} {given.distortion}, the log's "
            f"{camera.width}x{camera.height} fx {camera.fx:g} fy {camera.fy:g} cx "
            f"{camera.cx:g} cy {camera.cy:g} {camera.distortion}",
        )
    src = input_log_of(path)
    if src is None:
        raise InputError(path, "the run's input log (its keyframe images) is not found")
    kfs = snap.keyframes
    want = {int(t): int(k) for k, t in zip(kfs.ids, kfs.t_ns, strict=True)}
    images: dict[int, np.ndarray] = {}
    with LogReader(src) as r:
        topic = kfs.image_topic if r.schema_of(kfs.image_topic) else None
        for frame in iter_images(r, topic, min(want), max(want) + 1):
            k = want.get(int(frame.t_ns))
            if k is not None:
                images[k] = frame.decode(gray=True, source=f"{src}: keyframe {k}")
    if not images:
        raise InputError(src, f"holds none of the keyframe images of {path}")
    if len(images) < len(want):
        log.warning(
            "%s: %d of %d keyframe images missing; their keyframes are left out",
            src,
            len(want) - len(images),
            len(want),
        )
        keep = np.isin(kfs.ids, list(images))
        snap = MapSnapshot(
            snap.t_ns,
            snap.camera,
            Keyframes(
                kfs.ids[keep],
                kfs.t_ns[keep],
                kfs.T_world_cam[keep],
                kfs.segment[keep],
                kfs.image_topic,
            ),
            snap.points,
            snap.observations,
        )
    return PriorMap(path, snap, images)


def _annotations(r: FrameResult) -> ImageAnnotations:
    pts = PointsAnnotation(
        timestamp=messages.stamp(r.t_ns),
        type=PointsAnnotation.POINTS,
        points=[Point2(x=float(u), y=float(v)) for u, v in r.uv],
        outline_color=Color(r=0.1, g=1.0, b=0.2, a=1.0),
        thickness=3.0,
    )
    return ImageAnnotations(points=[pts])


def _write_frame(w: LogWriter, r: FrameResult, map_size: tuple[int, int]) -> None:
    """The frame's pose, tracking statistics (with the size of its segment's map: points,
    keyframes) and found features. Stage timings stay out of the log: it is byte-identical
    between runs."""
    t = r.t_ns
    if r.T_world_cam is not None:
        w.write(
            topics.SLAM_POSE,
            messages.pose_in_frame(t, r.T_world_cam, f"{topics.MAP_FRAME}{r.segment}"),
            t,
        )
    w.write(
        topics.SLAM_TRACKING,
        schemas.TrackingStats(
            timestamp_ns=t,
            frame_index=r.index,
            attempted=r.attempted,
            found=r.found,
            attempted_per_level=list(r.attempted_per_level),
            found_per_level=list(r.found_per_level),
            quality=str(r.quality),
            events=[str(e) for e in r.events],
            segment=r.segment,
            map_points=map_size[0],
            keyframes=map_size[1],
        ),
        t,
    )
    w.write(
        topics.SLAM_FEATURE_TRACKS,
        schemas.FeatureTracks(
            timestamp_ns=t,
            point_ids=r.point_ids.tolist(),
            u=r.uv[:, 0].tolist(),
            v=r.uv[:, 1].tolist(),
            level=r.levels.tolist(),
        ),
        t,
    )
    w.write(topics.SLAM_FEATURES, _annotations(r), t)


def _write_map(w: LogWriter, frontend: Frontend, t: int) -> None:
    snap = frontend.map.snapshot(t)
    frame = f"{topics.MAP_FRAME}{frontend.segment}"
    seg = snap.keyframes.segment == frontend.segment
    w.write(
        topics.SLAM_KEYFRAMES, messages.poses_in_frame(t, snap.keyframes.T_world_cam[seg], frame), t
    )
    cur = np.isin(snap.points.source_keyframe, snap.keyframes.ids[seg])
    w.write(
        topics.SLAM_MAP, messages.point_cloud_msg(t, snap.points.xyz_world[cur], None, frame), t
    )
    w.write(topics.SLAM_MAP_SNAPSHOT, messages.map_snapshot_msg(snap), t)


def _dense(
    writer: LogWriter, frontend: Frontend, images: dict[int, np.ndarray], t: int
) -> DenseMap | None:
    """The dense planar map of the final map's largest segment, written at log time ``t``;
    None (with a warning) for a map without keyframes."""
    from vsplam.backend.dense import KeyframeImage
    from vsplam.tools.dense import dense_map_of, write_dense

    snap = frontend.map.snapshot(t)
    if len(snap.keyframes) == 0:
        log.warning("no keyframes: no dense map")
        return None
    seg = snap.largest_segment()
    snap = snap.segment_part(seg)
    kf = snap.keyframes
    frames = [
        KeyframeImage(int(k), T, images[int(k)])
        for k, T in zip(kf.ids, kf.T_world_cam, strict=True)
        if int(k) in images
    ]
    dense, _, _ = dense_map_of(snap, seg, frames)
    write_dense(writer, dense, t)
    return dense


class RunSession:
    """``vsplam run`` one frame at a time, into an open log: what :func:`run_log` does for
    each image (:meth:`step`) and at the end (:meth:`finish`), for a caller that makes the
    frames as it goes (the SLAM-in-the-loop planner). The same frames in the same order give
    the same log as :func:`run_log`.

    Attributes:
        frontend: the tracker and its map (``frontend.map.snapshot(t)`` is the current map).
        report: frames, tracked, stage timings so far.
    """

    def __init__(
        self,
        writer: LogWriter,
        camera: CameraModel,
        config: FrontendConfig,
        backend: KeyframeSink,
        report: RunReport,
        dense: bool = False,
        prior: PriorMap | None = None,
    ) -> None:
        self.writer, self.report, self.dense = writer, report, dense
        self.frontend = Frontend(camera, config, backend)
        if prior is not None:
            self.frontend.start_in(prior.snapshot, prior.images)
            report.prior_map, report.prior_segment = prior.path, self.frontend.segment
        self.keyframe_rgb: dict[int, np.ndarray] = {}  # keyframe id -> RGB image (dense only)
        self.last_t = 0
        self._camera = self._given = camera  # the frames' calibration: tracked with, given
        writer.write(topics.CALIBRATION, messages.calibration_msg(camera, 0), 0)

    def step(
        self, t_ns: int, gray: np.ndarray, rgb: Callable[[], np.ndarray] | None = None
    ) -> FrameResult:
        """Track one grey image (H, W) uint8 taken at ``t_ns`` and log the result; ``rgb``
        gives the frame's colour image when it becomes a keyframe of a dense run."""
        result = self.frontend.process(t_ns, gray)
        _write_frame(self.writer, result, self.frontend.map.size(result.segment))
        if self.frontend.camera != self._camera:  # refined online (BAConfig.refine_intrinsics)
            self._camera = self.frontend.camera
            self.writer.write(
                topics.SLAM_CALIBRATION, messages.calibration_msg(self._camera, t_ns), t_ns
            )
        if result.new_keyframe is not None:
            _write_map(self.writer, self.frontend, t_ns)
            if self.dense and rgb is not None:
                self.keyframe_rgb[result.new_keyframe] = rgb()
        for k, v in result.stage_ms.items():
            self.report.stage_ms.setdefault(k, []).append(v)
        r = self.report
        if (
            r.prior_map is not None
            and r.localised_at is None
            and result.T_world_cam is not None
            and result.segment == r.prior_segment
        ):
            r.localised_at = r.frames
        self.report.frames += 1
        self.report.tracked += result.T_world_cam is not None
        self.last_t = t_ns
        return result

    def finish(self) -> None:
        """The backend's final refinement and what follows it: the final map (with the
        refined calibration), /slam/calibration, covariances, the dense map and the
        refined trajectory, at the last frame's time."""
        writer, report, frontend = self.writer, self.report, self.frontend
        final = frontend.finish()
        t_end = self.last_t if report.frames else 0
        _write_map(writer, frontend, t_end)  # with the refined calibration, if any
        # Snapshots do not hold their camera: readers give the final one the refined
        # calibration, logged at the same time t_end (access.snapshot_camera).
        if final.camera is not None:
            writer.write(
                topics.SLAM_CALIBRATION, messages.calibration_msg(final.camera, t_end), t_end
            )
        report.refined_camera = final.camera or (
            self._camera if self._camera != self._given else None
        )
        covs = final.covariances
        if covs:
            ids = sorted(covs)
            msg = schemas.PoseCovariances(
                timestamp_ns=t_end,
                keyframe_ids=ids,
                covariance=np.concatenate([covs[k].ravel() for k in ids]).tolist(),
                frame_id=f"{topics.MAP_FRAME}0",
            )
            writer.write(topics.SLAM_KEYFRAME_COVARIANCE, msg, t_end)
        if self.dense and report.frames:
            report.dense = _dense(writer, frontend, self.keyframe_rgb, t_end)
        for t, seg, T in frontend.refined_trajectory():
            writer.write(
                topics.SLAM_POSE_REFINED,
                messages.pose_in_frame(t, T, f"{topics.MAP_FRAME}{seg}"),
                t,
            )
        report.keyframes = len(frontend.map.keyframes)
        report.points = int(frontend.map.alive[: frontend.map.n].sum())
        report.segments = 1 + max([frontend.segment, *(mg.segment for mg in frontend.merges)])
        report.merges = len(frontend.merges)
        report.loops = len(frontend.loops)


def run_log(
    src: str | Path,
    output: str | Path,
    *,
    config: FrontendConfig | None = None,
    backend: KeyframeSink | None = None,
    overwrite: bool = False,
    max_frames: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    dense: bool = False,
    prior_map: str | Path | None = None,
) -> RunReport:
    """Run the frontend over every image of ``src`` and write the results to ``output``;
    with ``dense``, also the dense planar map of the final map's largest segment
    (:func:`vsplam.tools.dense.dense_map_of`, on the keyframes' colour images). With
    ``prior_map`` (a run output of the same camera, :func:`load_prior_map`) the run starts
    in that map: it relocalises in it from its first frames and extends it; if it cannot, it
    initialises a map of its own and says so."""
    src, output = Path(src), Path(output)
    config = config or FrontendConfig()
    with LogReader(src) as reader:
        check_output(
            output, overwrite, inputs=[src] if prior_map is None else [src, Path(prior_map)]
        )  # before any work
        from vsplam.backend.backend import GtsamBackend
        from vsplam.backend.config import Intrinsics

        if backend is None:
            backend = GtsamBackend()
        camera = read_camera(reader)
        prior = None if prior_map is None else load_prior_map(prior_map, camera)
        if isinstance(backend, GtsamBackend):
            approximate = calibration_approximate(reader)
            backend.set_calibration_approximate(approximate)
            if approximate and backend.intrinsics != Intrinsics.NONE:
                log.info(
                    "%s: the calibration is marked approximate; BA refines it (%s)",
                    src,
                    backend.intrinsics,
                )
        topic = image_topic(reader)
        total = reader.topics()[topic].message_count
        if total == 0:
            raise InputError(src, "log has no images")
        report = RunReport(output)
        meta = {
            topics.METADATA_CONFIG: {"yaml": config.to_yaml()},
            topics.METADATA_SOURCE: {"kind": "run", "input": str(src)},
        }
        if prior is not None:
            meta[topics.METADATA_SOURCE]["map"] = str(prior.path)
        start = time.perf_counter()
        with LogWriter(output, overwrite=overwrite, metadata=meta, inputs=[src]) as writer:
            session = RunSession(writer, camera, config, backend, report, dense, prior)
            for i, frame in enumerate(iter_images(reader, topic)):
                session.last_t = frame.t_ns  # the log's end time: the last frame read
                if max_frames is not None and i >= max_frames:
                    break
                t0 = time.perf_counter()
                try:
                    gray = frame.decode(gray=True, source=f"{src}: frame {i}")
                except ValueError as exc:
                    log.warning("%s: frame %d skipped (%s)", src, i, exc)
                    continue
                report.decode_ms.append((time.perf_counter() - t0) * 1e3)
                if gray.shape != (camera.height, camera.width):
                    raise InputError(
                        src,
                        f"frame {i} is {gray.shape[1]}x{gray.shape[0]}, the calibration {camera.width}x{camera.height}",
                    )
                session.step(
                    frame.t_ns,
                    gray,
                    lambda frame=frame, i=i: frame.decode_rgb(source=f"{src}: frame {i}"),
                )
                if progress:
                    progress(i + 1, total)
            session.finish()
        report.seconds = time.perf_counter() - start
    return report


__all__ = ["RunReport", "RunSession", "VsplamError", "run_log"]
