"""``vsplam bench long``: the measurement of one run (windows, memory), the figures, the CLI."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from vsplam.datasets.sim.specs import DEMO_WORLD, TrajectorySpec, simulate_from_specs
from vsplam.tools import bench_long
from vsplam.tools.bench_long import LongBench, LongRun
from vsplam.tools.cli import main


def test_a_run_is_measured_per_window_with_its_memory(tmp_path: Path) -> None:
    log = tmp_path / "drive.mcap"
    spec = TrajectorySpec("circle", radius=2.0, speed=0.3, duration=3.0)
    simulate_from_specs(DEMO_WORLD, spec, log)  # 90 frames
    r = bench_long.measure(log, tmp_path / "out.mcap", frames=80, window=20)
    assert r.frames == 80 and r.keyframes >= 2 and r.segments == 1
    assert len(r.window_fps) == 4 and all(f > 0 for f in r.window_fps)
    # the windows cover the frames: their time is at most the run's
    assert sum(20 / f for f in r.window_fps) <= r.seconds + 1e-6
    assert r.fps == pytest.approx(80 / r.seconds)
    assert r.peak_rss_mb >= r.rss_before_mb > 0


def _run(frames: int, seconds: float, peak: float) -> LongRun:
    return LongRun(frames, frames, 10, 1000, 1, seconds, (30.0, 29.0, 28.0), 150.0, peak)


def test_the_figures_compare_the_long_run_with_the_short_one() -> None:
    r = LongBench(_run(600, 20.0, 300.0), _run(6000, 250.0, 900.0), 5, 60.0, 3.0)
    assert r.fps_ratio == pytest.approx((6000 / 250) / (600 / 20))
    text = bench_long.format_result(r)
    assert "5 laps" in text and "long / short frames/s 0.80" in text and "0.88 GB" in text
    assert "10^7 additions takes 3.00 s" in text
    empty = LongBench(_run(600, 0.0, 300.0), _run(6000, 250.0, 900.0), 1, 60.0, 3.0)
    assert math.isnan(empty.fps_ratio)


def test_the_short_run_must_be_shorter(capsys) -> None:
    assert main(["bench", "long", "--frames", "100", "--short", "100"]) != 0
    assert "--short (100) must be less than --frames (100)" in capsys.readouterr().err
    with pytest.raises(ValueError, match="short < frames"):
        bench_long.run(frames=10, short=10)
