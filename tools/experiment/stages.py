"""The stages of one world: its start/goal pair and both plans (:func:`plan_world`, with the
RRT baseline in a fresh process: :class:`vsplam.planning.rrt.RrtProcess`), then per planner the warm-up drive, the
rendered log, the vsplam run and its evaluation (:func:`run_planner`)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vsplam.datasets.errors import InputError, PlanningError
from vsplam.datasets.fileio import add_to_manifest, write_text_atomic
from vsplam.planning.config import PlanningConfig
from vsplam.planning.plan_log import read_plan_info
from vsplam.tools.experiment.config import ExperimentConfig, whole_config

if TYPE_CHECKING:
    from vsplam.tools.config import VsplamConfig
    from vsplam.tools.evaluate import Evaluation


def world_rng(config: ExperimentConfig, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([config.seed, index]))


def world_dir(out: Path, index: int) -> Path:
    return out / f"world_{index:03d}"


# ---------------------------------------------------------------------------------------
# Stage 1: a world and its two plans


def _warmup_start(pose: tuple[float, float, float], config: ExperimentConfig) -> np.ndarray:
    """(2,) where the warm-up drive begins: ``warmup_m`` behind the start pose."""
    return np.array(pose[:2]) - config.warmup_m * np.array([math.cos(pose[2]), math.sin(pose[2])])


WARMUP_STEP_M = 0.02
"""The straight run ahead of a warm-up is checked free at this spacing (m)."""


def _warmup_room(
    world, begin: np.ndarray, heading: float, warmup_m: float, config: VsplamConfig
) -> float:
    """How far the SLAM loop's warm-up may go on straight from ``begin`` (world frame) while
    its map cannot be planned on yet: past the start pose (``warmup_m`` ahead, free by the
    pair's choice) as far as the world is free for the robot, at most
    ``SplamConfig.max_warmup_m``. The operator's setup, as the start and goal are: the robot
    is set down with a straight run ahead of it."""
    from vsplam.tools.splam import SplamConfig

    limit = max(SplamConfig().max_warmup_m, warmup_m)
    d = np.arange(warmup_m, limit + 1e-9, WARMUP_STEP_M)
    xy = begin + d[:, None] * np.array([math.cos(heading), math.sin(heading)])
    free = world.inside_free_space(xy, config.planning.robot_radius)
    if free.all():
        return float(limit)
    n = int(np.argmin(free))  # free samples before the first blocked one
    return float(d[n - 2]) if n >= 2 else warmup_m  # a step short of it


PAIR_CLEARANCE_M = 0.35
"""Start and goal lie this far (m) beyond the robot radius inside the free space."""


def _sample_pair(
    world, rng: np.random.Generator, config: ExperimentConfig, margin: float, radius: float
):
    """A start and goal (x, y, theta) at least ``margin`` inside the free space,
    ``min_distance_m`` to ``max_distance_m`` apart, headings uniform, with room for the
    warm-up drive (a robot of ``radius``)."""
    from vsplam.planning.world_inputs import random_free_point

    for _ in range(1000):
        a, b = random_free_point(world, rng, margin), random_free_point(world, rng, margin)
        start = (*a, float(rng.uniform(-math.pi, math.pi)))
        goal = (*b, float(rng.uniform(-math.pi, math.pi)))
        if not config.min_distance_m <= math.dist(a, b) <= config.max_distance_m:
            continue
        line = np.linspace(_warmup_start(start, config), a, 20)
        if world.inside_free_space(line, radius).all():
            return start, goal
    raise InputError(None, "no start/goal pair at the asked distance fits in this world")


def _plan_rrt(world_yaml: Path, start, goal, output: Path, planning: PlanningConfig) -> dict:
    """The RRT plan in a fresh process (:class:`vsplam.planning.rrt.RrtProcess`: OMPL seeds its
    generator once per process, so each plan gets the stream of a new process) on the world
    as its YAML file has it, poses rounded to 6 decimals; writes the plan log and returns its
    info. :class:`PlanningError` when RRT finds no path."""
    from vsplam.datasets.sim.world import world_from_spec
    from vsplam.planning.plan import PlanLimits, Planner, plan
    from vsplam.planning.plan_log import write_plan
    from vsplam.planning.rrt import RrtProcess

    world = world_from_spec(str(world_yaml))
    limits = PlanLimits.of(None, planning)  # the RRT ignores the tracker
    with RrtProcess() as rrt:
        result = plan(
            world,
            tuple(float(f"{v:.6f}") for v in start),  # type: ignore[arg-type]
            tuple(float(f"{v:.6f}") for v in goal),  # type: ignore[arg-type]
            limits,
            Planner.RRT,
            rrt=planning.rrt,
            rrt_runner=rrt,
        )
    write_plan(output, result, overwrite=True)
    return read_plan_info(output)


def plan_world(config: VsplamConfig | ExperimentConfig, index: int, out: Path) -> dict:
    """Stage 1: world ``index``, a start/goal pair both planners solve, and both plan logs
    (the robot of the ``planning`` section)."""
    from vsplam.datasets.sim.world import World
    from vsplam.planning.budget import world_budget
    from vsplam.planning.plan import PlanLimits, Planner, plan
    from vsplam.planning.plan_log import write_plan

    whole = whole_config(config)
    config, planning = whole.experiment, whole.planning
    radius = planning.robot_radius
    folder = world_dir(out, index)
    folder.mkdir(parents=True, exist_ok=True)
    rng = world_rng(config, index)
    world = World.random(rng, config.kind)
    world_yaml = write_text_atomic(folder / "world.yaml", world.to_yaml(), overwrite=True)
    budget = world_budget(fps=config.fps, pixels_per_frame=whole.frontend.tracking.fine_radius)
    limits = PlanLimits.of(budget, planning)
    margin = radius + PAIR_CLEARANCE_M
    reasons: list[str] = []
    for attempt in range(1, config.pair_attempts + 1):
        start, goal = _sample_pair(world, rng, config, margin, radius)
        try:
            plan_c = plan(world, start, goal, limits, Planner.FLAT, path_config=planning.path)
            info_u = _plan_rrt(world_yaml, start, goal, folder / "plan_U.mcap", planning)
        except (InputError, PlanningError) as exc:
            reasons.append(str(exc))
            continue
        write_plan(folder / "plan_C.mcap", plan_c, overwrite=True)
        return {
            "world": index,
            "attempts": attempt,
            "start": list(start),
            "goal": list(goal),
            "plan": {"C": _plain(plan_c.info.to_dict()), "U": _plain(info_u)},
        }
    return {
        "world": index,
        "attempts": config.pair_attempts,
        "error": f"no start/goal pair both planners solve in {config.pair_attempts} attempts"
        + (f" (last: {reasons[-1]})" if reasons else ""),
    }


def _plain(d: dict) -> dict:
    return {k: (float(v) if isinstance(v, np.floating | float) else v) for k, v in d.items()}


# ---------------------------------------------------------------------------------------
# Stage 2: render, run, evaluate one planner's path


def warmup_ns(config: ExperimentConfig) -> int:
    """Duration of the warm-up drive: the planned motion starts this long after t = 0."""
    return round(config.warmup_m / config.warmup_speed * 1e9)


def robot_path_with_warmup(plan_log: Path, config: ExperimentConfig):
    """The plan's robot path behind the straight warm-up drive (a RobotPath)."""
    from vsplam.datasets.sim.robot import RobotPath, path_from_plan_log

    plan = path_from_plan_log(plan_log)
    start = (plan.xy[0, 0], plan.xy[0, 1], float(plan.theta[0]))
    w0 = _warmup_start(start, config)
    n = max(2, round(config.warmup_m / config.warmup_speed * 100))
    s = np.linspace(0.0, 1.0, n, endpoint=False)
    xy = w0 + s[:, None] * (plan.xy[0] - w0)
    t_w = np.round(s * config.warmup_m / config.warmup_speed * 1e9).astype(np.int64)
    shift = warmup_ns(config)
    return RobotPath(
        np.concatenate([t_w, plan.t_ns - plan.t_ns[0] + shift]),
        np.concatenate([xy, plan.xy]),
        np.concatenate([np.full(n, plan.theta[0]), plan.theta]),
    )


def run_planner(
    config: VsplamConfig | ExperimentConfig, index: int, planner: str, out: Path
) -> dict:
    """Stage 2: render the planner's path, run vsplam on it (the ``frontend`` and ``backend``
    sections) and evaluate the run."""
    from vsplam.backend.backend import GtsamBackend
    from vsplam.datasets.sim.render import RenderConfig
    from vsplam.datasets.sim.robot import Mount
    from vsplam.datasets.sim.simulate import SimConfig, simulate
    from vsplam.datasets.sim.world import World
    from vsplam.frontend.interface import NoBackend
    from vsplam.planning.plan_log import read_plan_info
    from vsplam.tools.evaluate import evaluate, write_report
    from vsplam.tools.run import run_log

    whole = whole_config(config)
    config = whole.experiment
    folder = world_dir(out, index)
    world = World.load(folder / "world.yaml")
    path = robot_path_with_warmup(folder / f"plan_{planner}.mcap", config)
    traj = path.camera_trajectory(Mount())
    sim_log, run_out = folder / f"sim_{planner}.mcap", folder / f"run_{planner}.mcap"
    t0 = time.perf_counter()
    simulate(
        world,
        traj,
        sim_log,
        config=SimConfig(
            fps=config.fps,
            seed=int(np.random.SeedSequence([config.seed, index, 1]).generate_state(1)[0]),
            render=RenderConfig(noise_sigma=config.noise_sigma),
        ),
        overwrite=True,
        source={"world": str(folder / "world.yaml"), "trajectory": f"plan_{planner}.mcap"},
    )
    t1 = time.perf_counter()
    rep = run_log(
        sim_log,
        run_out,
        config=whole.frontend,
        backend=GtsamBackend(whole.backend) if config.bundle_adjustment else NoBackend(),
        overwrite=True,
    )
    t2 = time.perf_counter()
    write_text_atomic(
        folder / f"timings_{planner}.json",
        json.dumps({"seconds_sim": t1 - t0, "seconds_run": t2 - t1}) + "\n",
        overwrite=True,
    )
    duration = float((path.t_ns[-1] - path.t_ns[0] - warmup_ns(config)) * 1e-9)  # planned part
    info = read_plan_info(folder / f"plan_{planner}.mcap")
    motion = {"rotation_deg": float(info["rotation_deg"]), "cusps": int(info["cusps"])}
    init_frame = _first_tracked_frame(run_out)
    if init_frame is None:  # never initialised: a result (the worst), not an error
        return {
            "world": index,
            "planner": planner,
            "frames": rep.frames,
            "initialized": False,
            **{k: math.nan for k in ("q1", "q2", "q3", "ate_cm", "ate_whole_cm")},
            "ate_percent_of_path": math.nan,
            "breaks": 0,
            "tracked": 0.0,
            "init_frame": None,
            "init_s": math.nan,
            "tracked_after_init": 0.0,
            "main_coverage": 0.0,
            "duration_s": duration,
            **motion,
            "keyframes": rep.keyframes,
        }
    t_from = int(path.t_ns[0]) + warmup_ns(config) if config.planned_only else None
    ev = evaluate(run_out, sim_log, t_from_ns=t_from)
    write_report(ev, folder / f"eval_{planner}", overwrite=True)
    # frames the evaluation counts from the initialisation on (it may come after the start)
    skipped = rep.frames - ev.frames  # frames before the evaluated part
    after_init = ev.frames - max(0, init_frame - skipped)
    main = ev.main
    gt_len = main.gt_path_m if main and main.gt_path_m is not None else math.nan
    row = {
        "world": index,
        "planner": planner,
        "frames": ev.frames,
        "initialized": True,
        **_tracking_stats(ev),
        "ate_percent_of_path": 100 * main.ate.rmse / gt_len
        if main and main.ate and gt_len > 0
        else math.nan,
        "tracked": ev.tracked / ev.frames if ev.frames else 0.0,
        "init_frame": init_frame,
        "init_s": init_frame / config.fps if init_frame is not None else math.nan,
        "tracked_after_init": ev.tracked / after_init if after_init > 0 else 0.0,
        "main_coverage": (main.poses if main else 0) / after_init if after_init > 0 else 0.0,
        "duration_s": duration,
        **motion,
        "keyframes": rep.keyframes,
    }
    return row


def run_reference(config: VsplamConfig | ExperimentConfig, index: int, out: Path) -> dict:
    """With ``--loop slam``: the open-loop C run on the true world (:func:`run_planner`'s C),
    as the row :data:`vsplam.tools.experiment.config.REFERENCE`."""
    from vsplam.tools.experiment.config import REFERENCE

    return {**run_planner(config, index, "C", out), "planner": REFERENCE, "loop": "world"}


def run_splam(
    config: VsplamConfig | ExperimentConfig,
    index: int,
    planner: str,
    out: Path,
    start: list[float],
    goal: list[float],
) -> dict:
    """Stage 2 of ``--loop slam``: the robot drives from ``warmup_m`` behind the world's start
    pose (its warm-up ends there) to the goal, planning on vsplam's own map as it goes (C: the
    flatness planner, U: the RRT), and the run is evaluated after the warm-up. The row has the
    statistics of :func:`run_planner` and the drive's outcome (reached, collisions, replans)."""
    from vsplam.datasets.sim.world import World
    from vsplam.planning.plan import Planner
    from vsplam.tools.evaluate import evaluate, write_report
    from vsplam.tools.splam import SplamConfig, splam

    whole = whole_config(config)
    config = whole.experiment
    folder = world_dir(out, index)
    world = World.load(folder / "world.yaml")
    w0 = _warmup_start(tuple(start), config)  # type: ignore[arg-type]
    sc = SplamConfig(
        warmup_m=config.warmup_m,
        warmup_speed=config.warmup_speed,
        max_warmup_m=_warmup_room(world, w0, float(start[2]), config.warmup_m, whole),
        noise_sigma=config.noise_sigma,
        seed=int(np.random.SeedSequence([config.seed, index, 1]).generate_state(1)[0]),
    )
    drive_dir = folder / f"splam_{planner}"
    res = splam(
        world,
        (float(w0[0]), float(w0[1]), float(start[2])),
        tuple(goal),  # type: ignore[arg-type]
        drive_dir,
        config=whole,
        splam_config=sc,
        fps=config.fps,
        overwrite=True,
        planner=Planner.FLAT if planner == "C" else Planner.RRT,
    )
    row: dict = {
        "world": index,
        "planner": planner,
        "loop": "slam",
        "outcome": str(res.outcome),
        "reason": res.reason,
        "reached": float(res.reached),
        "collisions": res.collisions,
        "replans": res.replans,
        "goal_error_m": res.goal_error_m,
        "duration_s": res.duration_s,
        "rotation_deg": res.rotation_deg,
        "cusps": res.cusps,
        "losses": res.losses,
        "frames": res.frames,
        "keyframes": res.keyframes,
    }
    run_out, sim_log = drive_dir / "run.mcap", drive_dir / "sim.mcap"
    add_to_manifest(drive_dir, "eval")  # a rerun's splam() clears it with the logs
    if _first_tracked_frame(run_out) is None:
        return {
            **row,
            "initialized": False,
            **{k: math.nan for k in ("q1", "q2", "q3", "ate_cm", "ate_whole_cm")},
            "breaks": 0,
            "tracked_after_init": 0.0,
            "main_coverage": 0.0,
        }
    t_from = round(res.warmup_end_s * 1e9) if res.warmup_end_s is not None else None
    ev = evaluate(run_out, sim_log, t_from_ns=t_from if config.planned_only else None)
    write_report(ev, drive_dir / "eval", overwrite=True)  # eval_C is the open-loop reference's
    main = ev.main
    return {
        **row,
        "initialized": True,
        **_tracking_stats(ev),
        "tracked_after_init": ev.tracked / ev.frames if ev.frames else 0.0,
        "main_coverage": (main.poses if main else 0) / ev.frames if ev.frames else 0.0,
    }


def _tracking_stats(ev: Evaluation) -> dict:
    """Q1-Q3, ATE of the main segment and of all segments (cm), breaks of an evaluation."""
    main = ev.main
    return {
        "q1": ev.q1,
        "q2": ev.q2,
        "q3": ev.q3,
        "ate_cm": 100 * main.ate.rmse if main and main.ate else math.nan,
        "ate_whole_cm": 100 * ev.whole.ate_rmse if ev.whole else math.nan,
        "breaks": ev.breaks,
    }


def _first_tracked_frame(run_out: Path) -> int | None:
    """Index of the first frame with a pose (the map's initialisation), or None."""
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.reader import LogReader

    with LogReader(run_out) as r:
        for k, m in enumerate(r.messages([topics.SLAM_TRACKING])):
            if m.message.quality in ("good", "poor"):
                return k
    return None
