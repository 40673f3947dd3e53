"""SPLAM: the robot plans on the map vsplam builds, while it drives (:func:`splam`).

Every frame, the simulator renders the camera at the robot's *true* pose; vsplam tracks and
maps it as it arrives (:class:`vsplam.tools.run.RunSession`, the frontend and backend of
``vsplam run``); the planner sees only what the robot knows: the current SLAM map, the
camera's mounting (height, offset), its own pose estimate and its commanded warm-up drive.
It never reads the simulator's world, which serves only to render the images and to judge
the outcome (goal reached, collisions).

Frames:

- ``world``: the simulator's (truth; rendering and judging only).
- ``start``: the robot's pose at the start of its warm-up drive (x forward). The goal is
  given there (``vsplam splam`` takes it in world coordinates and turns it into the start
  frame once, as an operator telling the robot where to go).
- ``ground``: the run map's ground frame (:func:`vsplam.planning.map_inputs.map_inputs` with
  the known camera height: origin on the floor under the first keyframe's camera, x along
  its view). The robot ties it to the start frame by its warm-up odometry: it drove
  straight at a known speed, so it knows where it was when the first keyframe was taken.

Phases: a straight warm-up drive (``warmup_m``, longer up to ``max_warmup_m`` until the map
can be planned on), then plan and follow: a path-tracking controller (Kanayama's, on the
pose estimate) drives the plan's velocity profile. It replans when a keyframe's map
contradicts the plan (at most every ``replan_min_s``) and when the estimate is
``off_path_m`` off the plan; when the map blocks the path and no path around the block is
found, it stops ``stop_short_m`` before the block and tries again (``blocked_timeout_s``,
then the run ends). It slows to ``poor_speed`` of the profile while tracking is poor, and
when tracking is lost it stops and turns on the spot until it relocalises
(``lost_timeout_s``, then the run ends); with ``retrace_s`` it first backs along its own
last moves (by odometry: the way it came is free and its views were tracked). Never blind:
without a pose estimate the robot translates only back along the way it came.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import enum
import json
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from vsplam.datasets.errors import InputError, PlanningError
from vsplam.datasets.fileio import (
    check_output,
    clear_vsplam_folder,
    is_vsplam_folder,
    write_manifest,
    write_text_atomic,
)
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.access import image_frame
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.poses import make_transform
from vsplam.datasets.sim.robot import Mount
from vsplam.datasets.sim.simulate import DEFAULT_CAMERA, SimCamera, SimConfig
from vsplam.datasets.sim.world import World
from vsplam.datasets.trajectory import Trajectory
from vsplam.frontend.tracker import TrackingEvent, TrackingQuality
from vsplam.planning.config import FreeSpaceRule, PathConfig, RRTConfig
from vsplam.planning.dubins import _advance_scalar
from vsplam.planning.flatness import IterationBudget, _wrap_arr
from vsplam.planning.limits import TrackerBudget
from vsplam.planning.map_inputs import GridConfig, MapInputs, map_inputs, run_map_of
from vsplam.planning.plan import (
    DEPTH_STRIDE,
    PlanLimits,
    Planner,
    PlanResult,
    line_limits,
    map_depth,
    plan,
    speed_limit,
)
from vsplam.planning.plan_log import path_message, profile_message
from vsplam.planning.rrt import RrtProcess
from vsplam.planning.world_inputs import clearance
from vsplam.tools.config import VsplamConfig

if TYPE_CHECKING:
    from vsplam.frontend.tracker import FrameResult
    from vsplam.tools.run import RunSession

Pose = tuple[float, float, float]
OUTPUTS = ("sim.mcap", "run.mcap", "loop.mcap", "result.json")
"""What :func:`splam` writes in its output folder."""


@dataclass(frozen=True)
class SplamConfig:
    """The SLAM-in-the-loop robot (lengths in metres, times in seconds)."""

    warmup_m: float = 1.0  # the straight drive that initialises the map
    warmup_speed: float = 0.3  # m/s
    max_warmup_m: float = 2.0  # the warm-up goes on until the map can be planned on
    goal_tolerance_m: float = 0.2  # judged on the true pose
    goal_tolerance_deg: float = 15.0
    max_duration_s: float = 120.0
    replan_min_s: float = 1.0  # at most one replan per this long (keyframe-triggered)
    off_path_m: float = 0.3  # replan when the estimate is this far from the reference
    settle_s: float = 2.0  # after the profile ends, to close the last error
    poor_speed: float = 0.5  # fraction of the profile's speed while tracking is poor
    lost_timeout_s: float = 4.0  # lost this long: the run ends
    blocked_timeout_s: float = 4.0  # stopped short of a blocked path this long: the run ends
    stop_short_m: float = 0.3  # a blocked path is followed to this far (m) before the block
    # lost: back along this long of the last moves (0: none, the default), once lost this
    # long (until then it stands still)
    retrace_s: float = 0.0
    retrace_after_s: float = 0.5
    search_rate: float = 0.3  # rad/s of the small turns on the spot while lost
    search_amplitude: float = 0.2  # rad either side of the last keyframe's heading
    k_x: float = 1.5  # controller gains: along-track (1/s)
    k_y: float = 6.0  # cross-track (1/m^2)
    k_theta: float = 3.0  # heading (1/m)
    subgoal_tries: int = 4  # steps tried per plan toward a goal beyond the map
    limit_tolerance: float = 0.1  # a plan stands while its speed is this close to the limits
    # the last steps tried toward a goal beyond the map: this far ahead (then back), along
    # arcs that turn the camera at most this fraction of the heading-rate bound
    explore_m: float = 0.5
    explore_turn: float = 0.75
    turn_room: float = 0.75  # turning radii a step needs around it to turn round (3-point)
    # IPOPT iterations one replan's tries share (the goal's plan, then the steps'), and at
    # most what the plan toward one step may take: where no path fits, a replan costs this
    # much at most (about 3 ms per iteration on this machine), and a hopeless step leaves
    # the rest to the next one (a plan to a step takes ten to a hundred; one to the goal
    # round many of the map's obstacles, a few thousand). The goal's plan leaves one step's
    # share: a goal with no path yet still gets a step toward it.
    replan_iterations: int = 4000
    step_iterations: int = 300
    # the explore steps' own budget for one replan, and what one of them may take
    explore_iterations: int = 400
    explore_step_iterations: int = 100
    free_space: FreeSpaceRule = FreeSpaceRule.FACED  # the robot's map: what it counts free
    seed: int = 0  # the simulator's sensor noise
    noise_sigma: float = 2.0  # grey levels, as the experiment renders

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "free_space":
                try:
                    object.__setattr__(self, "free_space", FreeSpaceRule(v))
                except ValueError:
                    valid = ", ".join(r.value for r in FreeSpaceRule)
                    raise InputError(
                        None, f"splam.free_space must be one of {valid}, got {v!r}"
                    ) from None
                continue
            if f.name == "seed":
                continue
            if f.name in ("noise_sigma", "retrace_s", "retrace_after_s"):  # 0 allowed
                if not (math.isfinite(v) and v >= 0):
                    raise InputError(
                        None, f"splam.{f.name} must be a finite number >= 0, got {v!r}"
                    )
            elif not (math.isfinite(v) and v > 0):
                raise InputError(None, f"splam.{f.name} must be a finite number > 0, got {v!r}")
        if self.max_warmup_m < self.warmup_m:
            raise InputError(None, "splam.max_warmup_m must be at least warmup_m")
        if self.step_iterations >= self.replan_iterations:
            raise InputError(None, "splam.step_iterations must be less than replan_iterations")
        if self.explore_step_iterations > self.explore_iterations:
            raise InputError(
                None, "splam.explore_step_iterations must be at most explore_iterations"
            )


class Outcome(enum.StrEnum):
    """How a SLAM-in-the-loop drive ended (judged in the true world)."""

    REACHED = "reached"  # within the goal tolerances
    MISSED = "missed"  # the robot stopped where it believed the goal was, but it is not
    TIMEOUT = "timeout"
    COLLISION = "collision"  # the robot touched a wall or an obstacle
    LOST = "lost"  # tracking lost for good (or a new map started)
    NO_MAP = "no_map"  # the map never became plannable during the warm-up
    NO_PATH = "no_path"  # the planner found no path on the map


class Trigger(enum.StrEnum):
    """Why the robot planned (``trigger`` in every ``/plan/profile``'s info)."""

    WARMUP_END = "warm-up end"  # the first plan
    OFF_PATH = "off the path"  # the estimate is off_path_m from the reference
    RELOCALISED = "relocalised"  # tracking came back after being lost
    AT_STEP = "at the step"  # the end of a plan toward a step to a goal beyond the map
    GOAL_ON_MAP = "the goal is on the map"  # a keyframe: a step's plan, the goal now mapped
    BLOCKED = "the path crosses the map's obstacles"  # a keyframe: obstacles or unknown cells
    SLOWER = "the map's depth lowers the speed limit on the path"  # a keyframe


@dataclass(frozen=True)
class SplamResult:
    """What a SLAM-in-the-loop drive did."""

    outcome: Outcome
    reason: str
    goal_world: Pose  # the goal, world frame
    final_world: Pose  # the robot's true final pose
    goal_error_m: float
    goal_error_deg: float
    collisions: int  # frames at which the robot touched the world
    min_clearance_m: float  # true clearance of the robot's centre (beyond its radius)
    plans: int
    replans: int
    plan_failures: int
    path_length_m: float  # driven, true
    duration_s: float  # from the end of the warm-up
    frames: int
    keyframes: int
    lost_frames: int
    seconds: float  # wall clock
    output: Path
    plan_times_s: tuple[float, ...] = field(default_factory=tuple)
    rotation_deg: float = 0.0  # the camera's true rotation after the warm-up
    cusps: int = 0  # reversals of the commanded speed after the warm-up
    warmup_end_s: float | None = None  # when the first plan was made
    losses: int = 0  # times tracking was lost after the warm-up (each a stop and a recovery)

    @property
    def reached(self) -> bool:
        return self.outcome is Outcome.REACHED

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["outcome"] = str(self.outcome)
        d["output"] = str(self.output)
        return d

    def summary(self) -> str:
        return (
            f"{self.output}: {self.outcome} ({self.reason}); goal error {self.goal_error_m:.2f} m, "
            f"{self.goal_error_deg:.1f} deg; {self.plans} plans ({self.replans} replans, "
            f"{self.plan_failures} failed); {self.path_length_m:.2f} m in {self.duration_s:.1f} s "
            f"after the warm-up; {self.collisions} collision frames, clearance >= "
            f"{self.min_clearance_m:.2f} m; {self.frames} frames, {self.keyframes} keyframes, "
            f"{self.lost_frames} lost ({self.losses} losses); {self.seconds:.0f} s wall"
        )


# ------------------------------------------------------------------------------- frames
def compose(a: Pose, b: Pose) -> Pose:
    """Planar pose composition a * b."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2])


def arc(d: float, dtheta: float) -> Pose:
    """The pose (in the start's frame) after ``d`` metres (negative: backing up) along a
    circle that turns the heading by ``dtheta`` radians (0: a straight line): the Dubins
    pieces' constant-curvature step from the origin."""
    if abs(dtheta) < 1e-9:
        return (d, 0.0, 0.0)
    if d == 0.0:
        return (0.0, 0.0, dtheta)
    return _advance_scalar(0.0, 0.0, 0.0, d, dtheta / d)


def inverse(a: Pose) -> Pose:
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2])


def _wrap(a: float) -> float:
    """An angle difference in [-pi, pi]."""
    return math.remainder(a, 2 * math.pi)


def base_pose_in_ground(T_map_cam: np.ndarray, mi: MapInputs, mount: Mount) -> Pose:
    """The robot base's planar pose in the ground frame from a SLAM camera pose (map frame)."""
    g = mi.ground.sim3
    c = g.apply(T_map_cam[:3, 3][None])[0]
    axis = g.R @ T_map_cam[:3, 2]
    heading = math.atan2(axis[1], axis[0]) - mount.yaw
    x = c[0] - mount.forward * math.cos(heading)
    y = c[1] - mount.forward * math.sin(heading)
    return (float(x), float(y), float(heading))


def _T_world_base(p: Pose) -> np.ndarray:
    c, s = math.cos(p[2]), math.sin(p[2])
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return make_transform(R, [p[0], p[1], 0.0])


def _reference(profile: np.ndarray, tau: float) -> tuple[float, float, float, float, float]:
    """(x, y, theta, v, omega) at time ``tau`` (s, clipped) of a plan's profile as
    :func:`_profile_table` gives it."""
    t = profile[0]
    tau = min(max(tau, 0.0), float(t[-1]))
    return tuple(float(np.interp(tau, t, a)) for a in profile[1:])  # type: ignore[return-value]


def _profile_table(res: PlanResult) -> np.ndarray:
    """(6, N): t, x, y, theta (unwrapped), v, omega of a plan's profile, made once per plan
    (the controller reads it every frame)."""
    p = res.profile
    return np.stack([p.t, p.x, p.y, np.unwrap(p.theta), p.v, p.omega])


def kanayama(
    pose: Pose, ref: tuple[float, float, float, float, float], config: SplamConfig
) -> tuple[float, float]:
    """Kanayama's tracking law for a unicycle, for either direction of travel: (v, omega)
    from the pose error in the robot frame and the reference's (v_r, omega_r)."""
    x, y, th = pose
    xr, yr, thr, vr, wr = ref
    c, s = math.cos(th), math.sin(th)
    ex = c * (xr - x) + s * (yr - y)
    ey = -s * (xr - x) + c * (yr - y)
    et = _wrap(thr - th)
    v = vr * math.cos(et) + config.k_x * ex
    # cross-track: steer with the direction of travel; heading: the same sign either way
    w = wr + vr * config.k_y * ey + abs(vr) * config.k_theta * math.sin(et)
    return v, w


# ----------------------------------------------------------------------------- the loop
def splam(
    world: World,
    start: Pose,
    goal: Pose | None,
    output: str | Path,
    *,
    config: VsplamConfig | None = None,
    splam_config: SplamConfig | None = None,
    mount: Mount | None = None,
    fps: float = 30.0,
    overwrite: bool = False,
    planner: Planner = Planner.FLAT,
) -> SplamResult:
    """Drive a simulated robot from ``start`` (world frame; its warm-up drive goes straight
    ahead from there) to ``goal`` (world frame; None: the best viewpoint of the map, chosen
    at the first plan) with the planner on vsplam's own map. Writes ``output``/sim.mcap (the
    images and the true camera poses: a simulator log), run.mcap (what ``vsplam run``
    writes, from the same frames), loop.mcap (every plan at its time on ``/plan/path`` and
    ``/plan/profile``, the commands, the true and estimated robot poses) and result.json.

    ``planner``: the flatness planner (C), or the RRT baseline (U: straight lines at the
    robot's top speed, turns on the spot), planned and followed the same way.

    Raises InputError: the start (or its warm-up drive) or the goal is not free in the world.
    Every other end is an :class:`Outcome` of the result."""
    from vsplam.backend.backend import GtsamBackend
    from vsplam.datasets.sim.render import RenderConfig
    from vsplam.tools.run import RunReport, RunSession

    wall = time.perf_counter()
    cfg = config or VsplamConfig()
    sc = splam_config or SplamConfig()
    mount = mount or Mount()
    planning = cfg.planning
    radius = planning.robot_radius
    out = Path(output)
    check_output(out, overwrite, folder=True)
    _check_free(world, "start", start, radius)
    ahead = compose(start, (sc.max_warmup_m, 0.0, 0.0))
    line = np.linspace(start[:2], ahead[:2], 50)
    if not world.inside_free_space(line, radius).all():
        raise InputError(
            None,
            f"the warm-up drive from the start ({sc.max_warmup_m:g} m straight ahead) is not free",
        )
    goal_start = None  # the goal as the robot is told it: in its start frame
    if goal is not None:
        _check_free(world, "goal", goal, radius)
        goal_start = compose(inverse(start), goal)
    sim_cfg = SimConfig(fps=fps, seed=sc.seed, render=RenderConfig(noise_sigma=sc.noise_sigma))
    cam = SimCamera(world, DEFAULT_CAMERA, sim_cfg)
    # the frontend looks for its map while the robot searches for it (a new map would end
    # the drive: the robot cannot tie it to the goal)
    frontend = cfg.frontend
    reloc_frames = math.ceil(sc.lost_timeout_s * fps) + 1
    if frontend.reloc.max_reloc_frames < reloc_frames:
        frontend = dataclasses.replace(
            frontend, reloc=dataclasses.replace(frontend.reloc, max_reloc_frames=reloc_frames)
        )
    budget = TrackerBudget(frontend.tracking.fine_radius, fps, DEFAULT_CAMERA.fx)
    limits = PlanLimits.of(budget, planning)
    T_base_cam = mount.T_base_cam()
    dt = 1.0 / fps
    report = RunReport(out / "run.mcap")
    sim_path, run_path, loop_path = out / "sim.mcap", out / "run.mcap", out / "loop.mcap"
    meta_run = {
        topics.METADATA_CONFIG: {"yaml": frontend.to_yaml()},
        topics.METADATA_SOURCE: {"kind": "run", "input": str(sim_path)},
    }
    meta_loop = {
        topics.METADATA_SOURCE: {"kind": "splam", "sim": str(sim_path), "run": str(run_path)},
        "vsplam.splam": {
            "config": json.dumps(dataclasses.asdict(sc)),
            "start": json.dumps(list(start)),
            "goal": json.dumps(None if goal is None else list(goal)),
        },
    }
    if overwrite and is_vsplam_folder(out):
        clear_vsplam_folder(out)  # what an earlier splam wrote there, nothing else
    out.mkdir(parents=True, exist_ok=True)
    write_manifest(out, OUTPUTS, "vsplam splam")
    state = _Loop(sc, start, dt, goal_start, Planner(planner), planning.rrt, planning.path)
    with (
        state.rrt_runner or contextlib.nullcontext(),  # stops the RRT's child at the end
        LogWriter(sim_path, overwrite=True, metadata=cam.metadata({"kind": "splam"})) as sim_w,
        LogWriter(run_path, overwrite=True, metadata=meta_run, inputs=[sim_path]) as run_w,
        LogWriter(loop_path, overwrite=True, metadata=meta_loop) as loop_w,
    ):
        cam.write_header(sim_w, 0)
        session = RunSession(run_w, DEFAULT_CAMERA, frontend, GtsamBackend(cfg.backend), report)
        # the last frames' times and camera poses: enough for the camera's motion blur
        times: deque[int] = deque(maxlen=3)
        poses: deque[np.ndarray] = deque(maxlen=3)
        max_frames = math.ceil(sc.max_duration_s * fps)
        for k in range(max_frames):
            t = round(k * 1e9 / fps)
            T_wb = _T_world_base(state.true)
            T_wc = T_wb @ T_base_cam
            times.append(t)
            poses.append(T_wc)
            traj = Trajectory(np.array(times, np.int64), np.stack(poses))
            image, _ = cam.capture(t, traj if len(times) > 1 else _still(t, T_wc))
            msg = cam.write_frame(sim_w, t, image, T_wc)
            gray = image_frame(type(msg).DESCRIPTOR.full_name, t, msg).decode(gray=True)
            result = session.step(t, gray)
            loop_w.write(
                topics.ROBOT_TRUE_POSE,
                messages.pose_in_frame(t, T_wb, topics.WORLD_FRAME),
                t,
            )
            v, w = state.control(t * 1e-9, result, session, limits, mount, loop_w, radius)
            loop_w.write(
                topics.ROBOT_COMMAND,
                schemas.RobotCommand(
                    timestamp_ns=t,
                    v=v,
                    omega=w,
                    phase=state.phase,
                    quality=str(result.quality),
                    plan_index=state.plans - 1 if state.plan is not None else -1,
                    reference_s=state.tau,
                ),
                t,
            )
            if state.done is not None:
                break
            state.drive(v, w, dt, world, radius)
            if state.done is not None:
                break
        else:
            state.end(Outcome.TIMEOUT, f"not at the goal after {sc.max_duration_s:g} s")
        session.finish()
    outcome, reason = state.done  # type: ignore[misc]
    goal_world = (
        goal
        if goal is not None
        else (compose(start, state.goal_start) if state.goal_start else start)
    )
    if outcome is Outcome.MISSED or outcome is Outcome.REACHED:
        ok = state.at_goal(goal_world, sc)
        outcome = Outcome.REACHED if ok else Outcome.MISSED
        if not ok:
            reason = "stopped where the robot believed the goal was"
    err_m = math.hypot(state.true[0] - goal_world[0], state.true[1] - goal_world[1])
    err_deg = abs(math.degrees(_wrap(state.true[2] - goal_world[2])))
    res = SplamResult(
        outcome,
        reason,
        tuple(float(v) for v in goal_world),  # type: ignore[arg-type]
        tuple(float(v) for v in state.true),  # type: ignore[arg-type]
        err_m,
        err_deg,
        state.collisions,
        state.min_clearance,
        state.plans,
        max(0, state.plans - 1),
        state.plan_failures,
        state.driven,
        max(0.0, state.t - state.warmup_end) if state.warmup_end is not None else 0.0,
        report.frames,
        report.keyframes,
        state.lost_frames,
        time.perf_counter() - wall,
        out,
        tuple(state.plan_times),
        math.degrees(state.rotation),
        state.cusps,
        state.warmup_end,
        state.losses,
    )
    write_text_atomic(out / "result.json", json.dumps(res.to_dict(), indent=1) + "\n", True)
    return res


def _check_free(world: World, name: str, p: Pose, radius: float) -> None:
    if not world.inside_free_space(np.array([p[:2]]), radius)[0]:
        raise InputError(
            None, f"{name} ({p[0]:.2f}, {p[1]:.2f}) is off the map or within {radius} m of a wall"
        )


def _unseen_goal(problem: str) -> bool:
    """Whether a planning error says the goal is beyond what the map has seen."""
    return problem.startswith("goal") and any(
        words in problem for words in ("off the map", "no free floor", "has not seen")
    )


SUBGOAL_MIN_M = 0.5
"""A step toward a goal beyond the map is at least this far from the robot, and the steps
tried at one plan are at least this far apart."""

EXPLORE_MIN_TURN_RAD = 0.05
"""Explore steps in one direction whose turns differ by less than this (rad) are one step."""

VISITED_TURN_RAD = 0.25
"""An explore step this near a step the robot reached (half ``SUBGOAL_MIN_M``) is that step
again when its heading is within this (rad) of the robot's heading there."""


def _subgoals(
    mi: MapInputs,
    pose: Pose,
    goal: Pose,
    n: int,
    phi: float,
    turn_room: float,
    visited: np.ndarray | None = None,
) -> list[Pose]:
    """The next steps toward a goal beyond the map, best first, at most ``n``: free cells of
    the map (with the robot radius and 0.1 m to spare) nearest the goal, at least
    :data:`SUBGOAL_MIN_M` from the robot, from each other and from the steps already reached
    (``visited``: (V, 2) ground-frame xy; from there the map did not show the way), each
    facing the goal (so the camera looks where the map must grow). Cells with room to turn
    round first: at least the robot radius plus ``turn_room`` turning radii 1/``phi``
    (rad/m) from every obstacle and from the map's edge (near a robot that faces away from
    the goal, the cells nearest the goal on a small map leave no room for the turn; farther
    ones do). Empty when no free cell is far enough from the robot (the map does not reach
    further)."""
    g = mi.grid
    xy = g.cell_centres().reshape(-1, 2)
    free = g.inside_free_space(xy, g.robot_radius + 0.1)
    free &= np.hypot(xy[:, 0] - pose[0], xy[:, 1] - pose[1]) >= SUBGOAL_MIN_M
    for v in np.asarray(visited if visited is not None else [], float).reshape(-1, 2):
        free &= np.hypot(xy[:, 0] - v[0], xy[:, 1] - v[1]) >= SUBGOAL_MIN_M
    open_ = (~(g.barrier | ~g.known)).astype(np.uint8)
    room = ndimage.distance_transform_edt(open_) * g.resolution  # (exact, deterministic)
    roomy = room.reshape(-1) >= g.robot_radius + turn_room / phi
    d = np.hypot(xy[:, 0] - goal[0], xy[:, 1] - goal[1])
    cand = np.flatnonzero(free)
    steps: list[Pose] = []
    for k in cand[np.lexsort((d[cand], ~roomy[cand]))]:  # roomy first, then nearest the goal
        if len(steps) == n:
            break
        x, y = float(xy[k, 0]), float(xy[k, 1])
        if all(math.hypot(x - p[0], y - p[1]) >= SUBGOAL_MIN_M for p in steps):
            steps.append((x, y, math.atan2(goal[1] - y, goal[0] - x)))
    return steps


def _stop_short(t: np.ndarray, xy: np.ndarray, blocked: int, margin: float) -> float:
    """The profile time (s) at which a robot following the path ``xy`` (N, 2) sampled at
    times ``t`` (N,) stops ``margin`` (m of path) short of sample ``blocked``; its first time
    when the block is nearer than that."""
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
    before = np.flatnonzero(s <= s[blocked] - margin)
    return float(t[before[-1]] if len(before) else t[0])


def _phi_toward(mi: MapInputs, pose: Pose, goal: Pose, limits: PlanLimits) -> float:
    """The heading-rate bound (rad/m) the planner sets toward ``goal`` from the map's depth."""
    return line_limits(map_depth(mi), pose, goal, limits).phi


SEARCH_SETTLED_RAD = 0.02
"""While lost, the robot turns back to the last keyframe's heading to within this (rad)."""


def _still(t: int, T: np.ndarray) -> Trajectory:
    """A trajectory standing still at T over [t - 1 ms, t] (the first frame's)."""
    return Trajectory(np.array([t - 1_000_000, t], np.int64), np.stack([T, T]))


class _Loop:
    """The robot's state machine (true state for the simulator, beliefs for the planner)."""

    def __init__(
        self,
        config: SplamConfig,
        start: Pose,
        dt: float,
        goal_start: Pose | None,
        planner: Planner,
        rrt: RRTConfig,
        path: PathConfig | None = None,
    ) -> None:
        self.c = config
        self.dt = dt
        self.start = start
        self.true: Pose = start
        self.phase = "warmup"
        self.done: tuple[Outcome, str] | None = None
        self.t = 0.0
        self.odometry = 0.0  # m driven straight in the warm-up (the robot's own count)
        self.kf0_odometry: float | None = None  # warm-up odometry at the first keyframe
        self.kf0_segment: int | None = None
        self.warmup_end: float | None = None
        self.goal_start = goal_start  # None: an automatic goal, fixed at the first plan
        self.goal_given = False
        self.plan: PlanResult | None = None
        self.profile = np.zeros((6, 0))  # the plan's profile for the controller
        self.mi: MapInputs | None = None
        self.plan_t = 0.0
        self.tau = 0.0
        self.plans = 0
        self.plan_failures = 0
        self.plan_times: list[float] = []
        self.lost_since: float | None = None
        self.lost_frames = 0
        self.losses = 0  # times tracking was lost after the warm-up
        self.settle_since: float | None = None
        self.collisions = 0
        self.min_clearance = math.inf
        self.driven = 0.0
        self.rotation = 0.0
        self.cusps = 0
        self.last_sign = 0.0
        self.pending_keyframe = False
        self.relocalised = False
        self.tried_at: float | None = None  # the last try at a first plan in the warm-up
        self.odo_heading = 0.0  # rad turned since the start, by the robot's odometry
        self.kf_heading = 0.0  # odo_heading at the last keyframe
        self.sweep_since: float | None = None  # lost, back at kf_heading: the sweep began
        # the last moves (v, omega) driven while following since tracking last came back,
        # oldest first: while lost, the robot undoes them from the newest (the way it came)
        self.moves: collections.deque[tuple[float, float]] = collections.deque(
            maxlen=max(round(config.retrace_s / dt), 1)
        )
        self.searched = False  # lost: turned on the spot since the last retraced move
        self.retracing = False  # lost, and backing the way it came
        self.planner, self.rrt, self.path = planner, rrt, path or PathConfig()
        # the drive's RRT plans in a child process of their own (deterministic: RrtProcess)
        self.rrt_runner = RrtProcess() if planner is Planner.RRT else None
        self.subgoal = False  # the plan leads to a step toward the goal
        self.goal_beyond = False  # ... toward a goal beyond the map (not one with no path yet)
        self.visited = np.zeros((0, 3))  # map-frame positions of the steps reached
        self.visited_ahead = np.zeros((0, 3))  # and points ahead of them (their headings)
        # the map blocks the rest of the plan and no new path was found: the reference stops
        # at this profile time, short of the block; replans are retried from there
        self.block_tau: float | None = None
        self.block_tried = 0.0  # the last retry
        self.block_since: float | None = None  # the reference has stopped there
        self.last_error = ""  # why the last plan failed

    def end(self, outcome: Outcome, reason: str) -> None:
        if self.done is None:
            self.done = (outcome, reason)

    def at_goal(self, goal: Pose, c: SplamConfig) -> bool:
        d = math.hypot(self.true[0] - goal[0], self.true[1] - goal[1])
        a = abs(math.degrees(_wrap(self.true[2] - goal[2])))
        return d <= c.goal_tolerance_m and a <= c.goal_tolerance_deg

    # -- what the robot knows -----------------------------------------------------------
    def _map_inputs(self, session: RunSession, radius: float, mount: Mount) -> MapInputs:
        fe = session.frontend
        snap = fe.map.snapshot(0, fe.segment)
        run = run_map_of(snap, None, fe.segment)
        grid = GridConfig(free_space=self.c.free_space)
        return map_inputs(run, radius, camera_height_m=mount.height, config=grid)

    def _start_to_ground(self, mount: Mount) -> Pose:
        """The ground frame in the start frame, by the warm-up odometry at keyframe 0."""
        assert self.kf0_odometry is not None
        return (self.kf0_odometry + mount.forward, 0.0, mount.yaw)

    def _goal_in_ground(self, mount: Mount) -> Pose | None:
        """The goal in the current map's ground frame (None: an automatic goal not fixed yet)."""
        if self.goal_start is None:
            return None
        return compose(inverse(self._start_to_ground(mount)), self.goal_start)

    def _replan(
        self,
        T_map_cam: np.ndarray,
        session: RunSession,
        limits: PlanLimits,
        mount: Mount,
        radius: float,
        writer: LogWriter,
        trigger: Trigger,
        mi: MapInputs | None = None,
    ) -> bool:
        """Plan from the pose estimate ``T_map_cam`` (this frame's) on the current map (``mi``
        when it is already made); False (and the old plan kept) when the map cannot be planned
        on or no path is found. ``trigger``: why, for the log."""
        if trigger == Trigger.AT_STEP and self.mi is not None:  # remember the step reached
            x, y, th = self.profile[1:4, -1]
            to_map = self.mi.ground.sim3.inverse()
            self.visited = np.r_[self.visited, to_map.apply(np.array([[x, y, 0.0]]))]
            ahead = np.array([[x + math.cos(th), y + math.sin(th), 0.0]])
            self.visited_ahead = np.r_[self.visited_ahead, to_map.apply(ahead)]
        if mi is None:
            try:
                mi = self._map_inputs(session, radius, mount)
            except InputError:
                return False
        pose = base_pose_in_ground(T_map_cam, mi, mount)
        g_in_s = self._start_to_ground(mount)
        goal_g = self._goal_in_ground(mount)
        subgoal = beyond = False
        shared = IterationBudget(self.c.replan_iterations)
        try:
            # the goal's plan leaves the steps one plan's share at least
            goal_cap = self.c.replan_iterations - self.c.step_iterations
            res = self._plan(mi, pose, goal_g, limits, shared, goal_cap)
        except (InputError, PlanningError) as exc:
            # the goal beyond the map, or on it with no path there yet (from a step nearer
            # it, on the grown map, one may be found): a step toward it first
            beyond = isinstance(exc, InputError) and _unseen_goal(exc.problem)
            stepwise = beyond or isinstance(exc, PlanningError)
            steps: list[Pose] = []
            phi = None
            if stepwise and goal_g is not None:
                phi = _phi_toward(mi, pose, goal_g, limits)
                visited = mi.ground.sim3.apply(self.visited)[:, :2]
                steps = _subgoals(
                    mi, pose, goal_g, self.c.subgoal_tries, phi, self.c.turn_room, visited
                )
            # the explore steps (short arcs: about ten iterations each where one fits) have
            # a budget of their own: a replan whose steps toward the goal spent the shared
            # one still looks round
            explore = IterationBudget(self.c.explore_iterations)
            tries = [(sub, shared, self.c.step_iterations) for sub in steps]
            if stepwise:
                tries += [
                    (sub, explore, self.c.explore_step_iterations)
                    for sub in self._explore_steps(mi, pose, goal_g, phi, limits.allow_reverse)
                ]
            if not tries:
                self.plan_failures += 1
                self.last_error = exc.problem
                if isinstance(exc, InputError) and exc.problem.startswith("goal"):
                    # the map shows the goal in an obstacle, or it never grows toward it:
                    # stop rather than drive on
                    self.end(Outcome.NO_PATH, f"on the map, the {exc.problem}")
                return False
            step, why = self._plan_a_step(mi, pose, tries, limits)
            if step is None:
                self.plan_failures += 1
                self.last_error = why
                return False
            res, subgoal = step, True
        self.subgoal = subgoal
        self.goal_beyond = subgoal and beyond
        self.block_tau = self.block_since = None
        if self.goal_start is None:  # an automatic goal is fixed at the first plan
            self.goal_start = compose(g_in_s, res.goal)
        self.plan, self.mi, self.plan_t, self.tau = res, mi, self.t, 0.0
        self.profile = _profile_table(res)
        self.plans += 1
        self.plan_times.append(self.t)
        t_ns = round(self.t * 1e9)
        writer.write(topics.PLAN_PATH, path_message(res, t_ns, topics.GROUND_FRAME), t_ns)
        # the plan's figures without its solve time: the log is the same on a rerun
        info = {k: v for k, v in res.info.to_dict().items() if k != "solve_ms"}
        info["trigger"] = str(trigger)
        info["subgoal"] = subgoal
        writer.write(topics.PLAN_PROFILE, profile_message(res, t_ns, info), t_ns)
        return True

    def _explore_steps(
        self, mi: MapInputs, pose: Pose, goal: Pose | None, phi: float | None, reverse: bool
    ) -> list[Pose]:
        """The last steps tried toward a goal beyond the map when no step nearer it is
        reachable: ``explore_m`` ahead (to see more), then, for a robot that may reverse, as
        far back (from a pose with an obstacle just ahead no turn toward the steps fits;
        backed up, one does); then the same at half the distance (a narrow strip of map).
        Each first along an arc that turns the camera toward the goal (by its bearing, at
        most ``explore_turn`` of the heading-rate bound ``phi``: backing up straight, the
        camera sees what it saw), then straight, then along the arcs that turn it most
        either way, the goal's side first (to see beside a narrow strip of map). Each only
        where it is free and not where the robot already stood at a step facing within
        ``VISITED_TURN_RAD`` the same way (backed up from a step, straight ahead is that
        step again; facing another way it is a new one: a turn round in a small space is a
        series of such arcs, ahead and back)."""
        visited = mi.ground.sim3.apply(self.visited)[:, :2]
        ahead = mi.ground.sim3.apply(self.visited_ahead)[:, :2]
        facing = np.arctan2(ahead[:, 1] - visited[:, 1], ahead[:, 0] - visited[:, 0])
        bearing = 0.0
        if goal is not None and phi is not None:
            bearing = _wrap(math.atan2(goal[1] - pose[1], goal[0] - pose[0]) - pose[2])
        side = 1.0 if bearing >= 0 else -1.0
        rate = self.c.explore_turn * phi if phi is not None else 0.0
        m = self.c.explore_m
        candidates: list[Pose] = []
        for d in (m, -m, 0.5 * m, -0.5 * m) if reverse else (m, 0.5 * m):
            most = rate * abs(d)
            turns: list[float] = []
            for t in (side * min(abs(bearing), most), 0.0, side * most, -side * most):
                if all(abs(t - u) >= EXPLORE_MIN_TURN_RAD for u in turns):
                    turns.append(t)
            candidates += [compose(pose, arc(d, t)) for t in turns]
        if not candidates:
            return []
        P = np.array(candidates)  # (N, 3)
        near = (
            np.hypot(P[:, None, 0] - visited[None, :, 0], P[:, None, 1] - visited[None, :, 1])
            < 0.5 * SUBGOAL_MIN_M
        ) & (np.abs(_wrap_arr(facing[None, :] - P[:, None, 2])) < VISITED_TURN_RAD)
        keep = mi.grid.inside_free_space(P[:, :2]) & ~near.any(axis=1)
        return [p for p, k in zip(candidates, keep, strict=True) if k]

    def _plan_a_step(
        self,
        mi: MapInputs,
        pose: Pose,
        tries: list[tuple[Pose, IterationBudget, int]],
        limits: PlanLimits,
    ) -> tuple[PlanResult | None, str]:
        """The plan to the first of ``tries`` (step, the budget it spends, its cap) that the
        planner reaches, or None and why none: a step whose budget is spent is skipped."""
        errors, untried = [], 0
        for sub, budget, cap in tries:
            if budget.spent:  # (the RRT spends none)
                untried += 1
                continue
            try:
                return self._plan(mi, pose, sub, limits, budget, cap), ""
            except (InputError, PlanningError) as exc:
                errors.append(f"({sub[0]:.2f}, {sub[1]:.2f}): {exc.problem}")
        why = f"toward {len(errors)} of {len(tries)} steps" + (
            f", the first at {errors[0]}" if errors else ""
        )
        if untried:
            why += f"; {untried} not tried, their IPOPT budget spent"
        return None, why

    def _plan(
        self,
        mi: MapInputs,
        pose: Pose,
        goal: Pose | None,
        limits: PlanLimits,
        shared: IterationBudget | None = None,
        cap: int | None = None,
    ) -> PlanResult:
        """The drive's planner from ``pose`` to ``goal`` on the map ``mi`` (the flatness
        planner within what is left of ``shared``, which it spends, and within ``cap``)."""
        return plan(
            mi,
            pose,
            goal,
            limits,
            self.planner,
            path_config=self.path,
            rrt=self.rrt,
            rrt_runner=self.rrt_runner,
            iterations=shared.capped(cap) if shared is not None else None,
        )

    def _keyframe_check(
        self, session: RunSession, limits: PlanLimits, mount: Mount, radius: float
    ) -> tuple[Trigger | None, MapInputs | None]:
        """After a keyframe: why the plan must change on the grown map (None: it stands), and
        that map. A plan stands while the rest of its path is free on the new map and its
        speed stays within the limits the new map's depth sets there (to ``limit_tolerance``);
        a plan toward a step to a goal beyond the map is replaced as soon as the goal is on
        it. Replanning at every keyframe instead makes a robot on a small map start a new
        manoeuvre each time and never finish one."""
        try:
            mi = self._map_inputs(session, radius, mount)
        except InputError:
            return None, None
        g = self._goal_in_ground(mount)
        if self.goal_beyond and g is not None:
            if mi.grid.inside_free_space(np.array([g[:2]]))[0]:
                return Trigger.GOAL_ON_MAP, mi
        rest = self.profile[:, self.profile[0] >= self.tau]
        if rest.shape[1] < 2:
            return None, mi
        # the rest of the path, from the plan's ground frame to the new map's (via the map)
        old = np.c_[rest[1], rest[2], np.zeros(rest.shape[1])]
        xy = mi.ground.sim3.apply(self.mi.ground.sim3.inverse().apply(old))[:, :2]  # type: ignore[union-attr]
        free = mi.grid.inside_free_space(xy)
        if not free.all():
            self.block_tau = _stop_short(rest[0], xy, int(np.argmin(free)), self.c.stop_short_m)
            self.block_tried = self.t  # the replan this triggers is the first try
            return Trigger.BLOCKED, mi
        turn = mi.ground.sim3.R @ self.mi.ground.sim3.R.T  # type: ignore[union-attr]
        theta = rest[3] + math.atan2(turn[1, 0], turn[0, 0])
        s = {"x": xy[:, 0], "y": xy[:, 1], "theta": theta}
        v_lim = speed_limit(s, map_depth(mi), mi.grid.clearance_at(xy), limits)
        idx = np.arange(0, rest.shape[1], DEPTH_STRIDE)  # where the depth was taken
        if (np.abs(rest[4, idx]) > (1.0 + self.c.limit_tolerance) * v_lim[idx]).any():
            return Trigger.SLOWER, mi
        return None, mi

    # -- one frame ----------------------------------------------------------------------
    def control(
        self,
        t: float,
        result: FrameResult,
        session: RunSession,
        limits: PlanLimits,
        mount: Mount,
        writer: LogWriter,
        radius: float,
    ) -> tuple[float, float]:
        """The command (v, omega) after a frame's tracking result."""
        c = self.c
        self.t = t
        fe = session.frontend
        if TrackingEvent.INITIALIZED in result.events and self.kf0_odometry is None:
            snap = fe.map.snapshot(0, fe.segment)
            t0 = float(snap.keyframes.t_ns[0]) * 1e-9
            self.kf0_odometry = min(t0 * c.warmup_speed, self.odometry)
            self.kf0_segment = fe.segment
        if TrackingEvent.NEW_MAP in result.events and self.kf0_segment is not None:
            self.end(Outcome.LOST, "tracking was lost and a new map started")
            return 0.0, 0.0
        if result.new_keyframe is not None:
            self.pending_keyframe = True
            self.kf_heading = self.odo_heading
        if self.phase == "warmup":
            # the first try at warmup_m, then again after a keyframe, at most every
            # replan_min_s (a failed try can take seconds: the map has to change first)
            retry = self.tried_at is None or (
                self.pending_keyframe and t - self.tried_at >= c.replan_min_s
            )
            if (
                retry
                and self.odometry >= c.warmup_m
                and self.kf0_odometry is not None
                and result.T_world_cam is not None
            ):
                self.tried_at, self.pending_keyframe = t, False
                if self._replan(
                    result.T_world_cam, session, limits, mount, radius, writer, Trigger.WARMUP_END
                ):
                    self.phase = "follow"
                    self.warmup_end = t
                    self.pending_keyframe = False
            if self.phase == "warmup":
                if self.odometry >= c.max_warmup_m:
                    if self.kf0_odometry is None:
                        self.end(Outcome.NO_MAP, "the map did not initialise in the warm-up")
                    elif self.plan_failures:
                        self.end(
                            Outcome.NO_PATH,
                            f"no path on the map after the warm-up ({self.last_error})",
                        )
                    else:
                        self.end(Outcome.NO_MAP, "the map could not be planned on")
                    return 0.0, 0.0
                return c.warmup_speed, 0.0
        # follow / settle / lost
        tracked = result.T_world_cam is not None and result.quality != TrackingQuality.LOST
        if not tracked:
            self.lost_frames += 1
            if self.lost_since is None:
                self.lost_since = t
                self.losses += 1
                # back the way it came, unless it came only that far since the last
                # recovery: retracing again would lead back to the same loss
                self.retracing = c.retrace_s > 0 and (
                    self.losses == 1 or len(self.moves) == self.moves.maxlen
                )
            if t - self.lost_since > c.lost_timeout_s:
                self.end(
                    Outcome.LOST,
                    f"tracking lost for {c.lost_timeout_s:g} s from t = {self.lost_since:.1f} s",
                )
                return 0.0, 0.0
            self.phase = "lost"
            if self.retracing and t - self.lost_since < c.retrace_after_s:
                return 0.0, 0.0  # a short loss: the tracker finds its map from here
            if self.moves and self.retracing and not self.searched:
                v, w = self.moves.pop()  # back the way it came
                return -v, -w
            self.searched = True
            return 0.0, self._search(t)
        self.lost_since = None
        self.sweep_since = None
        if self.phase == "lost":
            self.phase = "follow"
            self.relocalised = True  # replan from where tracking came back
            self.moves.clear()  # a later loss retraces only what is driven from here
            self.searched = False
        assert self.plan is not None and self.mi is not None
        pose = base_pose_in_ground(result.T_world_cam, self.mi, mount)
        ref = _reference(self.profile, self.tau)
        off = math.hypot(ref[0] - pose[0], ref[1] - pose[1])
        trigger, mi = None, None
        if self.block_tau is not None and t - self.block_tried >= c.replan_min_s:
            trigger = Trigger.BLOCKED  # no path around the block yet: again, on the grown map
            self.block_tried = t
        elif t - self.plan_t >= c.replan_min_s:
            if self.relocalised:
                trigger = Trigger.RELOCALISED
            elif off > c.off_path_m:
                trigger = Trigger.OFF_PATH
            elif self.pending_keyframe:
                self.pending_keyframe = False
                trigger, mi = self._keyframe_check(session, limits, mount, radius)
        if trigger is not None:
            self.relocalised = False
            self.pending_keyframe = False
            if self._replan(
                result.T_world_cam, session, limits, mount, radius, writer, trigger, mi
            ):
                pose = base_pose_in_ground(result.T_world_cam, self.mi, mount)
                ref = _reference(self.profile, self.tau)
        writer.write(
            topics.ROBOT_ESTIMATE,
            messages.pose_in_frame(round(t * 1e9), _T_world_base(pose), topics.GROUND_FRAME),
            round(t * 1e9),
        )
        speed = c.poor_speed if result.quality == TrackingQuality.POOR else 1.0
        if self.tau >= self.plan.profile.duration and self.subgoal:
            # at the step toward a goal beyond the map: plan again on the grown map
            if not self._replan(
                result.T_world_cam, session, limits, mount, radius, writer, Trigger.AT_STEP
            ):
                self.end(
                    Outcome.NO_PATH, f"the map does not grow toward the goal ({self.last_error})"
                )
                return 0.0, 0.0
            pose = base_pose_in_ground(result.T_world_cam, self.mi, mount)
            ref = _reference(self.profile, self.tau)
        if self.tau >= self.plan.profile.duration:
            self.phase = "settle"
            if self.settle_since is None:
                self.settle_since = t
            g = (float(self.plan.profile.x[-1]), float(self.plan.profile.y[-1]))
            close = math.hypot(g[0] - pose[0], g[1] - pose[1]) < 0.25 * c.goal_tolerance_m
            if close or t - self.settle_since >= c.settle_s:
                self.end(Outcome.REACHED, "stopped at the goal")  # judged on the true pose
                return 0.0, 0.0
        # the reference runs at ``speed`` of the profile's own pace (short of a block: stopped)
        xr, yr, thr, vr, wr = ref
        if self.block_tau is not None and self.tau >= self.block_tau:
            speed = 0.0
            if self.block_since is None:
                self.block_since = t
            if t - self.block_since > c.blocked_timeout_s:
                self.end(
                    Outcome.NO_PATH,
                    f"the map blocks the path and no path around it is found ({self.last_error})",
                )
                return 0.0, 0.0
        v, w = kanayama(pose, (xr, yr, thr, speed * vr, speed * wr), c)
        self.tau += speed * self.dt
        robot = limits.robot
        v = float(np.clip(v, -robot.v_max, robot.v_max))
        w = float(np.clip(w, -robot.omega_max, robot.omega_max))
        self.moves.append((v, w))
        return v, w

    def _search(self, t: float) -> float:
        """The turn rate while lost, on the spot: first back to the heading of the last
        keyframe (by the robot's own odometry: the camera looks where the map is), then
        back and forth ``search_amplitude`` around it at up to ``search_rate``."""
        c = self.c
        target = self.kf_heading
        if self.sweep_since is None:
            if abs(target - self.odo_heading) <= SEARCH_SETTLED_RAD:
                self.sweep_since = t
        else:
            period = 2.0 * math.pi * c.search_amplitude / c.search_rate  # peak rate: search_rate
            target += c.search_amplitude * math.sin(2.0 * math.pi * (t - self.sweep_since) / period)
        rate = (target - self.odo_heading) / self.dt
        return float(np.clip(rate, -c.search_rate, c.search_rate))

    def drive(self, v: float, w: float, dt: float, world: World, radius: float) -> None:
        """Move the true robot by (v, omega) over dt (exact unicycle motion)."""
        x, y, th = self.true
        if abs(w) < 1e-12:
            nx, ny = x + v * dt * math.cos(th), y + v * dt * math.sin(th)
        else:
            nx = x + v / w * (math.sin(th + w * dt) - math.sin(th))
            ny = y - v / w * (math.cos(th + w * dt) - math.cos(th))
        self.true = (nx, ny, th + w * dt)
        if self.phase != "warmup":
            self.driven += abs(v) * dt
            self.rotation += abs(w) * dt
            if abs(v) > 1e-3:
                sign = math.copysign(1.0, v)
                self.cusps += self.last_sign != 0.0 and sign != self.last_sign
                self.last_sign = sign
        self.odo_heading += w * dt  # the robot's own count of its turning
        if self.phase == "warmup":
            self.odometry += v * dt
        xy = np.array([self.true[:2]])
        self.min_clearance = min(self.min_clearance, float(clearance(world, xy)[0]) - radius)
        if not world.inside_free_space(xy, radius)[0]:
            self.collisions += 1
            self.end(Outcome.COLLISION, f"the robot touched the world at ({nx:.2f}, {ny:.2f})")


__all__ = [
    "Outcome",
    "SplamConfig",
    "SplamResult",
    "Trigger",
    "base_pose_in_ground",
    "kanayama",
    "splam",
]
