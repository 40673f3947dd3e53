"""``vsplam experiment table1``: the paper's Table I over many random worlds.

For every world (a random simulator room, reproducible from ``--seed`` and its index):

1. **Plan.** A start/goal pair (x, y, theta) in the free space, at least ``min_distance_m``
   apart, headings uniform; C is the flatness planner with depth-driven limits and its
   velocity profile, U the RRT baseline driven at the robot's maximum speed with turns on the
   spot (both :func:`vsplam.planning.plan.plan`). A pair is kept when both planners find a
   path; up to ``pair_attempts`` pairs are tried per world. The robot (limits, radius) and the
   planners' settings are the config's ``planning:`` section.
2. **Render** both robot paths with the simulator at ``fps``, each behind the same straight
   warm-up drive of ``warmup_m`` metres that ends at the start pose (so both runs get the
   same chance to initialise the monocular map before the planned motion begins).
3. **Run** vsplam (frontend + GTSAM bundle adjustment, the ``frontend:`` and ``backend:``
   sections) on both logs and **evaluate** them against the simulator's ground truth: Q1, Q2,
   Q3 (the paper's statistics), ATE (Sim(3), main segment and every segment aligned on its
   own), breaks and the fraction of frames tracked.

Every log is kept as MCAP in ``OUT/world_NNN/``: ``plan_C.mcap``, ``plan_U.mcap``,
``sim_C.mcap``, ``sim_U.mcap``, ``run_C.mcap``, ``run_U.mcap``, plus ``eval_C/`` and
``eval_U/`` (metrics.json and plots) and ``result.json``; with ``--loop slam`` the
reference C's ``sim_C.mcap``, ``run_C.mcap`` and ``eval_C/``, and each SLAM-loop drive's
logs and evaluation in ``splam_C/`` and ``splam_U/``. ``OUT/`` gets ``config.yaml`` (the
whole config), ``table1.md`` (per world and aggregated: mean, standard deviation, paired
differences C - U with Wilcoxon's signed-rank test), ``results.json``, ``fig_table1.png`` and
``index.md``.

Worlds run in parallel processes (``jobs``); with ``scheduler="tcp://HOST:PORT"`` the same
tasks go to a Dask cluster (extra ``cluster``), whose workers must see ``OUT`` at the same path.
OMPL's random generator can be seeded only once per process, so the RRT baseline is planned by
a child Python process of its own (:class:`vsplam.planning.rrt.RrtProcess`): the same world gives the same U
path whatever else the worker process did before.

Modules: :mod:`.config` (the settings and the table's statistics), :mod:`.stages` (one
world's stages), :mod:`.executor` (the output folder, the pool, :func:`run_experiment`),
:mod:`.statistics` (paired tests, aggregate), :mod:`.report` (table, figures, index).
"""

from vsplam.tools.experiment.config import (
    AGG_FORMAT,
    DESCRIPTIVE,
    METRICS,
    PLANNERS,
    REFERENCE,
    ExperimentConfig,
    planners_of,
    whole_config,
)
from vsplam.tools.experiment.executor import (
    TOP_LEVEL_OUTPUTS,
    ExperimentResult,
    _check_out,
    run_experiment,
)
from vsplam.tools.experiment.report import (
    format_table,
    reference_stats,
    reproduce_command,
    write_outputs,
)
from vsplam.tools.experiment.stages import (
    plan_world,
    robot_path_with_warmup,
    run_planner,
    warmup_ns,
    world_dir,
)
from vsplam.tools.experiment.statistics import aggregate, holm, paired_stats

__all__ = [
    "AGG_FORMAT",
    "DESCRIPTIVE",
    "METRICS",
    "PLANNERS",
    "REFERENCE",
    "TOP_LEVEL_OUTPUTS",
    "ExperimentConfig",
    "ExperimentResult",
    "_check_out",
    "aggregate",
    "format_table",
    "holm",
    "paired_stats",
    "plan_world",
    "planners_of",
    "reference_stats",
    "reproduce_command",
    "robot_path_with_warmup",
    "run_experiment",
    "run_planner",
    "warmup_ns",
    "whole_config",
    "world_dir",
    "write_outputs",
]
