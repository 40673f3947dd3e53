"""The planning library call: typed results, the plan log, the budget and limits of a config."""

from __future__ import annotations

from pathlib import Path

import pytest

from vsplam.datasets.sim.world import world_from_spec
from vsplam.frontend.config import TrackingConfig
from vsplam.planning.budget import world_budget
from vsplam.planning.config import PlanningConfig
from vsplam.planning.limits import RobotLimits
from vsplam.planning.plan import FlatFigures, PlanLimits, Planner, PlanResult, plan
from vsplam.planning.plan_log import read_plan_info, write_plan

START, GOAL = (1.0, 1.0, 0.0), (6.5, 1.5, 0.8)
BUDGET = world_budget(fps=30.0, pixels_per_frame=TrackingConfig().fine_radius)


@pytest.fixture(scope="module")
def world():
    return world_from_spec("demo")


@pytest.fixture(scope="module")
def flat(world) -> PlanResult:
    return plan(world, START, GOAL, PlanLimits(BUDGET), Planner.FLAT)


def test_flat_plan_is_typed_and_within_its_limits(flat: PlanResult) -> None:
    info = flat.info
    assert info.planner is Planner.FLAT and isinstance(info.flat, FlatFigures)
    assert info.map is None and not info.on_map and info.budget == BUDGET
    assert info.flat.phi_rad_per_m <= PlanningConfig.max_phi
    assert info.flat.max_violation_of_phi <= 0.01
    assert info.duration_s == pytest.approx(flat.profile.duration)
    assert flat.samples is not None and flat.speed_limit is not None
    assert len(flat.speed_limit) == len(flat.samples["x"])
    assert (flat.profile.v <= flat.speed_limit.max() + 1e-9).all()
    assert abs(flat.profile.omega).max() <= info.flat.omega_max + 1e-9
    assert flat.start == START and flat.goal == GOAL


def test_plan_log_carries_the_figures(flat: PlanResult, tmp_path: Path) -> None:
    out = write_plan(tmp_path / "p.mcap", flat)
    back = read_plan_info(out)
    d = flat.info.to_dict()
    assert back == d
    assert list(d)[:2] == ["planner", "phi_rad_per_m"] and d["planner"] == "flat"
    assert d["budget_px_per_frame"] == flat.info.budget.pixels_per_frame


def test_rrt_plan_has_no_flat_figures(world) -> None:
    res = plan(world, START, GOAL, PlanLimits(BUDGET), Planner.RRT)
    assert res.info.flat is None and res.path is None and res.info.waypoints >= 2
    d = res.info.to_dict()
    assert set(d) == {
        "planner",
        "solve_ms",
        "duration_s",
        "length_m",
        "rotation_deg",
        "cusps",
        "waypoints",
    }


def test_limits_follow_the_config(world) -> None:
    """The robot's speed limit and the heading-rate clip come from the planning config."""
    slow = PlanningConfig(robot=RobotLimits(v_max=0.2), max_phi=1.0)
    res = plan(world, START, GOAL, PlanLimits.of(BUDGET, slow))
    assert res.profile.v.max() <= 0.2 + 1e-9 and res.info.flat.phi_rad_per_m <= 1.0


def test_automatic_goal_needs_a_run_map(world) -> None:
    from vsplam.datasets.errors import InputError

    with pytest.raises(InputError, match="automatic goal needs a run's map"):
        plan(world, START, None, PlanLimits(BUDGET))


def test_plan_command_takes_the_budget_and_radius_of_a_config(tmp_path: Path, capsys) -> None:
    """``vsplam plan --config``: frontend.tracking.fine_radius sets the world budget it prints,
    planning.robot_radius the margin (a start 0.3 m from a wall is refused at 0.4 m)."""
    from vsplam.tools.cli import main

    cfg = tmp_path / "c.yaml"
    cfg.write_text("frontend:\n  tracking:\n    fine_radius: 6\nplanning:\n  robot_radius: 0.4\n")
    argv = ["plan", "demo", "--start", "1,1,0", "--goal", "6.5,1.5,0.8", "--config", str(cfg)]
    assert main([*argv, "-o", str(tmp_path / "a.mcap")]) == 0
    assert "tracker budget 6 px/frame at 30.00 frames/s" in capsys.readouterr().out
    near_wall = ["plan", "demo", "--start", "0.3,1,0", "--goal", "6.5,1.5,0.8"]
    assert main([*near_wall, "-o", str(tmp_path / "b.mcap")]) == 0
    capsys.readouterr()
    assert main([*near_wall, "--config", str(cfg), "-o", str(tmp_path / "c.mcap")]) == 2
    assert "within 0.4 m of a wall" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("planning:\n  max_phi: 0\n", "max_phi must be a finite number > 0"),
        ("planning:\n  robot:\n    v_max: 0\n", "robot.v_max must be a finite number > 0"),
        ("planning:\n  rrt:\n    step_m: 0\n", "step_m > 0"),
        ("experiment:\n  kind: cave\n", "unknown world kind 'cave'"),
        ("frontend:\n  tracking:\n    fine_radius: 0\n", "pixels_per_frame must be a finite"),
    ],
)
def test_bad_planning_settings_are_one_line_errors(
    tmp_path: Path, capsys, text: str, message: str
) -> None:
    """Settings that would divide by zero deep in the planner are refused before any planning
    (exit 2, one line; the file's own checks name the file)."""
    from vsplam.tools.cli import main

    cfg = tmp_path / "c.yaml"
    cfg.write_text(text)
    argv = ["plan", "demo", "--start", "1,1,0", "--goal", "6.5,1.5,0.8", "--config", str(cfg)]
    assert main([*argv, "-o", str(tmp_path / "p.mcap")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "p.mcap").exists()


def test_plan_refuses_its_config_as_output_and_rrt_plots(tmp_path: Path, capsys) -> None:
    from vsplam.tools.cli import main

    cfg = tmp_path / "c.yaml"
    cfg.write_text("planning:\n  robot_radius: 0.3\n")
    before = cfg.read_bytes()
    argv = ["plan", "demo", "--start", "1,1,0", "--goal", "6.5,1.5,0.8", "--config", str(cfg)]
    assert main([*argv, "-o", str(cfg), "--overwrite"]) == 2
    assert cfg.read_bytes() == before
    capsys.readouterr()
    rrt = [*argv, "--planner", "rrt", "--plots", str(tmp_path / "figs")]
    assert main([*rrt, "-o", str(tmp_path / "u.mcap")]) == 2
    assert "the RRT has none" in capsys.readouterr().err
    assert not (tmp_path / "u.mcap").exists() and not (tmp_path / "figs").exists()


def test_resume_ignores_the_sim_section(tmp_path: Path) -> None:
    """The experiment renders with its own frame rate and noise: a changed ``sim:`` section
    does not change its results, so resume accepts it; a changed ``planning:`` does."""
    import dataclasses

    from vsplam.datasets.sim.simulate import SimConfig
    from vsplam.tools.config import VsplamConfig
    from vsplam.tools.experiment.executor import _same_config

    saved = tmp_path / "config.yaml"
    base = VsplamConfig()
    saved.write_text(base.to_yaml())
    assert _same_config(saved, dataclasses.replace(base, sim=SimConfig(fps=15.0)))
    other = dataclasses.replace(base, planning=PlanningConfig(robot_radius=0.3))
    assert not _same_config(saved, other)
