"""``vsplam bench long``: whether ``vsplam run``'s cost per frame and its memory grow with
the length of the log.

One simulator log of a long drive through one room (the demo world, a 2 m circle driven
lap after lap at 0.3 m/s, 30 frames/s) is run twice, each run in a fresh process: on its
first ``short`` frames and on all ``frames`` of it. Per run: frames/s end to end (decode,
tracking, mapping, BA in the loop, the final BA and the refined trajectory, log writing),
frames/s in consecutive windows of the drive (a cost that grows with the log shows as
falling windows), the map's size, and the peak resident memory of the process beside its
resident memory before the run (the imports). The peer is the short run in the same
benchmark: the long run's frames/s is printed as a ratio to it.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vsplam.tools.machine import python_loop_seconds

SPEED = 0.3  # m/s along the circle
RADIUS = 2.0  # m, round the demo world's centre
WINDOW = 300  # frames per window of the frames/s profile


@dataclass(frozen=True)
class LongRun:
    """One run of ``vsplam run`` over the first ``frames`` frames of the long log."""

    frames: int
    tracked: int
    keyframes: int
    points: int
    segments: int
    seconds: float  # wall clock of run_log (the final BA and refined trajectory included)
    window_fps: tuple[float, ...]  # frames/s in consecutive windows of WINDOW frames
    rss_before_mb: float  # resident memory of the process before the run (the imports)
    peak_rss_mb: float  # peak resident memory of the process

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds else 0.0


@dataclass(frozen=True)
class LongBench:
    short: LongRun
    long: LongRun
    laps: int
    sim_seconds: float  # rendering the long log
    loop_s: float  # the machine's pure-Python loop of 10^7 additions, seconds

    @property
    def fps_ratio(self) -> float:
        """Frames/s of the long run over the short run's (1: no slower per frame)."""
        return self.long.fps / self.short.fps if self.short.fps else math.nan


def _rss_mb() -> float:
    """The process's resident memory now (MB), from /proc (0 where there is none)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KB on Linux


def measure(log: Path, out: Path, frames: int, window: int = WINDOW) -> LongRun:
    """``run_log`` over the first ``frames`` frames of ``log`` in this process, with the
    frames/s of each full window of ``window`` frames and the process's memory."""
    from vsplam.tools.run import run_log

    before = _rss_mb()
    stamps: list[float] = []

    def progress(done: int, total: int) -> None:
        if done % window == 0:
            stamps.append(time.perf_counter())

    t0 = time.perf_counter()
    report = run_log(log, out, max_frames=frames, progress=progress)
    edges = np.r_[t0, stamps]
    return LongRun(
        report.frames,
        report.tracked,
        report.keyframes,
        report.points,
        report.segments,
        report.seconds,
        tuple(float(window / d) for d in np.diff(edges)),
        before,
        _peak_rss_mb(),
    )


def _child() -> None:
    """Entry point of a measuring process: ``LOG OUT FRAMES`` in argv, JSON on stdout."""
    log, out, frames = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    print(json.dumps(asdict(measure(log, out, frames))))


def _in_fresh_process(log: Path, out: Path, frames: int) -> LongRun:
    code = "from vsplam.tools.bench_long import _child; _child()"
    res = subprocess.run(
        [sys.executable, "-c", code, str(log), str(out), str(frames)],
        capture_output=True,
        text=True,
        check=False,
    )
    if res.returncode != 0:
        raise RuntimeError(f"the measuring process failed: {res.stderr.strip()[-2000:]}")
    d = json.loads(res.stdout.strip().splitlines()[-1])
    d["window_fps"] = tuple(d["window_fps"])
    return LongRun(**d)


def run(frames: int = 6000, short: int = 600) -> LongBench:
    """Simulate the long drive (``frames`` frames) and run vsplam on its first ``short``
    frames and on all of it, each in a fresh process."""
    from vsplam.datasets.sim.simulate import SimConfig
    from vsplam.datasets.sim.specs import DEMO_WORLD, TrajectorySpec, simulate_from_specs

    if not 0 < short < frames:
        raise ValueError(f"the short run needs 0 < short < frames, got {short} and {frames}")
    fps = SimConfig().fps
    lap_s = 2 * math.pi * RADIUS / SPEED
    duration = frames / fps
    laps = math.ceil(duration / lap_s)
    with tempfile.TemporaryDirectory(prefix="vsplam-bench-long-") as tmp:
        tmp = Path(tmp)
        log = tmp / "long.mcap"
        t0 = time.perf_counter()
        spec = TrajectorySpec("circle", radius=RADIUS, speed=SPEED, duration=duration, laps=laps)
        simulate_from_specs(DEMO_WORLD, spec, log)
        sim_s = time.perf_counter() - t0
        a = _in_fresh_process(log, tmp / "short.mcap", short)
        b = _in_fresh_process(log, tmp / "long-run.mcap", frames)
    return LongBench(a, b, laps, sim_s, python_loop_seconds())


def _row(name: str, r: LongRun) -> list[str]:
    w = np.array(r.window_fps) if r.window_fps else np.array([math.nan])
    return [
        f"  {name}: {r.frames} frames, {r.tracked} tracked, {r.keyframes} keyframes, "
        f"{r.points} points, {r.segments} segment(s)",
        f"    {r.fps:6.1f} frames/s end to end ({r.seconds:.1f} s); per {WINDOW}-frame window: "
        f"first {w[0]:.1f}, median {np.median(w):.1f}, last {w[-1]:.1f}, min {w.min():.1f}",
        f"    memory: {r.rss_before_mb:.0f} MB resident before the run, peak {r.peak_rss_mb:.0f} MB",
    ]


def format_result(r: LongBench) -> str:
    lines = [
        f"bench long: the demo world, a {RADIUS:g} m circle at {SPEED:g} m/s, {r.laps} "
        f"lap{'s' if r.laps != 1 else ''} "
        f"({r.long.frames} frames rendered in {r.sim_seconds:.0f} s); each run in a fresh "
        f"process; a pure-Python loop of 10^7 additions takes {r.loop_s:.2f} s here",
        *_row("short run", r.short),
        *_row("long run", r.long),
        f"  long / short frames/s {r.fps_ratio:.2f}   (target >= 0.8); long-run peak memory "
        f"{r.long.peak_rss_mb / 1024:.2f} GB   (target <= 1.5 GB)",
    ]
    return "\n".join(lines)
