"""The planner on the dense planar map: dense points join the grid, the segment check, the
grid against a world's true footprint, and ``vsplam bench dense``."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from vsplam.datasets.errors import InputError
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
from vsplam.datasets.planes import DenseMap, PlaneSegment, plane_frame
from vsplam.datasets.sim.simulate import DEFAULT_CAMERA
from vsplam.datasets.sim.world import Obstacle, World
from vsplam.datasets.trajectory import Trajectory
from vsplam.planning.footprint import footprint_errors
from vsplam.planning.map_inputs import (
    OccupancyGrid,
    RunMap,
    camera_pose_ground,
    map_inputs,
)

WALL_X = 4.0  # a wall x = 4 m, y in [-1.5, 1.5], up to 2 m; cameras on a line at x = 0..1


def _run() -> RunMap:
    """A map whose frame is the world frame (ground truth = the keyframes, floor at z = 0):
    a floor and a wall x = 4 with sparse points that leave gaps (every other 0.6 m of the
    wall has points), each point seen by 3 keyframes."""
    K = 6
    xs = np.linspace(0.0, 1.0, K)
    T = np.stack([camera_pose_ground(x, 0.05 * (k % 2), 0.0, 0.6, 0.1) for k, x in enumerate(xs)])
    t = np.arange(K, dtype=np.int64) * 10**8
    kf = Keyframes(np.arange(K, dtype=np.int64), t, T, np.zeros(K, np.int64))
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(0, 3.5, 300), rng.uniform(-1.5, 1.5, 300), np.zeros(300)]
    ys = rng.uniform(-1.5, 1.5, 400)
    ys = ys[(np.floor((ys + 1.5) / 0.6) % 2) == 0]  # gaps: y in [-0.9, -0.3), [0.3, 0.9)
    wall = np.c_[np.full(len(ys), WALL_X), ys, rng.uniform(0.2, 1.9, len(ys))]
    P = np.concatenate([floor, wall])
    n = len(P)
    ids = np.arange(n, dtype=np.int64)
    pts = MapPoints(ids, P, np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros((n, 2)))
    obs_p = np.repeat(ids, 3)
    obs_k = np.tile(np.arange(3, dtype=np.int64), n)
    obs = Observations(obs_p, obs_k, np.zeros((3 * n, 2)), np.zeros(3 * n, np.int64))
    snap = MapSnapshot(int(t[-1]), DEFAULT_CAMERA, kf, pts, obs)
    return RunMap(Path("run.mcap"), snap, 0, Trajectory(t, T), Path("sim.mcap"), True)


def _wall_dense(segment: int = 0, cell: float = 0.015) -> DenseMap:
    """The wall x = 4 as a dense planar map: a raster of 1.5 cm cells over y in [-1.5, 1.5],
    z in [0, 2]."""
    normal = np.array([-1.0, 0.0, 0.0])  # towards the cameras
    origin, axes = plane_frame(normal, np.array([WALL_X, 0.0, 1.0]))
    square = np.array([[-1.5, -1.0], [1.5, -1.0], [1.5, 1.0], [-1.5, 1.0]])
    plane = PlaneSegment(
        0, normal, WALL_X, origin, axes, (square,), np.zeros(0, np.int64), np.zeros(0, np.int64)
    )
    y, z = np.meshgrid(np.arange(-1.5, 1.5, cell) + cell / 2, np.arange(0, 2, cell) + cell / 2)
    pts = np.c_[np.full(y.size, WALL_X), y.ravel(), z.ravel()]
    return DenseMap(
        segment,
        (plane,),
        points=pts,
        colors=np.zeros((len(pts), 3), np.uint8),
        point_plane=np.zeros(len(pts), np.int64),
        metres_per_unit=1.0,
    )


def _wall_column_blocked(grid: OccupancyGrid, ys: np.ndarray) -> np.ndarray:
    # just short of the wall: its points, at x = 4 up to rounding, fall in that cell when a
    # cell boundary is at x = 4
    r, c, inside = grid.cell_of(np.c_[np.full(len(ys), WALL_X - 1e-3), ys])
    assert inside.all()
    return (grid.occupied | grid.enclosed)[r, c]


def test_dense_points_close_the_gaps_in_a_wall():
    run = _run()
    ys = np.array([-0.6, 0.6])  # inside the gaps
    plain = map_inputs(run, 0.2)
    assert plain.ground.method == "ground_truth"
    assert plain.dense_points == 0
    assert not _wall_column_blocked(plain.grid, ys).any()
    dense = map_inputs(run, 0.2, dense=_wall_dense())
    assert _wall_column_blocked(dense.grid, ys).all()
    # thinned: about one point per 5 cm voxel of the wall, not one per 1.5 cm cell
    assert 0 < dense.dense_points < 0.2 * len(_wall_dense().points)
    assert len(dense.points) == len(plain.points) + dense.dense_points
    # the depth query sees the wall where the sparse points have a gap
    looking_at_gap = (1.0, 0.6, 0.0)
    assert dense.depth(looking_at_gap).count > plain.depth(looking_at_gap).count


def test_without_a_dense_map_nothing_changes():
    run = _run()
    a, b = map_inputs(run, 0.2), map_inputs(run, 0.2, dense=None)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.grid.occupied, b.grid.occupied)
    np.testing.assert_array_equal(a.grid.clearance, b.grid.clearance)


def test_dense_map_of_another_segment_is_refused():
    with pytest.raises(InputError, match="segment 3"):
        map_inputs(_run(), 0.2, dense=_wall_dense(segment=3))


def _grid(occupied: np.ndarray, origin=(0.0, 0.0), res=1.0) -> OccupancyGrid:
    h, w = occupied.shape
    return OccupancyGrid(
        np.asarray(origin, float),
        res,
        occupied.astype(np.int32) * 2,
        occupied,
        np.ones((h, w), bool),
        np.zeros((h, w), bool),
        np.ones((h, w), np.float32),
        0.1,
    )


def test_footprint_errors_known_answer():
    # a 6 x 4 m room, a 2 x 2 m box on cells (2..3, 1..2); the grid covers x, y in [-1, 7) x
    # [-1, 5): a ring of true obstacle cells round the room, 1 m cells aligned with the walls
    world = World(((0.0, 0.0, 6.0, 4.0),), obstacles=(Obstacle("box", (3.0, 2.0), (2.0, 2.0)),))
    occ = np.zeros((6, 8), bool)  # rows: y = -1..4, cols: x = -1..6
    occ[0, :] = occ[-1, :] = True  # walls y < 0 and y > 4
    occ[:, 0] = True  # wall x < 0; the wall x > 6 (column 7) is missing: 6 cells free
    occ[2, 3] = True  # one of the box's 4 cells
    occ[2, 2] = True  # a free cell marked occupied
    e = footprint_errors(_grid(occ, (-1.0, -1.0)), world)
    assert e.mixed_cells == 0
    assert e.obstacle_cells == 6 * 8 - 6 * 4 + 4  # the ring and the box
    assert e.free_cells == 6 * 4 - 4
    assert e.obstacle_as_free == pytest.approx(
        (4 + 3) / 28
    )  # column 7 inside the ring, 3 box cells
    assert e.free_as_obstacle == pytest.approx(1 / 20)
    # every box cell is on its outline, so are the ring's cells next to the room
    assert e.outline_cells == 4 + 2 * 6 + 2 * 4
    # a shifted grid: the walls cross cells, which are left out
    assert footprint_errors(_grid(occ, (-1.5, -1.5)), world).mixed_cells > 0


@pytest.mark.slow
def test_bench_dense_one_room(tmp_path):
    out = subprocess.run(
        ["vsplam", "bench", "dense", "--rooms", "1", "--duration", "6"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    assert "bench dense: 1 random rooms" in out.stdout
    assert "with the dense planes" in out.stdout


def test_plan_on_the_seen_floor_refuses_an_unseen_goal():
    from vsplam.frontend.config import TrackingConfig
    from vsplam.planning.budget import world_budget
    from vsplam.planning.config import FreeSpaceRule
    from vsplam.planning.plan import PlanLimits, plan

    mi = map_inputs(_run(), 0.2, dense=_wall_dense())
    assert mi.grid.free_space == FreeSpaceRule.SEEN  # auto: seen with a dense map
    goal = (0.5, 1.4, 0.0)  # beside the cameras, which look along +x: in no image
    r, c, _ = mi.grid.cell_of(np.array([goal[:2]]))
    assert mi.grid.region[r[0], c[0]] and not mi.grid.known[r[0], c[0]]
    budget = world_budget(fps=30.0, pixels_per_frame=TrackingConfig().fine_radius)
    with pytest.raises(InputError, match="no keyframe saw the floor there"):
        plan(mi, (1.0, 0.0, 0.0), goal, PlanLimits(budget))


def test_structure_follows_the_grid_config():
    from vsplam.planning.map_inputs import GridConfig

    high = map_inputs(_run(), 0.2, config=GridConfig(min_height=0.5))
    assert high.config.min_height == 0.5
    assert len(high.structure) and (high.structure[:, 2] >= 0.5).all()
    low = map_inputs(_run(), 0.2)
    assert len(low.structure) > len(high.structure)
