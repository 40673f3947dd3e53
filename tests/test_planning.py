"""Planning: limits from depth (checked in the simulator), the path NLP, time scaling, CLI."""

from __future__ import annotations

import itertools
import math
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from vsplam.datasets.sim.render import Renderer
from vsplam.datasets.sim.robot import Mount
from vsplam.datasets.sim.simulate import DEFAULT_CAMERA
from vsplam.datasets.sim.world import World, demo_world
from vsplam.planning.flatness import (
    IterationBudget,
    Obstacle2D,
    PathConfig,
    _qp_initial_guess,
    evaluate,
    plan_path,
)
from vsplam.planning.limits import (
    RobotLimits,
    TrackerBudget,
    curvature_bound,
    omega_max,
    v_max_from_depth,
)
from vsplam.planning.timescale import time_scale
from vsplam.planning.world_inputs import median_depth, obstacle_circles


def test_limit_formulas() -> None:
    b = TrackerBudget(10.0, 30.0, 500.0)
    robot = RobotLimits(v_max=10.0, v_near=10.0, omega_max=10.0)
    assert v_max_from_depth(np.array([2.0]), b, robot)[0] == pytest.approx(10 * 30 * 2 / 500)
    assert omega_max(b, robot) == pytest.approx(0.6)
    assert curvature_bound(2.0, b, robot) == pytest.approx(0.5)  # 1 / Z
    clipped = v_max_from_depth(np.array([5.0, 5.0]), b, RobotLimits(), np.array([2.0, 0.3]))
    assert clipped.tolist() == [0.4, 0.2]


def test_a_motion_at_the_limit_moves_features_by_the_budget() -> None:
    """In the simulator, a sideways motion at v_max(Z) for one frame moves the image of a wall
    at depth Z by about b pixels (and a rotation at omega_max too)."""
    world = World(((0.0, -5.0, 3.0, 5.0),), 3.0, False, seed=4)
    b = TrackerBudget(8.0, 30.0, DEFAULT_CAMERA.fx)
    robot = RobotLimits(v_max=10.0, omega_max=10.0)
    r = Renderer(world, DEFAULT_CAMERA)
    mount = Mount(height=1.5, pitch=0.0, forward=0.0)
    from vsplam.datasets.sim.robot import RobotPath

    Z = 3.0 - 0.5
    v = v_max_from_depth(np.array([Z]), b, robot)[0]
    w = omega_max(b, robot)
    for path in (
        RobotPath(
            np.array([0, 1]), np.array([[0.5, 0.0], [0.5, v / b.fps]]), np.zeros(2)
        ),  # sideways
        RobotPath(
            np.array([0, 1]), np.array([[0.5, 0.0], [0.5, 0.0]]), np.array([0.0, w / b.fps])
        ),  # turn
    ):
        T = path.camera_trajectory(mount).T_world_cam
        a, c = r.render(T[0]).image, r.render(T[1]).image
        p0 = cv2.goodFeaturesToTrack(a, 300, 0.01, 8)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(a, c, p0, None)
        flow = np.linalg.norm((p1 - p0).reshape(-1, 2)[st.ravel() == 1], axis=1)
        assert np.median(flow) == pytest.approx(b.pixels_per_frame, rel=0.1)


CASES = [
    ((0, 0, 0.3), (5, 2, 0.0), 0.6),
    ((0, 0, 0.0), (4, 3, 1.2), 0.5),
    ((2, 1, 1.0), (7, 3, -0.5), 1.0),
]


@pytest.mark.parametrize(("start", "goal", "phi"), CASES)
def test_path_meets_boundary_conditions_and_the_heading_rate_bound(start, goal, phi) -> None:
    path = plan_path(start, goal, phi)
    assert path.success, path.message
    s = path.sample(2000)
    assert (s["x"][0], s["y"][0]) == pytest.approx(start[:2], abs=1e-9)
    assert s["theta"][0] == pytest.approx(start[2], abs=1e-6)
    assert math.hypot(s["x"][-1] - goal[0], s["y"][-1] - goal[1]) < 0.02
    assert math.remainder(s["theta"][-1] - goal[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-5)
    # Between the collocation points (7) can be exceeded slightly (the paper saw it too): a
    # piece that exceeds it on the dense grid is re-solved with a margin; the target is 1%.
    assert path.max_violation <= 0.01, (
        f"(7) violated by {100 * path.max_violation:.2f}% of phi on the dense grid"
    )
    dense = np.abs(s["kappa"]).max()
    assert dense <= phi * 1.01


# Headings far off the start-goal line (hard for heuristic waypoints): facing away from the
# goal, arriving from behind, a turn-around in place.
HARD = [
    ((0, 0, math.pi), (3, 0, 0.0), 1.5),
    ((0, 0, 2.0), (3, 1, -2.5), 1.5),
    ((1, 1, -1.6), (4, 1.5, 1.6), 1.2),
    ((0, 0, 0.0), (2.5, 0, math.pi), 1.5),
]


@pytest.mark.parametrize(("start", "goal", "phi"), HARD)
def test_far_off_headings_split_along_a_dubins_path(start, goal, phi) -> None:
    path = plan_path(start, goal, phi)
    assert path.success, path.message
    assert len(path.segments) >= 2  # a tan(theta) piece cannot turn more than the cone
    assert path.max_violation <= 0.01
    s = path.sample(2000)
    assert (s["x"][0], s["y"][0]) == pytest.approx(start[:2], abs=1e-9)
    assert math.remainder(s["theta"][0] - start[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
    assert math.hypot(s["x"][-1] - goal[0], s["y"][-1] - goal[1]) < 0.02
    assert math.remainder(s["theta"][-1] - goal[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-5)
    for a, b in itertools.pairwise(path.segments):
        ea, eb = evaluate(a, np.array([1.0])), evaluate(b, np.array([0.0]))
        # continuous position, heading and heading rate (curvature) at the junctions
        assert (ea["x"][0], ea["y"][0]) == pytest.approx((eb["x"][0], eb["y"][0]), abs=1e-6)
        assert math.remainder(ea["theta"][0] - eb["theta"][0], 2 * math.pi) == pytest.approx(
            0.0, abs=1e-6
        )
        assert ea["kappa"][0] == pytest.approx(eb["kappa"][0], abs=1e-4 * phi)
        # each piece stays far from the tan(theta) singularity of its own frame
        q = np.linspace(0, 1, 200)
        assert np.all(np.abs(np.polynomial.polynomial.polyval(q, a.b)) < math.tan(math.radians(85)))


def test_path_stays_in_the_free_space_it_is_given() -> None:
    """A free-space test forbidding y < -0.2: the skeleton and the pieces keep to y >= -0.2
    (the unconstrained shortest forward path to a goal behind the start dips below)."""

    def free(xy: np.ndarray) -> np.ndarray:
        return xy[:, 1] >= -0.2

    start, goal, phi = (0.0, 0.0, 0.0), (1.0, 0.5, math.pi), 1.2
    unconstrained = plan_path(start, goal, phi, reverse=False)
    assert unconstrained.success
    assert unconstrained.sample()["y"].min() < -0.2  # the test is not vacuous
    path = plan_path(start, goal, phi, PathConfig(), (), free, reverse=False)
    assert path.success, path.message
    assert path.sample()["y"].min() >= -0.2
    assert path.max_violation <= 0.01


def test_plans_spend_a_shared_iteration_budget_and_stop_when_it_is_spent() -> None:
    """A plan spends the IPOPT iterations it uses from a shared budget; a hopeless query (a
    forward-only U-turn between three circles) given a small budget stops after one chain,
    where it would otherwise go on through the other chains."""
    easy = IterationBudget(10**6)
    path = plan_path((0.0, 0.0, 0.0), (2.0, 0.5, 0.3), 1.0, shared=easy)
    assert path.success and 10**6 - easy.remaining == path.iterations > 0
    walls = (Obstacle2D(1.0, 0.8, 0.3), Obstacle2D(1.0, -0.8, 0.3), Obstacle2D(1.8, 0.0, 0.3))
    cfg = PathConfig(max_total_iterations=800)
    spent = {}
    for n in (10**6, 100):
        shared = IterationBudget(n)
        path = plan_path(
            (0.0, 0.0, 0.0), (1.0, 0.0, math.pi), 1.5, cfg, walls, reverse=False, shared=shared
        )
        assert not path.success
        spent[n] = n - shared.remaining
    assert spent[100] >= 100  # the chain it started is finished
    assert spent[100] < 0.6 * spent[10**6]
    # a capped share spends from the budget it was cut from
    outer = IterationBudget(1000)
    inner = outer.capped(300)
    inner.spend(120)
    assert (inner.remaining, outer.remaining) == (180, 880)
    assert outer.capped(None).remaining == 880 and outer.capped(5000).remaining == 880


def test_qp_warm_start_satisfies_its_constraints() -> None:
    qk = np.linspace(0, 1, 20)
    b = _qp_initial_guess(0.1, -0.4, 0.0, 0.8, 5.0, qk)
    z = np.polynomial.polynomial.polyval(qk, b)
    assert z[0] == pytest.approx(0.1, abs=1e-6)
    bound = np.tan(np.minimum(0.8 * 5.0 * np.diff(qk), 1.2))
    assert np.all(np.abs(np.diff(z)) <= bound + 1e-6)


def test_chebyshev_rows_match_the_monomial_polynomials() -> None:
    """The NLP's variables are Chebyshev coefficients: at any q, its basis rows give the
    same x, x', zeta, zeta' and y (eq. 4) as the monomial coefficients they map to
    (coefficients decaying with the degree, as a smooth path's do: T_12's monomial
    coefficients reach 2e8, and the monomials' round-off with them)."""
    from vsplam.planning.flatness import DEG_X, DEG_ZETA, PathSegment, _chebyshev, _rows

    rng = np.random.default_rng(3)
    cx = rng.normal(size=DEG_X + 1) * 0.3 ** np.arange(DEG_X + 1)
    cz = rng.normal(size=DEG_ZETA + 1) * 0.3 ** np.arange(DEG_ZETA + 1)
    a, b = _chebyshev(DEG_X)[1] @ cx, _chebyshev(DEG_ZETA)[1] @ cz
    seg = PathSegment(a, b, np.zeros(2), 0.0, 1.0)
    P = np.polynomial.polynomial
    for q in (0.0, 0.3, 1.0):
        px, dpx, pz, dpz, M = _rows(q)
        ev = evaluate(seg, np.array([q]))
        assert px @ cx == pytest.approx(P.polyval(q, a), abs=1e-9)
        assert dpx @ cx == pytest.approx(P.polyval(q, P.polyder(a)), abs=1e-9)
        assert pz @ cz == pytest.approx(P.polyval(q, b), abs=1e-9)
        assert dpz @ cz == pytest.approx(P.polyval(q, P.polyder(b)), abs=1e-9)
        assert cx @ M @ cz == pytest.approx(ev["y"][0], abs=1e-9)


def test_dubins_fit_guess_meets_the_boundary_conditions_and_follows_the_skeleton() -> None:
    """The second warm start: x(q), zeta(q) fitted to a Dubins piece, in the piece frame."""
    from vsplam.planning.dubins import dubins_paths
    from vsplam.planning.flatness import PathSegment, _dubins_fit_guess, split_dubins

    dub = dubins_paths((0.0, 0.0, 0.3), (3.0, 1.0, -0.4), 1.5)[0]
    cuts = split_dubins(dub, 60.0)
    s0, s1 = cuts[0], cuts[1]
    p = dub.sample(np.array([s0, s1]))
    length = math.hypot(p["x"][1] - p["x"][0], p["y"][1] - p["y"][0])
    alpha = math.atan2(p["y"][1] - p["y"][0], p["x"][1] - p["x"][0])
    t0, tf = math.tan(p["theta"][0] - alpha), math.tan(p["theta"][1] - alpha)
    a, b = _dubins_fit_guess(
        dub, s0, s1, (p["x"][0], p["y"][0]), alpha, length, t0, tf, 0.0, 1.0, 0.0
    )
    poly = np.polynomial.polynomial
    assert poly.polyval(0.0, b) == pytest.approx(t0)
    assert poly.polyval(1.0, b) == pytest.approx(tf)
    assert poly.polyval(0.0, poly.polyder(b)) == pytest.approx(0.0, abs=1e-9)
    assert poly.polyval(0.0, a) == pytest.approx(0.0, abs=1e-9)
    assert poly.polyval(0.0, poly.polyder(a)) == pytest.approx(1.0)
    ev = evaluate(
        PathSegment(a * length, b, np.array([p["x"][0], p["y"][0]]), alpha, length),
        np.linspace(0, 1, 50),
    )
    assert math.hypot(ev["x"][-1] - p["x"][1], ev["y"][-1] - p["y"][1]) < 1e-6  # x(1), y(1)
    ref = dub.sample(np.linspace(s0, s1, 400))
    gap = np.min(np.hypot(ev["x"][:, None] - ref["x"], ev["y"][:, None] - ref["y"]), axis=1)
    assert gap.max() < 0.05 * length


def test_path_keeps_clear_of_an_obstacle() -> None:
    ob = Obstacle2D(3.0, 0.1, 0.5)
    path = plan_path((0, 0, 0), (6, 0, 0), 0.6, PathConfig(), (ob,))
    assert path.success
    s = path.sample()
    assert np.min(np.hypot(s["x"] - ob.x, s["y"] - ob.y)) > ob.r


def test_a_goal_within_the_clearance_of_a_circle_is_reached() -> None:
    """The goal 3 cm outside a circle, less than ``clearance_m``: near it the path keeps
    half of those 3 cm (a clearance of ``clearance_m`` would exclude the goal itself)."""
    from vsplam.planning.flatness import end_clearance

    ob = Obstacle2D(1.3, 0.6, 0.64)  # the goal (1, 0) is 0.67 m from the centre
    config = PathConfig()
    half = 0.5 * (math.hypot(0.3, 0.6) - ob.r)
    assert end_clearance(ob, (0, 0, 0), (1, 0, 0), config.clearance_m) == pytest.approx(half)
    assert end_clearance(ob, (0, 0, 0), (0.5, 0, 0), config.clearance_m) == config.clearance_m
    assert end_clearance(ob, (0, 0, 0), (1.3, 0.5, 0), config.clearance_m) == 0.0  # inside
    path = plan_path((0, 0, 0), (1, 0, 0), 1.5, config, (ob,))
    assert path.success, path.message
    assert path.max_violation <= config.max_violation
    s = path.sample()
    assert np.min(np.hypot(s["x"] - ob.x, s["y"] - ob.y)) > ob.r
    assert math.hypot(s["x"][-1] - 1.0, s["y"][-1]) <= config.goal_tolerance_m


DEMO_START = (2.0, 2.0, 0.0)
# Short drives from DEMO_START in the demo world, as `vsplam plan demo` asks for them (phi
# 1.5 rad/m there). Straight ahead the box at (3.3, 2.6) is beside the line: the goal
# (3, 2) lies 3 cm outside its circle (inflated by the robot radius), and a robot driving
# straight on to (4, 2) would clip its corner, so that path swerves a little. Around them:
# lateral offsets, heading changes, a goal behind the start.
STRAIGHT_DRIVES = [(3.0, 2.0, 0.0), (4.0, 2.0, 0.0)]
NEAR_DRIVES = [
    (3.0, 1.95, 0.0),
    (3.0, 1.9, 0.0),
    (3.0, 2.0, 0.3),
    (3.0, 2.0, -0.3),
    (3.5, 1.9, 0.0),
    (4.0, 1.9, 0.0),
    (2.5, 2.0, 0.2),
    (2.5, 2.1, 0.0),
    (1.5, 2.0, 0.0),
]


def _plan_in_demo_world(goal: tuple[float, float, float]):
    """plan_path as ``vsplam plan demo`` calls it: the obstacle circles and the free space
    at the robot radius (0.25 m)."""
    world = demo_world()

    def free(xy: np.ndarray) -> np.ndarray:
        return world.inside_free_space(xy, 0.25)

    path = plan_path(DEMO_START, goal, 1.5, PathConfig(), obstacle_circles(world, 0.25), free)
    return path, free


def _pose_id(pose: tuple[float, float, float]) -> str:
    return ",".join(f"{v:g}" for v in pose)


@pytest.mark.parametrize("goal", STRAIGHT_DRIVES + NEAR_DRIVES, ids=_pose_id)
def test_short_drives_in_the_demo_world_reach_the_goal(goal) -> None:
    path, free = _plan_in_demo_world(goal)
    config = PathConfig()
    assert path.success, path.message
    assert path.goal_error_m <= config.goal_tolerance_m
    assert path.max_violation <= config.max_violation
    s = path.sample(2000)
    assert math.hypot(s["x"][-1] - goal[0], s["y"][-1] - goal[1]) <= config.goal_tolerance_m
    assert math.remainder(s["theta"][-1] - goal[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-5)
    assert np.abs(s["kappa"]).max() <= 1.5 * (1 + config.max_violation)
    assert free(np.c_[s["x"], s["y"]]).all()


@pytest.mark.parametrize("goal", STRAIGHT_DRIVES, ids=_pose_id)
def test_straight_drives_in_the_demo_world_stay_near_the_line(goal) -> None:
    """A drive along the start heading is (nearly) the straight line, and the same every
    time."""
    path, _ = _plan_in_demo_world(goal)
    assert path.success, path.message
    s = path.sample(2000)
    length = float(np.sum(np.hypot(np.diff(s["x"]), np.diff(s["y"]))))
    assert length <= 1.05 * math.dist(DEMO_START[:2], goal[:2])
    assert np.abs(s["y"] - DEMO_START[1]).max() < 0.2
    again, _ = _plan_in_demo_world(goal)
    assert len(again.segments) == len(path.segments)
    for a, b in zip(path.segments, again.segments, strict=True):
        assert np.array_equal(a.a, b.a) and np.array_equal(a.b, b.b)


def test_start_equal_to_goal_is_a_user_error() -> None:
    from vsplam.datasets.errors import VsplamError

    for goal in ((2.0, 2.0, 0.0), (2.0, 2.0, 2 * math.pi)):
        with pytest.raises(VsplamError, match="start and goal are the same pose"):
            plan_path((2.0, 2.0, 0.0), goal, 1.5)
    # the same position with another heading is a turn: a path
    assert plan_path((2.0, 2.0, 0.0), (2.0, 2.0, 3.0), 1.5).success


def test_plan_cli_straight_drives_and_start_equal_to_goal(tmp_path: Path, capsys) -> None:
    from vsplam.tools.cli import main

    for k, goal in enumerate(("3,2,0", "4,2,0")):
        out = tmp_path / f"plan{k}.mcap"
        code = main(["plan", "demo", "--start", "2,2,0", "--goal", goal, "-o", str(out)])
        assert code == 0, capsys.readouterr().err
        assert out.exists()
    capsys.readouterr()
    out = tmp_path / "same.mcap"
    code = main(["plan", "demo", "--start", "2,2,0", "--goal", "2,2,0", "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.splitlines() == [
        "vsplam: error: start and goal are the same pose (2.00, 2.00, 0.00): nothing to plan"
    ]
    assert not out.exists()
    argv = ["plan", "demo", "--planner", "rrt", "--start", "2,2,0", "--goal", "2,2,0"]
    code = main([*argv, "-o", str(out)])
    assert code == 2 and "nothing to plan" in capsys.readouterr().err and not out.exists()


def test_time_scaling_respects_the_limits() -> None:
    path = plan_path((0, 0, 0.3), (5, 2, 0.0), 0.6)
    s = path.sample()
    v_lim = np.where(s["x"] > 2.5, 0.4, 0.2)
    prof = time_scale(s, v_lim, 0.5)
    assert np.all(np.diff(prof.t) > 0) and prof.t[0] == 0
    assert np.all(prof.scale <= prof.s_max * (1 + 1e-9))
    assert np.all(prof.v <= v_lim * (1 + 1e-9)) and np.all(np.abs(prof.omega) <= 0.5 + 1e-9)
    seg = path.segments[0]
    # eq. (16) inside an interval: dq/dt = k1 exp(-k2 q)
    q = prof.q[5]
    assert prof.scale[5] == pytest.approx(prof.k1[0] * math.exp(-prof.k2[0] * q))
    assert evaluate(seg, np.array([0.0]))["x"][0] == pytest.approx(0.0, abs=1e-12)


def test_depth_query_sees_the_nearest_wall() -> None:
    world = World(((0.0, 0.0, 10.0, 4.0),), 3.0, True)
    assert median_depth(world, 2.0, 2.0, 0.0, hfov=0.01) == pytest.approx(8.0)


def test_plan_cli_writes_a_plan_that_sim_accepts(tmp_path: Path, capsys) -> None:
    from vsplam.tools.cli import main

    out = tmp_path / "plan.mcap"
    code = main(
        [
            "plan",
            "demo",
            "--start",
            "1.0,1.0,0.0",
            "--goal",
            "6.5,1.5,0.8",
            "-o",
            str(out),
            "--plots",
            str(tmp_path / "figs"),
        ]
    )
    text = capsys.readouterr().out
    assert code == 0 and "largest violation" in text
    assert (tmp_path / "figs" / "fig2_path.png").exists() and (
        tmp_path / "figs" / "fig3_velocity.png"
    ).exists()
    code = main(
        ["sim", "demo", "--trajectory", str(out), "-o", str(tmp_path / "s.mcap"), "--fps", "5"]
    )
    assert code == 0
    code = main(
        ["plan", "demo", "--start", "4,3,0", "--goal", "6,5,0", "-o", str(tmp_path / "x.mcap")]
    )
    err = capsys.readouterr().err
    assert code == 2 and "start (4.00, 3.00) is off the map or within" in err
    assert demo_world() is not None


def test_rrt_baseline(tmp_path: Path, capsys) -> None:
    pytest.importorskip("ompl", reason="the RRT baseline needs OMPL (pip install -e '.[plan]')")
    from vsplam.tools.cli import main

    out = tmp_path / "rrt.mcap"
    code = main(
        [
            "plan",
            "demo",
            "--start",
            "1.0,1.0,0.0",
            "--goal",
            "6.5,5.0,0.8",
            "--planner",
            "rrt",
            "-o",
            str(out),
        ]
    )
    assert code == 0 and "rrt path" in capsys.readouterr().out
    assert (
        main(
            ["sim", "demo", "--trajectory", str(out), "-o", str(tmp_path / "s.mcap"), "--fps", "2"]
        )
        == 0
    )


def test_rrt_in_its_own_process_does_not_depend_on_earlier_plans() -> None:
    """OMPL seeds its generator once per process: in-process, the same query after other
    plans gives another path; an RrtProcess per sequence of queries gives the same paths."""
    pytest.importorskip("ompl", reason="the RRT baseline needs OMPL (pip install -e '.[plan]')")
    from vsplam.datasets.sim.world import demo_world
    from vsplam.planning.rrt import RrtProcess, rrt_waypoints

    world = demo_world()
    query = (world, (1.0, 1.0), (6.5, 5.0), 0.25, 0)

    def twice() -> list[np.ndarray]:
        with RrtProcess() as rrt:
            return [rrt(*query, simplify=False), rrt(*query, simplify=False)]

    first = twice()
    rrt_waypoints(*query, simplify=False)  # this process's generator moves on
    again = twice()
    assert not np.array_equal(first[0], first[1])  # the stream goes on within a sequence
    for a, b in zip(first, again, strict=True):
        assert np.array_equal(a, b)


def _poses(rng: np.random.Generator, n: int) -> list[tuple[tuple, tuple]]:
    out = []
    for k in range(n):
        a = (*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi))
        b = (*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi))
        if k % 4 == 0:  # close pairs: the looping words (RLR, LRL) win there
            b = (a[0] + rng.uniform(-0.6, 0.6), a[1] + rng.uniform(-0.6, 0.6), b[2])
        out.append((tuple(map(float, a)), tuple(map(float, b))))
    return out


def test_dubins_words_arrive_with_bounded_curvature() -> None:
    from vsplam.planning.dubins import dubins_paths

    rng = np.random.default_rng(3)
    words = set()
    for a, b in _poses(rng, 200):
        paths = dubins_paths(a, b, 0.7)
        assert paths, "LSL and RSR always exist"
        assert [p.length for p in paths] == sorted(p.length for p in paths)
        assert paths[0].length >= math.dist(a[:2], b[:2]) - 1e-9
        words.add(paths[0].word)
        for p in paths:
            s = p.sample(np.linspace(0, p.length, 400))
            assert np.all(np.abs(s["kappa"]) <= 1 / 0.7 + 1e-12)
            # the sampled poses are consistent: position increments follow the heading
            step = np.hypot(np.diff(s["x"]), np.diff(s["y"]))
            assert np.all(step <= p.length / 399 + 1e-9)
            e = p.end()
            assert math.dist(e[:2], b[:2]) < 1e-6
            assert math.remainder(e[2] - b[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
    assert words == {"LSL", "RSR", "LSR", "RSL", "RLR", "LRL"}


def test_dubins_length_matches_ompl() -> None:
    ob = pytest.importorskip(
        "ompl.base", reason="comparing with OMPL's DubinsStateSpace needs ompl (extra 'plan')"
    )
    from vsplam.planning.dubins import dubins_paths

    space = ob.DubinsStateSpace(0.7)
    sa, sb = space.allocState(), space.allocState()
    rng = np.random.default_rng(5)
    for a, b in _poses(rng, 300):
        sa.setX(a[0])
        sa.setY(a[1])
        sa.setYaw(a[2])
        sb.setX(b[0])
        sb.setY(b[1])
        sb.setYaw(b[2])
        assert dubins_paths(a, b, 0.7)[0].length == pytest.approx(space.distance(sa, sb), abs=1e-6)


def test_dubins_split_keeps_each_piece_within_the_cone() -> None:
    from vsplam.planning.dubins import dubins_paths
    from vsplam.planning.flatness import split_dubins

    rng = np.random.default_rng(8)
    for a, b in _poses(rng, 40):
        dub = dubins_paths(a, b, 0.7)[0]
        cuts = split_dubins(dub, 60.0)
        assert cuts[0] == 0.0 and cuts[-1] == pytest.approx(dub.length)
        assert np.all(np.diff(cuts) > 0)
        for s0, s1 in itertools.pairwise(cuts):
            p = dub.sample(np.linspace(s0, s1, 200))
            chord = math.atan2(p["y"][-1] - p["y"][0], p["x"][-1] - p["x"][0])
            dev = np.abs(np.remainder(p["theta"] - chord + math.pi, 2 * math.pi) - math.pi)
            assert dev.max() <= math.radians(60.0) + 0.02  # the cut search samples every 2 cm
        # a heading change of more than 120 degrees cannot fit in one piece
        turn = sum(abs(k) * l for k, l in zip(dub.curvatures(), dub.lengths, strict=True))
        if turn > math.radians(121):
            assert len(cuts) >= 3


def test_time_scaling_against_toppra() -> None:
    pytest.importorskip(
        "toppra", reason="the TOPP-RA comparison needs toppra (pip install -e '.[plan]')"
    )
    from vsplam.planning.topp import arc_length, toppra_profile

    path = plan_path((0, 0, 0.3), (5, 2, 0.0), 0.6)
    s = path.sample()
    v_lim = np.where(s["x"] > 2.5, 0.4, 0.2)
    w_max = 0.15  # low enough for the turn-rate limit to bind on the curves
    ours = time_scale(s, v_lim, w_max)
    ref = toppra_profile(s, v_lim, w_max)
    # both respect the limits (TOPP-RA at its grid points, on the path it was given)
    assert np.all(ours.v <= v_lim * (1 + 1e-9)) and np.all(np.abs(ours.omega) <= w_max + 1e-9)
    assert np.all(ref.v <= ref.v_max * (1 + 1e-6))
    assert np.all(np.abs(ref.omega) <= w_max * (1 + 1e-6))
    # the turn-rate limit binds somewhere, the speed limit elsewhere
    assert np.any(np.abs(ref.omega) > 0.99 * w_max) and np.any(ref.v > 0.99 * ref.v_max)
    # TOPP-RA is time-optimal: never slower than the exponential scaling
    assert ref.duration <= ours.duration
    # and it is the optimum: the integral of ds / (largest admissible speed)
    bound = np.minimum(v_lim, w_max / np.maximum(np.abs(s["kappa"]), 1e-12))
    assert ref.duration == pytest.approx(np.trapezoid(1.0 / bound, arc_length(s)), rel=0.01)


def test_skeletons_with_a_limit_are_the_shortest_of_all() -> None:
    """``limit`` prunes the detour search but returns the same first chains."""
    from vsplam.planning.dubins import skeletons

    circles = ((2.0, 0.1, 0.6), (4.0, -0.3, 0.4))
    for goal in ((6.0, 0.0, 0.0), (5.0, 1.0, 1.5), (6.0, -0.5, -2.5)):
        full, test = skeletons((0.0, 0.0, 0.0), goal, 1.0, None, circles)
        some, test_l = skeletons((0.0, 0.0, 0.0), goal, 1.0, None, circles, limit=2)
        assert test_l == test and len(full) > 2
        key = [[(d.word, round(d.length, 9), d.start) for d in ch] for ch in full[:2]]
        assert [[(d.word, round(d.length, 9), d.start) for d in ch] for ch in some] == key


def test_no_path_is_a_planning_error_not_an_input_error() -> None:
    """A query without an admissible path is an outcome of planning (PlanningError, still a
    one-line VsplamError for the CLI), not a user-input error; a goal inside an obstacle is
    the user's input (InputError), for the RRT as for the flatness planner."""
    from vsplam.datasets.errors import InputError, PlanningError
    from vsplam.datasets.sim.world import world_from_spec
    from vsplam.planning.config import RRTConfig
    from vsplam.planning.limits import TrackerBudget
    from vsplam.planning.plan import PlanLimits, Planner, plan

    world = world_from_spec("demo")
    limits = PlanLimits(TrackerBudget(10.0, 30.0, 500.0))
    one_step = RRTConfig(max_iterations=1)  # one tree extension cannot reach a goal 5 m away
    with pytest.raises(PlanningError, match="RRT found no path") as e:
        plan(world, (1.0, 1.0, 0.0), (6.5, 4.5, 0.0), limits, Planner.RRT, rrt=one_step)
    assert not isinstance(e.value, InputError)
    again = pickle.loads(pickle.dumps(e.value))  # crosses process pools intact
    assert str(again) == str(e.value) and isinstance(again, PlanningError)
    for planner in Planner:  # (3.3, 2.6) is the centre of the demo world's box
        with pytest.raises(InputError, match=r"goal \(3.30, 2.60\) is off the map or within"):
            plan(world, (2.0, 2.0, 0.0), (3.3, 2.6, 0.0), limits, planner)
