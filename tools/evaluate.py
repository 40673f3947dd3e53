"""``vsplam eval``: a run compared to ground truth, printed and written as a report folder
(metrics.json, summary.md and PNG plots). ``vsplam compare``: runs side by side."""

from __future__ import annotations

import contextlib
import enum
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import atomic_path
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import read_map_snapshot, valid_pose, warn_dropped_poses
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.metrics import MetricsError, ate, rpe, scale_drift
from vsplam.datasets.poses import Sim3
from vsplam.datasets.trackstats import track_stats
from vsplam.datasets.trajectory import Trajectory


def read_segments(reader: LogReader, topic: str) -> dict[str, Trajectory]:
    """Poses of a topic grouped by frame_id (one trajectory per map segment)."""
    by: dict[str, tuple[list[int], list[np.ndarray]]] = {}
    dropped = 0
    for m in reader.messages([topic]):
        t = m.log_time_ns
        ts, Ts = by.setdefault(m.message.frame_id, ([], []))
        if ts and t <= ts[-1]:
            continue
        T = valid_pose(m.message.pose)
        if T is None:
            dropped += 1
            continue
        ts.append(t)
        Ts.append(T)
    warn_dropped_poses(reader.path, topic, dropped)
    return {k: Trajectory(np.array(v[0]), np.stack(v[1])) for k, v in sorted(by.items()) if v[0]}


POSE_TOPICS = (topics.SLAM_POSE_REFINED, topics.SLAM_POSE)
"""The estimated poses a run output holds: re-solved after the final BA, and online."""


def run_segments(reader: LogReader, topic: str | None = None) -> dict[str, Trajectory]:
    """A run output's estimated poses per segment, from ``topic`` (one of
    :data:`POSE_TOPICS`); by default the poses re-solved after BA (/slam/pose_refined) when
    the run has them, else the online ones."""
    if topic is None:
        topic = next((t for t in POSE_TOPICS if reader.schema_of(t)), topics.SLAM_POSE)
    elif topic not in POSE_TOPICS:
        raise InputError(None, f"unknown pose topic {topic!r}; valid: {', '.join(POSE_TOPICS)}")
    if reader.schema_of(topic) is None:
        raise InputError(
            reader.path, f"no estimated poses ({topic}) in the log: is it a vsplam run output?"
        )
    return read_segments(reader, topic)


class Alignment(enum.StrEnum):
    """How an estimate is aligned to the ground truth before its errors are taken."""

    SIM3 = "sim3"  # rotation, translation and scale (Umeyama)
    SE3 = "se3"  # rotation and translation (Umeyama without scale)
    SCALE = "scale"  # scale and translation about the centroids, no rotation
    NONE = "none"  # the estimate as it is


class RpeUnit(enum.StrEnum):
    """The unit of an RPE step: frames, or metres travelled along the ground truth."""

    FRAMES = "frames"
    METRES = "m"


class MapTruth(enum.StrEnum):
    """What a map is compared with."""

    WORLD = "world surfaces"  # the simulator's surfaces
    DEPTH = "depth images fused with GT poses"


@dataclass(frozen=True)
class AteFigures:
    """Absolute trajectory error of a segment after its alignment, metres (in the ground
    truth's world frame): statistics of the per-pose translation differences."""

    rmse: float
    mean: float
    median: float
    std: float
    max: float


@dataclass(frozen=True)
class RpeEval:
    """Relative pose error over steps of ``delta`` ``unit``: the RMSE of the translation
    differences (metres, after the alignment's scale) and of the rotation differences (degrees),
    or, when the step cannot be evaluated, ``error`` (and both RMSEs None)."""

    delta: float
    unit: RpeUnit
    trans_rmse: float | None = None
    rot_rmse_deg: float | None = None
    error: str | None = None

    @property
    def key(self) -> str:
        """The step's name in metrics.json, e.g. ``rpe_1frames`` or ``rpe_1m``."""
        return f"rpe_{self.delta:g}{self.unit}"

    def to_dict(self) -> dict[str, Any]:
        """metrics.json entries: ``<key>_trans_rmse`` and ``<key>_rot_rmse_deg``, or
        ``<key>`` with the error message."""
        if self.error is not None:
            return {self.key: self.error}
        return {
            f"{self.key}_trans_rmse": self.trans_rmse,
            f"{self.key}_rot_rmse_deg": self.rot_rmse_deg,
        }


@dataclass(frozen=True, eq=False)
class SegmentEval:
    """One SLAM segment (one map, frame ``name`` such as ``map0``) against the ground truth.

    Attributes:
        name: the segment's frame_id.
        poses: poses associated with the ground truth (all the segment's poses when it could
            not be evaluated).
        error: why the segment could not be evaluated (e.g. too few poses associate), or None;
            when set, every other figure is None.
        ate: ATE after ``alignment``, metres.
        alignment: estimate-to-ground-truth transform (points of the segment's map frame to
            the ground truth's world frame); its scale is the segment's metric scale.
        errors: (N,) per-pose ATE, metres, in the order of the associated poses.
        rpe_per_frame: RPE over one-frame steps.
        rpe_per_metre: RPE over one-metre steps.
        scale_drift: (min, max) of the local scale over sliding windows, normalised by the
            global scale (None when the segment is too short for a window).
        gt_path_m: length of the ground-truth path, metres (the whole evaluated ground truth).
    """

    name: str
    poses: int
    error: str | None = None
    ate: AteFigures | None = None
    alignment: Sim3 | None = None
    errors: np.ndarray | None = None
    rpe_per_frame: RpeEval | None = None
    rpe_per_metre: RpeEval | None = None
    scale_drift: tuple[float, float] | None = None
    gt_path_m: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The segment's entry of metrics.json."""
        if self.error is not None or self.ate is None or self.alignment is None:
            return {"poses": self.poses, "error": self.error}
        d: dict[str, Any] = {
            "poses": self.poses,
            "ate_rmse": self.ate.rmse,
            "ate_mean": self.ate.mean,
            "ate_median": self.ate.median,
            "ate_std": self.ate.std,
            "ate_max": self.ate.max,
            "scale": self.alignment.s,
        }
        for r in (self.rpe_per_frame, self.rpe_per_metre):
            if r is not None:
                d.update(r.to_dict())
        if self.scale_drift is not None:
            d["scale_drift_min"], d["scale_drift_max"] = self.scale_drift
        d["gt_path_m"] = self.gt_path_m
        return d


@dataclass(frozen=True)
class WholeRunEval:
    """Every segment aligned on its own and the per-pose errors pooled.

    Attributes:
        segments: segments of the evaluated run (including those that could not be evaluated).
        poses: pooled poses.
        ate_rmse, ate_max: of the pooled errors, metres.
    """

    segments: int
    poses: int
    ate_rmse: float
    ate_max: float

    def to_dict(self) -> dict[str, Any]:
        """The ``whole_run`` entry of metrics.json."""
        return {
            "segments": self.segments,
            "poses": self.poses,
            "ate_rmse": self.ate_rmse,
            "ate_max": self.ate_max,
        }


@dataclass(frozen=True)
class MapEval:
    """The main segment's map points (aligned by the segment's alignment) against the truth.

    Attributes:
        truth: the simulator's surfaces or a cloud fused from depth images.
        points: map points.
        accuracy_median_m, accuracy_p90_m: median and 90th percentile of the points' distances
            to the truth, metres (NaN without points).
        completeness: the fraction of truth samples (surface samples or truth cloud points)
            within ``tau_m`` of a map point.
        tau_m: the completeness threshold, metres.
        truth_samples: points of the truth the completeness counts: surface samples (None for
            a map without points) or truth cloud points.
    """

    truth: MapTruth
    points: int
    accuracy_median_m: float
    accuracy_p90_m: float
    completeness: float
    tau_m: float
    truth_samples: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """The ``map`` entry of metrics.json."""
        if self.truth is MapTruth.DEPTH:
            return {
                "points": self.points,
                "truth": str(self.truth),
                "truth_points": self.truth_samples,
                "accuracy_median_m": self.accuracy_median_m,
                "accuracy_p90_m": self.accuracy_p90_m,
                "completeness": self.completeness,
                "tau_m": self.tau_m,
            }
        d: dict[str, Any] = {
            "points": self.points,
            "accuracy_median_m": self.accuracy_median_m,
            "accuracy_p90_m": self.accuracy_p90_m,
            "completeness": self.completeness,
            "tau_m": self.tau_m,
        }
        if self.truth_samples is not None:
            d["truth_samples"] = self.truth_samples
        return d


@dataclass(frozen=True, eq=False)
class Evaluation:
    """A run against ground truth.

    Attributes:
        run: the run output.
        gt: where the reference trajectory came from: the ground-truth log, or a TUM file
            (``gt_file`` of :func:`evaluate`).
        align: how each segment is aligned to the ground truth.
        frames: evaluated frames (tracking statistics at or after ``t_from_ns``).
        tracked: evaluated poses over all segments.
        breaks: new map segments started within the evaluated frames.
        segments: per segment, in name order.
        q1, q2, q3: feature-track statistics over the frames with a pose: the found fraction of
            the attempted map points, frames per track, pixels a point travels.
        whole: every segment aligned on its own, errors pooled (None when no segment could be
            evaluated).
        map: the main segment's map against the truth (None without a map snapshot, an
            evaluated main segment, or a truth to compare with).
        track_lengths: (M,) frames per feature track.
        map_points: (P, 3) the main segment's map points in the ground truth's world frame.
        truth_points: (T, 3) the truth cloud fused from depth images (world frame), if used.
        t_from_ns: log time, ns: only frames at or after it are evaluated (None: all).
        gt_log: the log whose world or depth images gave the map's truth (None: none given).
        gt_trajectory: the reference trajectory (T_world_cam) the segments are compared
            with, from ``gt``.
        pose_topic: the run's topic the estimated poses came from (:data:`POSE_TOPICS`).
    """

    run: Path
    gt: Path
    align: Alignment
    frames: int
    tracked: int
    breaks: int
    segments: tuple[SegmentEval, ...] = ()
    q1: float = 0.0
    q2: float = 0.0
    q3: float = 0.0
    whole: WholeRunEval | None = None
    map: MapEval | None = None
    track_lengths: np.ndarray | None = None
    map_points: np.ndarray | None = None
    truth_points: np.ndarray | None = None
    t_from_ns: int | None = None
    gt_log: Path | None = None
    gt_trajectory: Trajectory | None = None
    pose_topic: str | None = None

    @property
    def main(self) -> SegmentEval | None:
        """The segment with the most poses (the first in name order on a tie), or None."""
        return max(self.segments, key=lambda s: s.poses) if self.segments else None

    @property
    def evaluated(self) -> tuple[SegmentEval, ...]:
        """The segments that could be evaluated (those with an alignment and errors)."""
        return tuple(s for s in self.segments if s.error is None)

    def segment(self, name: str) -> SegmentEval:
        """The segment of frame ``name`` (KeyError if the run has none such)."""
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        """The content of metrics.json (NaN as is; ``write_report`` writes it as null)."""
        return {
            "run": str(self.run),
            "ground_truth": str(self.gt),
            "ground_truth_log": None if self.gt_log is None else str(self.gt_log),
            "poses": self.pose_topic,
            "align": str(self.align),
            "from_s": None if self.t_from_ns is None else self.t_from_ns * 1e-9,
            "frames": self.frames,
            "tracked_fraction": self.tracked / self.frames if self.frames else 0.0,
            "breaks": self.breaks,
            "segments": {s.name: s.to_dict() for s in self.segments},
            "whole_run": {} if self.whole is None else self.whole.to_dict(),
            "Q1": self.q1,
            "Q2": self.q2,
            "Q3": self.q3,
            "map": {} if self.map is None else self.map.to_dict(),
        }


def _surface_distance(P: np.ndarray, surfaces) -> np.ndarray:
    best = np.full(len(P), np.inf)
    for s in surfaces:
        o, u, v = (np.asarray(x, float) for x in (s.origin, s.u, s.v))
        a = np.clip((P - o) @ u / (u @ u), 0, 1)
        b = np.clip((P - o) @ v / (v @ v), 0, 1)
        best = np.minimum(best, np.linalg.norm(P - (o + a[:, None] * u + b[:, None] * v), axis=1))
    return best


def _since(traj: Trajectory, t_from_ns: int | None) -> Trajectory | None:
    """The part of a trajectory at or after ``t_from_ns`` (None when nothing is left)."""
    if t_from_ns is None:
        return traj
    keep = traj.t_ns >= t_from_ns
    return Trajectory(traj.t_ns[keep], traj.T_world_cam[keep]) if keep.any() else None


def _rpe(est: Trajectory, gt: Trajectory, delta: float, unit: RpeUnit, align: Alignment) -> RpeEval:
    """The RPE of a segment over steps of ``delta`` ``unit`` (or why there is none)."""
    try:
        rp = rpe(est, gt, delta, unit, align)
    except MetricsError as exc:
        return RpeEval(delta, unit, error=str(exc))
    return RpeEval(delta, unit, rp.trans_rmse, rp.rot_rmse_deg)


def _segment(name: str, est: Trajectory, gt: Trajectory, align: Alignment) -> SegmentEval:
    """One segment's figures (or why there are none)."""
    try:
        a = ate(est, gt, align)
        rpe_frame = _rpe(est, gt, 1, RpeUnit.FRAMES, align)
        rpe_metre = _rpe(est, gt, 1.0, RpeUnit.METRES, align)
        drift = scale_drift(est, gt)
        return SegmentEval(
            name,
            a.pairs,
            ate=AteFigures(a.rmse, a.mean, a.median, a.std, a.max),
            alignment=a.alignment,
            errors=a.errors,
            rpe_per_frame=rpe_frame,
            rpe_per_metre=rpe_metre,
            scale_drift=(float(drift.min()), float(drift.max())) if len(drift) else None,
            gt_path_m=float(gt.path_length()),
        )
    except MetricsError as exc:
        return SegmentEval(name, len(est), error=str(exc))


def _log_truth(gt_log: Path) -> tuple[Trajectory, Any, np.ndarray | None]:
    """A ground-truth log's camera trajectory, its simulator world (or None) and, without a
    world, the truth cloud fused from its depth images (None without depth)."""
    with LogReader(gt_log) as r:
        if r.schema_of(topics.GT_POSE) is None:
            raise InputError(gt_log, f"no ground truth ({topics.GT_POSE}) in the log")
        gt = next(iter(read_segments(r, topics.GT_POSE).values()))
        if r.schema_of(topics.SIM_WORLD_DESCRIPTION):
            from vsplam.datasets.sim.world import World

            yaml = next(r.messages([topics.SIM_WORLD_DESCRIPTION])).message.yaml
            return gt, World.from_yaml(yaml, gt_log), None
        return gt, None, depth_ground_truth(r, gt)


def evaluate(
    run: str | Path,
    gt_log: str | Path | None,
    align: Alignment | str = Alignment.SIM3,
    tau: float = 0.05,
    t_from_ns: int | None = None,
    from_start_s: float | None = None,
    gt_file: str | Path | None = None,
    pose_topic: str | None = None,
) -> Evaluation:
    """A run against the ground truth of ``gt_log`` or of a TUM trajectory file ``gt_file``
    (``t tx ty tz qx qy qz qw``, camera-to-world, seconds on the log's clock; e.g. an
    independent SfM reference). With ``gt_file`` the poses are compared with the file and the
    map, when ``gt_log`` is given too, with that log's world or depth images (aligned to that
    log's own ground truth, whose frame they are in). With ``t_from_ns`` (log time, ns) or
    ``from_start_s`` (seconds after the first reference pose) only the frames from then on
    count (poses, alignment, breaks, Q1-Q3): e.g. the planned part of a drive that began with
    a warm-up; the map is the whole run's (aligned by the window's alignment). ``tau`` is the
    map completeness threshold, metres. ``pose_topic``: which estimate (:func:`run_segments`)."""
    if from_start_s is not None and not (math.isfinite(from_start_s) and from_start_s >= 0):
        raise InputError(None, f"--from must be a finite time >= 0 s, got {from_start_s}")
    try:
        align = Alignment(align)
    except ValueError:
        valid = ", ".join(Alignment)
        raise InputError(None, f"unknown alignment {align!r}; valid: {valid}") from None
    if gt_log is None and gt_file is None:
        raise InputError(
            None, "no ground truth: give a ground-truth log (--gt) or a TUM file (--gt-file)"
        )
    run = Path(run)
    gt_log = None if gt_log is None else Path(gt_log)
    log_gt = world = truth_cloud = None
    if gt_log is not None:
        log_gt, world, truth_cloud = _log_truth(gt_log)
    if gt_file is not None:
        from vsplam.datasets.importers.tum import read_tum_trajectory

        source = Path(gt_file)
        gt = read_tum_trajectory(source)
        if len(gt) == 0:
            raise InputError(source, "no poses in the trajectory file")
    else:
        source, gt = gt_log, log_gt
    if from_start_s is not None:
        # past the end of any log (300 years) is as good as past this one's end
        t_from_ns = int(gt.t_ns[0]) + round(min(from_start_s, 1e10) * 1e9)
    with LogReader(run) as r:
        segs = run_segments(r, pose_topic)
        if pose_topic is None:
            pose_topic = next(t for t in POSE_TOPICS if r.schema_of(t))
        stats = [m.message for m in r.messages([topics.SLAM_TRACKING])]
        tracks = [m.message for m in r.messages([topics.SLAM_FEATURE_TRACKS])]
        snap = read_map_snapshot(r)
    if t_from_ns is not None:
        gt = _since(gt, t_from_ns)
        if gt is None:
            raise InputError(
                source, f"no ground truth at or after log time {t_from_ns * 1e-9:.3f} s"
            )
        segs = {k: w for k, v in segs.items() if (w := _since(v, t_from_ns)) is not None}
        stats = [s for s in stats if s.timestamp_ns >= t_from_ns]
        tracks = [t for t in tracks if t.timestamp_ns >= t_from_ns]
    segments = tuple(_segment(name, est, gt, align) for name, est in segs.items())
    errs = [s.errors for s in segments if s.errors is not None]
    whole = None
    if errs:
        e = np.concatenate(errs)
        whole = WholeRunEval(len(segs), len(e), float(np.sqrt(np.mean(e**2))), float(e.max()))
    found = np.array([s.found for s in stats])
    attempted = np.array([s.attempted for s in stats])
    # Q1-Q3 count the frames with a pose: not the relocalisation attempts of a lost tracker
    posed = {int(t) for v in segs.values() for t in v.t_ns}
    tracked = np.array([s.timestamp_ns in posed for s in stats], bool)
    with_pose = [t for t in tracks if t.timestamp_ns in posed]
    ts = track_stats(
        found,
        attempted,
        tracked,
        [np.asarray(t.point_ids) for t in with_pose],
        [np.c_[t.u, t.v] if len(t.u) else np.zeros((0, 2)) for t in with_pose],
    )
    res = Evaluation(
        run,
        source,
        align,
        len(stats),
        sum(len(t) for t in segs.values()),
        sum("new_map" in s.events for s in stats),
        segments,
        ts.q1,
        ts.q2,
        ts.q3,
        whole,
        track_lengths=ts.track_lengths,
        t_from_ns=t_from_ns,
        gt_log=gt_log,
        gt_trajectory=gt,
        pose_topic=pose_topic,
    )
    main = res.main
    if (
        snap is None
        or main is None
        or main.alignment is None
        or (world is None and truth_cloud is None)
    ):
        return res
    alignment = main.alignment
    if gt_file is not None:  # the map's truth is in the frame of the log's own ground truth
        log_window = _since(log_gt, t_from_ns)
        own = _segment(
            main.name, segs[main.name], log_gt if log_window is None else log_window, align
        )
        if own.alignment is None:
            return res
        alignment = own.alignment
    # The map of the main (largest) segment, in the ground truth's frame.
    seg_id = int(main.name.removeprefix(topics.MAP_FRAME) or 0)
    part = snap.restricted(snap.keyframes.ids[snap.keyframes.segment == seg_id])
    P = alignment.apply(part.points.xyz_world)
    if world is not None:
        d = _surface_distance(P, world.surfaces())
        completeness, samples = _completeness(world, P, tau)
        m = MapEval(
            MapTruth.WORLD,
            len(P),
            float(np.median(d)) if len(d) else math.nan,
            float(np.percentile(d, 90)) if len(d) else math.nan,
            completeness,
            tau,
            samples,
        )
        return replace(res, map=m, map_points=P)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(truth_cloud).query(P)
    dt, _ = cKDTree(P).query(truth_cloud)
    m = MapEval(
        MapTruth.DEPTH,
        len(P),
        float(np.median(d)),
        float(np.percentile(d, 90)),
        float((dt <= tau).mean()),
        tau,
        len(truth_cloud),
    )
    return replace(res, map=m, map_points=P, truth_points=truth_cloud)


def _completeness(
    world, P: np.ndarray, tau: float, spacing: float = 0.1
) -> tuple[float, int | None]:
    """The fraction of surface samples (every ``spacing`` m) within ``tau`` m of a map point
    P (N, 3), and the number of samples (None, and completeness 0, without points)."""
    from scipy.spatial import cKDTree

    samples = []
    for s in world.surfaces():
        lu, lv = s.size
        a, b = np.meshgrid(np.arange(spacing / 2, lu, spacing), np.arange(spacing / 2, lv, spacing))
        o, u, v = (np.asarray(x, float) for x in (s.origin, s.u, s.v))
        samples.append(o + a.ravel()[:, None] * u / lu + b.ravel()[:, None] * v / lv)
    S = np.concatenate(samples)
    if len(P) == 0:
        return 0.0, None
    d, _ = cKDTree(P).query(S)
    return float((d <= tau).mean()), len(S)


def format_eval(r: Evaluation) -> str:
    """The evaluation as text (distances in cm or mm, as labelled)."""
    lines = [
        f"{r.run} against {r.gt} (alignment {r.align}"
        + ("" if r.pose_topic is None else f", poses {r.pose_topic}")
        + ")"
        + ("" if r.t_from_ns is None else f", from log time {r.t_from_ns * 1e-9:.3f} s"),
        f"  frames {r.frames}, tracked {r.tracked} ({100 * r.tracked / max(r.frames, 1):.1f}%), breaks {r.breaks}",
    ]
    for s in r.segments:
        if s.error is not None or s.ate is None or s.gt_path_m is None:
            lines.append(f"  {s.name}: {s.poses} poses: {s.error}")
            continue
        a = s.ate
        lines.append(
            f"  {s.name}: {s.poses} poses, ATE rmse {a.rmse * 100:.2f} cm (median {a.median * 100:.2f}, max {a.max * 100:.2f}), "
            f"{100 * a.rmse / max(s.gt_path_m, 1e-9):.2f}% of the {s.gt_path_m:.2f} m path"
        )
        rf = s.rpe_per_frame
        if rf is not None and rf.error is None:
            lines.append(
                f"      RPE per frame {rf.trans_rmse * 1000:.2f} mm / {rf.rot_rmse_deg:.3f} deg"
            )
    if r.whole is not None and r.whole.segments > 1:
        lines.append(
            f"  whole run ({r.whole.segments} segments, each aligned): ATE rmse {r.whole.ate_rmse * 100:.2f} cm over {r.whole.poses} poses"
        )
    lines.append(f"  Q1 {r.q1:.3f}   Q2 {r.q2:.1f} frames   Q3 {r.q3:.1f} px")
    if r.map is not None:
        m = r.map
        lines.append(
            f"  map ({m.truth}): {m.points} points, accuracy median {m.accuracy_median_m * 100:.1f} cm, p90 {m.accuracy_p90_m * 100:.1f} cm, completeness {m.completeness:.3f} (tau {m.tau_m} m)"
        )
    return "\n".join(lines)


def _clean(d):
    if isinstance(d, dict):
        return {k: _clean(v) for k, v in d.items()}
    if isinstance(d, float | np.floating):
        return None if not math.isfinite(d) else float(d)
    if isinstance(d, np.integer):
        return int(d)
    return d


def write_report(r: Evaluation, folder: str | Path, overwrite: bool = False) -> Path:
    """Write the report folder: metrics.json (``Evaluation.to_dict``, NaN as null),
    summary.md (``format_eval``) and the plots trajectory.png, error.png, map.png and
    tracks.png (top views in the ground truth's world frame, metres). Returns the folder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    inputs = [r.run, r.gt, *([r.gt_log] if r.gt_log is not None else [])]
    with atomic_path(folder, overwrite, inputs=inputs, folder=True) as tmp:
        (tmp / "metrics.json").write_text(json.dumps(_clean(r.to_dict()), indent=2))
        (tmp / "summary.md").write_text(
            "# vsplam evaluation\n\n```\n"
            + format_eval(r)
            + "\n```\n\n![trajectory](trajectory.png)\n![error](error.png)\n![map](map.png)\n![tracks](tracks.png)\n"
        )
        gt = r.gt_trajectory
        if gt is None:
            with LogReader(r.gt) as g:
                gt = next(iter(read_segments(g, topics.GT_POSE).values()))
        with LogReader(r.run) as rr:
            segs = run_segments(rr, r.pose_topic)
        fig, ax = plt.subplots(figsize=(7, 6))
        ax.plot(gt.positions[:, 0], gt.positions[:, 1], "k-", lw=1, label="ground truth")
        evaluated = r.evaluated
        for seg in evaluated:
            P = seg.alignment.apply(segs[seg.name].positions)
            err = seg.errors
            sc = ax.scatter(
                P[:, 0],
                P[:, 1],
                c=np.r_[err, np.zeros(max(0, len(P) - len(err)))][: len(P)] * 100,
                s=4,
                cmap="viridis",
                label=f"estimate {seg.name}",
            )
        if evaluated:
            fig.colorbar(sc, ax=ax, label="ATE (cm)")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="best", fontsize=8)
        ax.set_title("top view, estimate aligned by " + r.align)
        fig.savefig(tmp / "trajectory.png", dpi=120, bbox_inches="tight")
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(8, 3))
        for seg in evaluated:
            t = segs[seg.name].t_ns[: len(seg.errors)] * 1e-9
            ax.plot(t, seg.errors * 100, label=seg.name)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("ATE (cm)")
        ax.legend(fontsize=8)
        fig.savefig(tmp / "error.png", dpi=120, bbox_inches="tight")
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(7, 6))
        if r.truth_points is not None:
            T = r.truth_points[:: max(1, len(r.truth_points) // 20000)]
            ax.scatter(T[:, 0], T[:, 1], s=1, c="0.75", label="truth (depth)")
        truth_log = r.gt_log if r.gt_log is not None else r.gt if r.gt_trajectory is None else None
        with contextlib.nullcontext(None) if truth_log is None else LogReader(truth_log) as g:
            if g is not None and g.schema_of(topics.SIM_WORLD_DESCRIPTION):
                from vsplam.datasets.sim.world import World

                w = World.from_yaml(next(g.messages([topics.SIM_WORLD_DESCRIPTION])).message.yaml)
                outline = np.vstack([w.boundary(), w.boundary()[:1]])
                ax.plot(outline[:, 0], outline[:, 1], "k-", lw=1, label="walls")
                for fp in w.obstacle_polygons():
                    fp = np.vstack([fp, fp[:1]])
                    ax.plot(fp[:, 0], fp[:, 1], "k-", lw=1)
        if r.map_points is not None:
            ax.scatter(
                r.map_points[:, 0],
                r.map_points[:, 1],
                s=2,
                c="tab:red",
                label="map points (aligned)",
            )
        map_gt = gt  # the map is in the frame of the log's ground truth
        if r.gt_log is not None and r.gt_log != r.gt:
            with LogReader(r.gt_log) as g:
                map_gt = next(iter(read_segments(g, topics.GT_POSE).values()))
        ax.plot(map_gt.positions[:, 0], map_gt.positions[:, 1], "b-", lw=1, label="camera (GT)")
        ax.set_aspect("equal")
        ax.legend(loc="best", fontsize=8)
        ax.set_title("map, top view")
        fig.savefig(tmp / "map.png", dpi=120, bbox_inches="tight")
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(5, 3))
        if r.track_lengths is not None and len(r.track_lengths):
            ax.hist(r.track_lengths, bins=40)
        ax.set_xlabel("frames per track")
        ax.set_ylabel("points")
        fig.savefig(tmp / "tracks.png", dpi=120, bbox_inches="tight")
        plt.close(fig)
    return Path(folder)


def depth_rays(camera: CameraModel, stride: int) -> np.ndarray:
    """(N, 3) rays (z = 1, camera frame) of every ``stride``-th pixel of a depth image, in the
    order of ``depth[::stride, ::stride].ravel()``."""
    vv, uu = np.mgrid[0 : camera.height : stride, 0 : camera.width : stride]
    uv = np.c_[uu.ravel(), vv.ravel()].astype(float)
    return np.c_[camera.unproject(uv), np.ones(len(uv))]


def depth_points(depth: np.ndarray, rays: np.ndarray, stride: int, T_world_cam) -> np.ndarray:
    """(M, 3) world points of a z-depth image (H, W) at its ``depth_rays`` (0: no reading)."""
    z = depth[::stride, ::stride].ravel()
    ok = z > 0
    P = rays[ok] * z[ok, None]
    return P @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def voxel_thin(P: np.ndarray, voxel: float) -> np.ndarray:
    """The first point (N, 3) in each voxel of side ``voxel``, in their order."""
    if len(P) == 0:
        return P
    _, keep = np.unique(np.floor(P / voxel).astype(np.int64), axis=0, return_index=True)
    return P[np.sort(keep)]


def depth_ground_truth(
    reader: LogReader, gt: Trajectory, stride: int = 4, voxel: float = 0.02
) -> np.ndarray | None:
    """A ground-truth point cloud (N, 3) fused from the log's depth images and GT poses
    (voxel-downsampled), or None if the log has no depth. Depth images are 16-bit PNG with
    the ``vsplam.depth`` scale (7-Scenes), or 32FC1 z-depth in metres (the simulator)."""
    from vsplam.datasets.log.access import decode_depth, depth_scale_m, read_camera
    from vsplam.datasets.poses import interpolate_poses

    if reader.schema_of(topics.DEPTH) is None:
        return None
    cam_topic = topics.DEPTH_CALIBRATION if reader.schema_of(topics.DEPTH_CALIBRATION) else None
    cam = read_camera(reader, cam_topic)
    scale = depth_scale_m(reader)
    rays = depth_rays(cam, stride)
    clouds = []
    for m in reader.messages([topics.DEPTH]):
        try:
            d = decode_depth(m.message, scale)
        except ValueError as exc:
            raise InputError(reader.path, f"depth image at t={m.log_time_ns} ns: {exc}") from None
        T, inside = interpolate_poses(np.array([m.log_time_ns]), gt.t_ns, gt.T_world_cam)
        if len(inside) == 0:
            continue
        clouds.append(depth_points(d, rays, stride, T[0]))
    if not clouds:
        return None
    return voxel_thin(np.concatenate(clouds), voxel)


def compare_runs(
    runs: list[Path],
    gt: Path | None = None,
    align: Alignment | str = Alignment.SIM3,
    gt_file: Path | None = None,
) -> str:
    """A side-by-side table of runs (like evo_res). Each run is compared with the TUM
    trajectory ``gt_file``, or with the ground truth of ``gt``, or with that of the input log
    named in its metadata."""
    rows = []
    for run in runs:
        target = gt
        if target is None and gt_file is None:
            with LogReader(run) as r:
                src = r.metadata.get(topics.METADATA_SOURCE, {}).get("input")
            if not src:
                raise InputError(run, "no --gt given and the run does not name its input log")
            target = Path(src)
        res = evaluate(run, None if gt_file is not None else target, align, gt_file=gt_file)
        m = res.main
        rf = m.rpe_per_frame if m is not None else None
        rpe_m = rf.trans_rmse if rf is not None and rf.trans_rmse is not None else math.nan
        rows.append(
            (
                str(run),
                f"{100 * res.tracked / max(res.frames, 1):.1f}",
                str(res.breaks),
                f"{m.ate.rmse * 100:.2f}" if m is not None and m.ate is not None else "-",
                f"{rpe_m * 1000:.2f}",
                f"{res.q1:.3f}",
                f"{res.q2:.1f}",
                f"{res.q3:.1f}",
            )
        )
    head = ("run", "tracked %", "breaks", "ATE cm", "RPE mm/frame", "Q1", "Q2", "Q3")
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]

    def line(cells):
        return "  ".join(
            c.rjust(w) if i else c.ljust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    return "\n".join([line(head), line(tuple("-" * w for w in widths)), *(line(r) for r in rows)])
