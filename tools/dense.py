"""``vsplam dense``: the dense planar map of a run (the paper's "dense mapping over planar
segments").

From a ``vsplam run`` output log: the final map of its largest segment, planes fitted to its
points (:func:`vsplam.backend.planes.extract_planes`), then the keyframe images of the run's
input log (found from the run log's metadata, or given) fused on every plane where they agree
under the plane's homography (:func:`vsplam.backend.dense.densify`). The output log holds
``/slam/planes`` (Foxglove SceneUpdate, one entity per plane), ``/slam/dense_cloud`` (Foxglove
PointCloud) and the exact plane map for reading back.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import check_output
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import iter_images
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.planes import DenseMap

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DenseReport:
    """What ``dense_from_run`` made.

    Attributes:
        output: the dense log.
        dense: the dense planar map (map frame of ``dense.segment``).
        keyframes: keyframes whose images were fused.
        plane_seconds, dense_seconds: wall-clock time of the plane fit and of the dense step.
    """

    output: Path
    dense: DenseMap
    keyframes: int
    plane_seconds: float
    dense_seconds: float

    def summary(self) -> str:
        d = self.dense
        scale = f", {d.metres_per_unit:.4f} m per map unit" if d.metres_per_unit is not None else ""
        per_kf = (self.plane_seconds + self.dense_seconds) / max(self.keyframes, 1)
        return (
            f"{self.output}: {len(d.planes)} planes, {len(d.points)} dense points from "
            f"{self.keyframes} keyframes (segment {d.segment}{scale}); planes "
            f"{self.plane_seconds:.2f} s, dense {self.dense_seconds:.2f} s, "
            f"{per_kf:.2f} s per keyframe"
        )


def images_log_of(run_log: str | Path, images: str | Path | None) -> Path:
    """The log holding the run's images: ``images`` when given, else the run's input (its
    metadata ``vsplam.source``)."""
    from vsplam.planning.map_inputs import input_log_of

    if images is not None:
        return Path(images)
    src = input_log_of(run_log)
    if src is None:
        raise InputError(
            run_log,
            "the run's input log (its images) is not found: give it with --images LOG.mcap",
        )
    return src


def keyframe_images(images_log: str | Path, t_ns: np.ndarray, T_world_cam: np.ndarray, ids):
    """The keyframes' RGB images from ``images_log`` (matched by image time)."""
    from vsplam.backend.dense import KeyframeImage

    want = {int(t): k for k, t in enumerate(t_ns)}
    out: list[KeyframeImage | None] = [None] * len(want)
    with LogReader(images_log) as reader:
        for frame in iter_images(reader, None, int(min(want)), int(max(want)) + 1):
            k = want.get(int(frame.t_ns))
            if k is None:
                continue
            rgb = frame.decode_rgb(source=f"{images_log}: image at t={frame.t_ns} ns")
            out[k] = KeyframeImage(int(ids[k]), T_world_cam[k], rgb)
    missing = [int(ids[k]) for k, o in enumerate(out) if o is None]
    if len(missing) == len(out):
        raise InputError(images_log, "holds none of the run's keyframe images")
    if missing:
        log.warning("%s: %d keyframe images missing (ids %s)", images_log, len(missing), missing)
    return [o for o in out if o is not None]


def map_scale(run_log: str | Path, gt: str | Path | None) -> float | None:
    """Metres per map unit of the run's largest segment: from a Sim(3) to ground truth
    (``gt``, or the run log's own), else from the camera height of the run's input simulator
    log; None when neither is known."""
    from vsplam.planning.map_inputs import (
        camera_height_from_sim_log,
        ground_frame_from_gt,
        ground_frame_from_height,
        input_log_of,
        load_run_map,
    )

    run = load_run_map(run_log, gt)
    if run.gt is not None:
        return ground_frame_from_gt(run).scale
    src = input_log_of(run_log)
    height = camera_height_from_sim_log(src) if src is not None else None
    if height is None:
        return None
    return ground_frame_from_height(run, height).scale


def dense_map_of(
    snap,
    segment: int,
    frames,
    *,
    plane_config=None,
    dense_config=None,
    metres_per_unit: float | None = None,
) -> tuple[DenseMap, float, float]:
    """(dense map, plane seconds, dense seconds) of one segment of a map snapshot and the
    keyframe images ``frames`` (``KeyframeImage``): planes, then dense pixels on them with a
    metric cell (``DenseConfig.cell_m``) when ``metres_per_unit`` is known."""
    from vsplam.backend.dense import DenseConfig, densify_grown
    from vsplam.backend.planes import PlaneConfig, extract_planes

    t0 = time.perf_counter()
    planes = extract_planes(snap, segment, plane_config or PlaneConfig())
    t1 = time.perf_counter()
    config = dense_config or DenseConfig()
    if metres_per_unit is not None and config.cell == 0:
        config = dataclasses.replace(config, cell=config.cell_m / metres_per_unit)
    in_segment = snap.keyframes.ids[snap.keyframes.segment == segment]
    mine = np.isin(snap.points.source_keyframe, in_segment)
    dense = densify_grown(
        planes,
        frames,
        snap.camera,
        config,
        segment=segment,
        points=snap.points.xyz_world[mine],
        point_ids=snap.points.ids[mine],
    )
    dense = dataclasses.replace(dense, metres_per_unit=metres_per_unit)
    return dense, t1 - t0, time.perf_counter() - t1


def write_dense(writer: LogWriter, dense: DenseMap, t_ns: int) -> None:
    """The dense map's three topics (frame ``map<segment>``) at log time ``t_ns``."""
    from vsplam.datasets.log import messages

    frame_id = f"{topics.MAP_FRAME}{dense.segment}"
    writer.write(topics.SLAM_PLANES, messages.planes_scene_update(dense, t_ns, frame_id), t_ns)
    writer.write(topics.SLAM_DENSE_CLOUD, messages.dense_cloud_msg(dense, t_ns, frame_id), t_ns)
    writer.write(topics.SLAM_PLANE_MAP, messages.plane_map_msg(dense, t_ns), t_ns)


def dense_from_run(
    run_log: str | Path,
    output: str | Path,
    *,
    images: str | Path | None = None,
    gt: str | Path | None = None,
    plane_config=None,
    dense_config=None,
    overwrite: bool = False,
) -> DenseReport:
    """Planes and dense pixels of a run's final map, written to a new log ``output``."""
    from vsplam.planning.map_inputs import load_run_map

    run_log, output = Path(run_log), Path(output)
    src = images_log_of(run_log, images)
    check_output(output, overwrite, inputs=[run_log, src, *([Path(gt)] if gt else [])])
    run = load_run_map(run_log, gt)
    snap, seg = run.snapshot, run.segment
    kf = snap.keyframes
    frames = keyframe_images(src, kf.t_ns, kf.T_world_cam, kf.ids)
    dense, plane_s, dense_s = dense_map_of(
        snap,
        seg,
        frames,
        plane_config=plane_config,
        dense_config=dense_config,
        metres_per_unit=map_scale(run_log, gt),
    )
    meta = {
        topics.METADATA_SOURCE: {"kind": "dense", "input": str(run_log), "images": str(src)},
    }
    with LogWriter(output, overwrite=overwrite, metadata=meta, inputs=[run_log, src]) as w:
        write_dense(w, dense, int(snap.t_ns))
    return DenseReport(output, dense, len(frames), plane_s, dense_s)
