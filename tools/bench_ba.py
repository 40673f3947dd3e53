"""``vsplam bench ba``: the GTSAM backend against pycolmap's Ceres bundle adjustment on the
same problems (same residuals, Huber loss, constant first two keyframes, fixed intrinsics):
wall time of each, their ratio, and the RMS reprojection error and robust cost before and
after, both evaluated by the same numpy code.

Problems: a synthetic 40-keyframe / 3000-point scene with 1 px noise and perturbed initial
values, and the map that ``vsplam run --no-ba`` builds on the 7-Scenes data (if present).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vsplam.backend.ba import bundle_adjust, reprojection_errors
from vsplam.backend.colmap_peer import colmap_bundle_adjust
from vsplam.backend.config import BAConfig
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
from vsplam.datasets.poses import invert_transform, make_transform

SEVEN_SCENES = (
    Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes_redkitchen" / "data"
)


def synthetic_problem(n_kf: int = 40, n_pts: int = 3000, seed: int = 0) -> MapSnapshot:
    rng = np.random.default_rng(seed)
    cam = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5)
    T = np.array(
        [
            make_transform(
                Rotation.from_euler("y", 0.02 * k - 0.4).as_matrix(), [0.1 * k, 0.02 * np.sin(k), 0]
            )
            for k in range(n_kf)
        ]
    )
    P = np.c_[rng.uniform(-3, 7, n_pts), rng.uniform(-2, 2, n_pts), rng.uniform(4, 8, n_pts)]
    op, ok_, ouv = [], [], []
    for k in range(n_kf):
        T_cw = invert_transform(T[k])
        uv, valid = cam.project(P @ T_cw[:3, :3].T + T_cw[:3, 3])
        vis = np.flatnonzero(valid & cam.in_image(uv))
        op += vis.tolist()
        ok_ += [k] * len(vis)
        ouv.append(uv[vis] + rng.normal(0, 1.0, (len(vis), 2)))
    T0 = T.copy()
    for k in range(2, n_kf):
        T0[k] = make_transform(
            Rotation.from_rotvec(rng.normal(0, 0.005, 3)).as_matrix() @ T[k, :3, :3],
            T[k, :3, 3] + rng.normal(0, 0.02, 3),
        )
    P0 = P + rng.normal(0, 0.05, P.shape)
    return MapSnapshot(
        0,
        cam,
        Keyframes(np.arange(n_kf), np.arange(n_kf), T0, np.zeros(n_kf)),
        MapPoints(np.arange(n_pts), P0, np.zeros(n_pts), np.zeros(n_pts), np.zeros((n_pts, 2))),
        Observations(np.array(op), np.array(ok_), np.concatenate(ouv), np.zeros(len(op))),
    )


def seven_scenes_problem() -> MapSnapshot | None:
    if not SEVEN_SCENES.is_dir():
        return None
    from vsplam.datasets.importers.sevenscenes import convert_7scenes
    from vsplam.datasets.log.access import read_map_snapshot
    from vsplam.datasets.log.reader import LogReader
    from vsplam.frontend.interface import NoBackend
    from vsplam.tools.run import run_log

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "k.mcap"
        convert_7scenes(SEVEN_SCENES, log)  # the colour camera, fx = 525
        run_log(log, Path(tmp) / "o.mcap", backend=NoBackend())
        with LogReader(Path(tmp) / "o.mcap") as r:
            snap = read_map_snapshot(r)
    return snap.segment_part(snap.largest_segment())  # without BA a run may break up


@dataclass(frozen=True)
class Row:
    name: str
    keyframes: int
    points: int
    observations: int
    ours_s: float
    peer_s: float
    initial_rms: float
    ours_rms: float
    peer_rms: float
    initial_cost: float
    ours_cost: float
    peer_cost: float

    @property
    def ratio(self) -> float:
        return self.ours_s / self.peer_s


def _robust_cost(e: np.ndarray, k: float) -> float:
    e = e[np.isfinite(e)]
    return float(np.sum(np.where(e <= k, 0.5 * e**2, k * e - 0.5 * k**2)))


def compare(name: str, snap: MapSnapshot, iterations: int = 30, repeats: int = 3) -> Row:
    # The peer weighs every observation alike with a fixed loss scale: so do we here (no
    # per-level sigma, no noise estimated from the residuals).
    cfg = BAConfig(estimate_sigma=False)
    o = snap.observations
    snap = MapSnapshot(
        snap.t_ns,
        snap.camera,
        snap.keyframes,
        snap.points,
        Observations(o.point_ids, o.keyframe_ids, o.uv, np.zeros(len(o))),
    )
    ids = sorted(snap.keyframes.ids.tolist())
    free, fixed = np.array(ids[2:]), np.array(ids[:2])
    ours_t, peer_t = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ours = bundle_adjust(snap, free, fixed, cfg, iterations)
        ours_t.append(time.perf_counter() - t0)
        peer = colmap_bundle_adjust(snap, fixed.tolist(), cfg, iterations)
        peer_t.append(peer.seconds)
    obs = snap.observations
    kf_index = {int(k): i for i, k in enumerate(snap.keyframes.ids)}
    pts = set(ours.point_ids.tolist())
    rows = np.flatnonzero(np.isin(obs.point_ids, list(pts)))
    init_poses = {k: snap.keyframes.T_world_cam[i] for k, i in kf_index.items()}
    init_xyz = {
        int(p): snap.points.xyz_world[i]
        for p, i in zip(snap.points.ids, range(len(snap.points)), strict=True)
    }
    ours_poses = {
        **init_poses,
        **{int(k): T for k, T in zip(ours.keyframe_ids, ours.T_world_cam, strict=True)},
    }
    ours_xyz = {int(p): P for p, P in zip(ours.point_ids, ours.xyz_world, strict=True)}
    e0 = reprojection_errors(snap, rows, init_poses, init_xyz)
    e1 = reprojection_errors(snap, rows, ours_poses, ours_xyz)
    e2 = reprojection_errors(snap, rows, peer.T_world_cam, {**init_xyz, **peer.xyz_world})
    k = cfg.kernel_threshold * cfg.pixel_sigma

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e[np.isfinite(e)] ** 2)))

    med = statistics.median
    return Row(
        name,
        len(ids),
        len(pts),
        len(rows),
        med(ours_t),
        med(peer_t),
        rms(e0),
        rms(e1),
        rms(e2),
        _robust_cost(e0, k),
        _robust_cost(e1, k),
        _robust_cost(e2, k),
    )


def run(repeats: int = 3) -> list[Row]:
    rows = [compare("synthetic 40 kf / 3000 pts, 1 px", synthetic_problem(), repeats=repeats)]
    real = seven_scenes_problem()
    if real is not None:
        rows.append(compare("7-Scenes map (vsplam run --no-ba)", real, repeats=repeats))
    return rows


def format_result(rows: list[Row]) -> str:
    lines = ["bench ba: GTSAM (ours) vs pycolmap/Ceres (peer), Huber 2 px, medians, one thread"]
    for r in rows:
        lines += [
            f"  {r.name}: {r.keyframes} keyframes, {r.points} points, {r.observations} observations",
            f"    time        ours {r.ours_s * 1e3:8.1f} ms   peer {r.peer_s * 1e3:8.1f} ms   ratio {r.ratio:.2f} (target <= 1.5)",
            f"    rms px      initial {r.initial_rms:.3f}   ours {r.ours_rms:.4f}   peer {r.peer_rms:.4f}",
            f"    robust cost initial {r.initial_cost:.1f}   ours {r.ours_cost:.2f}   peer {r.peer_cost:.2f}   ({100 * (r.ours_cost / r.peer_cost - 1):+.2f}%)",
        ]
    return "\n".join(lines)
