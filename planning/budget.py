"""The tracker's pixel budget of a run, read from the run's own log.

``vsplam run`` writes its resolved frontend configuration into the output log's metadata
(``vsplam.config``), the calibration it tracked with on ``/camera/calibration`` (and the one
bundle adjustment refined on ``/slam/calibration``) and one ``/slam/tracking`` message per
frame. The budget of the map a planner uses is therefore that run's: its fine search radius,
its frame rate and its (refined) focal length. A path planned on a simulator world gets the
budget of the run that will track it (:func:`world_budget`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from vsplam.datasets.errors import InputError
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import read_camera, refined_camera
from vsplam.datasets.log.reader import LogReader
from vsplam.planning.limits import TrackerBudget


def tracking_search_radius(config_yaml: str, source: str | Path) -> float:
    """The fine search radius (px) of a resolved frontend configuration (YAML)."""
    try:
        b = float(yaml.safe_load(config_yaml)["tracking"]["fine_radius"])
    except (yaml.YAMLError, KeyError, TypeError, ValueError):
        raise InputError(source, "its configuration has no tracking.fine_radius") from None
    if not (np.isfinite(b) and b > 0):
        raise InputError(source, f"its tracking.fine_radius is not a positive number: {b}")
    return b


def budget_from_run_log(
    path: str | Path, *, fps: float | None = None, focal_px: float | None = None
) -> TrackerBudget:
    """The tracker budget of the run that wrote ``path``: b from its resolved configuration,
    F from the times of its tracked frames, f from the refined calibration when the run has one,
    else the one it tracked with. ``fps`` and ``focal_px`` override the log's values."""
    with LogReader(path) as reader:
        meta = reader.metadata.get(topics.METADATA_CONFIG, {})
        if "yaml" not in meta:
            raise InputError(path, "no resolved configuration (vsplam.config): not a run output")
        b = tracking_search_radius(meta["yaml"], path)
        if focal_px is None:
            focal_px = (refined_camera(reader) or read_camera(reader)).fx
        if fps is None:
            t = np.array(
                [m.log_time_ns for m in reader.messages([topics.SLAM_TRACKING], decode=False)]
            )
            if len(t) < 2 or t[-1] <= t[0]:
                raise InputError(path, "fewer than two tracked frames: the frame rate is unknown")
            fps = (len(t) - 1) * 1e9 / float(t[-1] - t[0])
    return TrackerBudget(b, float(fps), float(focal_px))


def world_budget(
    *, fps: float, pixels_per_frame: float, focal_px: float | None = None
) -> TrackerBudget:
    """The budget of a path planned on a simulator world: the fine search radius
    ``pixels_per_frame`` of the tracker that will track the rendered path (its
    ``TrackingConfig.fine_radius``), at ``fps``, with the simulator's camera unless
    ``focal_px``."""
    from vsplam.datasets.sim.simulate import DEFAULT_CAMERA

    return TrackerBudget(pixels_per_frame, fps, DEFAULT_CAMERA.fx if focal_px is None else focal_px)
