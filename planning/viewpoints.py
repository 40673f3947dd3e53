"""Goal viewpoints close to the structures of a map, facing them (the paper's introduction:
"it chooses viewpoints close enough to the structures in the environment").

The distance band comes from the depth limits (:mod:`vsplam.planning.limits`): with
v_max(Z) = b * F * Z / f,

    near = Z at which v_max(Z) = the robot's slow speed near obstacles (closer, the tracker
           would force the robot below its slow speed), at least robot radius + margin;
    far  = Z at which v_max(Z) = the robot's top speed (farther, the map depth no longer
           limits the motion: the view is not "close" any more), at least near + 2 cells.

A candidate is a free cell (the robot fits) whose clearance to the nearest occupied cell lies in
[near, far]; it faces that cell (heading = direction to it). It is kept when its camera sees at
least ``min_visible`` structure points (map points above the floor) with a median depth at most
``depth_factor * far``. Viewpoints are ranked by the number of structure points seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vsplam.planning.limits import RobotLimits, TrackerBudget
from vsplam.planning.map_inputs import DepthStats, MapInputs, OccupancyGrid


@dataclass(frozen=True)
class ViewpointConfig:
    """Attributes:
    spacing_m: candidates are taken on a grid of this step (metres).
    margin_m: beyond the robot radius, the least distance to the structure.
    min_visible: structure points a viewpoint must see.
    depth_factor: the median depth seen may be at most this times the band's far end
        (the camera also sees structure behind the one it faces).
    """

    spacing_m: float = 0.3
    margin_m: float = 0.1
    min_visible: int = 20
    depth_factor: float = 3.0


@dataclass(frozen=True)
class Viewpoint:
    """A goal pose (ground frame): x, y (m), theta (rad), its distance to the structure it
    faces (m) and what its camera sees."""

    x: float
    y: float
    theta: float
    distance_m: float
    depth: DepthStats

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)


def distance_band(
    budget: TrackerBudget,
    robot: RobotLimits,
    robot_radius: float,
    resolution: float,
    margin: float = 0.1,
) -> tuple[float, float]:
    """(near, far) metres from the structure, from the depth limits (see the module)."""
    per_depth = budget.rate_per_s  # v_max(Z) / Z, 1/s
    near = max(robot.v_near / per_depth, robot_radius + margin)
    far = max(robot.v_max / per_depth, near + 2 * resolution)
    return near, far


def _nearest_occupied(grid: OccupancyGrid) -> np.ndarray:
    """(H, W, 2) ground-frame xy of each cell's nearest occupied cell."""
    _, lab = cv2.distanceTransformWithLabels(
        (~grid.occupied).astype(np.uint8),
        cv2.DIST_L2,
        cv2.DIST_MASK_PRECISE,
        labelType=cv2.DIST_LABEL_PIXEL,
    )
    occ = np.argwhere(grid.occupied)  # label k is occ[k - 1] (row-major, as OpenCV numbers)
    rc = occ[lab - 1]
    return grid.cell_centres()[rc[..., 0], rc[..., 1]]


def find_viewpoints(
    inputs: MapInputs,
    budget: TrackerBudget,
    robot: RobotLimits,
    config: ViewpointConfig | None = None,
) -> tuple[Viewpoint, ...]:
    """Viewpoints of a map, best first (most structure points seen)."""
    config = config or ViewpointConfig()
    grid = inputs.grid
    if not grid.occupied.any():
        return ()
    near, far = distance_band(budget, robot, grid.robot_radius, grid.resolution, config.margin_m)
    step = max(1, round(config.spacing_m / grid.resolution))
    sub = np.zeros(grid.shape, bool)
    sub[step // 2 :: step, step // 2 :: step] = True
    cand = sub & grid.free & (grid.clearance >= near) & (grid.clearance <= far)
    centres = grid.cell_centres()
    target = _nearest_occupied(grid)
    out = []
    for r, c in np.argwhere(cand):
        x, y = centres[r, c]
        tx, ty = target[r, c]
        theta = math.atan2(ty - y, tx - x)
        d = inputs.depth((float(x), float(y), theta), structure_only=True)
        if d.count >= config.min_visible and d.median <= config.depth_factor * far:
            out.append(Viewpoint(float(x), float(y), theta, float(grid.clearance[r, c]), d))
    out.sort(key=lambda v: (-v.depth.count, v.x, v.y))
    return tuple(out)
