"""``vsplam eval``: a run compared to ground truth, printed and written as a report folder
(metrics.json, summary.md and PNG plots). ``vsplam compare``: runs side by side."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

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


def run_segments(reader: LogReader) -> dict[str, Trajectory]:
    """A run output's estimated poses per segment: the poses re-solved after BA
    (/slam/pose_refined) when the run has them, else the online ones."""
    topic = (
        topics.SLAM_POSE_REFINED if reader.schema_of(topics.SLAM_POSE_REFINED) else topics.SLAM_POSE
    )
    if reader.schema_of(topic) is None:
        raise InputError(
            reader.path, "no estimated poses (/slam/pose) in the log: is it a vsplam run output?"
        )
    return read_segments(reader, topic)


@dataclass
class EvalResult:
    run: Path
    gt: Path
    align: str
    frames: int
    tracked: int
    breaks: int
    segments: dict[str, dict] = field(default_factory=dict)
    q1: float = 0.0
    q2: float = 0.0
    q3: float = 0.0
    map: dict = field(default_factory=dict)
    track_lengths: np.ndarray | None = None
    map_points: np.ndarray | None = None  # aligned map points of the main segment
    truth_points: np.ndarray | None = None
    whole: dict = field(default_factory=dict)  # every segment aligned on its own, errors pooled
    alignments: dict[str, Sim3] = field(default_factory=dict)  # segment -> estimate-to-GT
    errors: dict[str, np.ndarray] = field(default_factory=dict)  # segment -> (N,) ATE, m
    t_from_ns: int | None = None  # only frames at or after this time were evaluated

    @property
    def main_name(self) -> str | None:
        """The segment with the most poses (the main one), or None without segments."""
        return (
            max(self.segments, key=lambda k: self.segments[k]["poses"]) if self.segments else None
        )

    @property
    def main(self) -> dict:
        return self.segments[self.main_name] if self.segments else {}

    def to_json(self) -> dict:
        return {
            "run": str(self.run),
            "ground_truth": str(self.gt),
            "align": self.align,
            "from_s": None if self.t_from_ns is None else self.t_from_ns * 1e-9,
            "frames": self.frames,
            "tracked_fraction": self.tracked / self.frames if self.frames else 0.0,
            "breaks": self.breaks,
            "segments": self.segments,
            "whole_run": self.whole,
            "Q1": self.q1,
            "Q2": self.q2,
            "Q3": self.q3,
            "map": self.map,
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


def evaluate(
    run: str | Path,
    gt_log: str | Path,
    align: str = "sim3",
    tau: float = 0.05,
    t_from_ns: int | None = None,
    from_start_s: float | None = None,
) -> EvalResult:
    """A run against the ground truth of ``gt_log``. With ``t_from_ns`` (log time) or
    ``from_start_s`` (seconds after the first ground-truth pose) only the frames from then on
    count (poses, alignment, breaks, Q1-Q3): e.g. the planned part of a drive that began with
    a warm-up; the map is the whole run's (aligned by the window's alignment)."""
    if from_start_s is not None and not (math.isfinite(from_start_s) and from_start_s >= 0):
        raise InputError(None, f"--from must be a finite time >= 0 s, got {from_start_s}")
    run, gt_log = Path(run), Path(gt_log)
    with LogReader(gt_log) as r:
        if r.schema_of(topics.GT_POSE) is None:
            raise InputError(gt_log, f"no ground truth ({topics.GT_POSE}) in the log")
        gts = read_segments(r, topics.GT_POSE)
        gt = next(iter(gts.values()))
        if from_start_s is not None:
            # past the end of any log (300 years) is as good as past this one's end
            t_from_ns = int(gt.t_ns[0]) + round(min(from_start_s, 1e10) * 1e9)
        world = None
        truth_cloud = None
        if r.schema_of(topics.SIM_WORLD_DESCRIPTION):
            from vsplam.datasets.sim.world import World

            world = World.from_yaml(
                next(r.messages([topics.SIM_WORLD_DESCRIPTION])).message.yaml, gt_log
            )
        else:
            truth_cloud = depth_ground_truth(r, gt)
    with LogReader(run) as r:
        segs = run_segments(r)
        stats = [m.message for m in r.messages([topics.SLAM_TRACKING])]
        tracks = [m.message for m in r.messages([topics.SLAM_FEATURE_TRACKS])]
        snap = read_map_snapshot(r)
    if t_from_ns is not None:
        gt = _since(gt, t_from_ns)
        if gt is None:
            raise InputError(
                gt_log, f"no ground truth at or after log time {t_from_ns * 1e-9:.3f} s"
            )
        segs = {k: w for k, v in segs.items() if (w := _since(v, t_from_ns)) is not None}
        stats = [s for s in stats if s.timestamp_ns >= t_from_ns]
        tracks = [t for t in tracks if t.timestamp_ns >= t_from_ns]
    res = EvalResult(
        run,
        gt_log,
        align,
        len(stats),
        sum(len(t) for t in segs.values()),
        sum("new_map" in s.events for s in stats),
        t_from_ns=t_from_ns,
    )
    for name, est in segs.items():
        try:
            a = ate(est, gt, align)
            entry = {
                "poses": a.pairs,
                "ate_rmse": a.rmse,
                "ate_mean": a.mean,
                "ate_median": a.median,
                "ate_std": a.std,
                "ate_max": a.max,
                "scale": a.alignment.s,
            }
            for delta, unit in ((1, "frames"), (1.0, "m")):
                try:
                    rp = rpe(est, gt, delta, unit, align)
                    entry[f"rpe_{delta:g}{unit}_trans_rmse"] = rp.trans_rmse
                    entry[f"rpe_{delta:g}{unit}_rot_rmse_deg"] = rp.rot_rmse_deg
                except MetricsError as exc:
                    entry[f"rpe_{delta:g}{unit}"] = str(exc)
            drift = scale_drift(est, gt)
            if len(drift):
                entry["scale_drift_min"], entry["scale_drift_max"] = (
                    float(drift.min()),
                    float(drift.max()),
                )
            entry["gt_path_m"] = float(gt.path_length())
            res.alignments[name] = a.alignment
            res.errors[name] = a.errors
        except MetricsError as exc:
            entry = {"poses": len(est), "error": str(exc)}
        res.segments[name] = entry
    errs = list(res.errors.values())
    if errs:
        e = np.concatenate(errs)
        res.whole = {
            "segments": len(segs),
            "poses": len(e),
            "ate_rmse": float(np.sqrt(np.mean(e**2))),
            "ate_max": float(e.max()),
        }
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
    res.q1, res.q2, res.q3, res.track_lengths = ts.q1, ts.q2, ts.q3, ts.track_lengths
    seg_name = res.main_name
    if snap is None or seg_name not in res.alignments or (world is None and truth_cloud is None):
        return res
    # The map of the main (largest) segment, in the ground truth's frame.
    seg_id = int(seg_name.removeprefix(topics.MAP_FRAME) or 0)
    part = snap.restricted(snap.keyframes.ids[snap.keyframes.segment == seg_id])
    P = res.alignments[seg_name].apply(part.points.xyz_world)
    res.map_points = P
    if world is not None:
        d = _surface_distance(P, world.surfaces())
        res.map = {
            "points": len(P),
            "accuracy_median_m": float(np.median(d)) if len(d) else math.nan,
            "accuracy_p90_m": float(np.percentile(d, 90)) if len(d) else math.nan,
        }
        res.map.update(_completeness(world, P, tau))
    else:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(truth_cloud).query(P)
        dt, _ = cKDTree(P).query(truth_cloud)
        res.map = {
            "points": len(P),
            "truth": "depth images fused with GT poses",
            "truth_points": len(truth_cloud),
            "accuracy_median_m": float(np.median(d)),
            "accuracy_p90_m": float(np.percentile(d, 90)),
            "completeness": float((dt <= tau).mean()),
            "tau_m": tau,
        }
        res.truth_points = truth_cloud
    return res


def _completeness(world, P: np.ndarray, tau: float, spacing: float = 0.1) -> dict:
    from scipy.spatial import cKDTree

    samples = []
    for s in world.surfaces():
        lu, lv = s.size
        a, b = np.meshgrid(np.arange(spacing / 2, lu, spacing), np.arange(spacing / 2, lv, spacing))
        o, u, v = (np.asarray(x, float) for x in (s.origin, s.u, s.v))
        samples.append(o + a.ravel()[:, None] * u / lu + b.ravel()[:, None] * v / lv)
    S = np.concatenate(samples)
    if len(P) == 0:
        return {"completeness": 0.0, "tau_m": tau}
    d, _ = cKDTree(P).query(S)
    return {"completeness": float((d <= tau).mean()), "tau_m": tau, "truth_samples": len(S)}


def format_eval(r: EvalResult) -> str:
    lines = [
        f"{r.run} against {r.gt} (alignment {r.align})"
        + ("" if r.t_from_ns is None else f", from log time {r.t_from_ns * 1e-9:.3f} s"),
        f"  frames {r.frames}, tracked {r.tracked} ({100 * r.tracked / max(r.frames, 1):.1f}%), breaks {r.breaks}",
    ]
    for name, s in r.segments.items():
        if "error" in s:
            lines.append(f"  {name}: {s['poses']} poses: {s['error']}")
            continue
        lines.append(
            f"  {name}: {s['poses']} poses, ATE rmse {s['ate_rmse'] * 100:.2f} cm (median {s['ate_median'] * 100:.2f}, max {s['ate_max'] * 100:.2f}), "
            f"{100 * s['ate_rmse'] / max(s['gt_path_m'], 1e-9):.2f}% of the {s['gt_path_m']:.2f} m path"
        )
        if "rpe_1frames_trans_rmse" in s:
            lines.append(
                f"      RPE per frame {s['rpe_1frames_trans_rmse'] * 1000:.2f} mm / {s['rpe_1frames_rot_rmse_deg']:.3f} deg"
            )
    if r.whole and r.whole["segments"] > 1:
        lines.append(
            f"  whole run ({r.whole['segments']} segments, each aligned): ATE rmse {r.whole['ate_rmse'] * 100:.2f} cm over {r.whole['poses']} poses"
        )
    lines.append(f"  Q1 {r.q1:.3f}   Q2 {r.q2:.1f} frames   Q3 {r.q3:.1f} px")
    if r.map:
        lines.append(
            f"  map ({r.map.get('truth', 'world surfaces')}): {r.map['points']} points, accuracy median {r.map['accuracy_median_m'] * 100:.1f} cm, p90 {r.map['accuracy_p90_m'] * 100:.1f} cm, completeness {r.map['completeness']:.3f} (tau {r.map['tau_m']} m)"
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


def write_report(r: EvalResult, folder: str | Path, overwrite: bool = False) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with atomic_path(folder, overwrite, inputs=[r.run, r.gt], folder=True) as tmp:
        (tmp / "metrics.json").write_text(json.dumps(_clean(r.to_json()), indent=2))
        (tmp / "summary.md").write_text(
            "# vsplam evaluation\n\n```\n"
            + format_eval(r)
            + "\n```\n\n![trajectory](trajectory.png)\n![error](error.png)\n![map](map.png)\n![tracks](tracks.png)\n"
        )
        with LogReader(r.gt) as g:
            gt = next(iter(read_segments(g, topics.GT_POSE).values()))
        with LogReader(r.run) as rr:
            segs = run_segments(rr)
        fig, ax = plt.subplots(figsize=(7, 6))
        ax.plot(gt.positions[:, 0], gt.positions[:, 1], "k-", lw=1, label="ground truth")
        for name, alignment in r.alignments.items():
            P = alignment.apply(segs[name].positions)
            err = r.errors[name]
            sc = ax.scatter(
                P[:, 0],
                P[:, 1],
                c=np.r_[err, np.zeros(max(0, len(P) - len(err)))][: len(P)] * 100,
                s=4,
                cmap="viridis",
                label=f"estimate {name}",
            )
        if r.alignments:
            fig.colorbar(sc, ax=ax, label="ATE (cm)")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="best", fontsize=8)
        ax.set_title("top view, estimate aligned by " + r.align)
        fig.savefig(tmp / "trajectory.png", dpi=120, bbox_inches="tight")
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(8, 3))
        for name, err in r.errors.items():
            t = segs[name].t_ns[: len(err)] * 1e-9
            ax.plot(t, err * 100, label=name)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("ATE (cm)")
        ax.legend(fontsize=8)
        fig.savefig(tmp / "error.png", dpi=120, bbox_inches="tight")
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(7, 6))
        if r.truth_points is not None:
            T = r.truth_points[:: max(1, len(r.truth_points) // 20000)]
            ax.scatter(T[:, 0], T[:, 1], s=1, c="0.75", label="truth (depth)")
        with LogReader(r.gt) as g:
            if g.schema_of(topics.SIM_WORLD_DESCRIPTION):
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
        ax.plot(gt.positions[:, 0], gt.positions[:, 1], "b-", lw=1, label="camera (GT)")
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
    vv, uu = np.mgrid[0 : cam.height : stride, 0 : cam.width : stride]
    uv = np.c_[uu.ravel(), vv.ravel()].astype(float)
    rays = np.c_[cam.unproject(uv), np.ones(len(uv))]
    clouds = []
    for m in reader.messages([topics.DEPTH]):
        try:
            d = decode_depth(m.message, scale)
        except ValueError as exc:
            raise InputError(reader.path, f"depth image at t={m.log_time_ns} ns: {exc}") from None
        z = d[::stride, ::stride].ravel()
        T, inside = interpolate_poses(np.array([m.log_time_ns]), gt.t_ns, gt.T_world_cam)
        if len(inside) == 0:
            continue
        ok = z > 0
        P = rays[ok] * z[ok, None]
        clouds.append(P @ T[0, :3, :3].T + T[0, :3, 3])
    if not clouds:
        return None
    P = np.concatenate(clouds)
    _, keep = np.unique(np.floor(P / voxel).astype(np.int64), axis=0, return_index=True)
    return P[np.sort(keep)]


def compare_runs(runs: list[Path], gt: Path | None = None, align: str = "sim3") -> str:
    """A side-by-side table of runs (like evo_res). Each run is compared with ``gt``, or
    with the input log named in its metadata."""
    rows = []
    for run in runs:
        target = gt
        if target is None:
            with LogReader(run) as r:
                src = r.metadata.get(topics.METADATA_SOURCE, {}).get("input")
            if not src:
                raise InputError(run, "no --gt given and the run does not name its input log")
            target = Path(src)
        res = evaluate(run, target, align)
        m = res.main
        rows.append(
            (
                str(run),
                f"{100 * res.tracked / max(res.frames, 1):.1f}",
                str(res.breaks),
                f"{m['ate_rmse'] * 100:.2f}" if "ate_rmse" in m else "-",
                f"{m.get('rpe_1frames_trans_rmse', float('nan')) * 1000:.2f}",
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
