"""Paired statistics of the two planners over the worlds: means, paired differences,
Wilcoxon's signed-rank test and Holm's adjustment (:func:`aggregate`)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from vsplam.tools.experiment.config import DESCRIPTIVE, METRICS

if TYPE_CHECKING:
    from vsplam.tools.experiment.executor import ExperimentResult


def paired_stats(c: np.ndarray, u: np.ndarray) -> dict:
    """Over the worlds where both values are finite (the same subset for every figure): mean
    and standard deviation per planner, the paired difference C - U (mean, median), how
    often C is above or below U, and Wilcoxon's signed-rank test (two-sided; zero
    differences dropped, no test when every difference is zero)."""
    from scipy.stats import wilcoxon

    c, u = np.asarray(c, float), np.asarray(u, float)
    ok = np.isfinite(c) & np.isfinite(u)
    c, u = c[ok], u[ok]
    d = c - u
    n = len(d)
    out = {
        "n": n,
        "C_mean": float(c.mean()) if n else math.nan,
        "C_std": float(c.std(ddof=1)) if n > 1 else math.nan,
        "U_mean": float(u.mean()) if n else math.nan,
        "U_std": float(u.std(ddof=1)) if n > 1 else math.nan,
        "diff_mean": float(d.mean()) if n else math.nan,
        "diff_median": float(np.median(d)) if n else math.nan,
        "C_greater": int((d > 0).sum()),
        "C_less": int((d < 0).sum()),
        "p_wilcoxon": math.nan,
    }
    if n and np.any(d != 0):
        out["p_wilcoxon"] = float(wilcoxon(d, zero_method="wilcox").pvalue)
    return out


def holm(p: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (NaN entries are left out of the family)."""
    idx = [i for i, v in enumerate(p) if np.isfinite(v)]
    order = sorted(idx, key=lambda i: p[i])
    adj = [math.nan] * len(p)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(order) - rank) * p[i]))
        adj[i] = running
    return adj


def aggregate(res: ExperimentResult) -> dict[str, dict]:
    """:func:`paired_stats` of every statistic of ``METRICS`` over the worlds with both runs,
    with Holm's adjustment over the tracking outcomes (``p_holm``; NaN for the
    ``DESCRIPTIVE`` statistics of the path)."""
    pairs = res.paired()
    agg = {}
    for key, *_ in METRICS:
        c = np.array([p[0].get(key, math.nan) for p in pairs], float)
        u = np.array([p[1].get(key, math.nan) for p in pairs], float)
        agg[key] = paired_stats(c, u)
    tested = [k for k, *_ in METRICS if k not in DESCRIPTIVE]
    for k, q in zip(tested, holm([agg[k]["p_wilcoxon"] for k in tested]), strict=True):
        agg[k]["p_holm"] = q
    for k in DESCRIPTIVE:
        agg[k]["p_holm"] = math.nan
    return agg
