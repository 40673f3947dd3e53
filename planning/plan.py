"""One call plans a path: :func:`plan` on a *space*, a simulator :class:`World` or the map a
``vsplam run`` has built (:class:`MapInputs`), from a start pose to a goal pose.

Planners (:class:`Planner`):

- ``flat``: the paper's heading-constrained path. phi, the bound of (7), is omega_max over the
  speed limit at the median scene depth seen along the straight start-goal line (clipped to
  :attr:`PlanLimits.max_phi`); the flatness NLP (:func:`vsplam.planning.flatness.plan_path`)
  solves it around the space's obstacles; the velocity profile is the non-linear time scaling
  (13)-(16) under the speed limit from the depth seen along the path and the clearance.
- ``rrt``: the unconstrained baseline (OMPL's RRT, driven at the robot's maximum speed with
  turns on the spot).

Poses are ``(x, y, theta)`` in metres and radians: the world's frame on a simulator world, the
run map's ground frame (:mod:`vsplam.planning.map_inputs`) on a run's map. A query without a
path raises :class:`PlanningError`; a start or goal off the map or inside an obstacle raises
:class:`InputError`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from vsplam.datasets.errors import InputError, PlanningError
from vsplam.planning.config import PathConfig, Planner, PlanningConfig, RRTConfig
from vsplam.planning.flatness import (
    IterationBudget,
    Obstacle2D,
    PlannedPath,
    plan_path,
    same_pose,
)
from vsplam.planning.limits import (
    RobotLimits,
    TrackerBudget,
    curvature_bound,
    omega_max,
    v_max_from_depth,
)
from vsplam.planning.map_inputs import MapInputs, plan_path_on_grid
from vsplam.planning.timescale import Profile, time_scale
from vsplam.planning.viewpoints import Viewpoint, find_viewpoints
from vsplam.planning.world_inputs import clearance, median_depth, obstacle_circles

if TYPE_CHECKING:
    from vsplam.datasets.sim.world import World

Pose = tuple[float, float, float]
"""(x, y, theta): metres, metres, radians."""

AUTO_GOAL_MIN_DISTANCE_M = 1.0
"""An automatic goal (a viewpoint) is at least this far from the start."""
AUTO_GOAL_CANDIDATES = 5
"""The best viewpoints tried as automatic goals; the first one a path reaches is the goal."""


@dataclass(frozen=True)
class PlanLimits:
    """What bounds a plan.

    Attributes:
        budget: the tracker's pixel budget (sets v_max(Z), omega_max and so phi); the RRT
            baseline ignores it (None is allowed there).
        robot: the robot's own speed and turn-rate limits.
        robot_radius: m, free-space margin on a simulator world; on a run's map the margin is
            the one its obstacle grid was built with (``MapInputs.grid.robot_radius``).
        max_phi: rad/m, the largest heading rate per metre the robot turns.
        allow_reverse: the robot may back up (the flatness planner's cusps).
    """

    budget: TrackerBudget | None
    robot: RobotLimits = field(default_factory=RobotLimits)
    robot_radius: float = PlanningConfig.robot_radius
    max_phi: float = PlanningConfig.max_phi
    allow_reverse: bool = PlanningConfig.allow_reverse

    @staticmethod
    def of(budget: TrackerBudget | None, config: PlanningConfig) -> PlanLimits:
        """The limits of a planning config with this budget."""
        return PlanLimits(
            budget, config.robot, config.robot_radius, config.max_phi, config.allow_reverse
        )


@dataclass(frozen=True)
class FlatFigures:
    """What the flatness planner chose and achieved."""

    phi_rad_per_m: float  # the bound of (7)
    omega_max: float  # rad/s
    v_max_line: float  # m/s at the median depth along the start-goal line
    median_depth_m: float  # along the start-goal line
    max_violation_of_phi: float  # largest excess over phi on the dense grid, fraction of phi
    segments: int  # pieces of the path
    directions: tuple[int, ...] = ()  # of the pieces: +1 forward, -1 reversing


@dataclass(frozen=True)
class MapFigures:
    """The run's map a plan was made on."""

    frame: str  # what the plan's poses are relative to
    scale_from: str  # ground_truth | camera_height
    metres_per_map_unit: float
    camera_height_m: float
    camera_pitch_rad: float
    map_points: int
    grid_resolution_m: float
    occupied_cells: int
    obstacle_circles: int


@dataclass(frozen=True)
class PlanInfo:
    """A plan's figures, as the plan log (:func:`vsplam.planning.plan_log.write_plan`) and the
    report carry them. ``flat`` is None for the RRT, ``map`` None on a simulator world and for
    the RRT, ``budget`` None for the RRT (it ignores the tracker)."""

    planner: Planner
    solve_ms: float
    duration_s: float
    length_m: float
    goal: Pose
    rotation_deg: float = 0.0  # the camera's total rotation, integral of |omega| dt
    cusps: int = 0  # reversals of the direction of travel
    on_map: bool = False  # planned on a run's map (else on a simulator world)
    flat: FlatFigures | None = None
    map: MapFigures | None = None
    budget: TrackerBudget | None = None
    waypoints: int | None = None  # RRT waypoints
    viewpoints: int | None = None  # viewpoints found for an automatic goal

    def to_dict(self) -> dict[str, Any]:
        """Flat plain data (the plan log's ``info_yaml`` and metadata)."""
        d: dict[str, Any] = {"planner": str(self.planner)}
        if self.on_map:
            d["map"] = "run"
        if self.map is not None:
            d.update(_fields(self.map))
        if self.flat is None:
            d.update(solve_ms=self.solve_ms, duration_s=self.duration_s, length_m=self.length_m)
            d.update(rotation_deg=self.rotation_deg, cusps=self.cusps)
        else:
            f = self.flat
            d.update(
                phi_rad_per_m=f.phi_rad_per_m,
                omega_max=f.omega_max,
                v_max_line=f.v_max_line,
                median_depth_m=f.median_depth_m,
                solve_ms=self.solve_ms,
                max_violation_of_phi=f.max_violation_of_phi,
                segments=f.segments,
                duration_s=self.duration_s,
                length_m=self.length_m,
                rotation_deg=self.rotation_deg,
                cusps=self.cusps,
                directions=list(f.directions),
            )
        if self.waypoints is not None:
            d["waypoints"] = self.waypoints
        if self.budget is not None:
            d.update(
                budget_px_per_frame=self.budget.pixels_per_frame,
                budget_fps=self.budget.fps,
                budget_focal_px=self.budget.focal_px,
            )
        if self.on_map:
            d["goal"] = [float(v) for v in self.goal]
        if self.viewpoints is not None:
            d["viewpoints"] = self.viewpoints
        return d


def _fields(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


@dataclass(frozen=True)
class PlanResult:
    """A plan: the velocity profile a robot drives, and how it was made.

    Attributes:
        profile: t, q, x, y, theta, v, omega along the path.
        info: the plan's figures.
        start, goal: the poses planned between (the goal the planner reached, for an
            automatic goal).
        path: the flatness path (None for the RRT).
        samples: the flatness path sampled densely (``PlannedPath.sample()``; None for RRT).
        speed_limit: (N,) m/s, v_max at each sample, the time scaling's limit (None for RRT).
        circles: the obstacle circles the flatness planner avoided.
        viewpoints: the viewpoints found for an automatic goal.
    """

    profile: Profile
    info: PlanInfo
    start: Pose
    goal: Pose
    path: PlannedPath | None = None
    samples: dict[str, np.ndarray] | None = None
    speed_limit: np.ndarray | None = None
    circles: tuple[Obstacle2D, ...] = ()
    viewpoints: tuple[Viewpoint, ...] = ()


def plan(
    space: World | MapInputs,
    start: Pose,
    goal: Pose | None,
    limits: PlanLimits,
    planner: Planner = Planner.FLAT,
    *,
    path_config: PathConfig | None = None,
    rrt: RRTConfig | None = None,
    rrt_runner: Callable[..., np.ndarray | None] | None = None,
    iterations: IterationBudget | None = None,
) -> PlanResult:
    """A path and velocity profile from ``start`` to ``goal`` in ``space``.

    ``iterations``: IPOPT iterations the flatness planner shares with other plans (it
    spends them; see :func:`vsplam.planning.flatness.plan_path`): a bound on the time of
    several tries together.

    ``rrt_runner``: what computes the RRT's waypoints (default
    :func:`vsplam.planning.rrt.rrt_waypoints` in this process; a
    :class:`vsplam.planning.rrt.RrtProcess` makes a sequence of plans independent of what
    this process planned before).

    ``goal=None`` asks for the best viewpoint near the map's structures
    (:func:`vsplam.planning.viewpoints.find_viewpoints`, at least
    :data:`AUTO_GOAL_MIN_DISTANCE_M` from the start; run maps only): the first of the
    :data:`AUTO_GOAL_CANDIDATES` best that a path reaches.

    Raises:
        InputError: start or goal off the map or inside an obstacle, start equal to goal,
            or an automatic goal on a simulator world.
        PlanningError: no admissible path.
    """
    planner = Planner(planner)
    if limits.budget is None and (planner is Planner.FLAT or goal is None):
        raise ValueError("the flatness planner and automatic goals need the tracker budget")
    path_config = path_config or PathConfig()
    rrt = rrt or RRTConfig()
    on_map = isinstance(space, MapInputs)
    source = str(space.run.path) if on_map and space.run.path is not None else None
    if not on_map:
        _check_world_pose(space, "start", start, limits.robot_radius)
    else:  # the robot stands at the start: its footprint is free (FreeSpaceRule.SEEN)
        space = dataclasses.replace(space, grid=space.grid.with_robot_at(start[:2]))
        _check_map_pose(space, "start", start)
    views: tuple[Viewpoint, ...] = ()
    if goal is not None:
        goals = [tuple(goal)]
    elif not on_map:
        raise InputError(
            None, "an automatic goal needs a run's map (the output log of `vsplam run`)"
        )
    else:
        views = tuple(find_viewpoints(space, limits.budget, limits.robot))
        goals = [
            v.pose
            for v in views
            if math.hypot(v.x - start[0], v.y - start[1]) >= AUTO_GOAL_MIN_DISTANCE_M
        ]
        if not goals:
            raise InputError(
                source,
                f"no viewpoint near the map's structures (at least {AUTO_GOAL_MIN_DISTANCE_M:g} m from the start)",
            )
        goals = goals[:AUTO_GOAL_CANDIDATES]
    if planner is Planner.RRT:
        return _plan_rrt(space, start, goals[0], limits, rrt, on_map, rrt_runner)
    errors: list[str] = []
    for g in goals:
        try:
            if on_map:
                result = _plan_flat_map(space, start, g, limits, path_config, iterations)
            else:
                result = _plan_flat_world(space, start, g, limits, path_config, iterations)
            break
        except (InputError, PlanningError) as exc:
            if goal is not None:
                raise
            errors.append(exc.problem)
    else:
        raise PlanningError(f"no path to the {len(errors)} best viewpoints ({errors[0]})", source)
    if views:
        result = dataclasses.replace(
            result, viewpoints=views, info=dataclasses.replace(result.info, viewpoints=len(views))
        )
    return result


# ---------------------------------------------------------------------------- checks
def _check_world_pose(world: World, name: str, p: Pose, robot_radius: float) -> None:
    if not world.inside_free_space(np.array([p[:2]]), robot_radius)[0]:
        raise InputError(
            None,
            f"{name} ({p[0]:.2f}, {p[1]:.2f}) is off the map or within {robot_radius} m of a wall or obstacle",
        )


def _check_map_pose(mi: MapInputs, name: str, p: Pose) -> None:
    source = mi.run.path
    xy = np.array([p[:2]])
    if not mi.grid.on_map(xy)[0]:
        x0, y0, x1, y1 = mi.grid.bounds()
        r, c, inside = mi.grid.cell_of(xy)
        if inside[0] and mi.grid.region[r[0], c[0]]:
            raise InputError(
                source,
                f"{name} ({p[0]:.2f}, {p[1]:.2f}) is where the map shows no free floor (no keyframe saw the floor there, grid free space '{mi.grid.free_space}')",
            )
        raise InputError(
            source,
            f"{name} ({p[0]:.2f}, {p[1]:.2f}) is off the map (the map covers x {x0:.1f}..{x1:.1f}, y {y0:.1f}..{y1:.1f} m)",
        )
    if not mi.grid.inside_free_space(xy)[0]:
        radius = mi.grid.robot_radius
        if mi.grid.obstacle_clearance_at(xy)[0] > radius:
            raise InputError(
                source,
                f"{name} ({p[0]:.2f}, {p[1]:.2f}) is within {radius} m of space the map has not seen (clearance {mi.grid.clearance_at(xy)[0]:.2f} m, grid free space '{mi.grid.free_space}')",
            )
        raise InputError(
            source,
            f"{name} ({p[0]:.2f}, {p[1]:.2f}) is inside an obstacle of the map (within {radius} m, clearance {mi.grid.clearance_at(xy)[0]:.2f} m)",
        )


# ---------------------------------------------------------------------------- limits
DepthAt = Callable[[float, float, float], float]
"""``depth_at(x, y, theta)``: the median depth (m) the camera sees from a pose."""


class LineLimits(NamedTuple):
    """The limits along the straight start-goal line."""

    median_depth_m: float  # median scene depth seen looking along the line
    omega_max: float  # rad/s
    v_max: float  # m/s at that depth
    phi: float  # rad/m, omega_max / v_max clipped to PlanLimits.max_phi: the bound of (7)


LINE_SAMPLES = 20
"""Poses along the start-goal line whose depth sets phi."""
DEPTH_STRIDE = 10
"""The speed limit along a path comes from the depth seen at every this many-th sample."""
FAR_DEPTH_M = 1e6
"""The depth (m) of a pose that sees no structure, for the speed limit."""


def line_limits(depth_at: DepthAt, start: Pose, goal: Pose, limits: PlanLimits) -> LineLimits:
    """phi and what sets it: the median scene depth seen looking along the straight
    start-goal line (at :data:`LINE_SAMPLES` poses), the speed limit there, omega_max."""
    line = np.linspace(start[:2], goal[:2], LINE_SAMPLES)
    heading = math.atan2(goal[1] - start[1], goal[0] - start[0])
    z_med = float(np.median([depth_at(x, y, heading) for x, y in line]))
    w_max = omega_max(limits.budget, limits.robot)
    v_line = float(v_max_from_depth(np.array([z_med]), limits.budget, limits.robot)[0])
    phi = curvature_bound(z_med, limits.budget, limits.robot)
    return LineLimits(z_med, w_max, v_line, min(phi, limits.max_phi))


def world_depth(world: World) -> DepthAt:
    """The depth query of a simulator world (its exact median depth)."""

    def depth_at(x: float, y: float, theta: float) -> float:
        return median_depth(world, x, y, theta)

    return depth_at


def map_depth(mi: MapInputs) -> DepthAt:
    """The depth query of a run's map (the median depth of the map points in view)."""

    def depth_at(x: float, y: float, theta: float) -> float:
        return mi.depth((float(x), float(y), float(theta))).median

    return depth_at


def speed_limit(
    s: dict[str, np.ndarray], depth_at: DepthAt, clearance_m: np.ndarray, limits: PlanLimits
) -> np.ndarray:
    """(N,) m/s along a sampled path: from the depth seen every :data:`DEPTH_STRIDE`-th
    sample (interpolated; no depth, an infinite one, counts as :data:`FAR_DEPTH_M`) and the
    clearance (N,)."""
    idx = np.arange(0, len(s["x"]), DEPTH_STRIDE)
    depth = np.array([depth_at(s["x"][k], s["y"][k], s["theta"][k]) for k in idx])
    depth = np.interp(np.arange(len(s["x"])), idx, np.minimum(depth, FAR_DEPTH_M))
    return v_max_from_depth(depth, limits.budget, limits.robot, clearance_m)


def _length(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.sum(np.hypot(np.diff(x), np.diff(y))))


def _flat_result(
    path: PlannedPath,
    s: dict[str, np.ndarray],
    v_lim: np.ndarray,
    line: LineLimits,
    limits: PlanLimits,
    start: Pose,
    goal: Pose,
    map_figures: MapFigures | None = None,
    circles: tuple[Obstacle2D, ...] = (),
) -> PlanResult:
    z_med, w_max, v_line, phi = line
    prof = time_scale(s, v_lim, w_max, a_max=limits.robot.a_max)
    directions = tuple(seg.direction for seg in path.segments)
    info = PlanInfo(
        planner=Planner.FLAT,
        solve_ms=path.solve_ms,
        duration_s=prof.duration,
        length_m=_length(s["x"], s["y"]),
        goal=tuple(float(v) for v in goal),  # type: ignore[arg-type]
        rotation_deg=math.degrees(prof.rotation),
        cusps=prof.cusps,
        flat=FlatFigures(
            phi, w_max, v_line, z_med, path.max_violation, len(path.segments), directions
        ),
        on_map=map_figures is not None,
        map=map_figures,
        budget=limits.budget,
    )
    return PlanResult(prof, info, start, goal, path, s, v_lim, circles)


# ---------------------------------------------------------------------------- planners
def _plan_flat_world(
    world: World,
    start: Pose,
    goal: Pose,
    limits: PlanLimits,
    config: PathConfig,
    shared: IterationBudget | None = None,
) -> PlanResult:
    radius = limits.robot_radius
    _check_world_pose(world, "goal", goal, radius)

    depth_at = world_depth(world)
    line = line_limits(depth_at, start, goal, limits)
    phi = line.phi
    path = plan_path(
        start,
        goal,
        phi,
        config,
        obstacle_circles(world, radius),
        free_space=lambda xy: world.inside_free_space(xy, radius),
        reverse=limits.allow_reverse,
        shared=shared,
    )
    if not path.success:
        raise PlanningError(
            f"no path meets the heading-rate bound phi = {phi:.2f} rad/m ({path.message}, goal missed by {path.goal_error_m:.2f} m)",
        )
    s = path.sample()
    xy = np.c_[s["x"], s["y"]]
    inside = world.inside_free_space(xy, 0.5 * radius)
    if not inside.all():
        k = int(np.flatnonzero(~inside)[0])
        raise PlanningError(
            f"the planned path leaves the free space at ({xy[k, 0]:.2f}, {xy[k, 1]:.2f}); try other waypoints",
        )
    v_lim = speed_limit(s, depth_at, clearance(world, xy), limits)
    return _flat_result(path, s, v_lim, line, limits, start, goal)


def _plan_flat_map(
    mi: MapInputs,
    start: Pose,
    goal: Pose,
    limits: PlanLimits,
    config: PathConfig,
    shared: IterationBudget | None = None,
) -> PlanResult:
    _check_map_pose(mi, "goal", goal)
    depth_at = map_depth(mi)
    line = line_limits(depth_at, start, goal, limits)
    phi = line.phi
    path, circles = plan_path_on_grid(
        start, goal, phi, mi.grid, config, reverse=limits.allow_reverse, shared=shared
    )
    if not path.success:
        raise PlanningError(
            f"no path meets the heading-rate bound phi = {phi:.2f} rad/m around the map's obstacles ({path.message}, goal missed by {path.goal_error_m:.2f} m)",
            mi.run.path,
        )
    s = path.sample()
    xy = np.c_[s["x"], s["y"]]
    v_lim = speed_limit(s, depth_at, mi.grid.clearance_at(xy), limits)
    g = mi.ground
    figures = MapFigures(
        frame="world (ground-truth alignment)"
        if g.method == "ground_truth" and mi.run.gt_world_is_floor
        else "ground (first keyframe's floor point, x along its view)",
        scale_from=g.method,
        metres_per_map_unit=g.scale,
        camera_height_m=g.camera_height_m,
        camera_pitch_rad=g.camera_pitch_rad,
        map_points=len(mi.points),
        grid_resolution_m=mi.grid.resolution,
        occupied_cells=int(mi.grid.occupied.sum()),
        obstacle_circles=len(circles),
    )
    return _flat_result(path, s, v_lim, line, limits, start, goal, figures, tuple(circles))


def _plan_rrt(
    space: World | MapInputs,
    start: Pose,
    goal: Pose,
    limits: PlanLimits,
    config: RRTConfig,
    on_map: bool,
    runner: Callable[..., np.ndarray | None] | None = None,
) -> PlanResult:
    from vsplam.planning.rrt import drive, rrt_waypoints

    if on_map:
        _check_map_pose(space, "goal", goal)  # type: ignore[arg-type]
        free_space = space.grid  # type: ignore[union-attr]
        radius = space.grid.robot_radius  # type: ignore[union-attr]
    else:
        radius = limits.robot_radius
        _check_world_pose(space, "goal", goal, radius)  # type: ignore[arg-type]
        free_space = space
    if same_pose(start, goal):
        x, y, th = start
        raise InputError(
            None, f"start and goal are the same pose ({x:.2f}, {y:.2f}, {th:.2f}): nothing to plan"
        )
    t0 = time.perf_counter()
    wp = (runner or rrt_waypoints)(
        free_space,
        start[:2],
        goal[:2],
        radius,
        config.seed,
        max_iterations=config.max_iterations,
        step_m=config.step_m,
        simplify=config.simplify,
    )
    if wp is None:
        raise PlanningError("RRT found no path between start and goal")
    prof = drive(wp, start[2], goal[2], limits.robot)
    info = PlanInfo(
        planner=Planner.RRT,
        solve_ms=(time.perf_counter() - t0) * 1e3,
        duration_s=prof.duration,
        length_m=float(np.sum(np.hypot(*np.diff(wp, axis=0).T))),
        goal=tuple(float(v) for v in goal),  # type: ignore[arg-type]
        rotation_deg=math.degrees(prof.rotation),
        cusps=prof.cusps,
        on_map=on_map,
        waypoints=len(wp),
    )
    return PlanResult(prof, info, start, goal)


__all__ = [
    "FlatFigures",
    "LineLimits",
    "MapFigures",
    "PlanInfo",
    "PlanLimits",
    "PlanResult",
    "Planner",
    "Pose",
    "line_limits",
    "plan",
    "world_depth",
]
