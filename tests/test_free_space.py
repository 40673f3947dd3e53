"""The grid's free-space rules (``FreeSpaceRule``): the seen floor with its sight-line test, the low
parts of clear sight lines, the robot's own footprint, and the footprint figures over the
extent."""

from __future__ import annotations

import numpy as np
import pytest

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.sim.world import Obstacle, World
from vsplam.planning.config import FreeSpaceRule
from vsplam.planning.footprint import footprint_errors
from vsplam.planning.map_inputs import (
    FloorViews,
    GridConfig,
    _clearance,
    camera_pose_ground,
    occupancy_grid,
)

CAMERA = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5)
CAM_XY = (0.5, 2.0)  # one camera, 0.6 m up, looking along +x, pitched down 0.3 rad
BOX = (3.0, 1.5, 3.5, 2.5)  # x0, y0, x1, y1 of a 1 m tall box
RADIUS = 0.25


def _points() -> np.ndarray:
    """Floor points every 5 cm over [0, 6] x [0, 4] outside the box, points on the box's face
    towards the camera (x = 3) from 0.2 to 1 m, and floor points wrongly placed inside the box
    (a face pixel taken for the floor lands behind the face)."""
    g = np.arange(0.025, 6.0, 0.05)
    X, Y = np.meshgrid(g, np.arange(0.025, 4.0, 0.05))
    floor = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    x0, y0, x1, y1 = BOX
    in_box = (floor[:, 0] > x0) & (floor[:, 0] < x1) & (floor[:, 1] > y0) & (floor[:, 1] < y1)
    wrong, floor = floor[in_box], floor[~in_box]
    z = np.arange(0.2, 1.01, 0.05)
    ys, zs = np.meshgrid(np.arange(y0, y1 + 1e-9, 0.05), z)
    face = np.c_[np.full(ys.size, x0 + 0.01), ys.ravel(), zs.ravel()]
    return np.concatenate([floor, face, wrong])


def _grid(free_space: FreeSpaceRule, views: bool = True):
    T = camera_pose_ground(*CAM_XY, 0.0, 0.6, 0.3)[None]
    return occupancy_grid(
        _points(),
        np.array([CAM_XY]),
        RADIUS,
        GridConfig(free_space=free_space, min_observations=1),
        views=FloorViews(T, CAMERA) if views else None,
    )


def _known(grid, x: float, y: float) -> bool:
    r, c, _ = grid.cell_of(np.array([[x, y]]))
    return bool(grid.known[r[0], c[0]])


def _free(grid, x: float, y: float) -> bool:
    r, c, _ = grid.cell_of(np.array([[x, y]]))
    return bool(grid.known[r[0], c[0]] and not (grid.occupied | grid.enclosed)[r[0], c[0]])


def test_hull_marks_the_box_inside_and_its_shadow_free():
    g = _grid(FreeSpaceRule.HULL)
    assert g.free_space == FreeSpaceRule.HULL and g.known.all() == g.extent.all()
    assert _free(g, 3.25, 2.0)  # inside the box, where the wrong floor points are
    assert _free(g, 5.0, 2.0)  # behind the box, never seen


def test_seen_floor_needs_a_clear_sight_line_inside_the_image():
    g = _grid(FreeSpaceRule.SEEN)
    assert g.free_space == FreeSpaceRule.SEEN
    assert _free(g, 2.0, 2.0)  # in front of the box, in view
    assert _free(g, 2.5, 2.9)  # to the side, in view (24 degrees off the axis)
    assert not _free(g, 3.25, 2.0)  # the wrong floor points inside the box: behind its face
    assert not _known(g, 5.0, 2.0)  # in the box's shadow: nobody saw it
    assert not _known(g, 2.0, 3.9)  # outside the image (55 degrees off the axis)
    assert not _known(g, 0.5, 0.3)  # behind the camera
    # unknown cells keep the robot away like obstacles do
    assert g.clearance_at(np.array([[5.0, 2.0]]))[0] == 0.0
    assert not g.inside_free_space(np.array([[2.5, 2.9]]), 0.7)[0]
    # without views every floor point counts, the wrong ones too
    assert _free(_grid(FreeSpaceRule.SEEN, views=False), 3.25, 2.0)


def test_visible_and_unhidden_floor_need_no_floor_points():
    """``visible``: what a camera could see of the floor, whether or not the floor had texture
    there; the box's face hides its inside and its shadow. ``unhidden``: the same without the
    image bounds."""
    P = _points()
    bare = P[P[:, 2] > 0]  # no floor points at all: only the box's face
    T = camera_pose_ground(*CAM_XY, 0.0, 0.6, 0.3)[None]
    # the ceiling over the floor's extent (above max_height: no obstacle, no floor)
    X, Y = np.meshgrid(np.arange(0.025, 6.0, 0.1), np.arange(0.025, 4.0, 0.1))
    ceiling = np.c_[X.ravel(), Y.ravel(), np.full(X.size, 3.0)]

    def grid(rule: FreeSpaceRule):
        return occupancy_grid(
            np.concatenate([bare, ceiling]),
            np.array([CAM_XY]),
            RADIUS,
            GridConfig(free_space=rule, min_observations=1),
            views=FloorViews(T, CAMERA),
        )

    g = grid(FreeSpaceRule.VISIBLE)
    assert g.free_space == FreeSpaceRule.VISIBLE
    assert _free(g, 2.0, 2.0) and _free(g, 2.5, 2.9)  # in view, in front of the box
    assert not _free(g, 3.25, 2.0)  # behind its face
    assert not _known(g, 5.0, 2.0)  # in its shadow
    assert _known(g, 5.0, 0.7)  # beside the shadow, in view
    assert not _known(g, 2.0, 3.9) and not _known(g, 0.5, 0.3)  # outside the image, behind
    assert g.clearance_at(np.array([[5.0, 2.0]]))[0] == 0.0  # unknown keeps the robot away
    assert _free(_grid(FreeSpaceRule.HULL), 5.0, 2.0)  # where the hull rule counts it free
    # unhidden: the same without the image bounds: only what the box hides is unknown
    u = grid(FreeSpaceRule.UNHIDDEN)
    assert u.free_space == FreeSpaceRule.UNHIDDEN
    assert _free(u, 2.0, 3.9) and _free(u, 0.5, 0.3) and _free(u, 5.0, 0.7)
    assert not _free(u, 3.25, 2.0) and not _known(u, 5.0, 2.0)
    # faced: unhidden and between the image's left and right edges, at any height
    f = grid(FreeSpaceRule.FACED)
    assert f.free_space == FreeSpaceRule.FACED
    assert _free(f, 1.0, 2.0) and not _known(g, 1.0, 2.0)  # just ahead, below the image
    assert _free(f, 5.0, 0.7) and _free(f, 2.5, 2.9)  # ahead, inside the horizontal view
    assert not _known(f, 2.0, 3.9) and not _known(f, 0.5, 0.3)  # beside the camera
    assert not _free(f, 3.25, 2.0) and not _known(f, 5.0, 2.0)  # what the box hides


def test_max_range_bounds_the_grid_and_what_a_view_shows():
    """Stray points of a drifting map far from every keyframe do not stretch the grid, and a
    keyframe shows floor free only within ``max_range``."""
    stray = np.array([[40.0 + 0.01 * i, -30.0, 0.5] for i in range(400)])  # 4% of the points
    T = camera_pose_ground(*CAM_XY, 0.0, 0.6, 0.3)[None]

    def grid(max_range: float | None):
        return occupancy_grid(
            np.concatenate([_points(), stray]),
            np.array([CAM_XY]),
            RADIUS,
            GridConfig(free_space=FreeSpaceRule.UNHIDDEN, min_observations=1, max_range=max_range),
            views=FloorViews(T, CAMERA),
        )

    wide, bounded, near = grid(None), grid(15.0), grid(3.0)
    assert wide.bounds()[2] > 40.0 and bounded.bounds()[2] < 7.0  # x0, y0, x1, y1
    assert bounded.shape == _grid(FreeSpaceRule.UNHIDDEN).shape
    assert (bounded.known == _grid(FreeSpaceRule.UNHIDDEN).known).all()
    assert _free(near, 2.0, 2.0) and _free(bounded, 5.0, 0.7)
    assert not _known(near, 5.0, 0.7)  # 4.7 m from the camera
    with pytest.raises(ValueError, match="max_range"):
        GridConfig(max_range=0.0)


def test_clear_sight_lines_show_the_floor_they_pass_low_over():
    # drop the floor points of x in [1.5, 2.5]: the sight lines to the floor beyond pass
    # below 0.15 m over its far part (the last quarter of a line from 0.6 m) only
    P = _points()
    gap = (P[:, 2] == 0) & (P[:, 0] > 1.5) & (P[:, 0] < 2.5)
    T = camera_pose_ground(*CAM_XY, 0.0, 0.6, 0.3)[None]
    g = occupancy_grid(
        P[~gap],
        np.array([CAM_XY]),
        RADIUS,
        GridConfig(free_space=FreeSpaceRule.SEEN),
        views=FloorViews(T, CAMERA),
    )
    # the line to the floor just in front of the box's face (x = 2.975) is below 0.15 m
    # beyond x = 2.36; over x = 1.7 it is 0.31 m up, and the lines past the box higher still
    assert _free(g, 2.45, 2.0)
    assert not _known(g, 1.7, 2.0)


def test_the_robot_footprint_is_free_where_it_stands():
    g = _grid(FreeSpaceRule.SEEN)
    start = np.array([[0.7, 2.0]])  # the driven-over disc round the camera, blind zone ahead
    assert _known(g, 0.7, 2.0) and not _known(g, 0.85, 2.0)
    assert not g.inside_free_space(start)[0]
    h = g.with_robot_at((0.7, 2.0))
    assert h.inside_free_space(start)[0]
    assert h.clearance_at(start)[0] >= RADIUS
    assert (h.known & ~g.known).sum() > 0 and not (h.occupied ^ g.occupied).any()
    # an unknown cell stays unknown: the robot cannot claim space it was never near
    assert g.with_robot_at((5.0, 2.0)) is g
    hull = _grid(FreeSpaceRule.HULL)
    assert hull.with_robot_at((0.7, 2.0)) is hull


@pytest.mark.parametrize("rule", [FreeSpaceRule.HULL, FreeSpaceRule.FACED])
def test_map_points_where_the_robot_stands_are_no_obstacle(rule):
    """An occupied cell 0.15 m from the robot (inside its radius) is cleared where the robot
    stands; one 0.5 m away stays."""
    import dataclasses

    g = _grid(rule)
    at = (0.7, 2.0)
    r, c, _ = g.cell_of(np.array([[at[0] + 0.15, at[1]], [at[0] + 0.5, at[1]]]))
    occupied = g.occupied.copy()
    occupied[r, c] = True
    g = dataclasses.replace(g, occupied=occupied)
    g = dataclasses.replace(g, clearance=_clearance(g.barrier, g.resolution))
    assert g.clearance_at(np.array([at]))[0] < RADIUS
    h = g.with_robot_at(at)
    assert not h.occupied[r[0], c[0]] and h.occupied[r[1], c[1]]
    assert h.clearance_at(np.array([at]))[0] >= RADIUS
    assert g.occupied[r[0], c[0]]  # the grid it was made from is unchanged


def test_footprint_figures_over_the_extent():
    world = World(((0.0, 0.0, 6.0, 4.0),), obstacles=(Obstacle("box", (3.25, 2.0), (0.5, 1.0)),))
    hull = footprint_errors(_grid(FreeSpaceRule.HULL), world)
    seen = footprint_errors(_grid(FreeSpaceRule.SEEN), world)
    # the same cells are compared under both rules
    assert (hull.obstacle_cells, hull.free_cells) == (seen.obstacle_cells, seen.free_cells)
    assert hull.obstacle_as_free > 0.1  # the wrong floor inside the box, the outside
    assert seen.obstacle_as_free == 0.0
    assert hull.free_as_unknown == 0.0
    assert 0.2 < seen.free_as_unknown < 0.9  # the shadow, outside the image


def test_grid_config_checks():
    with pytest.raises(ValueError, match="floor_band"):
        GridConfig(floor_band=0.2)
    with pytest.raises(ValueError, match="floor_close_cells"):
        GridConfig(floor_close_cells=-1)
    with pytest.raises(ValueError):
        GridConfig(free_space="everywhere")


def test_a_goal_beside_unseen_space_is_told_apart_from_one_at_an_obstacle():
    """With a rule whose unknown cells block, a goal too close to space no camera saw is
    not "inside an obstacle": the SLAM loop steps toward it to see that space (a goal at an
    obstacle ends its drive)."""
    from types import SimpleNamespace

    from vsplam.datasets.errors import InputError
    from vsplam.planning.plan import _check_map_pose
    from vsplam.tools.splam import _unseen_goal

    g = _grid(FreeSpaceRule.SEEN)
    mi = SimpleNamespace(grid=g, run=SimpleNamespace(path=None))
    beside, at_box = np.array([[1.2, 2.0]]), np.array([[2.9, 2.0]])
    assert g.clearance_at(beside)[0] <= RADIUS < g.obstacle_clearance_at(beside)[0]
    assert g.obstacle_clearance_at(at_box)[0] == g.clearance_at(at_box)[0] < RADIUS
    with pytest.raises(InputError, match="space the map has not seen") as unseen:
        _check_map_pose(mi, "goal", (1.2, 2.0, 0.0))  # type: ignore[arg-type]
    with pytest.raises(InputError, match="inside an obstacle of the map") as obstacle:
        _check_map_pose(mi, "goal", (2.9, 2.0, 0.0))  # type: ignore[arg-type]
    assert _unseen_goal(unseen.value.problem) and not _unseen_goal(obstacle.value.problem)
