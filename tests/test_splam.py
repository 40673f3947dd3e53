"""SPLAM: the robot plans on vsplam's own map while it drives (tools/splam.py)."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from vsplam.datasets.errors import InputError
from vsplam.datasets.sim.world import demo_world
from vsplam.tools.splam import (
    SUBGOAL_MIN_M,
    Outcome,
    SplamConfig,
    Trigger,
    _subgoals,
    arc,
    compose,
    inverse,
    kanayama,
    splam,
)

START = (1.0, 1.0, 0.0)
GOAL = (4.5, 1.5, 0.5)


def test_pose_algebra() -> None:
    a, b = (1.0, 2.0, 0.3), (-0.5, 0.7, 2.0)
    back = compose(inverse(a), compose(a, b))
    assert np.allclose(back, b)
    assert np.allclose(compose(a, inverse(a)), (0.0, 0.0, 0.0), atol=1e-12)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_kanayama_converges_forward_and_reversing(direction: float) -> None:
    """A unicycle on the tracking law, started 0.2 m beside and 0.3 rad off a straight
    reference driven at 0.3 m/s forward or backward, ends on it."""
    c = SplamConfig()
    x, y, th = 0.0, 0.2, 0.3
    dt = 1 / 30
    for k in range(600):
        t = k * dt
        ref = (direction * 0.3 * t, 0.0, 0.0, direction * 0.3, 0.0)
        v, w = kanayama((x, y, th), ref, c)
        x, y, th = x + v * dt * math.cos(th), y + v * dt * math.sin(th), th + w * dt
    assert abs(y) < 0.01 and abs(th) < 0.01 and abs(x - direction * 0.3 * 600 * dt) < 0.02


def test_steps_toward_a_goal_behind_leave_room_to_turn() -> None:
    """The map after a short straight drive is a wedge ahead of the robot; the goal is 4 m
    behind it, off the map. The steps toward it face the goal, keep apart, and the first has
    room to turn round (the cells nearest the goal, at the wedge's tip, have none)."""
    from types import SimpleNamespace

    from vsplam.planning.map_inputs import GridConfig, occupancy_grid

    rng = np.random.default_rng(0)
    x = rng.uniform(0.5, 5.0, 4000)
    y = rng.uniform(-1.0, 1.0, 4000) * 0.6 * (x - 0.3)
    cams = np.c_[np.linspace(0.0, 1.0, 10), np.zeros(10)]
    grid = occupancy_grid(np.c_[x, y, np.zeros_like(x)], cams, 0.25, GridConfig())
    pose, goal, phi, room = (1.0, 0.0, 0.0), (-3.0, 0.0, 0.0), 1.5, 0.75
    steps = _subgoals(SimpleNamespace(grid=grid), pose, goal, 4, phi, room)  # type: ignore[arg-type]
    assert len(steps) == 4
    fx, fy = steps[0][:2]  # its distance to the wedge's edges y = +-0.6 (x - 0.3)
    assert (0.6 * (fx - 0.3) - abs(fy)) / math.hypot(1.0, 0.6) >= 0.25 + room / phi - 0.15
    for a, b in itertools.combinations(steps, 2):
        assert math.hypot(a[0] - b[0], a[1] - b[1]) >= SUBGOAL_MIN_M
    for sx, sy, sth in steps:
        assert math.hypot(sx - pose[0], sy - pose[1]) >= SUBGOAL_MIN_M
        assert abs(math.remainder(sth - math.atan2(goal[1] - sy, goal[0] - sx), 2 * math.pi)) < 1e-9
    assert steps[0][0] > 1.5  # not the wedge's tip behind the robot
    # the steps already reached are not chosen again: no shuttling between two cells
    again = _subgoals(SimpleNamespace(grid=grid), pose, goal, 4, phi, room, np.array(steps)[:2, :2])  # type: ignore[arg-type]
    assert len(again) == 4 and again[0][:2] == steps[2][:2]
    for a, b in itertools.product(again, steps[:2]):
        assert math.hypot(a[0] - b[0], a[1] - b[1]) >= SUBGOAL_MIN_M


@pytest.mark.parametrize(
    "d, dtheta", [(0.5, 0.0), (0.5, 0.6), (0.5, -0.6), (-0.5, 0.6), (-0.3, -1.2)]
)
def test_an_arc_is_where_a_unicycle_at_constant_curvature_ends(d: float, dtheta: float) -> None:
    """``arc(d, dtheta)``: the pose a unicycle reaches driving ``d`` metres (backwards when
    negative) with its heading turning steadily by ``dtheta``, integrated in small steps."""
    n = 20000
    x = y = th = 0.0
    for _ in range(n):
        x += d / n * math.cos(th + 0.5 * dtheta / n)
        y += d / n * math.sin(th + 0.5 * dtheta / n)
        th += dtheta / n
    assert arc(d, dtheta) == pytest.approx((x, y, th), abs=1e-9)


def test_a_robot_facing_an_obstacle_backs_up_to_explore() -> None:
    """With a wall 0.4 m ahead of the robot, straight ahead is no step toward a goal beyond
    the map, straight back is (a robot that may reverse); a forward-only robot has none, and
    no step is where the robot already stood at a step facing the same way. With the goal off to the left, the
    robot first backs up along an arc that turns its camera toward the goal: at the rate
    the step's fraction of phi allows, on the circle that takes it there; then straight,
    then along the arc turning it the other way."""
    from types import SimpleNamespace

    from vsplam.planning.map_inputs import GridConfig, occupancy_grid
    from vsplam.tools.splam import _Loop

    rng = np.random.default_rng(0)
    wall = np.c_[np.full(400, 1.4), rng.uniform(-1.5, 1.5, 400), rng.uniform(0.2, 1.0, 400)]
    room = np.c_[rng.uniform(-3.0, 1.4, 400), rng.choice([-1.5, 1.5], 400), np.full(400, 0.5)]
    cams = np.c_[np.linspace(-2.0, 1.0, 10), np.zeros(10)]
    grid = occupancy_grid(np.r_[wall, room], cams, 0.25, GridConfig())
    identity = SimpleNamespace(apply=lambda p: np.asarray(p, float).reshape(-1, 3))
    mi = SimpleNamespace(grid=grid, ground=SimpleNamespace(sim3=identity))
    config = SplamConfig()
    loop = _Loop(config, START, 1 / 30, None, "flat", None)  # type: ignore[arg-type]
    pose, phi = (1.0, 0.0, 0.0), 1.5
    half = 0.5 * config.explore_m  # the same steps at half the distance come last
    back = [(1.0 - config.explore_m, 0.0, 0.0), (1.0 - half, 0.0, 0.0)]
    assert loop._explore_steps(mi, pose, None, None, reverse=True) == back  # type: ignore[arg-type]
    assert loop._explore_steps(mi, pose, None, None, reverse=False) == []  # type: ignore[arg-type]
    left = loop._explore_steps(mi, pose, (1.0, 5.0, 0.0), phi, reverse=True)  # type: ignore[arg-type]
    assert len(left) == 6 and left[1] == back[0] and left[4] == back[1]
    x, y, th = left[0]
    assert left[2] == pytest.approx((x, -y, -th))  # then the arc turning it most the other way
    assert th == pytest.approx(config.explore_turn * phi * config.explore_m)  # turned left
    radius = config.explore_m / th  # backing up, the robot's rear swings to its right
    assert (x - 1.0) ** 2 + (y + radius) ** 2 == pytest.approx(radius**2)
    assert x < 1.0 and y < 0.0
    # a goal just left of straight ahead: the arc turns by the bearing, no more
    slight = loop._explore_steps(mi, pose, (4.0, 0.1, 0.0), phi, reverse=True)  # type: ignore[arg-type]
    assert slight[0][2] == pytest.approx(math.atan2(0.1, 3.0))
    loop.visited = np.array([[0.5, 0.0, 0.0], [x, y, 0.0]])
    loop.visited_ahead = loop.visited + np.array([[1.0, 0.0, 0.0], [math.cos(th), math.sin(th), 0]])
    assert loop._explore_steps(mi, pose, (1.0, 5.0, 0.0), phi, reverse=True) == left[2:]  # type: ignore[arg-type]
    # where the robot stood facing another way is a new step (a turn round, arc by arc)
    loop.visited_ahead[0] = [0.5, 1.0, 0.0]
    assert loop._explore_steps(mi, pose, (1.0, 5.0, 0.0), phi, reverse=True) == [back[0], *left[2:]]  # type: ignore[arg-type]


def test_steps_that_spent_the_shared_budget_leave_the_explore_steps_their_own() -> None:
    """A replan tries its steps in order, each spending its own budget up to its cap: once
    the steps toward the goal have spent the shared budget, the rest of them are skipped,
    and an explore step, with a budget of its own, is still planned."""
    from vsplam.datasets.errors import PlanningError
    from vsplam.planning.flatness import IterationBudget
    from vsplam.tools.splam import _Loop

    loop = _Loop(SplamConfig(), START, 1 / 30, None, "flat", None)  # type: ignore[arg-type]
    calls = []

    def fake_plan(mi, pose, goal, limits, shared=None, cap=None):  # type: ignore[no-untyped-def]
        calls.append(goal)
        share = shared.capped(cap)
        if goal[0] < 1.0:  # the steps toward the goal: hopeless, each runs to its cap
            share.spend(cap)
            raise PlanningError("no path meets the heading-rate bound")
        share.spend(9)  # an explore arc
        return "the explore step's plan"

    loop._plan = fake_plan  # type: ignore[method-assign]
    shared, explore = IterationBudget(500), IterationBudget(100)
    tries = [((0.1, 0, 0), shared, 300), ((0.2, 0, 0), shared, 300), ((0.3, 0, 0), shared, 300)]
    tries += [((1.5, 0, 0), explore, 100)]
    res, why = loop._plan_a_step(None, (0.0, 0.0, 0.0), tries, None)  # type: ignore[arg-type]
    assert res == "the explore step's plan" and why == ""
    assert calls == [(0.1, 0, 0), (0.2, 0, 0), (1.5, 0, 0)]  # the third skipped: 500 spent
    assert shared.spent and explore.remaining == 91
    res, why = loop._plan_a_step(None, (0.0, 0.0, 0.0), tries[:3], None)  # type: ignore[arg-type]
    assert res is None
    assert why.startswith("toward 0 of 3 steps") and "3 not tried" in why


def test_a_lost_robot_turns_back_to_its_last_keyframe_then_sweeps_around_it() -> None:
    """While lost, on the spot: back to the heading of the last keyframe (where the map is),
    then back and forth ``search_amplitude`` around it, never faster than ``search_rate``."""
    from vsplam.planning.config import RRTConfig
    from vsplam.planning.plan import Planner
    from vsplam.tools.splam import _Loop

    c = SplamConfig()
    dt = 1 / 30
    loop = _Loop(c, START, dt, None, Planner.FLAT, RRTConfig())
    loop.kf_heading, loop.odo_heading = 0.5, 0.0  # turned 0.5 rad past the last keyframe
    headings, rates = [], []
    for k in range(int(8.0 / dt)):
        w = loop._search(k * dt)
        rates.append(w)
        loop.odo_heading += w * dt
        headings.append(loop.odo_heading)
    h, w = np.array(headings), np.abs(rates)
    assert w.max() <= c.search_rate + 1e-12
    back = int(np.argmax(np.abs(h - 0.5) <= 0.02))  # back at the keyframe's heading ...
    assert back * dt == pytest.approx((0.5 - 0.02) / c.search_rate, abs=2 * dt)
    sweep = h[back:] - 0.5  # ... then sweeps around it, both ways
    assert sweep.max() > 0.9 * c.search_amplitude and sweep.min() < -0.9 * c.search_amplitude
    assert np.abs(sweep).max() <= c.search_amplitude + 0.02


def test_a_lost_robot_backs_the_way_it_came_then_turns_on_the_spot() -> None:
    """Lost, with ``retrace_s``: the robot stands still for ``retrace_after_s`` (a short loss
    ends there), then undoes its last ``retrace_s`` of moves (newest first: it ends where it
    stood then, facing the same way), and only then turns on the spot; a turn on the spot
    breaks the chain, so once tracking is back the old moves are forgotten. Without it (the
    default), lost means on the spot at once."""
    from types import SimpleNamespace

    from vsplam.frontend.tracker import TrackingQuality
    from vsplam.planning.config import RRTConfig
    from vsplam.planning.plan import Planner
    from vsplam.tools.splam import _Loop

    c = SplamConfig(retrace_s=1.0)
    dt = 1 / 30
    world = demo_world()
    loop = _Loop(c, START, dt, None, Planner.FLAT, RRTConfig())
    loop.phase = "follow"
    poses = [loop.true]
    for k in range(60):  # 2 s of an S-bend, as the controller would have driven it
        v, w = 0.2, 0.6 * math.sin(k * dt * 3.0)
        loop.moves.append((v, w))
        loop.drive(v, w, dt, world, 0.2)
        poses.append(loop.true)
    lost = SimpleNamespace(events=(), new_keyframe=None, T_world_cam=None)
    lost.quality = TrackingQuality.LOST
    session = SimpleNamespace(frontend=None)
    commands = []
    wait = round(c.retrace_after_s / dt)
    for k in range(wait + 40):
        v, w = loop.control(2.0 + k * dt, lost, session, None, None, None, 0.2)  # type: ignore[arg-type]
        commands.append((v, w))
        loop.drive(v, w, dt, world, 0.2)
        if k == wait + 29:  # 1 s of moves undone: where it stood 1 s before it was lost
            assert np.allclose(loop.true, poses[60 - 30], atol=1e-9)
    assert all(cmd == (0.0, 0.0) for cmd in commands[:wait])  # standing still a while ...
    assert all(v < 0 for v, _ in commands[wait : wait + 30])  # ... backing up ...
    assert all(v == 0.0 for v, _ in commands[wait + 30 :])  # ... then on the spot only
    assert loop.done is None and loop.collisions == 0
    assert loop.searched and not loop.moves
    # without retracing, lost means on the spot at once
    still = _Loop(SplamConfig(retrace_s=0.0), START, dt, None, Planner.FLAT, RRTConfig())
    still.phase = "follow"
    still.moves.append((0.2, 0.0))
    assert still.control(0.0, lost, session, None, None, None, 0.2)[0] == 0.0  # type: ignore[arg-type]
    assert still.control(1.0, lost, session, None, None, None, 0.2)[0] == 0.0  # type: ignore[arg-type]
    # lost again soon after a recovery (within retrace_s of moves): on the spot at once
    again = _Loop(c, START, dt, None, Planner.FLAT, RRTConfig())
    again.phase = "follow"
    for fresh in (30, 10):  # the first loss after 1 s of moves, the second after 1/3 s
        for _ in range(fresh):
            again.moves.append((0.2, 0.0))
        again.control(0.0, lost, session, None, None, None, 0.2)  # type: ignore[arg-type]
        v, _w = again.control(1.0, lost, session, None, None, None, 0.2)  # type: ignore[arg-type]
        assert (v < 0) == (fresh == 30)
        again.lost_since, again.searched = None, False  # tracking came back
        again.moves.clear()
    assert again.losses == 2


def test_a_blocked_path_is_followed_to_short_of_the_block() -> None:
    """When the grown map blocks the plan and no path around is found, the reference stops
    ``stop_short_m`` of path before the first blocked sample (at once when it is nearer)."""
    from vsplam.tools.splam import _stop_short

    s = np.linspace(0.0, 2.0, 201)  # 2 m straight at 0.2 m/s
    t, xy = s / 0.2, np.c_[s, np.zeros_like(s)]
    assert _stop_short(t, xy, 150, 0.3) == pytest.approx(1.2 / 0.2)
    assert _stop_short(t, xy, 10, 0.3) == t[0]


def test_the_robot_reaches_a_goal_on_its_own_map(tmp_path: Path) -> None:
    """The demo world: warm-up, plans on the map vsplam builds (replanning as it grows),
    follows them on its own pose estimate, and stops within the tolerances of the true
    goal, without touching the world; every log is there and readable."""
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.reader import LogReader

    res = splam(
        demo_world(), START, GOAL, tmp_path / "out", splam_config=SplamConfig(max_duration_s=25)
    )
    assert res.outcome is Outcome.REACHED, res.summary()
    assert res.goal_error_m <= 0.2 and res.goal_error_deg <= 15.0
    assert res.collisions == 0 and res.min_clearance_m > 0
    # the first tries, on the map of a 1 m drive, may find no path; the warm-up goes on
    assert res.plans >= 1 and res.plan_failures <= 3
    c = SplamConfig()
    assert res.warmup_end_s is not None
    assert res.warmup_end_s <= c.max_warmup_m / c.warmup_speed + c.replan_min_s
    assert json.loads((tmp_path / "out" / "result.json").read_text())["outcome"] == "reached"
    with LogReader(tmp_path / "out" / "loop.mcap") as r:
        counts = {t: i.message_count for t, i in r.topics().items()}
    assert counts[topics.PLAN_PATH] == res.plans == counts[topics.PLAN_PROFILE]
    with LogReader(tmp_path / "out" / "loop.mcap") as r:
        infos = [yaml.safe_load(m.message.info_yaml) for m in r.messages([topics.PLAN_PROFILE])]
    triggers = [Trigger(i["trigger"]) for i in infos]
    assert triggers[0] is Trigger.WARMUP_END and Trigger.WARMUP_END not in triggers[1:]
    # a plan stands until the map contradicts it: fewer plans than keyframes after the first
    assert res.plans < res.keyframes
    assert counts[topics.ROBOT_COMMAND] == res.frames == counts[topics.ROBOT_TRUE_POSE]
    with LogReader(tmp_path / "out" / "sim.mcap") as r:
        assert r.topics()[topics.IMAGE].message_count == res.frames
    with LogReader(tmp_path / "out" / "run.mcap") as r:
        assert r.topics()[topics.SLAM_TRACKING].message_count == res.frames
    # the same folder again needs --overwrite, and with it replaces only what it wrote
    (tmp_path / "out" / "notes.txt").write_text("mine")
    with pytest.raises(InputError):
        splam(
            demo_world(), START, GOAL, tmp_path / "out", splam_config=SplamConfig(max_duration_s=1)
        )
    splam(
        demo_world(),
        START,
        GOAL,
        tmp_path / "out",
        splam_config=SplamConfig(max_duration_s=1, max_warmup_m=1.0),
        overwrite=True,
    )
    assert (tmp_path / "out" / "notes.txt").read_text() == "mine"


@pytest.mark.slow
def test_the_loops_run_log_is_what_vsplam_run_makes_of_its_images(tmp_path: Path) -> None:
    """Deterministic, and the same frontend and backend as ``vsplam run``: the run log the
    loop writes frame by frame is byte-identical to ``vsplam run`` on its simulator log with
    the frontend configuration the loop logs (its relocalisation lasts as long as the
    robot's search), and a second drive writes the same logs."""
    from mcap.reader import make_reader

    from vsplam.datasets.log import topics
    from vsplam.frontend.config import FrontendConfig
    from vsplam.tools.run import run_log

    cfg = SplamConfig(max_duration_s=12)
    out = tmp_path / "a"
    a = splam(demo_world(), START, GOAL, out, splam_config=cfg)
    first = {n: (out / n).read_bytes() for n in ("sim.mcap", "run.mcap", "loop.mcap")}
    b = splam(demo_world(), START, GOAL, out, splam_config=cfg, overwrite=True)
    assert a.frames == b.frames and a.final_world == b.final_world
    for name, data in first.items():
        assert (out / name).read_bytes() == data, name
    with open(out / "run.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    logged = FrontendConfig.from_dict(yaml.safe_load(meta[topics.METADATA_CONFIG]["yaml"]))
    assert logged.reloc.max_reloc_frames == math.ceil(cfg.lost_timeout_s * 30.0) + 1
    run_log(out / "sim.mcap", tmp_path / "replay.mcap", config=logged)
    assert (tmp_path / "replay.mcap").read_bytes() == first["run.mcap"]


def test_bad_starts_and_goals_are_user_errors(tmp_path: Path) -> None:
    world = demo_world()
    with pytest.raises(InputError, match="start"):
        splam(world, (-5.0, -5.0, 0.0), GOAL, tmp_path / "x")
    with pytest.raises(InputError, match="warm-up"):
        splam(world, (1.0, 1.0, math.pi), GOAL, tmp_path / "x")  # into the wall behind
    with pytest.raises(InputError, match="goal"):
        splam(world, START, (3.3, 2.6, 0.0), tmp_path / "x")  # inside the box
    with pytest.raises(InputError, match=r"splam\.warmup_m"):
        SplamConfig(warmup_m=0.0)
    with pytest.raises(InputError, match=r"splam\.step_iterations"):
        SplamConfig(step_iterations=4000, replan_iterations=4000)
    assert not (tmp_path / "x").exists()
