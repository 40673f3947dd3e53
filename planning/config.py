"""Settings of the planners: the robot's limits, its radius, the flatness NLP and the RRT
baseline. The ``planning:`` section of a vsplam config file (:mod:`vsplam.tools.config`)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from vsplam.datasets.errors import InputError
from vsplam.planning.limits import RobotLimits


class FreeSpaceRule(enum.StrEnum):
    """Which cells of a run map's obstacle grid are known (``GridConfig.free_space``; see
    :mod:`vsplam.planning.map_inputs`)."""

    HULL = "hull"
    UNHIDDEN = "unhidden"
    FACED = "faced"
    VISIBLE = "visible"
    SEEN = "seen"
    AUTO = "auto"  # SEEN with a dense planar map, HULL without (resolved by map_inputs)

    @property
    def unknown_blocks(self) -> bool:
        """Whether the robot keeps away from the grid's unknown cells (all rules but ``hull``)."""
        return self in (
            FreeSpaceRule.UNHIDDEN,
            FreeSpaceRule.FACED,
            FreeSpaceRule.VISIBLE,
            FreeSpaceRule.SEEN,
        )


class Planner(enum.StrEnum):
    """The planners of :func:`vsplam.planning.plan.plan`."""

    FLAT = "flat"  # heading-constrained flatness NLP with depth-driven limits
    RRT = "rrt"  # the unconstrained baseline


@dataclass(frozen=True)
class PathConfig:
    """Settings of the path NLP and of the Dubins skeleton (lengths in metres)."""

    constraint_points: int = 24  # n + 2 collocation points of constraint (7) per piece
    dense_points: int = 2000  # grid per piece on which (7) is checked after solving
    goal_tolerance_m: float = 0.02
    min_dx: float = 1e-3  # x'(q) >= min_dx * D: forward along the piece's chord
    split_cone_deg: float = 60.0  # a piece's Dubins heading stays within this of its chord
    # Dubins radius 1 / (fraction * phi): slack for the polynomials; larger fractions are
    # tried when no skeleton with that much slack fits in the free space
    dubins_curvature_fractions: tuple[float, ...] = (0.8, 0.9, 0.95)
    phi_margin: float = 0.02  # (7) is imposed at the points with phi * (1 - phi_margin)
    violation_retries: int = 2  # re-solves of a piece with the margin its dense excess asks
    max_words: int = 3  # Dubins words tried, shortest free ones first
    max_bisections: int = 2  # a failing piece is halved (along the Dubins path) this deep
    skeleton_tube_m: float = 0.15  # clearance of the Dubins skeleton inside the free space
    # detour poses beside a circle blocking the direct Dubins path, this far (m) beyond its
    # grown radius; 0 touches it: the least swerve, for a goal just past the obstacle
    detours_m: tuple[float, ...] = (0.0, 0.3, 0.8)
    max_total_iterations: int = 1500  # IPOPT iterations per plan before giving up
    clearance_m: float = 0.1  # beyond the obstacle radius
    near_obstacle_m: float = 0.3  # with a free-space test: circles this near a piece's skeleton
    ipopt_max_iter: int = 50
    # IPOPT's tol: the dense check of (7), the goal tolerance and the obstacle checks judge
    # a solve; 1e-4 instead of 1e-6 saves the last barrier steps (about 0.5% on the length)
    ipopt_tol: float = 1e-4
    length_weight: float = 1e-2
    max_violation: float = 0.01  # of phi on the dense grid, beyond which a solve is a failure
    # A robot that may reverse: the forward chains first, the reversing ones (least camera
    # rotation first) when none of those gives a path (the paper's reversals "when
    # conventional maneuvers do not satisfy the orientation constraints") or when one turns
    # the camera at least this much less (degrees) than every forward chain. On Table I,
    # reversing chains tried first whatever they saved broke tracking more often than the
    # forward paths (docs/planning.md).
    reverse_saving_deg: float = 180.0
    rotation_tie_deg: float = 20.0  # chains within this rotation (deg): the shorter first
    min_leg_m: float = 0.05  # a Reeds-Shepp end leg shorter than this is dropped (m)
    # the longest leg driven backwards (m): a reversal is a manoeuvre. Backing into space the
    # camera has not seen, the map must grow at the image borders faster than its keyframes
    # add points (Table I with unbounded reversals: C lost tracking on long reversing legs)
    max_reverse_m: float = 1.0


@dataclass(frozen=True)
class RRTConfig:
    """The unconstrained baseline (OMPL's RRT, :func:`vsplam.planning.rrt.rrt_waypoints`)."""

    seed: int = 0  # OMPL's seed (fixed once per process: see rrt_waypoints)
    max_iterations: int = 20000  # tree extensions before giving up
    step_m: float = 0.5  # RRT's range
    simplify: bool = True  # shortcut the tree's path (OMPL's PathSimplifier)

    def __post_init__(self) -> None:
        if self.max_iterations < 1 or not self.step_m > 0:
            raise InputError(None, "rrt: max_iterations must be >= 1 and step_m > 0")


@dataclass(frozen=True)
class PlanningConfig:
    """What the planners of ``vsplam plan`` (and of the experiment) use.

    Attributes:
        robot: speed and turn-rate limits of the robot.
        robot_radius: m, the free-space margin of both planners.
        max_phi: rad/m, the largest heading rate per metre a wheeled robot turns (a 0.5 m
            turning radius): the bound phi of (7) is the tracker's, clipped to this.
        allow_reverse: the robot may back up: the flatness planner's skeleton may reverse
            (Reeds-Shepp), and it prefers the path that turns the camera least. False keeps
            the forward-only planner (Dubins skeletons, shortest first).
        path: the flatness NLP and its Dubins skeleton.
        rrt: the RRT baseline.
    """

    robot: RobotLimits = field(default_factory=RobotLimits)
    robot_radius: float = 0.25
    max_phi: float = 2.0
    allow_reverse: bool = True
    path: PathConfig = field(default_factory=PathConfig)
    rrt: RRTConfig = field(default_factory=RRTConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_phi) and self.max_phi > 0):
            raise InputError(None, f"max_phi must be a finite number > 0, got {self.max_phi!r}")
        if not (math.isfinite(self.robot_radius) and self.robot_radius >= 0):
            raise InputError(None, f"robot_radius must be >= 0, got {self.robot_radius!r}")
