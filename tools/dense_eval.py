"""``vsplam eval DENSE.mcap --gt LOG.mcap``: how well a dense planar map covers the true
surfaces.

The dense map is in the map frame of one segment of its run; the run's keyframe centres are
aligned with the ground-truth camera positions by a Sim(3) (Umeyama), which takes the dense
points and planes to the ground-truth frame (metres). Then:

- **accuracy**: distance of every dense point to the true surfaces (median, 90th percentile):
  the simulator world's surfaces when the ground-truth log is a simulator log, else the point
  cloud fused from the log's depth images;
- **completeness** at tau (2 cm and 5 cm): the share of the *seen* true surface within tau of
  a dense point. The seen surface is sampled by back-projecting ground-truth depth at the
  keyframes' ground-truth poses (rendered by the simulator, or the log's depth images nearest
  in time), every ``stride`` pixels, voxel-thinned;
- **planes** (simulator only): per plane, the true surface nearest its centroid, the angle
  between the normals and the offset (the plane's distance from that surface along the true
  normal, at the plane's centroid).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.datasets.log import topics
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.planes import DenseMap
from vsplam.datasets.poses import Sim3

TAUS_M = (0.02, 0.05)
"""Completeness thresholds (m)."""
DEPTH_STRIDE_PX = 4
"""Ground-truth depth is back-projected every this many pixels."""
VOXEL_M = 0.01
"""The seen-surface samples are thinned to one per voxel of this size (m)."""


@dataclass(frozen=True)
class PlaneError:
    """One plane against the true surface nearest its centroid."""

    plane_id: int
    surface: str
    normal_deg: float
    offset_m: float


@dataclass(frozen=True)
class DenseEval:
    """Dense accuracy and completeness (metres) and, on the simulator, plane errors."""

    dense: Path
    gt: Path
    truth: str  # what the true surface is: "world surfaces" or "depth images"
    points: int
    accuracy_median_m: float
    accuracy_p90_m: float
    completeness: tuple[tuple[float, float], ...]  # (tau m, share of the seen surface)
    truth_samples: int
    metres_per_unit: float  # of the alignment
    planes: tuple[PlaneError, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "dense": str(self.dense),
            "ground_truth": str(self.gt),
            "truth": self.truth,
            "points": self.points,
            "accuracy_median_m": self.accuracy_median_m,
            "accuracy_p90_m": self.accuracy_p90_m,
            "completeness": {f"{tau:g}": c for tau, c in self.completeness},
            "truth_samples": self.truth_samples,
            "metres_per_unit": self.metres_per_unit,
            "planes": [vars(p) for p in self.planes],
        }

    def summary(self) -> str:
        comp = ", ".join(f"{c:.3f} at {100 * tau:g} cm" for tau, c in self.completeness)
        lines = [
            f"dense map {self.dense} against {self.gt} ({self.truth}):",
            f"  {self.points} dense points; accuracy median {100 * self.accuracy_median_m:.2f} cm, "
            f"p90 {100 * self.accuracy_p90_m:.2f} cm",
            f"  completeness of the seen surface ({self.truth_samples} samples): {comp}",
        ]
        if self.planes:
            nd = np.array([p.normal_deg for p in self.planes])
            off = np.array([abs(p.offset_m) for p in self.planes])
            lines.append(
                f"  {len(self.planes)} planes: normal error median {np.median(nd):.2f} deg "
                f"(max {nd.max():.2f}), offset error median {100 * np.median(off):.2f} cm "
                f"(max {100 * off.max():.2f})"
            )
            for p in self.planes:
                lines.append(
                    f"    plane {p.plane_id} ~ {p.surface}: {p.normal_deg:.2f} deg, "
                    f"{100 * p.offset_m:+.2f} cm"
                )
        return "\n".join(lines)


def is_dense_log(path: str | Path) -> bool:
    """Whether ``path`` is a log ``vsplam dense`` wrote (it has a plane map)."""
    with LogReader(path) as r:
        return r.schema_of(topics.SLAM_PLANE_MAP) is not None


def _alignment(run_log: Path, gt_log: Path) -> tuple[Sim3, np.ndarray, np.ndarray]:
    """(Sim(3) map -> ground truth, keyframe times, their ground-truth poses (K, 4, 4))."""
    from vsplam.planning.map_inputs import keyframe_alignment, load_run_map

    run = load_run_map(run_log, gt_log)  # raises when gt_log has no ground truth
    S, i, j = keyframe_alignment(run)
    return S, run.snapshot.keyframes.t_ns[i], run.gt.T_world_cam[j]


def _seen_from_world(world, gt_reader: LogReader, T_gt: np.ndarray) -> np.ndarray:
    """Seen-surface samples: simulator depth rendered at the keyframes' true poses."""
    from vsplam.datasets.log.access import read_camera
    from vsplam.datasets.sim.render import Renderer
    from vsplam.tools.evaluate import depth_points, depth_rays, voxel_thin

    cam = read_camera(gt_reader)
    renderer = Renderer(world, cam)
    rays = depth_rays(cam, DEPTH_STRIDE_PX)
    clouds = [depth_points(renderer.render(T).depth, rays, DEPTH_STRIDE_PX, T) for T in T_gt]
    return voxel_thin(np.concatenate(clouds), VOXEL_M)


def _seen_from_depth(gt_reader: LogReader, t_kf: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """Seen-surface samples: the log's depth images nearest the keyframe times."""
    from vsplam.datasets.log.access import decode_depth, depth_scale_m, read_camera
    from vsplam.tools.evaluate import depth_points, depth_rays, voxel_thin

    if gt_reader.schema_of(topics.DEPTH) is None:
        raise InputError(
            gt_reader.path, "neither a simulator world nor depth images: no true surface"
        )
    cam_topic = topics.DEPTH_CALIBRATION if gt_reader.schema_of(topics.DEPTH_CALIBRATION) else None
    cam = read_camera(gt_reader, cam_topic)
    scale = depth_scale_m(gt_reader)
    rays = depth_rays(cam, DEPTH_STRIDE_PX)
    times = np.array(
        [m.log_time_ns for m in gt_reader.messages([topics.DEPTH], decode=False)], np.int64
    )
    want = {int(times[np.argmin(np.abs(times - t))]): k for k, t in enumerate(t_kf)}
    clouds = []
    for m in gt_reader.messages([topics.DEPTH]):
        k = want.get(int(m.log_time_ns))
        if k is None:
            continue
        try:
            d = decode_depth(m.message, scale)
        except ValueError as exc:
            raise InputError(gt_reader.path, f"depth image at t={m.log_time_ns}: {exc}") from None
        clouds.append(depth_points(d, rays, DEPTH_STRIDE_PX, T_gt[k]))
    return voxel_thin(np.concatenate(clouds), VOXEL_M)


def _plane_errors(dense: DenseMap, S: Sim3, world) -> tuple[PlaneError, ...]:
    from vsplam.tools.evaluate import _surface_distance

    out = []
    surfaces = world.surfaces()
    for p in dense.planes:
        if not p.polygons:
            continue
        centroid = p.to_map(np.concatenate(p.polygons).mean(axis=0)[None])
        c = S.apply(centroid)[0]
        dist = [_surface_distance(c[None], [s])[0] for s in surfaces]
        s = surfaces[int(np.argmin(dist))]
        n_true = s.normal
        n_est = S.R @ p.normal
        angle = float(np.degrees(np.arccos(min(1.0, abs(float(n_true @ n_est))))))
        offset = float(n_true @ (c - np.asarray(s.origin, float)))
        out.append(PlaneError(p.id, s.name, angle, offset))
    return tuple(out)


def evaluate_dense(dense_log: str | Path, gt_log: str | Path) -> DenseEval:
    """Accuracy, completeness and (on the simulator) plane errors of a dense log against the
    ground truth of ``gt_log`` (the run's input, typically)."""
    from scipy.spatial import cKDTree

    from vsplam.datasets.log.access import read_dense_map
    from vsplam.tools.evaluate import _surface_distance

    dense_log, gt_log = Path(dense_log), Path(gt_log)
    with LogReader(dense_log) as r:
        dense = read_dense_map(r)
        source = r.metadata.get(topics.METADATA_SOURCE, {})
    if dense is None:
        raise InputError(dense_log, f"no {topics.SLAM_PLANE_MAP}: not an output of `vsplam dense`")
    if source.get("kind") == "run":  # vsplam run --dense: the run log holds the planes
        run_log = dense_log
    elif "input" in source:
        run_log = Path(source["input"])
    else:
        raise InputError(dense_log, "its metadata does not name the run it was made from")
    S, t_kf, T_gt = _alignment(run_log, gt_log)
    P = S.apply(dense.points) if len(dense.points) else np.zeros((0, 3))
    with LogReader(gt_log) as gt_reader:
        world = None
        if gt_reader.schema_of(topics.SIM_WORLD_DESCRIPTION) is not None:
            from vsplam.datasets.sim.world import World

            msg = next(gt_reader.messages([topics.SIM_WORLD_DESCRIPTION])).message
            world = World.from_yaml(msg.yaml, gt_log)
            seen = _seen_from_world(world, gt_reader, T_gt)
        else:
            seen = _seen_from_depth(gt_reader, t_kf, T_gt)
    if world is not None:
        acc = _surface_distance(P, world.surfaces()) if len(P) else np.zeros(0)
    else:
        acc = cKDTree(seen).query(P)[0] if len(P) else np.zeros(0)
    d_seen = cKDTree(P).query(seen)[0] if len(P) else np.full(len(seen), np.inf)
    return DenseEval(
        dense_log,
        gt_log,
        "world surfaces" if world is not None else "depth images",
        len(P),
        float(np.median(acc)) if len(acc) else float("nan"),
        float(np.percentile(acc, 90)) if len(acc) else float("nan"),
        tuple((tau, float((d_seen <= tau).mean())) for tau in TAUS_M),
        len(seen),
        float(S.s),
        _plane_errors(dense, S, world) if world is not None else (),
    )
