"""How well an obstacle grid matches a simulator world's true 2D footprint.

The truth is rasterised at the grid's cells over its *extent* (``OccupancyGrid.region``, the
convex hull of the map, the same for a grid with and without a dense map): a cell is a true
obstacle when ``World.inside_free_space`` (margin 0) is False at its centre (outside the
rooms, or inside an obstacle's footprint), and truly free otherwise. A cell that a true
boundary (a wall or an obstacle's side) crosses is *mixed*: ``subsamples`` x ``subsamples``
points spread over the cell disagree. Mixed cells are left out: the grid cannot be right or
wrong about them at its resolution.

The grid marks a cell as blocked when it is occupied or enclosed (``OccupancyGrid.occupied |
OccupancyGrid.enclosed``, before inflation by the robot radius), as free when it is known and
not blocked, and leaves the rest of the extent unknown (the planner does not go there; with
``FreeSpaceRule.HULL`` nothing in the extent is unknown). The figures:

- ``obstacle_as_free``: the share of true obstacle cells the grid marks free (dangerous:
  the planner may drive there);
- ``free_as_obstacle``: the share of truly free cells the grid blocks (wasteful);
- ``free_as_unknown``: the share of truly free cells the grid leaves unknown (the planner
  cannot use them either);
- ``outline_as_free``: the share of the true obstacle cells on an obstacle's outline (next
  to a free or mixed cell) the grid marks free. The inside of a box or pillar is never seen,
  and the grid blocks it only when the box's outline is closed (``enclosed``): an outline
  cell marked free is a gap the robot could drive through, an inside cell behind a closed
  outline is not.

The grid's ground frame must be the world frame (``ground_to_world``, a 3x3 homogeneous 2D
transform, maps one to the other; identity when the map's scale and frame came from a
simulator's ground truth: ``GroundFrame.method == "ground_truth"`` with
``RunMap.gt_world_is_floor``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vsplam.datasets.sim.world import World
from vsplam.planning.map_inputs import OccupancyGrid


@dataclass(frozen=True)
class FootprintErrors:
    """Grid cells against the true footprint (see the module's docstring).

    Attributes:
        obstacle_as_free: share of true obstacle cells (known, not mixed) marked free.
        free_as_obstacle: share of truly free cells (in the extent, not mixed) marked blocked.
        outline_as_free: share of the true obstacle cells on the outline (a 4-neighbour is
            free or mixed) marked free: the cells that keep the robot out of an obstacle.
        free_as_unknown: share of truly free cells (in the extent, not mixed) left unknown.
        obstacle_cells, free_cells, outline_cells: how many cells of each kind were compared.
        mixed_cells: cells of the extent a true boundary crosses (left out).
    """

    obstacle_as_free: float
    free_as_obstacle: float
    outline_as_free: float
    free_as_unknown: float
    obstacle_cells: int
    free_cells: int
    outline_cells: int
    mixed_cells: int


def footprint_errors(
    grid: OccupancyGrid,
    world: World,
    ground_to_world: np.ndarray | None = None,
    subsamples: int = 3,
) -> FootprintErrors:
    """The grid's errors against ``world``'s footprint over its extent. A share is nan
    when there is no cell of its kind."""
    T = np.eye(3) if ground_to_world is None else np.asarray(ground_to_world, float)
    h, w = grid.shape
    rows, cols = (a.ravel() for a in np.indices((h, w)))
    n = max(int(subsamples), 1)
    offs = (np.arange(n) + 0.5) / n  # sub-sample positions inside a cell, fractions
    ox, oy = np.meshgrid(offs, offs)
    res = grid.resolution
    x = grid.origin[0] + (cols[:, None] + ox.ravel()[None, :]) * res  # (H*W, n*n)
    y = grid.origin[1] + (rows[:, None] + oy.ravel()[None, :]) * res
    xy = np.c_[x.ravel(), y.ravel()]
    xy = xy @ T[:2, :2].T + T[:2, 2]
    free_sub = world.inside_free_space(xy, 0.0).reshape(h * w, n * n)
    free = free_sub.all(axis=1).reshape(h, w)
    obst = (~free_sub.any(axis=1)).reshape(h, w)
    mixed = ~(free | obst)
    # obstacle cells next to (4-neighbours) free or mixed ones: the outline that keeps the robot out
    near = cv2.dilate(
        (~obst).astype(np.uint8), np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
    )
    outline = obst & near.astype(bool)
    region = grid.region
    blocked = grid.occupied | grid.enclosed
    marked_free = grid.known & ~blocked
    obst, free, outline = obst & region, free & region, outline & region

    def share(kind: np.ndarray, wrong: np.ndarray) -> float:
        total = int(kind.sum())
        return float((kind & wrong).sum() / total) if total else float("nan")

    return FootprintErrors(
        share(obst, marked_free),
        share(free, blocked),
        share(outline, marked_free),
        share(free, ~grid.known),
        int(obst.sum()),
        int(free.sum()),
        int(outline.sum()),
        int((mixed & region).sum()),
    )
