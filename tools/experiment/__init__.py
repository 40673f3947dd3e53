"""``vsplam experiment table1``: the paper's Table I over many random worlds.

For every world (a random simulator room, reproducible from ``--seed`` and its index):

1. **Plan.** A start/goal pair (x, y, theta) in the free space, at least ``min_distance_m``
   apart, headings uniform; C is the flatness planner with depth-driven limits and its
   velocity profile (:func:`vsplam.tools.plan_cli.plan_on_world`), U the RRT baseline driven
   at the robot's maximum speed with turns on the spot (:func:`plan_rrt`). A pair is kept
   when both planners find a path; up to ``pair_attempts`` pairs are tried per world.
2. **Render** both robot paths with the simulator at ``fps``, each behind the same straight
   warm-up drive of ``warmup_m`` metres that ends at the start pose (so both runs get the
   same chance to initialise the monocular map before the planned motion begins).
3. **Run** vsplam (frontend + GTSAM bundle adjustment) on both logs and **evaluate** them
   against the simulator's ground truth: Q1, Q2, Q3 (the paper's statistics), ATE (Sim(3),
   main segment and every segment aligned on its own), breaks and the fraction of frames
   tracked.

Every log is kept as MCAP in ``OUT/world_NNN/``: ``plan_C.mcap``, ``plan_U.mcap``,
``sim_C.mcap``, ``sim_U.mcap``, ``run_C.mcap``, ``run_U.mcap``, plus ``eval_C/`` and
``eval_U/`` (metrics.json and plots) and ``result.json``. ``OUT/`` gets ``table1.md`` (per
world and aggregated: mean, standard deviation, paired differences C - U with Wilcoxon's
signed-rank test), ``results.json``, ``fig_table1.png`` and ``index.md``.

Worlds run in parallel processes (``jobs``); with ``scheduler="tcp://HOST:PORT"`` the same
tasks go to a Dask cluster (extra ``cluster``), whose workers must see ``OUT`` at the same path.
OMPL's random generator can be seeded only once per process, so the RRT baseline is planned by
a library call (:func:`rrt_child`) in a fresh Python process: the same world gives the same U
path whatever else the worker process did before.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import logging
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from vsplam.datasets.errors import InputError, OutputExistsError, PlanningError, VsplamError
from vsplam.datasets.fileio import (
    MARKER,
    add_to_manifest,
    atomic_path,
    clear_vsplam_folder,
    is_vsplam_folder,
    write_text_atomic,
)
from vsplam.tools.experiment.config import ExperimentConfig

log = logging.getLogger(__name__)

PLANNERS = ("C", "U")
# (key in a result row, column title, format, True when larger is better)
METRICS = (
    ("q1", "Q1", "{:.3f}", True),
    ("q2", "Q2 (frames)", "{:.1f}", True),
    ("q3", "Q3 (px)", "{:.1f}", True),
    ("ate_cm", "ATE main (cm)", "{:.2f}", False),
    ("ate_whole_cm", "ATE all segs (cm)", "{:.2f}", False),
    ("breaks", "breaks", "{:.0f}", False),
    ("tracked_after_init", "tracked after init", "{:.1%}", True),
    ("main_coverage", "in main segment", "{:.1%}", True),
    ("duration_s", "duration (s)", "{:.1f}", False),
)


# aggregate rows of integer statistics need decimals
AGG_FORMAT = {"breaks": "{:.2f}"}


def world_rng(config: ExperimentConfig, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([config.seed, index]))


def world_dir(out: Path, index: int) -> Path:
    return out / f"world_{index:03d}"


# ---------------------------------------------------------------------------------------
# Stage 1: a world and its two plans


def _warmup_start(pose: tuple[float, float, float], config: ExperimentConfig) -> np.ndarray:
    """(2,) where the warm-up drive begins: ``warmup_m`` behind the start pose."""
    return np.array(pose[:2]) - config.warmup_m * np.array([math.cos(pose[2]), math.sin(pose[2])])


def _sample_pair(world, rng: np.random.Generator, config: ExperimentConfig, margin: float):
    """A start and goal (x, y, theta) in the free space, ``min_distance_m`` to
    ``max_distance_m`` apart, headings uniform, with room for the warm-up drive."""
    from vsplam.planning.world_inputs import random_free_point

    for _ in range(1000):
        a, b = random_free_point(world, rng, margin), random_free_point(world, rng, margin)
        start = (*a, float(rng.uniform(-math.pi, math.pi)))
        goal = (*b, float(rng.uniform(-math.pi, math.pi)))
        if not config.min_distance_m <= math.dist(a, b) <= config.max_distance_m:
            continue
        line = np.linspace(_warmup_start(start, config), a, 20)
        if world.inside_free_space(line, config.robot_radius).all():
            return start, goal
    raise InputError(None, "no start/goal pair at the asked distance fits in this world")


def _rrt_subprocess(world_yaml: Path, start, goal, output: Path, radius: float) -> dict:
    """The RRT plan in a fresh process (OMPL seeds its generator once per process, so each plan
    gets the stream of a new process); writes the plan log and returns its info. The query
    goes in as JSON, poses rounded to 6 decimals; :class:`PlanningError` when RRT finds no
    path."""
    request = {
        "world": str(world_yaml),
        "start": [float(f"{v:.6f}") for v in start],
        "goal": [float(f"{v:.6f}") for v in goal],
        "radius": float(radius),
        "output": str(output),
    }
    code = "from vsplam.tools.experiment import rrt_child; rrt_child()"
    proc = subprocess.run(
        [sys.executable, "-c", code],
        input=json.dumps(request),
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
    )
    try:
        answer = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):  # a crash: not a property of the pair, do not resample
        raise VsplamError(
            f"the RRT process failed ({proc.returncode}): {proc.stderr.strip()}"
        ) from None
    if "no_path" in answer:
        raise PlanningError(f"RRT: {answer['no_path']}")
    return _plan_info(output)


def _plan_info(plan_log: Path) -> dict:
    """The planner's info of a plan log (its /plan/profile's YAML)."""
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.reader import LogReader

    with LogReader(plan_log) as r:
        prof = next(r.messages([topics.PLAN_PROFILE])).message
    return yaml.safe_load(prof.info_yaml)


def rrt_child() -> None:
    """The RRT process of :func:`_rrt_subprocess`: a JSON query on stdin, a JSON answer (the
    plan's info, or why there is no path) as the last line of stdout."""
    from vsplam.datasets.sim.world import world_from_spec
    from vsplam.planning.limits import RobotLimits
    from vsplam.tools.plan_cli import plan_rrt, write_plan

    q = json.loads(sys.stdin.read())
    try:
        world = world_from_spec(q["world"])
        prof, info = plan_rrt(
            world, tuple(q["start"]), tuple(q["goal"]), RobotLimits(), q["radius"]
        )
    except (PlanningError, InputError) as exc:
        print(json.dumps({"no_path": str(exc)}))
        return
    write_plan(Path(q["output"]), prof, info, overwrite=True)
    print(json.dumps({"written": q["output"]}))


def plan_world(config: ExperimentConfig, index: int, out: Path) -> dict:
    """Stage 1: world ``index``, a start/goal pair both planners solve, and both plan logs."""
    from vsplam.datasets.sim.simulate import DEFAULT_CAMERA
    from vsplam.datasets.sim.world import World
    from vsplam.planning.limits import RobotLimits
    from vsplam.tools.plan_cli import plan_on_world, world_budget, write_plan

    folder = world_dir(out, index)
    folder.mkdir(parents=True, exist_ok=True)
    rng = world_rng(config, index)
    world = World.random(rng, config.kind)
    world_yaml = write_text_atomic(folder / "world.yaml", world.to_yaml(), overwrite=True)
    robot = RobotLimits()
    budget = world_budget(config.fps, DEFAULT_CAMERA.fx)
    margin = config.robot_radius + 0.35
    reasons: list[str] = []
    for attempt in range(1, config.pair_attempts + 1):
        start, goal = _sample_pair(world, rng, config, margin)
        try:
            _path, prof_c, info_c = plan_on_world(
                world, start, goal, budget, robot, config.robot_radius
            )
            info_u = _rrt_subprocess(
                world_yaml, start, goal, folder / "plan_U.mcap", config.robot_radius
            )
        except (InputError, PlanningError) as exc:
            reasons.append(str(exc))
            continue
        write_plan(folder / "plan_C.mcap", prof_c, info_c, overwrite=True)
        return {
            "world": index,
            "attempts": attempt,
            "start": list(start),
            "goal": list(goal),
            "plan": {"C": _plain(info_c), "U": _plain(info_u)},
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


def run_planner(config: ExperimentConfig, index: int, planner: str, out: Path) -> dict:
    """Stage 2: render the planner's path, run vsplam on it and evaluate the run."""
    from vsplam.datasets.sim.render import RenderConfig
    from vsplam.datasets.sim.robot import Mount
    from vsplam.datasets.sim.simulate import SimConfig, simulate
    from vsplam.datasets.sim.world import World
    from vsplam.frontend.interface import NoBackend
    from vsplam.tools.evaluate import evaluate, write_report
    from vsplam.tools.run import run_log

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
        backend=None if config.bundle_adjustment else NoBackend(),
        overwrite=True,
    )
    t2 = time.perf_counter()
    write_text_atomic(
        folder / f"timings_{planner}.json",
        json.dumps({"seconds_sim": t1 - t0, "seconds_run": t2 - t1}) + "\n",
        overwrite=True,
    )
    duration = float((path.t_ns[-1] - path.t_ns[0] - warmup_ns(config)) * 1e-9)  # planned part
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
            "keyframes": rep.keyframes,
        }
    t_from = int(path.t_ns[0]) + warmup_ns(config) if config.planned_only else None
    ev = evaluate(run_out, sim_log, t_from_ns=t_from)
    write_report(ev, folder / f"eval_{planner}", overwrite=True)
    # frames the evaluation counts from the initialisation on (it may come after the start)
    skipped = rep.frames - ev.frames  # frames before the evaluated part
    after_init = ev.frames - max(0, init_frame - skipped)
    main = ev.main
    gt_len = float(main.get("gt_path_m", math.nan)) if main else math.nan
    row = {
        "world": index,
        "planner": planner,
        "frames": ev.frames,
        "initialized": True,
        "q1": ev.q1,
        "q2": ev.q2,
        "q3": ev.q3,
        "ate_cm": 100 * main["ate_rmse"] if main and "ate_rmse" in main else math.nan,
        "ate_whole_cm": 100 * ev.whole["ate_rmse"] if ev.whole else math.nan,
        "ate_percent_of_path": 100 * main["ate_rmse"] / gt_len
        if main and "ate_rmse" in main and gt_len > 0
        else math.nan,
        "breaks": ev.breaks,
        "tracked": ev.tracked / ev.frames if ev.frames else 0.0,
        "init_frame": init_frame,
        "init_s": init_frame / config.fps if init_frame is not None else math.nan,
        "tracked_after_init": ev.tracked / after_init if after_init > 0 else 0.0,
        "main_coverage": main.get("poses", 0) / after_init if after_init > 0 else 0.0,
        "duration_s": duration,
        "keyframes": rep.keyframes,
    }
    return row


def _first_tracked_frame(run_out: Path) -> int | None:
    """Index of the first frame with a pose (the map's initialisation), or None."""
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.reader import LogReader

    with LogReader(run_out) as r:
        for k, m in enumerate(r.messages([topics.SLAM_TRACKING])):
            if m.message.quality in ("good", "poor"):
                return k
    return None


# ---------------------------------------------------------------------------------------
# Orchestration


class _Pool:
    """Local processes, or a Dask cluster through its concurrent.futures executor."""

    def __init__(self, jobs: int, scheduler: str | None):
        self.client = None
        if scheduler:
            try:
                from distributed import Client
            except ImportError:
                raise VsplamError("--scheduler needs Dask: pip install -e '.[cluster]'") from None
            try:
                self.client = Client(scheduler, timeout="10s")
            except OSError as exc:
                raise VsplamError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from None
            # tasks write files: never cache or deduplicate them (pure=False)
            self.executor = self.client.get_executor(pure=False)
        elif jobs <= 1:
            self.executor = _InlineExecutor()
        else:
            import multiprocessing

            self.executor = cf.ProcessPoolExecutor(
                jobs, mp_context=multiprocessing.get_context("spawn")
            )

    def submit(self, fn, *args) -> cf.Future:
        return self.executor.submit(fn, *args)

    def close(self) -> None:
        if self.client is not None:  # Dask's executor has no cancel_futures
            self.executor.shutdown(wait=True)
        else:
            self.executor.shutdown(wait=True, cancel_futures=True)
        if self.client is not None:
            self.client.close()


class _InlineExecutor(cf.Executor):
    """Runs each task at submission (jobs = 1: easy to debug, same results)."""

    def submit(self, fn, /, *args, **kwargs) -> cf.Future:
        f: cf.Future = cf.Future()
        try:
            f.set_result(fn(*args, **kwargs))
        except Exception as exc:
            f.set_exception(exc)
        return f


@dataclass
class ExperimentResult:
    out: Path
    config: ExperimentConfig
    worlds: list[dict]  # stage-1 records (start, goal, plan info, or error)
    rows: list[dict]  # stage-2 rows, one per (world, planner) that ran
    seconds: float = 0.0

    def paired(self) -> list[tuple[dict, dict]]:
        by = {(r["world"], r["planner"]): r for r in self.rows if "error" not in r}
        return [
            (by[(w["world"], "C")], by[(w["world"], "U")])
            for w in self.worlds
            if (w["world"], "C") in by and (w["world"], "U") in by
        ]


def _config_text(config: ExperimentConfig) -> str:
    """The configuration that fixes each world's results (``worlds`` only says how many)."""
    d = dataclasses.asdict(config)
    d.pop("worlds")
    return yaml.safe_dump(d, sort_keys=True)


TOP_LEVEL_OUTPUTS = (
    "config.yaml",
    "experiment.log",
    "table1.md",
    "results.json",
    "index.md",
    "fig_table1.png",
)
"""What an experiment writes directly in its folder, besides one ``world_NNN`` folder a world."""


def _check_out(out: Path, config: ExperimentConfig, overwrite: bool, resume: bool) -> None:
    """Make ``out`` the experiment's folder. ``overwrite`` removes only what vsplam wrote there
    (listed in its marker file); a folder vsplam did not write is never cleared."""
    cfg_file = out / "config.yaml"
    text = _config_text(config)
    if out.exists() and not out.is_dir():
        raise InputError(out, "the experiment's output must be a folder, this is a file")
    if out.exists() and any(out.iterdir()):
        if resume:
            if not cfg_file.is_file() or cfg_file.read_text() != text:
                raise InputError(out, "--resume needs a folder written with the same configuration")
        elif not overwrite:
            raise OutputExistsError(out)
        elif not is_vsplam_folder(out):
            raise InputError(
                out,
                f"--overwrite replaces only an experiment's folder (no {MARKER} of vsplam's "
                "here); choose another -o",
            )
        else:
            clear_vsplam_folder(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise InputError(out, "cannot write: a parent of the output is a file") from None
    worlds = (world_dir(out, i).name for i in range(config.worlds))
    add_to_manifest(out, *TOP_LEVEL_OUTPUTS, *worlds)
    write_text_atomic(cfg_file, text, overwrite=True)


def run_experiment(
    config: ExperimentConfig,
    out: str | Path,
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    overwrite: bool = False,
    resume: bool = False,
    progress: Callable[[str], None] | None = None,
) -> ExperimentResult:
    """Plan, render, run and evaluate every world; write the table and plots to ``out``.

    A world whose stage fails is recorded with its error and the experiment goes on; each
    finished world's ``result.json`` is written as soon as it is known (``--resume`` reuses
    them), so an interrupted experiment keeps what it did.
    """
    out = Path(out).resolve()  # workers (Dask) may run elsewhere: absolute paths only
    _check_out(out, config, overwrite, resume)
    log_file = (out / "experiment.log").open("a", encoding="utf-8")

    def say(msg: str) -> None:
        log_file.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {msg}\n")
        log_file.flush()
        if progress is not None:
            progress(msg)

    jobs = jobs or os.cpu_count() or 1
    t0 = time.perf_counter()
    worlds: dict[int, dict] = {}
    rows: dict[tuple[int, str], dict] = {}
    for i in range(config.worlds):
        f = world_dir(out, i) / "result.json"
        if resume and f.is_file():
            done = json.loads(f.read_text())
            if _reusable(done):
                worlds[i] = done["world"]
                for r in done["rows"]:
                    rows[(i, r["planner"])] = r
    if worlds:
        say(f"resuming: {len(worlds)} worlds already done")
    pool = _Pool(jobs, scheduler)
    try:
        stage1 = {
            pool.submit(plan_world, config, i, out): i
            for i in range(config.worlds)
            if i not in worlds
        }
        stage2: dict[cf.Future, tuple[int, str]] = {}
        pending = set(stage1)
        while pending:
            done, pending = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for f in sorted(done, key=lambda f: (stage1[f], "") if f in stage1 else stage2[f]):
                if f in stage1:
                    i = stage1[f]
                    try:
                        worlds[i] = f.result()
                    except cf.BrokenExecutor:
                        raise  # a worker died: nothing about this world is known, keep no record
                    except Exception as exc:
                        worlds[i] = {
                            "world": i,
                            "error": f"planning failed: {type(exc).__name__}: {exc}",
                            "traceback": _traceback(exc),
                        }
                    if "error" in worlds[i]:
                        say(f"world {i}: skipped ({worlds[i]['error']})")
                        _write_world(out, i, worlds[i], [])
                        continue
                    say(f"world {i}: planned (pair {worlds[i]['attempts']})")
                    for p in PLANNERS:
                        g = pool.submit(run_planner, config, i, p, out)
                        stage2[g] = (i, p)
                        pending.add(g)
                else:
                    i, p = stage2[f]
                    try:
                        rows[(i, p)] = f.result()
                    except cf.BrokenExecutor:
                        raise
                    except Exception as exc:
                        rows[(i, p)] = {
                            "world": i,
                            "planner": p,
                            "error": f"{type(exc).__name__}: {exc}",
                            "traceback": _traceback(exc),
                        }
                    r = rows[(i, p)]
                    say(
                        f"world {i} {p}: "
                        + (
                            r["error"]
                            if "error" in r
                            else f"Q1 {r['q1']:.3f}, breaks {r['breaks']}, ATE {r['ate_cm']:.2f} cm"
                        )
                    )
                    if all((i, q) in rows for q in PLANNERS):
                        _write_world(out, i, worlds[i], [rows[(i, q)] for q in PLANNERS])
    finally:
        pool.close()
        log_file.close()
    res = ExperimentResult(
        out,
        config,
        [worlds[i] for i in sorted(worlds)],
        [rows[k] for k in sorted(rows)],
        time.perf_counter() - t0,
    )
    write_outputs(res)
    return res


def _reusable(done: dict) -> bool:
    """A finished world's record that ``--resume`` keeps: complete results, or the
    repeatable "no start/goal pair" outcome (a crash is retried)."""
    w = done.get("world", {})
    if "error" in w:
        return w["error"].startswith("no start/goal pair")
    return len(done.get("rows", [])) == len(PLANNERS) and not any(
        "error" in r for r in done["rows"]
    )


def _traceback(exc: BaseException) -> str:
    import traceback

    return "".join(traceback.format_exception(exc))


def _write_world(out: Path, i: int, world: dict, rows: list[dict]) -> None:
    text = json.dumps({"world": world, "rows": rows}, indent=1, default=_json_default)
    write_text_atomic(world_dir(out, i) / "result.json", text, overwrite=True)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


# ---------------------------------------------------------------------------------------
# Table and statistics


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
    pairs = res.paired()
    agg = {}
    for key, *_ in METRICS:
        c = np.array([p[0][key] for p in pairs], float)
        u = np.array([p[1][key] for p in pairs], float)
        agg[key] = paired_stats(c, u)
    tested = [k for k, *_ in METRICS if k != "duration_s"]
    for k, q in zip(tested, holm([agg[k]["p_wilcoxon"] for k in tested]), strict=True):
        agg[k]["p_holm"] = q
    agg["duration_s"]["p_holm"] = math.nan
    return agg


def _fmt(fmt: str, v: float) -> str:
    return "n/a" if v is None or not np.isfinite(v) else fmt.format(v)


def format_table(res: ExperimentResult) -> str:
    """Markdown: the per-world table in the paper's form and the aggregate."""
    pairs = res.paired()
    head = "| world | " + " | ".join(f"{t} C | {t} U" for _, t, _, _ in METRICS) + " |"
    lines = [head, "|" + "---|" * (1 + 2 * len(METRICS))]
    for c, u in pairs:
        cells = []
        for key, _t, fmt, _ in METRICS:
            cells += [_fmt(fmt, c[key]), _fmt(fmt, u[key])]
        lines.append(f"| {c['world']} | " + " | ".join(cells) + " |")
    agg = aggregate(res)
    lines += [
        "",
        f"Aggregate over {len(pairs)} worlds (n: worlds where both values exist; mean ± "
        "standard deviation; paired difference C − U; 'better' counts the worlds where one "
        "planner's value is the better one; Wilcoxon signed-rank test, two-sided, and "
        f"Holm's adjustment over the {len(METRICS) - 1} statistics; a run that never initialised has no "
        "Q1-Q3 or ATE):",
        "",
        "| statistic | n | C | U | C − U (mean) | C better / U better | p | p (Holm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for key, title, fmt, larger_better in METRICS:
        a = agg[key]
        f = AGG_FORMAT.get(key, fmt)
        better = (a["C_greater"], a["C_less"]) if larger_better else (a["C_less"], a["C_greater"])
        lines.append(
            f"| {title} | {a['n']} | {_fmt(f, a['C_mean'])} ± {_fmt(f, a['C_std'])} "
            f"| {_fmt(f, a['U_mean'])} ± {_fmt(f, a['U_std'])} "
            f"| {_fmt(f, a['diff_mean'])} | {better[0]} / {better[1]} "
            f"| {_fmt('{:.3g}', a['p_wilcoxon'])} | {_fmt('{:.3g}', a['p_holm'])} |"
        )
    skipped = [w for w in res.worlds if "error" in w]
    failed = [r for r in res.rows if "error" in r]
    if skipped or failed:
        lines.append("")
        for w in skipped:
            lines.append(f"- world {w['world']} skipped: {w['error']}")
        for r in failed:
            lines.append(f"- world {r['world']} {r['planner']} failed: {r['error']}")
    return "\n".join(lines)


def write_outputs(res: ExperimentResult) -> None:
    out = res.out
    table = format_table(res)
    write_text_atomic(out / "table1.md", table + "\n", overwrite=True)
    payload = {
        "config": dataclasses.asdict(res.config),
        "seconds": res.seconds,
        "worlds": res.worlds,
        "rows": res.rows,
        "aggregate": aggregate(res),
    }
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
    keys = [m for m in METRICS if m[0] != "duration_s"]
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


def reproduce_command(c: ExperimentConfig, out: str) -> str:
    """The command line that reproduces an experiment (the CLI's options)."""
    cmd = f"vsplam experiment table1 --worlds {c.worlds} --seed {c.seed}"
    if c.kind != ExperimentConfig.kind:
        cmd += f" --kind {c.kind}"
    if not c.bundle_adjustment:
        cmd += " --no-ba"
    return cmd + f" -o {out}"


def _index(res: ExperimentResult, table: str, figs: list[str]) -> str:
    c = res.config
    lines = [
        "# vsplam experiment: the paper's Table I",
        "",
        f"{len(res.paired())} of {c.worlds} worlds ({c.kind}, seed {c.seed}) with both runs; "
        f"{res.seconds:.0f} s. C: flatness planner with depth-driven limits and its velocity "
        "profile; U: RRT at the robot's maximum speed, turning on the spot.",
        "",
        f"Reproduce: `{reproduce_command(c, res.out.name)}`",
        "",
        table,
        "",
    ]
    for f in figs:
        lines += [f"![{f}]({f})", ""]
    lines += [
        "Logs (MCAP, open in Foxglove) per world: `world_NNN/plan_{C,U}.mcap`, "
        "`sim_{C,U}.mcap` (rendered camera + ground truth), `run_{C,U}.mcap` (vsplam output); "
        "evaluation reports in `world_NNN/eval_{C,U}/`.",
        "",
    ]
    return "\n".join(lines)
