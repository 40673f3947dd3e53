"""The machine's speed, printed beside every absolute time a benchmark reports."""

from __future__ import annotations

import time


def python_loop_seconds() -> float:
    """Seconds of a pure-Python loop of 10^7 additions (about 3 s on the 2-core reference
    machine, some 4x slower than a desktop)."""
    t0 = time.perf_counter()
    total = 0
    for i in range(10**7):
        total += i
    return time.perf_counter() - t0
