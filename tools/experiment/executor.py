"""Running an experiment: its output folder (:func:`_check_out`: overwrite, resume), the
worlds' stages on local processes, inline (``jobs=1``) or on a Dask cluster, each finished
world's ``result.json``, and the report at the end (:func:`run_experiment`)."""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from vsplam.datasets.errors import InputError, OutputExistsError, VsplamError
from vsplam.datasets.fileio import (
    MARKER,
    add_to_manifest,
    clear_vsplam_folder,
    is_vsplam_folder,
    write_text_atomic,
)
from vsplam.tools.experiment.config import (
    REFERENCE,
    ExperimentConfig,
    planners_of,
    whole_config,
)
from vsplam.tools.experiment.report import _json_default, write_outputs
from vsplam.tools.experiment.stages import (
    plan_world,
    run_planner,
    run_reference,
    run_splam,
    world_dir,
)

if TYPE_CHECKING:
    from vsplam.tools.config import VsplamConfig


ONE_THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENCV_FOR_THREADS_NUM",
)
"""Thread counts of the numeric libraries (OpenMP, OpenBLAS, MKL, OpenCV's parallel loops),
set to 1 for the local worker processes where the user has not set them: ``jobs`` processes
of one thread each instead of every process's threads on every core (the results are the
same; docs/experiment.md)."""


class _Pool:
    """Local processes, or a Dask cluster through its concurrent.futures executor."""

    def __init__(self, jobs: int, scheduler: str | None, connect_timeout_s: float = 10.0):
        self.client = None
        self.unset: list[str] = []  # the thread variables this pool set (and unsets)
        if scheduler:
            try:
                from distributed import Client
            except ImportError:
                raise VsplamError("--scheduler needs Dask: pip install -e '.[cluster]'") from None
            try:
                self.client = Client(scheduler, timeout=f"{connect_timeout_s}s")
            except OSError as exc:
                raise VsplamError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from None
            # tasks write files: never cache or deduplicate them (pure=False)
            self.executor = self.client.get_executor(pure=False)
        elif jobs <= 1:
            self.executor = _InlineExecutor()
        else:
            import multiprocessing

            # the workers are spawned as tasks come, with the environment of the moment
            self.unset = [k for k in ONE_THREAD_ENV if k not in os.environ]
            os.environ.update(dict.fromkeys(self.unset, "1"))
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
        for k in self.unset:
            os.environ.pop(k, None)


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
    """What :func:`run_experiment` found: the stage-1 record of every world and the stage-2
    row of every (world, planner) that ran; ``config`` is the whole config (a bare
    ExperimentConfig is taken as ``VsplamConfig(experiment=config)``)."""

    out: Path
    config: VsplamConfig
    worlds: list[dict]  # stage-1 records (start, goal, plan info, or error)
    rows: list[dict]  # stage-2 rows, one per (world, planner) that ran
    seconds: float = 0.0

    def __post_init__(self) -> None:
        self.config = whole_config(self.config)  # a bare ExperimentConfig: the defaults around it

    def paired(self) -> list[tuple[dict, dict]]:
        by = {(r["world"], r["planner"]): r for r in self.rows if "error" not in r}
        return [
            (by[(w["world"], "C")], by[(w["world"], "U")])
            for w in self.worlds
            if (w["world"], "C") in by and (w["world"], "U") in by
        ]


def _resume_key(d: Any) -> str | None:
    """What fixes each world's results, of a config's plain data (``VsplamConfig.to_dict``):
    every section the experiment reads (all but ``sim``: it renders with its own frame rate and
    noise) except the experiment's ``worlds`` (which only says how many); None for data that
    is not a whole config."""
    if not isinstance(d, dict) or not isinstance(d.get("experiment"), dict):
        return None
    d = {k: v for k, v in d.items() if k != "sim"}
    d["experiment"] = {k: v for k, v in d["experiment"].items() if k != "worlds"}
    return yaml.safe_dump(d, sort_keys=True)


def _same_config(cfg_file: Path, config: VsplamConfig) -> bool:
    """Whether the ``config.yaml`` of an experiment's folder is ``config`` (but for the number
    of worlds)."""
    if not cfg_file.is_file():
        return False
    try:
        saved = yaml.safe_load(cfg_file.read_text())
    except yaml.YAMLError:
        return False
    key = _resume_key(saved)
    return key is not None and key == _resume_key(config.to_dict())


TOP_LEVEL_OUTPUTS = (
    "config.yaml",
    "experiment.log",
    "table1.md",
    "results.json",
    "index.md",
    "fig_table1.png",
)
"""What an experiment writes directly in its folder, besides one ``world_NNN`` folder a world."""


def _check_out(
    out: Path, config: VsplamConfig | ExperimentConfig, overwrite: bool, resume: bool
) -> None:
    """Make ``out`` the experiment's folder and write the whole config to its ``config.yaml``.
    ``resume`` needs the same config there (but for the number of worlds); ``overwrite``
    removes only what vsplam wrote there (listed in its marker file); a folder vsplam did
    not write is never cleared."""
    config = whole_config(config)
    cfg_file = out / "config.yaml"
    if out.exists() and not out.is_dir():
        raise InputError(out, "the experiment's output must be a folder, this is a file")
    if out.exists() and any(out.iterdir()):
        if resume:
            if not _same_config(cfg_file, config):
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
    worlds = (world_dir(out, i).name for i in range(config.experiment.worlds))
    add_to_manifest(out, *TOP_LEVEL_OUTPUTS, *worlds)
    write_text_atomic(cfg_file, config.to_yaml(), overwrite=True)


def run_experiment(
    config: VsplamConfig | ExperimentConfig,
    out: str | Path,
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    overwrite: bool = False,
    resume: bool = False,
    progress: Callable[[str], None] | None = None,
) -> ExperimentResult:
    """Plan, render, run and evaluate every world; write the table and plots to ``out``.

    ``config`` is the whole config (its ``experiment``, ``planning``, ``frontend`` and
    ``backend`` sections); a bare ExperimentConfig keeps the other sections' defaults.
    A world whose stage fails is recorded with its error and the experiment goes on; each
    finished world's ``result.json`` is written as soon as it is known (``--resume`` reuses
    them), so an interrupted experiment keeps what it did.
    """
    whole = whole_config(config)
    config = whole.experiment
    out = Path(out).resolve()  # workers (Dask) may run elsewhere: absolute paths only
    _check_out(out, whole, overwrite, resume)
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
    planners = planners_of(config.loop)
    for i in range(config.worlds):
        f = world_dir(out, i) / "result.json"
        if resume and f.is_file():
            done = json.loads(f.read_text())
            if _reusable(done, planners):
                worlds[i] = done["world"]
                for r in done["rows"]:
                    rows[(i, r["planner"])] = r
    if worlds:
        say(f"resuming: {len(worlds)} worlds already done")
    pool = _Pool(jobs, scheduler)
    try:
        stage1 = {
            pool.submit(plan_world, whole, i, out): i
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
                    for p in planners:
                        if p == REFERENCE:
                            g = pool.submit(run_reference, whole, i, out)
                        elif config.loop == "slam":
                            w = worlds[i]
                            g = pool.submit(run_splam, whole, i, p, out, w["start"], w["goal"])
                        else:
                            g = pool.submit(run_planner, whole, i, p, out)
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
                    if all((i, q) in rows for q in planners):
                        _write_world(out, i, worlds[i], [rows[(i, q)] for q in planners])
    finally:
        pool.close()
        log_file.close()
    res = ExperimentResult(
        out,
        whole,
        [worlds[i] for i in sorted(worlds)],
        [rows[k] for k in sorted(rows)],
        time.perf_counter() - t0,
    )
    write_outputs(res)
    return res


def _reusable(done: dict, planners: tuple[str, ...]) -> bool:
    """A finished world's record that ``--resume`` keeps: complete results, or the
    repeatable "no start/goal pair" outcome (a crash is retried)."""
    w = done.get("world", {})
    if "error" in w:
        return w["error"].startswith("no start/goal pair")
    return len(done.get("rows", [])) == len(planners) and not any(
        "error" in r for r in done["rows"]
    )


def _traceback(exc: BaseException) -> str:
    import traceback

    return "".join(traceback.format_exception(exc))


def _write_world(out: Path, i: int, world: dict, rows: list[dict]) -> None:
    text = json.dumps({"world": world, "rows": rows}, indent=1, default=_json_default)
    write_text_atomic(world_dir(out, i) / "result.json", text, overwrite=True)
