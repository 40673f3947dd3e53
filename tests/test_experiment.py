"""The Table I experiment: statistics, table, warm-up path, output handling, and one world end
to end (plan both, render, run, evaluate)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import wilcoxon

from vsplam.datasets.errors import InputError, OutputExistsError
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.poses import make_transform
from vsplam.tools import experiment as ex
from vsplam.tools.experiment import executor
from vsplam.tools.splam import Outcome


def test_paired_stats_means_differences_and_test() -> None:
    c = np.array([0.70, 0.74, 0.65, 0.80, 0.72, 0.69, 0.77])
    u = np.array([0.47, 0.42, 0.66, 0.50, 0.40, 0.55, 0.52])
    s = ex.paired_stats(c, u)
    assert s["n"] == 7
    assert s["C_mean"] == pytest.approx(c.mean())
    assert s["U_std"] == pytest.approx(u.std(ddof=1))
    assert s["diff_mean"] == pytest.approx((c - u).mean())
    assert (s["C_greater"], s["C_less"]) == (6, 1)
    # one negative difference among seven: the exact two-sided p is 2 * 2 / 2^7
    assert s["p_wilcoxon"] == pytest.approx(wilcoxon(c - u).pvalue)
    assert s["p_wilcoxon"] == pytest.approx(4 / 128)


def test_paired_stats_skips_missing_and_equal_values() -> None:
    s = ex.paired_stats(np.array([1.0, np.nan, 2.0]), np.array([1.0, 3.0, 2.0]))
    assert s["n"] == 2 and s["diff_mean"] == 0.0
    assert math.isnan(s["p_wilcoxon"])  # no difference at all: no test
    # every figure over the same complete pairs: the means differ by the mean difference
    assert s["C_mean"] == pytest.approx(1.5) and s["U_mean"] == pytest.approx(1.5)


def test_holm_adjustment() -> None:
    np.testing.assert_allclose(ex.holm([0.01, 0.04, 0.03]), [0.03, 0.06, 0.06])
    adj = ex.holm([0.5, math.nan, 0.01])
    assert math.isnan(adj[1]) and adj[2] == pytest.approx(0.02) and adj[0] == pytest.approx(0.5)


def test_resume_keeps_only_complete_or_repeatable_records() -> None:
    ok = {"world": {"world": 0}, "rows": [{"planner": "C"}, {"planner": "U"}]}
    assert executor._reusable(ok, ex.PLANNERS)
    assert executor._reusable(
        {"world": {"world": 0, "error": "no start/goal pair both ..."}, "rows": []}, ex.PLANNERS
    )
    assert not executor._reusable(
        {"world": {"world": 0, "error": "planning failed: boom"}, "rows": []}, ex.PLANNERS
    )
    assert not executor._reusable(
        {"world": {"world": 0}, "rows": [{"planner": "C"}, {"planner": "U", "error": "x"}]},
        ex.PLANNERS,
    )


def _row(world: int, planner: str, q1: float, breaks: int) -> dict:
    return {
        "world": world,
        "planner": planner,
        "q1": q1,
        "q2": 40.0,
        "q3": 150.0,
        "ate_cm": 1.0 + breaks,
        "ate_whole_cm": 1.5 + breaks,
        "breaks": breaks,
        "tracked_after_init": 1.0 - 0.1 * breaks,
        "main_coverage": 1.0 - 0.2 * breaks,
        "duration_s": 10.0,
        "rotation_deg": 120.0 if planner == "C" else 200.0,
        "cusps": 1 if planner == "C" else 0,
    }


def test_table_pairs_worlds_and_lists_the_skipped(tmp_path: Path) -> None:
    res = ex.ExperimentResult(
        tmp_path,
        ex.ExperimentConfig(worlds=3),
        [{"world": 0}, {"world": 1}, {"world": 2, "error": "no start/goal pair"}],
        [
            _row(0, "C", 0.71, 0),
            _row(0, "U", 0.47, 2),
            _row(1, "C", 0.74, 0),
            {"world": 1, "planner": "U", "error": "boom"},
        ],
    )
    assert [(c["world"], u["world"]) for c, u in res.paired()] == [(0, 0)]
    table = ex.format_table(res)
    assert "| 0 | 0.710 | 0.470 |" in table
    assert "Aggregate over 1 worlds" in table
    assert "world 2 skipped: no start/goal pair" in table
    assert "world 1 U failed: boom" in table
    # ATE: smaller is better, so C's 1.0 cm against U's 3.0 cm counts for C
    assert "| ATE main (cm) | 1 | 1.00 ± n/a | 3.00 ± n/a | -2.00 | 1 / 0 |" in table
    assert "goal reached" not in table  # the SLAM loop's columns only with its rows
    assert "open-loop reference" not in table and not ex.reference_stats(res)


def test_slam_table_compares_c_slam_with_the_open_loop_reference(tmp_path: Path) -> None:
    """With ``--loop slam`` every world has a third row, the open-loop C; the report sets
    C-slam beside it (ratio of the means) and keeps it out of the C-U pairs."""
    assert ex.planners_of("slam") == ("C", "U", ex.REFERENCE)
    assert ex.planners_of("world") == ex.PLANNERS
    rows = []
    for w, (q_slam, q_open) in enumerate([(0.70, 0.75), (0.72, 0.80)]):
        rows += [_row(w, "C", q_slam, 0), _row(w, "U", 0.6, 1), _row(w, ex.REFERENCE, q_open, 0)]
    res = ex.ExperimentResult(
        tmp_path, ex.ExperimentConfig(worlds=2, loop="slam"), [{"world": 0}, {"world": 1}], rows
    )
    assert len(res.paired()) == 2 and all(u["planner"] == "U" for _, u in res.paired())
    ref = ex.reference_stats(res)
    assert ref["q1"]["n"] == 2
    assert ref["q1"]["C_mean"] == pytest.approx(0.71) and ref["q1"]["U_mean"] == pytest.approx(
        0.775
    )
    table = ex.format_table(res)
    assert "open-loop reference" in table
    assert f"| Q1 | 2 | 0.710 | 0.775 | {0.71 / 0.775:.2f} |" in table
    assert "How the drives ended" not in table  # rows without a drive's outcome
    rows[0] = {**rows[0], "outcome": "no_path", "reason": "no path on the map after the warm-up"}
    table = ex.format_table(res)
    assert "- world 0 C: no_path (no path on the map after the warm-up)" in table
    assert executor._reusable({"world": {"world": 0}, "rows": rows[:3]}, ex.planners_of("slam"))
    assert not executor._reusable({"world": {"world": 0}, "rows": rows[:2]}, ex.planners_of("slam"))


def test_the_slam_loop_is_an_option_of_its_own() -> None:
    with pytest.raises(InputError, match="unknown loop"):
        ex.ExperimentConfig(loop="open")
    cmd = ex.reproduce_command(ex.ExperimentConfig(worlds=2, loop="slam"), "x")
    assert cmd == "vsplam experiment table1 --worlds 2 --seed 0 --loop slam -o x"


@pytest.mark.slow
def test_demo_runs_table1_through_the_slam_loop(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """``vsplam demo`` (``--loop slam``) on one world: C and U drive on vsplam's own map; the
    rows have the tracking statistics and the drive's outcome, the open-loop C runs beside
    them as the reference, and the printed table shows both."""
    pytest.importorskip("ompl", reason="the RRT baseline needs OMPL (extra 'plan')")
    from vsplam.tools.cli import main

    assert main(["demo", "-o", str(tmp_path / "exp")]) == 0
    printed = capsys.readouterr().out
    assert "goal reached" in printed and "open-loop reference" in printed
    assert "- world 0 C: " in printed and "- world 0 U: " in printed  # how the drives ended
    saved = json.loads((tmp_path / "exp" / "results.json").read_text())
    rows = {r["planner"]: r for r in saved["rows"]}
    assert set(rows) == {"C", "U", ex.REFERENCE}
    for p in ("C", "U"):
        r = rows[p]
        assert r["loop"] == "slam" and r["outcome"] in {o.value for o in Outcome}
        assert r["collisions"] >= 0 and r["reached"] in (0.0, 1.0) and "q1" in r
        assert (tmp_path / "exp" / "world_000" / f"splam_{p}" / "run.mcap").is_file()
    assert rows[ex.REFERENCE]["loop"] == "world" and rows[ex.REFERENCE]["breaks"] >= 0
    assert saved["reference"]["q1"]["n"] == 1


def _plan_log(path: Path, t, x, y, theta) -> None:
    with LogWriter(path) as w:
        T = make_transform(np.tile(np.eye(3), (len(t), 1, 1)), np.c_[x, y, np.zeros(len(t))])
        w.write(topics.PLAN_PATH, messages.poses_in_frame(0, T, topics.WORLD_FRAME), 0)
        w.write(
            topics.PLAN_PROFILE,
            schemas.PlanProfile(
                timestamp_ns=0,
                planner="flat",
                t=list(t),
                q=list(np.linspace(0, 1, len(t))),
                x=list(x),
                y=list(y),
                theta=list(theta),
                v=[0.3] * len(t),
                omega=[0.0] * len(t),
                info_yaml="{}",
            ),
            0,
        )


def test_warmup_drive_ends_at_the_start_pose(tmp_path: Path) -> None:
    t = np.linspace(0, 5, 51)
    th = 0.3 + 0.1 * t
    _plan_log(tmp_path / "p.mcap", t, 2 + 0.3 * t * np.cos(0.3), 1 + 0.3 * t * np.sin(0.3), th)
    cfg = ex.ExperimentConfig(worlds=1, warmup_m=1.0, warmup_speed=0.25)
    path = ex.robot_path_with_warmup(tmp_path / "p.mcap", cfg)
    assert np.all(np.diff(path.t_ns) > 0)
    warm = path.t_ns < 4e9  # 1 m at 0.25 m/s
    np.testing.assert_allclose(path.xy[0], [2 - math.cos(0.3), 1 - math.sin(0.3)], atol=1e-9)
    np.testing.assert_allclose(path.theta[warm], 0.3)
    speed = np.linalg.norm(np.diff(path.xy[warm], axis=0), axis=1) / np.diff(path.t_ns[warm] * 1e-9)
    np.testing.assert_allclose(speed, 0.25, rtol=1e-6)
    k = int(np.argmax(~warm))
    np.testing.assert_allclose(path.xy[k], [2, 1], atol=1e-12)
    assert path.t_ns[k] == 4_000_000_000
    assert path.t_ns[-1] - path.t_ns[0] == pytest.approx(9e9, abs=1e3)


def test_config_and_output_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="--worlds"):
        ex.ExperimentConfig(worlds=0)
    out = tmp_path / "exp"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    with pytest.raises(OutputExistsError):
        ex.run_experiment(ex.ExperimentConfig(worlds=1), out)
    assert (out / "keep.txt").read_text() == "user data"
    with pytest.raises(InputError, match="same configuration"):
        ex.run_experiment(ex.ExperimentConfig(worlds=1), out, resume=True)
    with pytest.raises(InputError, match="only an experiment's folder"):
        ex.run_experiment(ex.ExperimentConfig(worlds=1), out, overwrite=True)
    assert (out / "keep.txt").read_text() == "user data"
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="must be a folder"):
        ex.run_experiment(ex.ExperimentConfig(worlds=1), tmp_path / "file")
    with pytest.raises(InputError, match="--seed"):
        ex.ExperimentConfig(seed=-1)


def _no_timing(rec: dict) -> dict:
    """A stage-one record without its wall-clock figures (solve times)."""
    plans = {p: {k: v for k, v in i.items() if k != "solve_ms"} for p, i in rec["plan"].items()}
    return {**rec, "plan": plans}


def test_stage_one_is_deterministic(tmp_path: Path) -> None:
    """World, pair and both plans depend only on (seed, index): two folders, same plans."""
    pytest.importorskip("ompl", reason="the RRT baseline needs OMPL (extra 'plan')")
    cfg = ex.ExperimentConfig(worlds=1, seed=3)
    a = ex.plan_world(cfg, 0, tmp_path / "a")
    b = ex.plan_world(cfg, 0, tmp_path / "b")
    assert "error" not in a, a.get("error")
    assert _no_timing(a) == _no_timing(b)
    for p in ("C", "U"):
        for k in ("a", "b"):
            assert (tmp_path / k / "world_000" / f"plan_{p}.mcap").is_file()
    assert a["plan"]["C"]["planner"] == "flat" and a["plan"]["U"]["planner"] == "rrt"
    assert math.dist(a["start"][:2], a["goal"][:2]) >= cfg.min_distance_m


@pytest.mark.slow
def test_demo_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """``vsplam demo --loop world``: both planners, rendered, run and evaluated; the table printed, the
    report and every log written; a resumed run reuses the finished world."""
    pytest.importorskip("ompl", reason="the RRT baseline needs OMPL (extra 'plan')")
    from vsplam.tools.cli import main

    assert main(["demo", "--loop", "world", "-o", str(tmp_path / "exp")]) == 0
    printed = capsys.readouterr().out
    assert "| world | Q1 C | Q1 U |" in printed and "Aggregate over 1 worlds" in printed
    w = tmp_path / "exp" / "world_000"
    stamps = {f: f.stat().st_mtime_ns for f in w.glob("*.mcap")}
    res = ex.run_experiment(ex.ExperimentConfig(worlds=1, seed=0), tmp_path / "exp", resume=True)
    assert {f: f.stat().st_mtime_ns for f in w.glob("*.mcap")} == stamps  # nothing recomputed
    assert ex.format_table(res) in printed
    assert len(res.paired()) == 1, ex.format_table(res)
    c, u = res.paired()[0]
    for r in (c, u):
        assert r["frames"] > 100
        assert 0 < r["q1"] <= 1 and r["q2"] > 1 and r["q3"] > 0
        assert r["init_frame"] is not None
    # The constrained path is smooth and slow enough: never lost, accurate.
    assert c["breaks"] == 0 and c["tracked_after_init"] > 0.98
    assert c["ate_percent_of_path"] < 1.0
    for name in ("plan", "sim", "run"):
        for p in ("C", "U"):
            assert (w / f"{name}_{p}.mcap").stat().st_size > 0
    for f in ("table1.md", "results.json", "index.md", "fig_table1.png", "world_000/paths.png"):
        assert (tmp_path / "exp" / f).is_file(), f
    saved = json.loads((tmp_path / "exp" / "results.json").read_text())
    assert saved["aggregate"]["q1"]["n"] == 1


def test_dask_scheduler_runs_the_same_tasks(tmp_path: Path) -> None:
    """``--scheduler``: stage one through a Dask cluster gives what the local run gives."""
    pytest.importorskip("ompl", reason="the RRT baseline needs OMPL (extra 'plan')")
    distributed = pytest.importorskip("distributed", reason="needs Dask (extra 'cluster')")
    cfg = ex.ExperimentConfig(worlds=1, seed=3)
    local = ex.plan_world(cfg, 0, tmp_path / "local")
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        pool = executor._Pool(1, cluster.scheduler_address)
        try:
            remote = pool.submit(ex.plan_world, cfg, 0, tmp_path / "remote").result()
        finally:
            pool.close()
    assert "error" not in local, local.get("error")
    assert _no_timing(remote) == _no_timing(local)


def test_local_workers_run_one_thread_each(monkeypatch: pytest.MonkeyPatch) -> None:
    """The worker processes get one thread per numeric library (two jobs on two cores, not
    every job's threads on both), unless the user set a count; the parent's environment is
    as it was afterwards."""
    for k in executor.ONE_THREAD_ENV:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    pool = executor._Pool(2, None)
    try:
        seen = {k: pool.submit(os.getenv, k).result(timeout=120) for k in executor.ONE_THREAD_ENV}
    finally:
        pool.close()
    assert seen == {k: "3" if k == "MKL_NUM_THREADS" else "1" for k in executor.ONE_THREAD_ENV}
    assert {k: os.environ.get(k) for k in executor.ONE_THREAD_ENV} == {
        k: "3" if k == "MKL_NUM_THREADS" else None for k in executor.ONE_THREAD_ENV
    }


def test_unreachable_scheduler_is_a_clear_error(tmp_path: Path) -> None:
    pytest.importorskip("distributed", reason="needs Dask (extra 'cluster')")
    from vsplam.datasets.errors import VsplamError

    with pytest.raises(VsplamError, match="cannot reach the Dask scheduler"):
        executor._Pool(1, "tcp://127.0.0.1:9", connect_timeout_s=1.0)


def _table1_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, *options: str):
    """(exit code, the whole config ``vsplam experiment table1`` runs with): the experiment
    itself is replaced by one that records its config."""
    from vsplam.tools.cli import main

    seen = []

    def fake(config, out, **_kwargs):
        seen.append(config)
        return ex.ExperimentResult(Path(out), config, [], [])

    monkeypatch.setattr(ex, "run_experiment", fake)
    code = main(["experiment", "table1", "-o", str(tmp_path / "exp"), *options])
    return code, (seen[0] if seen else None)


def test_config_file_sets_the_experiment_and_the_robot(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from vsplam.tools.config import VsplamConfig

    f = tmp_path / "c.yaml"
    f.write_text("experiment:\n  worlds: 3\n  seed: 7\nplanning:\n  robot_radius: 0.3\n")
    _code, config = _table1_config(monkeypatch, tmp_path, "--config", str(f))
    assert isinstance(config, VsplamConfig)
    assert (config.experiment.worlds, config.experiment.seed) == (3, 7)
    assert config.planning.robot_radius == 0.3
    assert config.experiment.kind == ex.ExperimentConfig.kind  # what the file leaves out
    # without a file: every section at its default
    _code, config = _table1_config(monkeypatch, tmp_path)
    assert config == VsplamConfig()


def test_config_file_option_given_wins(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("experiment:\n  worlds: 3\n  seed: 7\n  bundle_adjustment: true\n")
    _code, config = _table1_config(
        monkeypatch, tmp_path, "--config", str(f), "--seed", "2", "--no-ba"
    )
    assert (config.experiment.worlds, config.experiment.seed) == (3, 2)
    assert config.experiment.bundle_adjustment is False


def test_config_file_unknown_key_is_a_one_line_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("experiment:\n  wrlds: 3\n")
    code, config = _table1_config(monkeypatch, tmp_path, "--config", str(f))
    err = capsys.readouterr().err
    assert code == 2 and config is None
    assert err.count("\n") == 1 and "wrlds" in err
    assert "valid" in err and "worlds" in err and "seed" in err


def test_output_folder_keeps_the_whole_config_and_resume_compares_it(tmp_path: Path) -> None:
    """config.yaml is the whole config (a ``--config`` file); resume needs the same one but
    for the number of worlds."""
    import dataclasses

    from vsplam.tools.config import VsplamConfig, load_config

    out = tmp_path / "exp"
    config = VsplamConfig(experiment=ex.ExperimentConfig(worlds=2, seed=4))
    ex._check_out(out, config, overwrite=False, resume=False)
    assert load_config(out / "config.yaml") == config
    more = dataclasses.replace(config, experiment=dataclasses.replace(config.experiment, worlds=5))
    ex._check_out(out, more, overwrite=False, resume=True)  # more worlds: resumable
    wider = dataclasses.replace(
        config, planning=dataclasses.replace(config.planning, robot_radius=0.3)
    )
    with pytest.raises(InputError, match="same configuration"):
        ex._check_out(out, wider, overwrite=False, resume=True)
    # a bare ExperimentConfig is the defaults around it
    ex._check_out(out, ex.ExperimentConfig(worlds=2, seed=4), overwrite=False, resume=True)


def test_reproduce_command_names_the_config_only_when_needed() -> None:
    import dataclasses

    from vsplam.tools.config import VsplamConfig

    plain = ex.ExperimentConfig(worlds=3, seed=1)
    assert ex.reproduce_command(plain, "x") == "vsplam experiment table1 --worlds 3 --seed 1 -o x"
    wider = VsplamConfig(
        experiment=plain,
        planning=dataclasses.replace(VsplamConfig().planning, robot_radius=0.3),
    )
    assert ex.reproduce_command(wider, "x").endswith(" --config x/config.yaml -o x-repro")
