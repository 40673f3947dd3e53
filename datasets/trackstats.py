"""The paper's feature-track statistics (Table I) from a run's tracking outputs.

- Q1: fraction of the attempted map points found, averaged over tracked frames;
- Q2: frames per feature track: for every map point, the number of frames it was found in,
  averaged over points;
- Q3: image distance (pixels) a point travels over its track: the sum of its displacements
  between successive frames it was found in, averaged over points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrackStats:
    q1: float
    q2: float
    q3: float
    frames: int
    tracked_frames: int
    points: int
    track_lengths: np.ndarray  # (points,) frames per track
    track_distances: np.ndarray  # (points,) pixels per track


def track_stats(
    found: np.ndarray,
    attempted: np.ndarray,
    tracked: np.ndarray,
    frame_point_ids: list[np.ndarray],
    frame_uv: list[np.ndarray],
) -> TrackStats:
    """Q1-Q3 from per-frame counts and the found points of every frame.

    Args:
        found, attempted: (F,) per-frame counts. tracked: (F,) bool, frames with a pose.
        frame_point_ids: per frame, the ids of the map points found; frame_uv: their pixels.
    """
    found, attempted, tracked = (np.asarray(x) for x in (found, attempted, tracked))
    for k, (p, u) in enumerate(zip(frame_point_ids, frame_uv, strict=True)):
        if len(p) != len(u):
            raise ValueError(f"frame {k}: {len(p)} point ids but {len(u)} pixels")
    use = tracked & (attempted > 0)
    q1 = float(np.mean(found[use] / attempted[use])) if use.any() else 0.0
    ids = np.concatenate(frame_point_ids) if frame_point_ids else np.zeros(0, np.int64)
    if len(ids) == 0:
        return TrackStats(q1, 0.0, 0.0, len(found), int(tracked.sum()), 0, np.zeros(0), np.zeros(0))
    uv = np.concatenate(frame_uv)
    frame = np.concatenate([np.full(len(p), k) for k, p in enumerate(frame_point_ids)])
    order = np.lexsort((frame, ids))
    ids, uv = ids[order], uv[order]
    uniq, start, counts = np.unique(ids, return_index=True, return_counts=True)
    step = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    same = ids[1:] == ids[:-1]
    step = np.where(same, step, 0.0)
    cum = np.concatenate([[0.0], np.cumsum(step)])
    dist = cum[start + counts - 1] - cum[start]
    return TrackStats(
        q1,
        float(counts.mean()),
        float(dist.mean()),
        len(found),
        int(tracked.sum()),
        len(uniq),
        counts,
        dist,
    )
