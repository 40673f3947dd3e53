"""Sim(3) pose-graph optimisation over keyframes with GTSAM, for loop closure.

Each keyframe i is a node: its camera-to-world similarity ``T_w_i`` (``X_w = s_i R_i X_c +
t_i``; the scale of its part of the map, 1 before the optimisation). Edges are the relative
similarities ``T_w_i^-1 T_w_j`` between covisible keyframes as the map has them now (they
keep the map's local shape), and the loop's, which puts the loop keyframe where the older map
sees it. The oldest keyframe is held. After the optimisation each map point moves with the
keyframe it was created in (``X' = T_w_h' T_w_h^-1 X``), as in ORB-SLAM's essential-graph
correction; a global bundle adjustment then refines the result.

gtsam's ``Similarity3(R, t, s)`` is the matrix ``[[R, t], [0, 1/s]]``; as a projective
matrix that is ``[[s R, s t], [0, 1]]``, so ``(s, R, t)`` of :class:`Sim3` maps to
``Similarity3(R, t / s, s)`` and composition is the matrix product in both.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import gtsam
import numpy as np

from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.poses import Sim3, invert_transform


def to_gtsam(S: Sim3) -> gtsam.Similarity3:
    return gtsam.Similarity3(gtsam.Rot3(S.R), np.asarray(S.t, float) / S.s, float(S.s))


def from_gtsam(S: gtsam.Similarity3) -> Sim3:
    M = S.matrix()
    s = 1.0 / float(M[3, 3])
    return Sim3(s, np.array(M[:3, :3]), np.array(M[:3, 3]) * s)


def rigid_sim3(T: np.ndarray) -> Sim3:
    """A rigid pose (4, 4) as a similarity of scale 1."""
    return Sim3(1.0, np.array(T[:3, :3]), np.array(T[:3, 3]))


@dataclass(frozen=True)
class PoseGraphResult:
    """The keyframes and points after a Sim(3) pose-graph optimisation.

    Attributes:
        keyframe_ids: (K,) the graph's keyframes.
        T_world_cam: (K, 4, 4) their rigid poses after.
        scales: (K,) how much each keyframe's part of the map grew (its node's scale).
        point_ids: (N,) the points moved; xyz_world (N, 3) their positions after.
        edges: covisibility edges in the graph (the loop's not counted).
        initial_error, final_error: the graph's error before and after.
    """

    keyframe_ids: np.ndarray
    T_world_cam: np.ndarray
    scales: np.ndarray
    point_ids: np.ndarray
    xyz_world: np.ndarray
    edges: int
    initial_error: float
    final_error: float


def covisibility_edges(snap: MapSnapshot, min_shared: int) -> list[tuple[int, int]]:
    """Pairs (i < j) of keyframes that observe at least ``min_shared`` common points, and
    every pair of consecutive keyframes (by id), so that the graph is connected."""
    obs = snap.observations
    ids = np.sort(snap.keyframes.ids)
    pos = np.searchsorted(ids, obs.keyframe_ids)
    n = len(ids)
    # keyframe-by-point incidence, then the shared-point counts of every pair
    pts, col = np.unique(obs.point_ids, return_inverse=True)
    A = np.zeros((n, len(pts)), np.float32)
    A[pos, col] = 1.0
    shared = A @ A.T
    i, j = np.nonzero(np.triu(shared >= min_shared, k=1))
    pairs = {(int(ids[a]), int(ids[b])) for a, b in zip(i, j, strict=True)}
    pairs |= {(int(a), int(b)) for a, b in itertools.pairwise(ids.tolist())}
    return sorted(pairs)


def optimize_loop(
    snap: MapSnapshot,
    old: int,
    new: int,
    S_new: Sim3,
    min_shared: int = 20,
    iterations: int = 50,
) -> PoseGraphResult:
    """The Sim(3) pose graph of ``snap``'s keyframes closed by one loop: keyframe ``new``
    belongs at ``S_new`` applied to its pose (``S_new`` takes the map near it into the
    frame of keyframe ``old``'s part of the map: X_old = S_new(X_new)).

    Args:
        snap: the map (one segment) with the loop's two keyframes.
        min_shared: common points that make two keyframes an edge.
        iterations: Levenberg-Marquardt iteration cap.
    """
    kf = snap.keyframes
    ids = kf.ids.tolist()
    T = {k: kf.T_world_cam[i] for i, k in enumerate(ids)}
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in ids:
        values.insert(k, to_gtsam(rigid_sim3(T[k])))
    unit = gtsam.noiseModel.Isotropic.Sigma(7, 1.0)  # as ORB-SLAM: every edge alike
    edges = covisibility_edges(snap, min_shared)
    for a, b in edges:
        rel = rigid_sim3(invert_transform(T[a]) @ T[b])
        graph.add(gtsam.BetweenFactorSimilarity3(a, b, to_gtsam(rel), unit))
    loop_pose = S_new.compose(rigid_sim3(T[new]))  # keyframe ``new`` in the old map's frame
    loop_rel = rigid_sim3(invert_transform(T[old])).compose(loop_pose)
    graph.add(gtsam.BetweenFactorSimilarity3(old, new, to_gtsam(loop_rel), unit))
    oldest = min(ids)
    graph.add(
        gtsam.PriorFactorSimilarity3(
            oldest, to_gtsam(rigid_sim3(T[oldest])), gtsam.noiseModel.Isotropic.Sigma(7, 1e-6)
        )
    )
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    initial_error = graph.error(values)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    after = {k: from_gtsam(result.atSimilarity3(k)) for k in ids}
    T_after = np.stack([rigid(after[k]) for k in ids])
    # points move with their source keyframe: X' = T_w_h' T_w_h^-1 X
    pts = snap.points
    xyz = np.array(pts.xyz_world, float)
    for k in np.unique(pts.source_keyframe).tolist():
        sel = pts.source_keyframe == k
        move = after[k].compose(rigid_sim3(invert_transform(T[k])))
        xyz[sel] = move.apply(xyz[sel])
    return PoseGraphResult(
        kf.ids.copy(),
        T_after,
        np.array([after[k].s for k in ids]),
        pts.ids.copy(),
        xyz,
        len(edges),
        float(initial_error),
        float(graph.error(result)),
    )


def rigid(S: Sim3) -> np.ndarray:
    """The rigid pose of a camera-to-world similarity: its rotation and position."""
    T = np.eye(4)
    T[:3, :3] = S.R
    T[:3, 3] = S.t
    return T
