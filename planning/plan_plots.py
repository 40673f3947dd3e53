"""Figures of a flatness plan: the path and constraint (7) (the paper's Fig. 2), the path
derivatives, the time scaling and the velocity profile (Fig. 3), and on a run's map the
obstacle grid with the path."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from vsplam.datasets.fileio import atomic_path
from vsplam.planning.map_inputs import MapInputs
from vsplam.planning.plan import PlanResult


def write_plan_plots(
    folder: str | Path, result: PlanResult, space: object = None, overwrite: bool = False
) -> Path:
    """``fig2_path.png`` and ``fig3_velocity.png`` in a new folder (atomically), and
    ``map_grid.png`` when ``space`` is a run's map. Needs a flatness plan."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if result.path is None or result.samples is None or result.info.flat is None:
        raise ValueError("plots show a flatness plan; this plan is an RRT")
    s, prof, start, goal = result.samples, result.profile, result.start, result.goal
    phi = result.info.flat.phi_rad_per_m
    folder = Path(folder)
    with atomic_path(folder, overwrite, folder=True) as tmp:
        fig, ax = plt.subplots(1, 2, figsize=(11, 4))
        draw_path(ax[0], s, "heading-constrained")
        ax[0].plot(
            [start[0], goal[0]], [start[1], goal[1]], "r--", label="straight (unconstrained)"
        )
        ax[0].set_aspect("equal")
        ax[0].legend(fontsize=8)
        info = result.info
        ax[0].set_title(
            f"Fig. 2(a): path, camera rotation {info.rotation_deg:.0f} deg, {info.cusps} cusps"
        )
        ax[1].plot(s["q"], np.abs(s["kappa"]), label="|dtheta/ds|")
        ax[1].axhline(phi, color="r", ls="--", label="phi")
        ax[1].set_xlabel("q")
        ax[1].legend(fontsize=8)
        ax[1].set_title("Fig. 2(b): constraint (7)")
        fig.savefig(tmp / "fig2_path.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        fig, ax = plt.subplots(1, 3, figsize=(14, 3.5))
        ax[0].plot(s["q"], s["ds_dq"], label="ds/dq")
        ax[0].plot(s["q"], s["dtheta_dq"], label="dtheta/dq")
        ax[0].legend(fontsize=8)
        ax[0].set_title("Fig. 3(a): path derivatives")
        ax[1].plot(prof.q, prof.s_max, label="s_max (admissible)")
        ax[1].plot(prof.q, prof.scale, label="dq/dt = k1 exp(-k2 q)")
        ax[1].set_yscale("log")
        ax[1].legend(fontsize=8)
        ax[1].set_title("Fig. 3(b): scaling")
        ax[2].plot(prof.t, prof.v, label="v (m/s)")
        ax[2].plot(prof.t, prof.omega, label="omega (rad/s)")
        ax[2].set_xlabel("t (s)")
        ax[2].legend(fontsize=8)
        ax[2].set_title(f"Fig. 3(c): {prof.duration:.2f} s")
        fig.savefig(tmp / "fig3_velocity.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        if isinstance(space, MapInputs):
            plot_grid(tmp / "map_grid.png", space, result)
    return folder


def draw_path(ax: Any, s: dict[str, np.ndarray], label: str, lw: float = 1.5) -> None:
    """A sampled path on matplotlib axes: driven forward solid blue, reversing dashed
    orange, a cross at every cusp, and the robot's heading every ~10% of the samples."""
    d = s.get("direction", np.ones_like(s["x"]))
    fwd = np.where(d > 0, s["y"], np.nan)
    back = np.where(d < 0, s["y"], np.nan)
    # a run of one direction is drawn up to the sample where the next one starts
    cusp = np.flatnonzero(d[1:] != d[:-1]) + 1
    for k in cusp:
        (fwd if d[k] < 0 else back)[k] = s["y"][k]
    ax.plot(s["x"], fwd, "b-", lw=lw, label=label)
    if (d < 0).any():
        ax.plot(s["x"], back, "--", color="tab:orange", lw=lw, label="reversing")
    if len(cusp):
        ax.plot(s["x"][cusp], s["y"][cusp], "kx", ms=8, mew=2, label="cusp")
    step = max(1, len(s["x"]) // 10)
    for k in range(0, len(s["x"]), step):
        c, n = math.cos(s["theta"][k]), math.sin(s["theta"][k])
        ax.arrow(s["x"][k], s["y"][k], 0.12 * c, 0.12 * n, color="0.3", width=0.008)


def plot_grid(png: Path, mi: MapInputs, result: PlanResult) -> None:
    """The obstacle grid (occupied dark, inflated orange, known light grey), the keyframe
    cameras, the obstacle circles the planner used, viewpoints and the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = mi.grid
    s, start, goal = result.samples, result.start, result.goal
    x0, y0, x1, y1 = g.bounds()
    img = np.ones((*g.shape, 3))
    img[g.known] = 0.9
    img[g.inflated & g.known] = (1.0, 0.8, 0.6)
    img[g.occupied] = 0.2
    fig, ax = plt.subplots(figsize=(8, 6.5))
    ax.imshow(img, origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest")
    ax.plot(*mi.camera_xy.T, "c.", ms=3, label="keyframe cameras")
    for o in result.circles:
        ax.add_patch(plt.Circle((o.x, o.y), o.r, fill=False, ec="m", lw=0.8))
    for v in result.viewpoints[:20]:
        ax.arrow(v.x, v.y, 0.3 * math.cos(v.theta), 0.3 * math.sin(v.theta), color="g", width=0.02)
    if s is not None:
        draw_path(ax, s, "path", lw=2)
    ax.plot(*start[:2], "go", label="start")
    ax.plot(*goal[:2], "r*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(f"run map: {g.resolution} m cells, {int(g.occupied.sum())} occupied")
    fig.savefig(png, dpi=110, bbox_inches="tight")
    plt.close(fig)
