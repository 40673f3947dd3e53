"""The space a plan is made in, from what a user names: a simulator world (a world YAML,
``demo``, ``KIND[:SEED]`` or a simulator log) or the map of a ``vsplam run`` output log."""

from __future__ import annotations

import logging
from pathlib import Path

from vsplam.datasets.errors import InputError
from vsplam.datasets.log import topics
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.planes import DenseMap
from vsplam.datasets.sim.world import World, world_from_spec
from vsplam.planning.config import FreeSpaceRule, PlanningConfig
from vsplam.planning.map_inputs import (
    GridConfig,
    MapInputs,
    camera_height_from_sim_log,
    input_log_of,
    load_run_map,
    map_inputs,
)

log = logging.getLogger(__name__)


def is_run_log(spec: str | Path) -> bool:
    """Whether ``spec`` is the output log of ``vsplam run`` (it has a map snapshot)."""
    spec = str(spec)
    if not spec.endswith(".mcap") or not Path(spec).is_file():
        return False
    with LogReader(spec) as r:
        return r.schema_of(topics.SLAM_MAP_SNAPSHOT) is not None


def load_world(spec: str | Path) -> World:
    """The simulator world of a world spec (:func:`world_from_spec`) or a simulator log."""
    spec = str(spec)
    if spec.endswith(".mcap"):
        with LogReader(spec) as r:
            if r.schema_of(topics.SIM_WORLD_DESCRIPTION) is None:
                raise InputError(
                    spec,
                    f"neither a simulator log ({topics.SIM_WORLD_DESCRIPTION}) nor the output of `vsplam run` ({topics.SLAM_MAP_SNAPSHOT})",
                )
            return World.from_yaml(
                next(r.messages([topics.SIM_WORLD_DESCRIPTION])).message.yaml, spec
            )
    return world_from_spec(spec)


def load_map_inputs(
    spec: str | Path,
    robot_radius: float = PlanningConfig.robot_radius,
    camera_height: float | None = None,
    gt: str | Path | None = None,
    dense: DenseMap | None = None,
    *,
    free_space: FreeSpaceRule = FreeSpaceRule.AUTO,
) -> MapInputs:
    """Planning inputs of a run's output log: scale from ``gt`` (Sim(3)), else from the camera
    height (given, or the median ground-truth camera height of the run's input simulator
    log). ``dense``: the dense planar map of the run (``vsplam dense``), whose points join
    the map points (:func:`~vsplam.planning.map_inputs.map_inputs`); ``free_space``: which
    cells are free (:class:`~vsplam.planning.map_inputs.FreeSpaceRule`)."""
    run = load_run_map(spec, gt)
    if gt is None and camera_height is None:
        src = input_log_of(spec)
        camera_height = camera_height_from_sim_log(src) if src is not None else None
        if camera_height is None:
            raise InputError(
                spec,
                "the camera height is unknown (the run's input is not a simulator log here): give --camera-height (m) or --gt LOG",
            )
        log.info("camera height %.3f m from %s", camera_height, src)
    return map_inputs(
        run,
        robot_radius,
        camera_height if gt is None else None,
        GridConfig(free_space=free_space),
        dense=dense,
    )


def load_space(
    spec: str | Path,
    robot_radius: float = PlanningConfig.robot_radius,
    camera_height: float | None = None,
    gt: str | Path | None = None,
    dense: DenseMap | None = None,
    *,
    free_space: FreeSpaceRule = FreeSpaceRule.AUTO,
) -> World | MapInputs:
    """The run's map (:func:`load_map_inputs`) when ``spec`` is a run's output log, else the
    simulator world it names. ``camera_height``, ``gt`` and ``dense`` apply to a run's map
    only."""
    if is_run_log(spec):
        return load_map_inputs(spec, robot_radius, camera_height, gt, dense, free_space=free_space)
    for option, value in (("--gt", gt), ("--camera-height", camera_height), ("--dense", dense)):
        if value is not None:
            raise InputError(None, f"{option} applies to a run's map only, not to {spec}")
    return load_world(spec)
