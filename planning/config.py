"""Settings of the planners: the robot's limits, its radius, the flatness NLP and the RRT
baseline. The ``planning:`` section of a vsplam config file (:mod:`vsplam.tools.config`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from vsplam.planning.flatness import PathConfig
from vsplam.planning.limits import RobotLimits


@dataclass(frozen=True)
class RRTConfig:
    """The unconstrained baseline (OMPL's RRT, :func:`vsplam.planning.rrt.rrt_waypoints`)."""

    seed: int = 0  # OMPL's seed (fixed once per process: see rrt_waypoints)
    max_iterations: int = 20000  # tree extensions before giving up
    step_m: float = 0.5  # RRT's range
    simplify: bool = True  # shortcut the tree's path (OMPL's PathSimplifier)


@dataclass(frozen=True)
class PlanningConfig:
    """What the planners of ``vsplam plan`` (and of the experiment) use.

    Attributes:
        robot: speed and turn-rate limits of the robot.
        robot_radius: m, the free-space margin of both planners.
        max_phi: rad/m, the largest heading rate per metre a wheeled robot turns (a 0.5 m
            turning radius): the bound phi of (7) is the tracker's, clipped to this.
        world_fps: frames/s of the tracker budget on a simulator world (a run's map has its
            own frame rate).
        path: the flatness NLP and its Dubins skeleton.
        rrt: the RRT baseline.
    """

    robot: RobotLimits = field(default_factory=RobotLimits)
    robot_radius: float = 0.25
    max_phi: float = 2.0
    world_fps: float = 30.0
    path: PathConfig = field(default_factory=PathConfig)
    rrt: RRTConfig = field(default_factory=RRTConfig)
