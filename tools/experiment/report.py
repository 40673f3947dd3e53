"""The experiment's report: the table in the paper's form with the aggregate
(:func:`format_table`), ``results.json``, the figures and ``index.md`` (:func:`write_outputs`),
and the command that reproduces it (:func:`reproduce_command`)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vsplam.datasets.fileio import atomic_path, write_text_atomic
from vsplam.tools.experiment.config import (
    AGG_FORMAT,
    DESCRIPTIVE,
    METRICS,
    PLANNERS,
    REFERENCE,
    ExperimentConfig,
    whole_config,
)
from vsplam.tools.experiment.stages import world_dir
from vsplam.tools.experiment.statistics import aggregate, paired_stats

if TYPE_CHECKING:
    from vsplam.tools.config import VsplamConfig
    from vsplam.tools.experiment.executor import ExperimentResult


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _fmt(fmt: str, v: float) -> str:
    return "n/a" if v is None or not np.isfinite(v) else fmt.format(v)


def metrics_of(res: ExperimentResult) -> tuple[tuple[str, str, str, bool], ...]:
    """The ``METRICS`` some row has (the SLAM loop's only with ``--loop slam``)."""
    return tuple(m for m in METRICS if any(m[0] in r for r in res.rows))


def format_table(res: ExperimentResult) -> str:
    """Markdown: the per-world table in the paper's form and the aggregate."""
    pairs = res.paired()
    metrics = metrics_of(res)
    head = "| world | " + " | ".join(f"{t} C | {t} U" for _, t, _, _ in metrics) + " |"
    lines = [head, "|" + "---|" * (1 + 2 * len(metrics))]
    for c, u in pairs:
        cells = []
        for key, _t, fmt, _ in metrics:
            # rows of an older run may lack a statistic
            cells += [_fmt(fmt, c.get(key, math.nan)), _fmt(fmt, u.get(key, math.nan))]
        lines.append(f"| {c['world']} | " + " | ".join(cells) + " |")
    agg = aggregate(res)
    lines += [
        "",
        f"Aggregate over {len(pairs)} worlds (n: worlds where both values exist; mean ± "
        "standard deviation; paired difference C − U; 'better' counts the worlds where one "
        "planner's value is the better one; Wilcoxon signed-rank test, two-sided, and "
        f"Holm's adjustment over the {len(METRICS) - len(DESCRIPTIVE)} tracking statistics "
        "(not the path's or the drive's); a run that never initialised has no "
        "Q1-Q3 or ATE):",
        "",
        "| statistic | n | C | U | C − U (mean) | C better / U better | p | p (Holm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for key, title, fmt, larger_better in metrics:
        a = agg[key]
        f = AGG_FORMAT.get(key, fmt)
        better = (a["C_greater"], a["C_less"]) if larger_better else (a["C_less"], a["C_greater"])
        lines.append(
            f"| {title} | {a['n']} | {_fmt(f, a['C_mean'])} ± {_fmt(f, a['C_std'])} "
            f"| {_fmt(f, a['U_mean'])} ± {_fmt(f, a['U_std'])} "
            f"| {_fmt(f, a['diff_mean'])} | {better[0]} / {better[1]} "
            f"| {_fmt('{:.3g}', a['p_wilcoxon'])} | {_fmt('{:.3g}', a['p_holm'])} |"
        )
    lines += _reference_lines(res)
    drives = [r for r in res.rows if "outcome" in r and "error" not in r]
    if drives:  # the SLAM loop's: how each drive ended, and why
        lines += ["", "How the drives ended:", ""]
        lines += [
            f"- world {r['world']} {r['planner']}: {r['outcome']} ({r.get('reason', '')})"
            for r in drives
        ]
    skipped = [w for w in res.worlds if "error" in w]
    failed = [r for r in res.rows if "error" in r]
    if skipped or failed:
        lines.append("")
        for w in skipped:
            lines.append(f"- world {w['world']} skipped: {w['error']}")
        for r in failed:
            lines.append(f"- world {r['world']} {r['planner']} failed: {r['error']}")
    return "\n".join(lines)


REFERENCE_METRICS = ("q1", "q2", "breaks", "tracked_after_init", "ate_cm")
"""The tracking statistics C-slam is compared on with the open-loop reference."""


def reference_stats(res: ExperimentResult) -> dict[str, dict]:
    """C-slam against the open-loop C on the true world (:data:`REFERENCE`), per statistic of
    :data:`REFERENCE_METRICS` (:func:`paired_stats`, C-slam as "C", the reference as "U");
    empty without reference rows (``--loop world``)."""
    by = {(r["world"], r["planner"]): r for r in res.rows if "error" not in r}
    worlds = [w["world"] for w in res.worlds if (w["world"], "C") in by]
    worlds = [w for w in worlds if (w, REFERENCE) in by]
    if not worlds:
        return {}
    return {
        key: paired_stats(
            np.array([by[(w, "C")].get(key, math.nan) for w in worlds], float),
            np.array([by[(w, REFERENCE)].get(key, math.nan) for w in worlds], float),
        )
        for key in REFERENCE_METRICS
    }


def _reference_lines(res: ExperimentResult) -> list[str]:
    stats = reference_stats(res)
    if not stats:
        return []
    titles = {key: (title, fmt) for key, title, fmt, _ in METRICS}
    lines = [
        "",
        f"C-slam against the open-loop reference ({REFERENCE}: C's path planned on the true "
        "world before the run, rendered and tracked; the same worlds and pairs; Wilcoxon "
        "signed-rank test, two-sided, not in the Holm family):",
        "",
        "| statistic | n | C-slam | open-loop C | ratio | p |",
        "|---|---|---|---|---|---|",
    ]
    for key, a in stats.items():
        title, fmt = titles[key]
        f = AGG_FORMAT.get(key, fmt)
        ratio = a["C_mean"] / a["U_mean"] if a["U_mean"] else math.nan
        lines.append(
            f"| {title} | {a['n']} | {_fmt(f, a['C_mean'])} | {_fmt(f, a['U_mean'])} "
            f"| {_fmt('{:.2f}', ratio)} | {_fmt('{:.3g}', a['p_wilcoxon'])} |"
        )
    return lines


def write_outputs(res: ExperimentResult) -> None:
    out = res.out
    table = format_table(res)
    write_text_atomic(out / "table1.md", table + "\n", overwrite=True)
    payload = {
        "config": res.config.to_dict(),
        "seconds": res.seconds,
        "worlds": res.worlds,
        "rows": res.rows,
        "aggregate": aggregate(res),
    }
    reference = reference_stats(res)
    if reference:
        payload["reference"] = reference
    write_text_atomic(
        out / "results.json",
        json.dumps(payload, indent=1, default=_json_default) + "\n",
        overwrite=True,
    )
    figs = []
    if res.paired():
        figs.append(_plot_paired(res))
    for w in res.worlds:
        if "error" not in w:
            figs.append(_plot_world(res, w))
    write_text_atomic(out / "index.md", _index(res, table, figs), overwrite=True)


def _plot_paired(res: ExperimentResult) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = res.paired()
    keys = [m for m in metrics_of(res) if m[0] not in DESCRIPTIVE]
    fig, axes = plt.subplots(1, len(keys), figsize=(2.3 * len(keys), 3.4))
    for ax, (key, title, *_) in zip(axes, keys, strict=True):
        c = np.array([p[0][key] for p in pairs], float)
        u = np.array([p[1][key] for p in pairs], float)
        for a, b in zip(c, u, strict=True):
            ax.plot([0, 1], [a, b], "-", color="0.7", lw=0.8)
        ax.plot(np.zeros(len(c)), c, "o", color="tab:blue", ms=4)
        ax.plot(np.ones(len(u)), u, "o", color="tab:red", ms=4)
        ax.set_xticks([0, 1], ["C", "U"])
        ax.set_xlim(-0.4, 1.4)
        ax.set_title(title, fontsize=9)
    fig.suptitle(f"Table I over {len(pairs)} worlds: C (constrained) vs U (RRT)", fontsize=10)
    fig.tight_layout()
    name = "fig_table1.png"
    _savefig(fig, res.out / name)
    plt.close(fig)
    return name


def _plot_world(res: ExperimentResult, w: dict) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vsplam.datasets.log import topics
    from vsplam.datasets.log.reader import LogReader
    from vsplam.datasets.sim.world import World

    folder = world_dir(res.out, w["world"])
    world = World.load(folder / "world.yaml")
    fig, ax = plt.subplots(figsize=(6, 4.5))
    b = world.boundary()
    ax.fill(b[:, 0], b[:, 1], color="0.95", ec="k", lw=1)
    for fp in world.obstacle_polygons():
        ax.fill(fp[:, 0], fp[:, 1], color="0.6")
    for p, color in (("C", "tab:blue"), ("U", "tab:red")):
        f = folder / f"plan_{p}.mcap"
        if not f.is_file():
            continue
        with LogReader(f) as r:
            prof = next(r.messages([topics.PLAN_PROFILE])).message
        ax.plot(prof.x, prof.y, "-", color=color, label=f"{p} ({prof.t[-1]:.1f} s)")
    s, g = w["start"], w["goal"]
    for (x, y, th), m in ((s, "go"), (g, "r^")):
        ax.plot(x, y, m)
        ax.arrow(x, y, 0.4 * math.cos(th), 0.4 * math.sin(th), head_width=0.08, color="k")
    rows = {r["planner"]: r for r in res.rows if r["world"] == w["world"] and "error" not in r}
    title = f"world {w['world']}"
    for p in PLANNERS:
        if p in rows:
            title += f"   {p}: breaks {rows[p]['breaks']}, Q1 {rows[p]['q1']:.2f}"
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")
    ax.legend(fontsize=8, loc="best")
    name = f"{folder.name}/paths.png"
    _savefig(fig, res.out / name)
    plt.close(fig)
    return name


def _savefig(fig, path: Path) -> None:
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight")


def reproduce_command(config: VsplamConfig | ExperimentConfig, out: str) -> str:
    """The command line that reproduces an experiment (the CLI's options; ``--config`` with
    the folder's ``config.yaml``, and another output folder, when a setting the options do not
    cover is not the default)."""
    whole = whole_config(config)
    c = whole.experiment
    cmd = f"vsplam experiment table1 --worlds {c.worlds} --seed {c.seed}"
    if c.kind != ExperimentConfig.kind:
        cmd += f" --kind {c.kind}"
    if not c.bundle_adjustment:
        cmd += " --no-ba"
    if c.loop != ExperimentConfig.loop:
        cmd += f" --loop {c.loop}"
    options = ("worlds", "seed", "kind", "bundle_adjustment", "loop")
    rest = dataclasses.replace(
        whole,
        experiment=dataclasses.replace(c, **{k: getattr(ExperimentConfig, k) for k in options}),
    )
    if rest != type(whole)():  # the folder's config, into another folder
        return cmd + f" --config {out}/config.yaml -o {out}-repro"
    return cmd + f" -o {out}"


def _index(res: ExperimentResult, table: str, figs: list[str]) -> str:
    c = res.config.experiment
    lines = [
        "# vsplam experiment: the paper's Table I",
        "",
        f"{len(res.paired())} of {c.worlds} worlds ({c.kind}, seed {c.seed}) with both runs; "
        f"{res.seconds:.0f} s. C: flatness planner with depth-driven limits and its velocity "
        "profile; U: RRT at the robot's maximum speed, turning on the spot.",
        "",
        f"Reproduce: `{reproduce_command(res.config, res.out.name)}`",
        "",
        table,
        "",
    ]
    for f in figs:
        lines += [f"![{f}]({f})", ""]
    lines += [
        (
            "Logs (MCAP, open in Foxglove) per world: `world_NNN/plan_{C,U}.mcap` (the plans "
            "on the true world); the open-loop reference C's `sim_C.mcap` (rendered camera + "
            "ground truth), `run_C.mcap` (vsplam output) and evaluation `eval_C/`; the SLAM "
            "loop's drives in `world_NNN/splam_{C,U}/` (`loop.mcap`, `run.mcap`, `sim.mcap`, "
            "`result.json`, `eval/`)."
            if c.loop == "slam"
            else "Logs (MCAP, open in Foxglove) per world: `world_NNN/plan_{C,U}.mcap`, "
            "`sim_{C,U}.mcap` (rendered camera + ground truth), `run_{C,U}.mcap` (vsplam "
            "output); evaluation reports in `world_NNN/eval_{C,U}/`."
        ),
        "",
    ]
    return "\n".join(lines)
