"""Reversals: Reeds-Shepp skeletons from OMPL, pieces driven backwards, the stop at a cusp,
the camera's rotation as the planner's cost, and the forward-only robot."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from vsplam.datasets.sim.world import demo_world
from vsplam.frontend.config import TrackingConfig
from vsplam.planning.budget import world_budget
from vsplam.planning.config import PathConfig, PlanningConfig
from vsplam.planning.flatness import Obstacle2D, plan_path
from vsplam.planning.plan import PlanLimits, Planner, plan
from vsplam.planning.reeds_shepp import reeds_shepp_path
from vsplam.planning.timescale import time_scale

pytest.importorskip("ompl")

BUDGET = world_budget(fps=30.0, pixels_per_frame=TrackingConfig().fine_radius)
DEMO_START = (2.0, 2.0, 0.0)


def _rotation_deg(theta: np.ndarray) -> float:
    return math.degrees(float(np.sum(np.abs(np.diff(np.unwrap(theta))))))


def test_reeds_shepp_pieces_rebuild_ompls_path() -> None:
    """The pieces read off OMPL's interpolation have OMPL's length, reach the goal, turn at
    the radius, and the path's rotation is the heading change of its samples."""
    import ompl.base as ob

    rng = np.random.default_rng(3)
    radius = 0.6
    space = ob.ReedsSheppStateSpace(radius)
    reversing = 0
    for _ in range(40):
        start = (*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi))
        goal = (*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi))
        path = reeds_shepp_path(start, goal, radius)
        assert path is not None
        a, b = space.allocState(), space.allocState()
        for st, p in ((a, start), (b, goal)):
            st.setX(p[0])
            st.setY(p[1])
            st.setYaw(p[2])
        assert path.length == pytest.approx(space.distance(a, b), abs=1e-6)
        end = path.end()
        assert math.hypot(end[0] - goal[0], end[1] - goal[1]) < 1e-6
        assert math.remainder(end[2] - goal[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
        s = path.sample(np.linspace(0.0, path.length, 4000))
        assert np.abs(s["kappa"]).max() <= 1.0 / radius + 1e-12
        assert math.radians(_rotation_deg(s["theta"])) == pytest.approx(path.rotation, abs=1e-3)
        # driven backwards: the robot moves against its heading
        step = np.diff(np.c_[s["x"], s["y"]], axis=0)
        along = step[:, 0] * np.cos(s["theta"][:-1]) + step[:, 1] * np.sin(s["theta"][:-1])
        d = s["direction"]
        moving = (np.abs(along) > 1e-9) & (d[:-1] == d[1:])  # not the step over a cusp
        assert np.all(np.sign(along[moving]) == s["direction"][:-1][moving])
        reversing += path.cusps > 0 or (s["direction"] < 0).any()
    assert reversing >= 20  # most random pairs reverse somewhere


def test_a_goal_straight_behind_is_reached_by_backing_up() -> None:
    """The issue's test: 1 m straight behind, same heading. The forward-only robot loops
    round (the test is not vacuous); the robot that may reverse backs up, turning the camera
    less than 30 degrees, and its speed is negative all the way."""
    world = demo_world()
    goal = (DEMO_START[0] - 1.0, DEMO_START[1], DEMO_START[2])
    back = plan(world, DEMO_START, goal, PlanLimits(BUDGET), Planner.FLAT)
    fwd = plan(world, DEMO_START, goal, PlanLimits(BUDGET, allow_reverse=False), Planner.FLAT)
    assert fwd.info.rotation_deg > 300.0 and fwd.info.cusps == 0
    assert back.info.rotation_deg < 30.0
    assert back.info.flat is not None and set(back.info.flat.directions) == {-1}
    assert back.profile.v[0] == 0.0 and np.all(back.profile.v[1:-1] < 0)  # from rest
    assert back.info.length_m == pytest.approx(1.0, abs=0.05)
    assert back.info.duration_s < fwd.info.duration_s
    assert abs(back.profile.x[-1] - goal[0]) < 0.02 and abs(back.profile.y[-1] - goal[1]) < 0.02


def test_a_goal_behind_and_turned_takes_cusps_and_less_rotation() -> None:
    """A goal beside and facing back: the forward planner loops round; the reversing plan (a
    three-point turn) turns the 180 degrees it must, stops at each cusp (speed zero, braking
    at the robot's a_max) and keeps (7)."""
    world = demo_world()
    goal = (2.0, 2.8, math.pi)
    limits = PlanLimits(BUDGET)
    res = plan(world, DEMO_START, goal, limits, Planner.FLAT)
    fwd = plan(world, DEMO_START, goal, PlanLimits(BUDGET, allow_reverse=False), Planner.FLAT)
    assert res.info.cusps >= 1 and res.info.rotation_deg < 0.5 * fwd.info.rotation_deg
    assert res.info.rotation_deg == pytest.approx(180.0, abs=15.0)
    assert res.path is not None and res.path.max_violation <= PathConfig().max_violation
    prof = res.profile
    sign = np.sign(prof.v)
    cusp = np.flatnonzero(sign[1:] * sign[:-1] < 0)
    zero = np.flatnonzero(prof.v == 0.0)
    assert len(zero) == res.info.cusps  # the robot stops exactly at each cusp
    assert np.all(np.diff(prof.t) > 0)
    # braking into and out of a cusp at a_max: where the cap sqrt(2 a_max d) holds, the
    # steps are of constant acceleration a_max
    arc = np.r_[0.0, np.cumsum(np.hypot(np.diff(prof.x), np.diff(prof.y)))]
    d = np.min(np.abs(arc[:, None] - arc[zero][None, :]), axis=1)
    capped = np.isclose(np.abs(prof.v), np.sqrt(2 * limits.robot.a_max * d), rtol=1e-9)
    ramp = capped[1:] & capped[:-1]
    assert ramp.sum() > 20
    acc = np.abs(np.diff(np.abs(prof.v))) / np.diff(prof.t)
    assert acc[ramp] == pytest.approx(limits.robot.a_max, rel=1e-6)
    assert len(cusp) == 0  # v passes through zero, never jumps from + to -
    free = world.inside_free_space(np.c_[prof.x, prof.y], 0.5 * limits.robot_radius)
    assert free.all()


def test_a_cusp_in_an_obstacle_margin_is_rejected() -> None:
    """A circle on the cusp of the shortest Reeds-Shepp path: the plan keeps out of it (the
    cusp's piece fails the obstacle check like any other)."""
    start, goal, phi = (0.0, 0.0, 0.0), (0.5, 0.5, 2.5), 1.5
    rs = reeds_shepp_path(start, goal, 1.0 / (0.8 * phi))
    assert rs is not None and rs.cusps >= 1
    cx, cy, _ = rs.legs[1].body_pose(0.0)
    circle = Obstacle2D(cx, cy, 0.15)
    free = plan_path(start, goal, phi)
    s = free.sample()
    assert np.min(np.hypot(s["x"] - cx, s["y"] - cy)) < 0.15  # unobstructed, it goes there
    path = plan_path(start, goal, phi, PathConfig(), (circle,))
    s = path.sample()
    if path.success:
        assert np.min(np.hypot(s["x"] - cx, s["y"] - cy)) >= 0.15
    else:
        assert "hits an obstacle" in path.message or "missed" in path.message


def test_forward_only_keeps_the_forward_planner() -> None:
    """``allow_reverse: false``: Dubins skeletons only, every piece forward, positive speed."""
    world = demo_world()
    goal = (2.0, 2.8, math.pi)
    config = PlanningConfig(allow_reverse=False)
    res = plan(world, DEMO_START, goal, PlanLimits.of(BUDGET, config), Planner.FLAT)
    assert res.path is not None and res.info.flat is not None
    assert res.path.message.startswith("Dubins")
    assert set(res.info.flat.directions) == {1} and res.info.cusps == 0
    assert np.all(res.profile.v > 0)


def test_time_scaling_stops_at_a_cusp() -> None:
    """Samples with a direction change: the speed is zero at the cusp and capped by
    sqrt(2 a_max d) around it; away from it the paper's scaling is unchanged."""
    path = plan_path((0.0, 0.0, 0.0), (0.5, 0.5, 2.5), 1.5)
    assert path.success and path.cusps >= 1
    s = path.sample()
    v_lim = np.full(len(s["q"]), 0.4)
    prof = time_scale(s, v_lim, 1.0, a_max=0.5)
    k = int(np.flatnonzero(s["direction"][1:] != s["direction"][:-1])[0]) + 1
    assert prof.v[k] == 0.0 and prof.cusps == path.cusps
    arc = np.r_[0.0, np.cumsum(np.hypot(np.diff(s["x"]), np.diff(s["y"])))]
    assert np.all(np.abs(prof.v) <= np.sqrt(2 * 0.5 * np.abs(arc - arc[k])) + 1e-12)
    assert np.all(np.sign(prof.v[prof.v != 0]) == s["direction"][prof.v != 0])
    with pytest.raises(ValueError, match="a_max"):
        time_scale(s, v_lim, 1.0)


def test_the_plan_log_carries_directions_and_the_simulator_backs_up(tmp_path: Path) -> None:
    """The plan log has the pieces' directions, the rotation and the cusps; the robot path
    the simulator drives from it moves against its heading on a reversing piece."""
    from vsplam.datasets.sim.robot import path_from_plan_log
    from vsplam.planning.plan_log import read_plan_info, write_plan
    from vsplam.planning.plan_plots import write_plan_plots

    world = demo_world()
    res = plan(world, DEMO_START, (2.0, 2.8, math.pi), PlanLimits(BUDGET), Planner.FLAT)
    log = write_plan(tmp_path / "plan.mcap", res)
    info = read_plan_info(log)
    assert info["directions"] == list(res.info.flat.directions) and -1 in info["directions"]
    assert info["cusps"] == res.info.cusps and info["rotation_deg"] == res.info.rotation_deg
    robot = path_from_plan_log(log)
    step = np.diff(robot.xy, axis=0)
    along = step[:, 0] * np.cos(robot.theta[:-1]) + step[:, 1] * np.sin(robot.theta[:-1])
    assert (along < -1e-6).any() and (along > 1e-6).any()
    figs = write_plan_plots(tmp_path / "figs", res)
    assert (figs / "fig2_path.png").stat().st_size > 0


def test_long_reversals_are_not_candidates() -> None:
    """No leg driven backwards is longer than ``path.max_reverse_m``: a goal 3 m straight
    behind is not reached by backing up 3 m, and a longer limit allows it."""
    start, goal, phi = (0.0, 0.0, 0.0), (-3.0, 0.0, 0.0), 1.5
    path = plan_path(start, goal, phi)
    assert path.success and all(seg.direction > 0 for seg in path.segments)
    far = plan_path(start, goal, phi, PathConfig(max_reverse_m=3.5))
    assert far.success and all(seg.direction < 0 for seg in far.segments)


def test_a_robot_that_backs_up_first_starts_from_rest() -> None:
    world = demo_world()
    res = plan(world, DEMO_START, (1.0, 2.0, 0.0), PlanLimits(BUDGET), Planner.FLAT)
    assert res.profile.v[0] == 0.0 and np.all(res.profile.v[1:-1] < 0)


def test_config_file_sets_allow_reverse(tmp_path: Path) -> None:
    from vsplam.tools.config import load_config

    path = tmp_path / "c.yaml"
    path.write_text("planning:\n  allow_reverse: false\n")
    cfg = load_config(path)
    assert cfg.planning.allow_reverse is False
    assert PlanLimits.of(BUDGET, cfg.planning).allow_reverse is False
