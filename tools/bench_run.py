"""``vsplam bench run``: end-to-end frames/s of ``vsplam run`` (log decode, tracking,
mapping, bundle adjustment) in one process, and milliseconds per frame for each stage.

The peer measured in the same run is decoding the log alone (read + JPEG decode of every
frame), the floor that no tracker can go below.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vsplam.datasets.log.access import iter_images
from vsplam.datasets.log.reader import LogReader
from vsplam.tools.run import RunReport, run_log

SEVEN_SCENES = (
    Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes_redkitchen" / "data"
)


@dataclass(frozen=True)
class RunBenchResult:
    log: Path
    report: RunReport
    decode_only_fps: float
    ba_ms_per_keyframe: float


def default_log(tmp: Path) -> Path:
    """The benchmarks' log, written into ``tmp``: 7-Scenes redkitchen (fx = 525) when the
    shared data is here, else the simulator's default drive."""
    if SEVEN_SCENES.is_dir():
        from vsplam.datasets.importers.sevenscenes import convert_7scenes

        out = tmp / "7scenes.mcap"
        convert_7scenes(SEVEN_SCENES, out)  # the colour camera, fx = 525
        return out
    from vsplam.datasets.sim.specs import DEMO_TRAJECTORY, DEMO_WORLD, simulate_from_specs

    out = tmp / "demo.mcap"
    simulate_from_specs(DEMO_WORLD, DEMO_TRAJECTORY, out)
    return out


def run(log: Path | None = None) -> RunBenchResult:
    from vsplam.backend.backend import GtsamBackend

    with tempfile.TemporaryDirectory(prefix="vsplam-bench-run-") as tmp:
        tmp = Path(tmp)
        src = log or default_log(tmp)
        t0 = time.perf_counter()
        n = 0
        with LogReader(src) as r:
            for f in iter_images(r):
                f.decode()
                n += 1
        decode_fps = n / (time.perf_counter() - t0)
        backend = GtsamBackend()
        report = run_log(src, tmp / "out.mcap", backend=backend)
        ba = [res.seconds * 1e3 for _, res in backend.results]
    return RunBenchResult(
        Path(src)
        if log
        else Path("(7-Scenes redkitchen, fx=525)" if SEVEN_SCENES.is_dir() else "(demo log)"),
        report,
        decode_fps,
        float(np.mean(ba)) if ba else 0.0,
    )


def format_result(r: RunBenchResult) -> str:
    rep = r.report
    lines = [
        f"bench run: {r.log}, {rep.frames} frames, one process",
        f"  vsplam run end to end   {rep.fps:8.1f} frames/s   (target >= 30)",
        f"  peer: decode only       {r.decode_only_fps:8.1f} frames/s   (ratio {rep.fps / r.decode_only_fps:.2f})",
        f"  decode                  {np.mean(rep.decode_ms):8.2f} ms/frame",
    ]
    for k, v in rep.stage_ms.items():
        lines.append(
            f"  {k:<22}  {np.sum(v) / rep.frames:8.2f} ms/frame  (median {np.median(v):.1f} ms over {len(v)} frames)"
        )
    lines.append(
        f"  bundle adjustment       {r.ba_ms_per_keyframe:8.1f} ms per keyframe (mean; in 'mapping' above)"
    )
    return "\n".join(lines)
