"""SPLAM: the robot plans on vsplam's own map while it drives (tools/splam.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from vsplam.datasets.errors import InputError
from vsplam.datasets.sim.world import demo_world
from vsplam.tools.splam import Outcome, SplamConfig, compose, inverse, kanayama, splam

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


def test_the_robot_reaches_a_goal_on_its_own_map(tmp_path: Path) -> None:
    """The demo world: warm-up, plans on the map vsplam builds (replanning at keyframes),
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
    assert res.plans >= 2 and res.plan_failures == 0
    assert json.loads((tmp_path / "out" / "result.json").read_text())["outcome"] == "reached"
    with LogReader(tmp_path / "out" / "loop.mcap") as r:
        counts = {t: i.message_count for t, i in r.topics().items()}
    assert counts[topics.PLAN_PATH] == res.plans == counts[topics.PLAN_PROFILE]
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
    loop writes frame by frame is byte-identical to ``vsplam run`` on its simulator log, and
    a second drive writes the same logs."""
    from vsplam.tools.run import run_log

    cfg = SplamConfig(max_duration_s=12)
    out = tmp_path / "a"
    a = splam(demo_world(), START, GOAL, out, splam_config=cfg)
    first = {n: (out / n).read_bytes() for n in ("sim.mcap", "run.mcap", "loop.mcap")}
    b = splam(demo_world(), START, GOAL, out, splam_config=cfg, overwrite=True)
    assert a.frames == b.frames and a.final_world == b.final_world
    for name, data in first.items():
        assert (out / name).read_bytes() == data, name
    run_log(out / "sim.mcap", tmp_path / "replay.mcap")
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
    assert not (tmp_path / "x").exists()
