"""The command line: each job end to end, and user errors as one line with exit code 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import shared, write_demo_log
from vsplam.tools.cli import main


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_convert_and_info_on_7scenes(tmp_path: Path, capsys) -> None:
    src = shared("7scenes_redkitchen") / "data"
    out = tmp_path / "k.mcap"
    code, text, _ = run(capsys, "convert", "7scenes", str(src), "-o", str(out))
    assert code == 0 and "600 frames, 600 ground-truth poses" in text
    code, text, _ = run(capsys, "info", str(out))
    assert code == 0
    assert "frames: 600 on /camera/image" in text
    assert "ground truth: yes (600 poses on /groundtruth/pose)" in text
    assert "frame rate: 30.00 Hz" in text and "damage: none" in text
    assert "camera: 640x480 fx=525.000" in text


def test_info_reports_damage(tmp_path: Path, capsys) -> None:
    path = tmp_path / "d.mcap"
    write_demo_log(path, n=20)
    data = path.read_bytes()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data[: len(data) // 2])
    code, text, _ = run(capsys, "info", str(bad))
    assert code == 1 and "DAMAGE: truncated at byte" in text and "NOT indexed" in text
    good = tmp_path / "good.mcap"
    code, text, err = run(capsys, "recover", str(bad), "-o", str(good))
    assert code == 1 and "messages recovered" in text and "messages kept" in err
    code, text, _ = run(capsys, "info", str(good))
    assert code == 0 and "damage: none" in text


def test_export_tum_from_ground_truth(tmp_path: Path, capsys) -> None:
    path = tmp_path / "d.mcap"
    write_demo_log(path, n=10)
    code, _, _ = run(capsys, "export", str(path), "--format", "tum", "-o", str(tmp_path / "t.txt"))
    assert code == 0
    assert len((tmp_path / "t.txt").read_text().splitlines()) == 10


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["convert", "nope", "/tmp", "-o", "/tmp/x.mcap"], "unknown dataset kind"),
        (
            ["convert", "7scenes", "/nonexistent/folder", "-o", "/tmp/x.mcap"],
            "/nonexistent/folder: 7-Scenes sequence folder not found",
        ),
        (["convert", "images", "/tmp", "-o", "/tmp/x.mcap"], "calibration is required"),
        (["info", "/nonexistent.mcap"], "/nonexistent.mcap: log file not found"),
        (
            ["export", "/nonexistent.mcap", "--format", "ply", "-o", "/tmp/x.ply"],
            "log file not found",
        ),
    ],
)
def test_user_errors_are_one_line_with_exit_code_2(capsys, argv: list[str], message: str) -> None:
    code, _, err = run(capsys, *argv)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("vsplam: error: ") and message in err


def test_existing_output_is_refused(tmp_path: Path, capsys) -> None:
    path = tmp_path / "d.mcap"
    write_demo_log(path, n=3)
    code, _, err = run(capsys, "recover", str(path), "-o", str(path.with_name("x.mcap")))
    assert code == 0
    code, _, err = run(capsys, "recover", str(path), "-o", str(path.with_name("x.mcap")))
    assert code == 2 and "output exists" in err


def test_bench_io_prints_figures_and_ratio(capsys) -> None:
    code, text, _ = run(capsys, "bench", "io", "--frames", "20", "--repeats", "1")
    assert code == 0 and "msg/s" in text and "ratio read log / read files" in text


def test_console_script_is_installed() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "vsplam.tools.cli", "--version"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.startswith("vsplam ")


def test_sim_demo_info_and_sheet(tmp_path: Path, capsys) -> None:
    out = tmp_path / "d.mcap"
    code, text, err = run(capsys, "sim", "--demo", "--duration", "1", "-o", str(out))
    assert code == 0, err
    assert "31 frames" in text
    code, text, _ = run(capsys, "info", str(out))
    assert "frames: 31" in text and "ground truth: yes" in text
    code, text, _ = run(capsys, "sheet", str(out), "-o", str(tmp_path / "s.png"), "--count", "4")
    assert code == 0 and (tmp_path / "s.png").stat().st_size > 1000


def test_sim_with_a_world_file_and_a_tum_trajectory(tmp_path: Path, capsys) -> None:
    from vsplam.datasets.exporters import export_tum
    from vsplam.datasets.sim.robot import Mount, pattern
    from vsplam.datasets.sim.world import demo_world

    (tmp_path / "w.yaml").write_text(demo_world().to_yaml())
    traj = pattern("circle", (4.0, 3.0), 2.0, 0.5).camera_trajectory(Mount())
    export_tum(traj, tmp_path / "t.txt")
    out = tmp_path / "s.mcap"
    code, text, err = run(
        capsys,
        "sim",
        str(tmp_path / "w.yaml"),
        "--trajectory",
        str(tmp_path / "t.txt"),
        "-o",
        str(out),
        "--duration",
        "0.5",
        "--fps",
        "10",
        "--depth",
    )
    assert code == 0, err
    assert "6 frames" in text


def test_sim_errors_are_one_line(tmp_path: Path, capsys) -> None:
    code, _, err = run(
        capsys,
        "sim",
        "demo",
        "--trajectory",
        "circle",
        "--radius",
        "3.5",
        "-o",
        str(tmp_path / "x.mcap"),
    )
    assert code == 2 and "leaves the free space" in err and err.count("\n") == 1
    code, _, err = run(
        capsys, "sim", "demo", "--trajectory", "spiral", "-o", str(tmp_path / "x.mcap")
    )
    assert code == 2 and "trajectory not found" in err
    code, _, err = run(
        capsys, "sim", "castle", "--trajectory", "circle", "-o", str(tmp_path / "x.mcap")
    )
    assert code == 2 and "world file not found" in err
    assert not (tmp_path / "x.mcap").exists()


def test_bench_sim_prints_figures(capsys) -> None:
    code, text, _ = run(capsys, "bench", "sim", "--frames", "10", "--repeats", "1")
    assert code == 0 and "frames/s" in text and "warpPerspective" in text


def test_run_and_eval_on_the_demo(tmp_path: Path, capsys) -> None:
    log = tmp_path / "d.mcap"
    assert run(capsys, "sim", "--demo", "--duration", "5", "-o", str(log))[0] == 0
    out = tmp_path / "o.mcap"
    code, text, err = run(capsys, "run", str(log), "-o", str(out))
    assert code == 0, err
    assert "151 frames" in text
    code, text, err = run(
        capsys, "eval", str(out), "--gt", str(log), "-o", str(tmp_path / "report")
    )
    assert code == 0, err
    assert "ATE rmse" in text and "Q1" in text
    import json

    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert metrics["segments"]["map0"]["ate_rmse"] < 0.05
    assert all(
        (tmp_path / "report" / f).stat().st_size > 1000
        for f in ("trajectory.png", "error.png", "tracks.png")
    )
    # --from: only the frames from 3 s on (of 5 s at 30 fps) count
    code, text, err = run(capsys, "eval", str(out), "--gt", str(log), "--from", "3")
    assert code == 0, err
    assert "from log time 3.000 s" in text and "frames 61," in text
    poses = int(text.split("map0: ")[1].split(" poses")[0])
    assert 0 < poses <= 61 and poses < metrics["segments"]["map0"]["poses"]
    code, _, err = run(capsys, "eval", str(out), "--gt", str(log), "--from", "60")
    assert code == 2 and "no ground truth at or after log time 60.000 s" in err
    code, _, err = run(capsys, "eval", str(out), "--gt", str(log), "--from", "nan")
    assert code == 2 and "argument --from: must be a number in [0, " in err
    code, _, err = run(capsys, "eval", str(out), "--gt", str(out))
    assert code == 2 and "no ground truth" in err
    code, text, err = run(
        capsys, "compare", str(out), str(out)
    )  # the input comes from the metadata
    assert code == 0, err
    assert text.count(str(out)) == 2 and "ATE cm" in text
    assert (tmp_path / "report" / "map.png").stat().st_size > 1000
    # a reference trajectory file: here the log's own ground truth, so the same figures
    ref = tmp_path / "gt.tum"
    code, _, err = run(
        capsys,
        "export",
        str(log),
        "--format",
        "tum",
        "--topic",
        "/groundtruth/pose",
        "-o",
        str(ref),
    )
    assert code == 0, err
    code, text, err = run(capsys, "eval", str(out), "--gt-file", str(ref))
    assert code == 0, err
    ate_line = f"ATE rmse {metrics['segments']['map0']['ate_rmse'] * 100:.2f} cm"
    assert f"against {ref}" in text and ate_line in text and "map (" not in text
    code, text, err = run(capsys, "compare", str(out), "--gt-file", str(ref))
    assert code == 0 and f"{metrics['segments']['map0']['ate_rmse'] * 100:.2f}" in text, err
    code, _, err = run(capsys, "eval", str(out))
    assert code == 2 and "give the ground truth: --gt LOG, --gt-file REF.tum, or both" in err


# ----------------------------------------------------------------- vsplam plan on a run's map
@pytest.fixture(scope="module")
def run_map_logs(tmp_path_factory) -> tuple[Path, Path]:
    from test_map_inputs import _snapshot, _write_run_log, _write_sim_log

    d = tmp_path_factory.mktemp("planmap")
    sim = _write_sim_log(d / "sim.mcap")
    return _write_run_log(d / "run.mcap", _snapshot(), sim), sim


def test_plan_on_a_run_map(tmp_path: Path, capsys, run_map_logs) -> None:
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.reader import LogReader

    run_log, sim = run_map_logs
    out = tmp_path / "plan.mcap"
    code, text, err = run(
        capsys, "plan", str(run_log), "--gt", str(sim), "--start", "1.8,3.1,0",
        "--goal", "6.2,2.9,0", "-o", str(out), "--plots", str(tmp_path / "plots"),
    )  # fmt: skip
    assert code == 0, err
    assert "flat path" in text
    assert (tmp_path / "plots" / "map_grid.png").stat().st_size > 10_000
    with LogReader(out) as r:
        prof = next(r.messages([topics.PLAN_PROFILE])).message
    x, y = np.array(prof.x), np.array(prof.y)
    assert np.hypot(x - 4.0, y - 3.0).min() > 0.42 + 0.25 - 0.05  # around the pillar
    assert abs(x[-1] - 6.2) < 0.05 and abs(y[-1] - 2.9) < 0.05


def test_plan_auto_goal_with_camera_height(tmp_path: Path, capsys, run_map_logs) -> None:
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.reader import LogReader

    out = tmp_path / "plan.mcap"
    code, _, err = run(
        capsys, "plan", str(run_map_logs[0]), "--camera-height", "0.6", "--start", "0,0,3.14",
        "--goal", "auto", "-o", str(out),
    )  # fmt: skip
    assert code == 0, err
    with LogReader(out) as r:
        prof = next(r.messages([topics.PLAN_PROFILE])).message
    assert np.hypot(prof.x[-1] - prof.x[0], prof.y[-1] - prof.y[0]) >= 1.0


@pytest.mark.parametrize(
    ("start", "goal", "message"),
    [
        ("4,3,0", "6.2,2.9,0", "start (4.00, 3.00) is inside an obstacle"),
        ("1.8,3.1,0", "40,3,0", "goal (40.00, 3.00) is off the map"),
    ],
)
def test_plan_on_a_run_map_bad_poses(
    tmp_path: Path, capsys, run_map_logs, start: str, goal: str, message: str
) -> None:
    run_log, sim = run_map_logs
    code, _, err = run(
        capsys, "plan", str(run_log), "--gt", str(sim), "--start", start, "--goal", goal,
        "-o", str(tmp_path / "p.mcap"),
    )  # fmt: skip
    assert code == 2
    assert message in err and str(run_log) in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "p.mcap").exists()


def test_plan_on_a_run_map_without_points_or_scale(tmp_path: Path, capsys, run_map_logs) -> None:
    from test_map_inputs import _scene, _snapshot, _write_run_log

    empty = _write_run_log(tmp_path / "empty.mcap", _snapshot(np.zeros(len(_scene()[2]), bool)))
    code, _, err = run(
        capsys, "plan", str(empty), "--camera-height", "0.6", "--start", "0,0,0",
        "--goal", "1,0,0", "-o", str(tmp_path / "p.mcap"),
    )  # fmt: skip
    assert code == 2 and "no map points" in err and str(empty) in err
    lone = _write_run_log(tmp_path / "lone.mcap", _snapshot())  # its input log does not exist
    code, _, err = run(
        capsys, "plan", str(lone), "--start", "0,0,0", "--goal", "1,0,0",
        "-o", str(tmp_path / "p.mcap"),
    )  # fmt: skip
    assert code == 2 and "camera height is unknown" in err


def test_plan_uses_and_prints_the_runs_own_budget(tmp_path: Path, capsys) -> None:
    """A run made with another fine search radius plans with that budget, not the default."""
    from test_map_inputs import _snapshot, _write_run_log, _write_sim_log

    sim = _write_sim_log(tmp_path / "sim.mcap")
    run_log = _write_run_log(tmp_path / "run.mcap", _snapshot(), sim, {"fine_radius": 6.0}, 15.0)
    argv = ["plan", str(run_log), "--gt", str(sim), "--start", "1.8,3.1,0", "--goal", "6.2,2.9,0"]
    code, text, err = run(capsys, *argv, "-o", str(tmp_path / "p.mcap"))
    assert code == 0, err
    assert "tracker budget 6 px/frame at 15.00 frames/s" in text
    code, text, err = run(capsys, *argv, "-o", str(tmp_path / "q.mcap"), "--fps", "30")
    assert code == 0 and "tracker budget 6 px/frame at 30.00 frames/s" in text, err
