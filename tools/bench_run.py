"""``vsplam bench run``: end-to-end frames/s of ``vsplam run`` (log decode, tracking,
mapping, bundle adjustment) in one process, and milliseconds per frame for each stage.

Two peers are timed in the same run on the same frames: decoding the log alone (read +
JPEG decode of every frame), the floor that no tracker can go below, and a minimal OpenCV
visual odometry (:mod:`vsplam.tools.vo_peer`: FAST, pyramidal Lucas-Kanade,
``solvePnPRansac`` against triangulated points); vsplam's per-frame cost (decode excluded) is
printed as a ratio to the odometry's, beside the machine's Python loop time.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vsplam.datasets.log.access import iter_images
from vsplam.datasets.log.reader import LogReader
from vsplam.tools.config import VsplamConfig
from vsplam.tools.machine import python_loop_seconds
from vsplam.tools.run import RunReport, run_log
from vsplam.tools.vo_peer import VoResult, opencv_odometry

SEVEN_SCENES = (
    Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes_redkitchen" / "data"
)


@dataclass(frozen=True)
class RunBenchResult:
    log: Path
    report: RunReport
    decode_only_fps: float
    ba_ms_per_keyframe: float
    odometry: VoResult
    loop_s: float  # the machine's pure-Python loop of 10^7 additions, seconds

    @property
    def vsplam_ms_per_frame(self) -> float:
        """vsplam's cost per frame without the decode (tracking, mapping, BA, log writing)."""
        rep = self.report
        return rep.seconds * 1e3 / max(rep.frames, 1) - float(np.mean(rep.decode_ms))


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


def run(log: Path | None = None, config: VsplamConfig | None = None) -> RunBenchResult:
    """The benchmark on ``log`` (default :func:`default_log`) with the ``frontend`` and
    ``backend`` sections of ``config`` (default: the defaults)."""
    from vsplam.backend.backend import GtsamBackend

    config = config or VsplamConfig()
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
        backend = GtsamBackend(config.backend)
        report = run_log(src, tmp / "out.mcap", config=config.frontend, backend=backend)
        ba = [res.seconds * 1e3 for _, res in backend.results]
        odometry = opencv_odometry(src)
    return RunBenchResult(
        Path(src)
        if log
        else Path("(7-Scenes redkitchen, fx=525)" if SEVEN_SCENES.is_dir() else "(demo log)"),
        report,
        decode_fps,
        float(np.mean(ba)) if ba else 0.0,
        odometry,
        python_loop_seconds(),
    )


def format_result(r: RunBenchResult) -> str:
    rep = r.report
    vo = r.odometry
    lines = [
        f"bench run: {r.log}, {rep.frames} frames, one process; a pure-Python loop of 10^7 "
        f"additions takes {r.loop_s:.2f} s here",
        f"  vsplam run end to end   {rep.fps:8.1f} frames/s   (target >= 30)",
        f"  peer: decode only       {r.decode_only_fps:8.1f} frames/s   (ratio {rep.fps / r.decode_only_fps:.2f})",
        f"  decode                  {np.mean(rep.decode_ms):8.2f} ms/frame",
        f"  vsplam without decode   {r.vsplam_ms_per_frame:8.2f} ms/frame",
        f"  peer: OpenCV odometry   {vo.ms_per_frame:8.2f} ms/frame over {vo.frames} frames, "
        f"{vo.tracked} with a pose{'' if not vo.stopped else f'; stopped at {vo.stopped}'}"
        f"   (vsplam / odometry {r.vsplam_ms_per_frame / max(vo.ms_per_frame, 1e-9):.2f}, "
        "target <= 2)",
    ]
    for k, v in rep.stage_ms.items():
        lines.append(
            f"  {k:<22}  {np.sum(v) / rep.frames:8.2f} ms/frame  (median {np.median(v):.1f} ms over {len(v)} frames)"
        )
    lines.append(
        f"  bundle adjustment       {r.ba_ms_per_keyframe:8.1f} ms per keyframe (mean; in 'mapping' above)"
    )
    return "\n".join(lines)
