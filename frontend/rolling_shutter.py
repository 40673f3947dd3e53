"""First-order rolling-shutter model: image rows are read one after another, so a point
seen in row v was imaged later than one in the row above, by ``readout * (v - v_mid) / H``
of the frame interval (``readout``: fraction of the frame interval that reading all H rows
takes; 0 is a global shutter; v_mid = (H - 1) / 2, the row the frame's pose belongs to).

With the camera moving at a constant per-frame twist over the frame, a point's raw image
position is its global-shutter position (at the frame's pose) plus that time offset times
its per-frame image motion ("flow"). The frontend searches at raw positions (where the
corners are) and hands the global-shutter positions to everything geometric (pose,
triangulation, bundle adjustment), which then keep their global-shutter models.

All pixels are level-0 pixels; twists are (6,) [rotation vector, translation] with
``T_cw(next frame) = exp(twist) @ T_cw`` (see :mod:`vsplam.frontend.motion`).
"""

from __future__ import annotations

import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.frontend import motion
from vsplam.frontend.geometry import project_points


def image_flow(
    camera: CameraModel,
    T_cw: np.ndarray,
    twist: np.ndarray,
    X: np.ndarray,
    uv: np.ndarray | None = None,
) -> np.ndarray:
    """Per-frame image motion (N, 2) of world points X (N, 3) seen from T_cw (world->cam)
    while the camera moves by ``twist`` per frame; 0 where a point does not project.
    ``uv``: the points' projections in T_cw, when the caller has them already."""
    if len(X) == 0 or not np.any(twist):
        return np.zeros((len(X), 2))
    a = project_points(camera, T_cw, X)[0] if uv is None else uv
    b, _ = project_points(camera, motion.apply(twist, T_cw), X)
    return np.nan_to_num(b - a, nan=0.0)


def row_offset(camera: CameraModel, v: np.ndarray, readout: float) -> np.ndarray:
    """Imaging time (N,) of rows v relative to the frame's pose, in frame intervals."""
    return readout * (np.asarray(v, float) - 0.5 * (camera.height - 1)) / camera.height


def to_global(
    camera: CameraModel, uv_raw: np.ndarray, flow: np.ndarray, readout: float
) -> np.ndarray:
    """Global-shutter positions (N, 2) of raw image positions uv_raw (N, 2) with flow (N, 2)."""
    if readout == 0.0 or len(uv_raw) == 0:
        return uv_raw
    return uv_raw - row_offset(camera, uv_raw[:, 1], readout)[:, None] * flow


def to_raw(camera: CameraModel, uv: np.ndarray, flow: np.ndarray, readout: float) -> np.ndarray:
    """Raw image positions (N, 2) of global-shutter positions uv (N, 2): the inverse of
    :func:`to_global` (exact for the linear row-time model)."""
    if readout == 0.0 or len(uv) == 0:
        return uv
    h, mid = camera.height, 0.5 * (camera.height - 1)
    # v_raw = v + readout (v_raw - mid) / h * flow_v, solved for v_raw
    denom = 1.0 - readout * flow[:, 1] / h
    v_raw = (uv[:, 1] - readout * mid / h * flow[:, 1]) / np.where(np.abs(denom) > 1e-3, denom, 1.0)
    s = row_offset(camera, v_raw, readout)
    return np.stack([uv[:, 0] + s * flow[:, 0], v_raw], axis=1)
