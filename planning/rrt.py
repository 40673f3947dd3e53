"""The paper's unconstrained baseline: RRT (OMPL, extra ``plan``) in the free space, driven at
the robot's maximum speed with turns on the spot at its maximum turn rate.

The free space is anything with ``bounds()`` and ``inside_free_space(xy, margin)``
(:class:`FreeSpace`): a simulator :class:`World`, or the obstacle grid of a run's map
(:class:`vsplam.planning.map_inputs.OccupancyGrid`)."""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import pickle
import subprocess
import sys
from typing import Protocol

import numpy as np

from vsplam.datasets.errors import VsplamError
from vsplam.planning.limits import RobotLimits
from vsplam.planning.timescale import Profile

_SEEDED = False  # OMPL allows setting its seed only before the first random number


class RrtProcess:
    """:func:`rrt_waypoints` in a child interpreter of its own (started at the first call):
    OMPL seeds its generator once per process, so in a process that planned before (another
    drive of an experiment's worker, an earlier call of a script) the same queries would give
    other paths. With a child per sequence of queries (one SLAM-loop drive) the paths depend
    on that sequence and its seed alone. The child is a plain subprocess (queries and answers
    pickled over its stdin and stdout), so it also starts from a daemon process such as a
    Dask worker. A context manager; :meth:`close` stops the child."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None

    def __call__(self, *args, **kwargs) -> np.ndarray | None:
        """:func:`rrt_waypoints` (same arguments), in the child."""
        if self._proc is None:
            code = "from vsplam.planning.rrt import _serve; _serve()"
            self._proc = subprocess.Popen(
                [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE
            )
        assert self._proc.stdin is not None and self._proc.stdout is not None
        try:
            pickle.dump((args, kwargs), self._proc.stdin)
            self._proc.stdin.flush()
            ok, value = pickle.load(self._proc.stdout)
        except (EOFError, OSError, pickle.UnpicklingError) as exc:
            code = self._proc.poll()
            self.close()
            raise VsplamError(f"the RRT's child process failed (exit code {code}): {exc}") from None
        if not ok:
            raise value
        return value

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(OSError):
            proc.stdin.close()  # type: ignore[union-attr]  # the child's loop ends at EOF
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        with contextlib.suppress(OSError):
            proc.stdout.close()  # type: ignore[union-attr]

    def __enter__(self) -> RrtProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _serve() -> None:
    """The child of :class:`RrtProcess`: answers pickled queries on stdin until EOF. The answer
    channel is the original stdout; what OMPL or Python print goes to stderr."""
    channel = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    queries = sys.stdin.buffer
    while True:
        try:
            args, kwargs = pickle.load(queries)
        except EOFError:
            return
        try:
            answer = (True, rrt_waypoints(*args, **kwargs))
        except Exception as exc:
            answer = (False, exc)
        pickle.dump(answer, channel)
        channel.flush()


class FreeSpace(Protocol):
    """A 2D free space: its extent and a state-validity check."""

    def bounds(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) metres."""
        ...

    def inside_free_space(self, xy: np.ndarray, margin: float = ...) -> np.ndarray:
        """(N,) bool: points (N, 2) at least ``margin`` metres inside the free space."""
        ...


def rrt_waypoints(
    world: FreeSpace,
    start: tuple[float, float],
    goal: tuple[float, float],
    robot_radius: float,
    seed: int = 0,
    max_iterations: int = 20000,
    step_m: float = 0.5,
    simplify: bool = True,
) -> np.ndarray | None:
    """(N, 2) RRT waypoints from start to goal, or None if none was found in
    ``max_iterations`` tree extensions.

    ``simplify``: shortcut the tree's path with OMPL's PathSimplifier (``simplifyMax``, which
    runs to convergence rather than to a time limit), as a robot would drive it; the raw
    tree path zig-zags at every 0.5 m step. OMPL seeds its generator once per process: the
    first call's ``seed`` fixes the stream, so a process that plans the same queries in the
    same order gets the same paths (``vsplam experiment`` plans each RRT in a fresh process).
    """
    try:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou
    except ImportError:
        raise VsplamError("the RRT baseline needs OMPL: pip install -e '.[plan]'") from None
    ou.setLogLevel(ou.LOG_WARN)
    global _SEEDED
    if not _SEEDED:
        ou.RNG.setSeed(int(seed) + 1)  # OMPL treats seed 0 as "random"
        _SEEDED = True
    x0, y0, x1, y1 = world.bounds()
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, x0)
    bounds.setLow(1, y0)
    bounds.setHigh(0, x1)
    bounds.setHigh(1, y1)
    space.setBounds(bounds)
    space.setLongestValidSegmentFraction(0.02 / max(x1 - x0, y1 - y0))
    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(
        lambda s: bool(world.inside_free_space(np.array([[s[0], s[1]]]), robot_radius)[0])
    )
    a, b = space.allocState(), space.allocState()
    a[0], a[1] = start
    b[0], b[1] = goal
    ss.setStartAndGoalStates(a, b, 0.05)
    planner = og.RRT(ss.getSpaceInformation())
    planner.setRange(step_m)
    ss.setPlanner(planner)
    # Stop after a number of iterations, not a wall-clock time, so the result does not depend
    # on the machine's load (RRT returns at its first solution anyway).
    calls = itertools.count()
    ss.solve(ob.PlannerTerminationCondition(lambda: next(calls) >= max_iterations))
    if not ss.haveExactSolutionPath():
        return None
    path = ss.getSolutionPath()
    if simplify:
        og.PathSimplifier(ss.getSpaceInformation()).simplifyMax(path)
    return np.array(
        [(path.getState(i)[0], path.getState(i)[1]) for i in range(path.getStateCount())]
    )


def drive(
    waypoints: np.ndarray,
    start_theta: float,
    goal_theta: float,
    robot: RobotLimits,
    dt: float = 0.01,
) -> Profile:
    """Turn on the spot towards each waypoint at omega_max, then drive at v_max."""
    ts, xs, ys, ths, vs, ws = (
        [0.0],
        [waypoints[0, 0]],
        [waypoints[0, 1]],
        [start_theta],
        [0.0],
        [0.0],
    )

    def turn_to(target: float) -> None:
        d = math.remainder(target - ths[-1], 2 * math.pi)
        n = max(1, math.ceil(abs(d) / robot.omega_max / dt))
        for _k in range(1, n + 1):
            ts.append(ts[-1] + abs(d) / robot.omega_max / n)
            xs.append(xs[-1])
            ys.append(ys[-1])
            ths.append(ths[-1] + d / n)
            vs.append(0.0)
            ws.append(math.copysign(robot.omega_max, d))

    for p, q in itertools.pairwise(waypoints):
        turn_to(math.atan2(q[1] - p[1], q[0] - p[0]))
        L = float(np.hypot(*(q - p)))
        n = max(1, math.ceil(L / robot.v_max / dt))
        for k in range(1, n + 1):
            ts.append(ts[-1] + L / robot.v_max / n)
            xs.append(p[0] + (q[0] - p[0]) * k / n)
            ys.append(p[1] + (q[1] - p[1]) * k / n)
            ths.append(ths[-1])
            vs.append(robot.v_max)
            ws.append(0.0)
    turn_to(goal_theta)
    t = np.array(ts)
    keep = np.concatenate([[True], np.diff(t) > 1e-9])
    arr = [np.array(v)[keep] for v in (ts, xs, ys, ths, vs, ws)]
    n = len(arr[0])
    return Profile(
        np.linspace(0, 1, n),
        arr[0],
        arr[1],
        arr[2],
        arr[3],
        arr[4],
        arr[5],
        np.ones(n),
        np.ones(n),
        np.zeros(0),
        np.zeros(0),
    )
