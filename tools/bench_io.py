"""``vsplam bench io``: writing and reading 640x480 JPEG frames through a log, against
reading the same JPEG files straight from disk in the same run.

Both readers run warm (files in the page cache), alternating, ``repeats`` times; the figures
are medians. "Reading a log" means what every consumer does: iterate the image topic, decode
each message and get its JPEG bytes (CRC-checked chunks).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vsplam.datasets.log import messages, topics
from vsplam.datasets.log.access import iter_images
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.log.writer import LogWriter


@dataclass(frozen=True)
class IoBenchResult:
    frames: int
    mean_jpeg_bytes: float
    write_msgs_per_s: float
    read_log_msgs_per_s: float
    read_files_msgs_per_s: float

    @property
    def read_ratio(self) -> float:
        """Time to read the log / time to read the bare files (target <= 1.5)."""
        return self.read_files_msgs_per_s / self.read_log_msgs_per_s


def synthetic_jpegs(n: int, rng: np.random.Generator) -> list[bytes]:
    """n textured 640x480 JPEGs (quality 90) of a drifting random-blob scene."""
    base = cv2.GaussianBlur((rng.random((600, 800)) * 255).astype(np.uint8), (0, 0), 3)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    out = []
    for i in range(n):
        x, y = int(80 + 60 * np.sin(i / 40)), int(60 + 40 * np.cos(i / 55))
        out.append(
            cv2.imencode(".jpg", base[y : y + 480, x : x + 640], [cv2.IMWRITE_JPEG_QUALITY, 90])[
                1
            ].tobytes()
        )
    return out


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def run(frames: int = 300, repeats: int = 5, seed: int = 0) -> IoBenchResult:
    jpegs = synthetic_jpegs(frames, np.random.default_rng(seed))
    with tempfile.TemporaryDirectory(prefix="vsplam-bench-io-") as tmp:
        tmp = Path(tmp)
        files = []
        for i, data in enumerate(jpegs):
            files.append(tmp / f"{i:06d}.jpg")
            files[-1].write_bytes(data)
        period = 33_333_333

        def write_log(k: int) -> None:
            with LogWriter(tmp / f"w{k}.mcap") as w:
                for i, data in enumerate(jpegs):
                    w.write(
                        topics.IMAGE,
                        messages.compressed_image_msg(i * period, data, "jpeg"),
                        i * period,
                    )

        def read_log() -> None:
            total = 0
            with LogReader(tmp / "w0.mcap") as r:
                for frame in iter_images(r):
                    total += len(frame.data)
            assert total == sum(map(len, jpegs))

        def read_files() -> None:
            total = 0
            for f in files:
                total += len(f.read_bytes())
            assert total == sum(map(len, jpegs))

        write_times = [_time(lambda k=k: write_log(k)) for k in range(repeats)]
        read_log(), read_files()  # warm the page cache for both
        log_times, file_times = [], []
        for _ in range(repeats):
            log_times.append(_time(read_log))
            file_times.append(_time(read_files))
    med = statistics.median
    return IoBenchResult(
        frames=frames,
        mean_jpeg_bytes=float(np.mean([len(j) for j in jpegs])),
        write_msgs_per_s=frames / med(write_times),
        read_log_msgs_per_s=frames / med(log_times),
        read_files_msgs_per_s=frames / med(file_times),
    )


def format_result(r: IoBenchResult) -> str:
    return "\n".join(
        [
            f"bench io: {r.frames} frames 640x480 JPEG (mean {r.mean_jpeg_bytes / 1e3:.1f} kB), medians",
            f"  write log          {r.write_msgs_per_s:10.0f} msg/s",
            f"  read log           {r.read_log_msgs_per_s:10.0f} msg/s",
            f"  read bare files    {r.read_files_msgs_per_s:10.0f} msg/s",
            f"  ratio read log / read files (time): {r.read_ratio:.2f}  (target <= 1.5)",
        ]
    )
