"""Simulations named by specs: a world spec (a YAML file, ``demo``, or ``KIND[:SEED]``, see
:func:`~vsplam.datasets.sim.world.world_from_spec`) and a :class:`TrajectorySpec` (a pattern,
a TUM file or a planning log, with the pattern's options), rendered into a camera log by
:func:`simulate_from_specs`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import check_output, write_text_atomic
from vsplam.datasets.importers.tum import read_tum_trajectory
from vsplam.datasets.poses import interpolate_poses
from vsplam.datasets.sim.robot import PATTERNS, Mount, path_from_plan_log, pattern
from vsplam.datasets.sim.simulate import SimConfig, SimReport, simulate
from vsplam.datasets.sim.world import World, world_from_spec
from vsplam.datasets.trajectory import Trajectory


@dataclass(frozen=True)
class TrajectorySpec:
    """A camera trajectory by name.

    Attributes:
        source: a pattern (one of :data:`~vsplam.datasets.sim.robot.PATTERNS`), a TUM
            trajectory file (camera poses T_world_cam), or a planning log (``.mcap`` with
            ``/plan/profile``: the robot path, seen through ``mount``).
        radius: pattern size, metres; None: 0.3 x the world's smaller side.
        speed: pattern speed, m/s.
        center: pattern centre (x, y), world frame, metres; None: the centre of the world.
        duration: seconds kept from the start (None: all of it).
        laps: times a closed pattern (circle, figure8) is driven without stopping.
        mount: the camera on the robot, for patterns and planning logs.
    """

    source: str
    radius: float | None = None
    speed: float = 0.3
    center: tuple[float, float] | None = None
    duration: float | None = None
    laps: int = 1
    mount: Mount = field(default_factory=Mount)

    def __post_init__(self) -> None:
        for name in ("radius", "speed", "duration"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise InputError(
                    None, f"trajectory {name} must be a finite number > 0, got {value}"
                )
        if not (isinstance(self.laps, int) and self.laps >= 1):
            raise InputError(None, f"trajectory laps must be a whole number >= 1, got {self.laps}")


DEMO_WORLD = "demo"
"""The world of ``vsplam sim --demo``."""
DEMO_TRAJECTORY = TrajectorySpec("circle", radius=2.0, duration=10.0)
"""The trajectory of ``vsplam sim --demo``: a 2 m circle round the demo world's centre, 10 s."""


def _pattern_trajectory(world: World, spec: TrajectorySpec) -> Trajectory:
    x0, y0, x1, y1 = world.bounds()
    center = spec.center if spec.center is not None else ((x0 + x1) / 2, (y0 + y1) / 2)
    radius = spec.radius or 0.3 * min(x1 - x0, y1 - y0)
    path = pattern(spec.source, center, radius, spec.speed, spec.laps)
    return path.camera_trajectory(spec.mount)


def trajectory_from_spec(spec: TrajectorySpec, world: World) -> Trajectory:
    """The camera trajectory (T_world_cam) that ``spec`` names, in ``world`` (whose bounds
    place a pattern), cut to ``spec.duration``. Raises InputError for a missing file or a
    TUM file with fewer than two poses."""
    if spec.source in PATTERNS:
        traj = _pattern_trajectory(world, spec)
    else:
        path = Path(spec.source)
        if not path.is_file():
            raise InputError(
                path, f"trajectory not found (a file, or one of {', '.join(PATTERNS)})"
            )
        if path.suffix == ".mcap":
            traj = path_from_plan_log(path).camera_trajectory(spec.mount)
        else:
            traj = read_tum_trajectory(path)
            if len(traj) < 2:
                raise InputError(
                    path, f"a trajectory needs at least two poses, the file has {len(traj)}"
                )
    return traj if spec.duration is None else truncate(traj, spec.duration)


def truncate(traj: Trajectory, duration_s: float) -> Trajectory:
    """The first ``duration_s`` seconds of a trajectory, ending with the pose interpolated
    exactly at the cut."""
    end = int(traj.t_ns[0] + round(duration_s * 1e9))
    if end >= traj.t_ns[-1]:
        return traj
    keep = traj.t_ns < end
    T_end, _ = interpolate_poses(np.array([end]), traj.t_ns, traj.T_world_cam)
    return Trajectory(
        np.append(traj.t_ns[keep], end), np.concatenate([traj.T_world_cam[keep], T_end])
    )


def simulate_from_specs(
    world: str,
    trajectory: TrajectorySpec,
    output: str | Path,
    *,
    config: SimConfig | None = None,
    overwrite: bool = False,
    save_world: str | Path | None = None,
) -> SimReport:
    """Render the camera log of the world spec ``world`` along ``trajectory`` into ``output``
    (see :func:`~vsplam.datasets.sim.simulate.simulate`); the log's source metadata names both
    specs. With ``save_world``, the world's YAML description is also written there.

    The outputs are checked before any work (an existing file without ``overwrite``, an
    output that is one of the inputs): a one-line InputError."""
    inputs = [Path(world), Path(trajectory.source)]
    check_output(output, overwrite, inputs=inputs)
    if save_world:
        check_output(save_world, overwrite, inputs=[*inputs, output])
    scene = world_from_spec(world)
    if save_world:
        write_text_atomic(save_world, scene.to_yaml(), overwrite)
    traj = trajectory_from_spec(trajectory, scene)
    source = {"world": world, "trajectory": trajectory.source}
    return simulate(scene, traj, output, config=config, overwrite=overwrite, source=source)
