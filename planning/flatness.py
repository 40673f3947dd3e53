"""The paper's heading-constrained path (Sec. III): flat outputs x(q) and tan(theta) = zeta(q).

In a frame with the start at the origin and the goal on the +x axis (so the heading stays
far from +-90 degrees, where tan(theta) is singular; a start or goal heading beyond
``max_frame_heading`` is handled by an intermediate waypoint, see :func:`plan_path`):

    x(q)    = sum_{i=0}^{12} a_i q^i,   zeta(q) = tan(theta(q)) = sum_{j=0}^{5} b_j q^j,
    y(q)    = int_0^q x'(s) zeta(s) ds  = sum_{i,j} i a_i b_j q^{i+j} / (i + j)   (eq. 4),

q in [0, 1]. The NLP (5)-(7): minimise the squared distance of the end point to the goal,
subject to the boundary conditions (6), the heading-rate constraint (7)
``theta'(q)^2 <= phi^2 (x'(q)^2 + y'(q)^2)`` at n + 2 points, x'(q) > 0 (forward motion in
this frame) and, beyond the paper, clearance from circular obstacles. The initial guess is
the paper's: a QP (8)-(10) on zeta's coefficients (CasADi ``conic`` with qpOASES), then x's
coefficients by the pseudo-inverse of the position boundary conditions (11). The NLP is
solved by IPOPT through CasADi. Constraint (7) is checked on a dense grid afterwards.

The QP's step bound |zeta(q_{k+1}) - zeta(q_k)| <= tan(phi) is read as a bound on the heading
change over the step: tan(phi * D * (q_{k+1} - q_k)) for a straight-line length D.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)

DEG_X, DEG_ZETA = 12, 5


@dataclass(frozen=True)
class PathConfig:
    constraint_points: int = 40  # n + 2 collocation points of constraint (7)
    dense_points: int = 2000  # grid on which (7) is checked after solving
    goal_tolerance_m: float = 0.02
    min_dx: float = 1e-3  # x'(q) >= min_dx * D: forward in the goal frame
    max_frame_heading_deg: float = 75.0  # beyond: split with a waypoint
    clearance_m: float = 0.1  # beyond the obstacle radius
    ipopt_max_iter: int = 300
    length_weight: float = 1e-2
    max_violation: float = 0.05  # of phi on the dense grid, beyond which a solve is a failure


@dataclass(frozen=True)
class Obstacle2D:
    """A circle (world frame): centre and radius (already inflated by the robot radius)."""

    x: float
    y: float
    r: float


@dataclass(frozen=True)
class PathSegment:
    """One polynomial piece, in its own frame (origin, rotation alpha)."""

    a: np.ndarray  # (13,) x coefficients
    b: np.ndarray  # (6,) zeta coefficients
    origin: np.ndarray  # (2,) world position of the frame origin (the segment start)
    alpha: float  # rotation of the frame (world angle of its +x axis)
    length_guess: float


@dataclass(frozen=True)
class PlannedPath:
    """A path of one or more segments, each parametrised by q in [0, 1]."""

    segments: tuple[PathSegment, ...]
    phi: float
    success: bool
    message: str
    solve_ms: float
    goal_error_m: float
    max_violation: float = 0.0  # largest (|dtheta/ds| - phi) / phi on the dense grid, >= 0
    iterations: int = 0
    stats: dict = field(default_factory=dict)

    def sample(self, n_per_segment: int = 400) -> dict[str, np.ndarray]:
        """Dense samples: q (global, segment k spans [k, k + 1]), x, y, theta (world),
        ds/dq, dtheta/dq."""
        out = {k: [] for k in ("q", "x", "y", "theta", "ds_dq", "dtheta_dq", "kappa")}
        for k, seg in enumerate(self.segments):
            last = k == len(self.segments) - 1
            q = np.linspace(0.0, 1.0, n_per_segment, endpoint=last)
            ev = evaluate(seg, q)
            for key in out:
                out[key].append(ev[key] + (k if key == "q" else 0.0))
        return {k: np.concatenate(v) for k, v in out.items()}


def _poly(c: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.polynomial.polynomial.polyval(q, c)


def _y_coeffs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Coefficients of y(q) = int_0^q x' zeta (degree 17)."""
    c = np.zeros(DEG_X + DEG_ZETA + 1)
    for i in range(1, DEG_X + 1):
        for j in range(DEG_ZETA + 1):
            c[i + j] += i * a[i] * b[j] / (i + j)
    return c


def evaluate(seg: PathSegment, q: np.ndarray) -> dict[str, np.ndarray]:
    """Position, heading and derivatives of a segment at q (world frame)."""
    a, b = seg.a, seg.b
    x = _poly(a, q)
    y = _poly(_y_coeffs(a, b), q)
    dx = _poly(np.polynomial.polynomial.polyder(a), q)
    z = _poly(b, q)
    dz = _poly(np.polynomial.polynomial.polyder(b), q)
    theta = np.arctan(z)
    ds = np.abs(dx) * np.sqrt(1 + z * z)
    dth = dz / (1 + z * z)
    c, s = math.cos(seg.alpha), math.sin(seg.alpha)
    return {
        "q": q,
        "x": seg.origin[0] + c * x - s * y,
        "y": seg.origin[1] + s * x + c * y,
        "theta": theta + seg.alpha,
        "ds_dq": ds,
        "dtheta_dq": dth,
        "kappa": np.where(ds > 1e-12, dth / np.maximum(ds, 1e-12), 0.0),
    }


def _qp_initial_guess(
    t0: float, tf: float, dz0: float, phi: float, D: float, qk: np.ndarray
) -> np.ndarray:
    """Eq. (8)-(10): zeta's coefficients from a QP (CasADi conic, qpOASES)."""
    nb = DEG_ZETA + 1
    V = np.vander(qk, nb, increasing=True)  # zeta(q_k) = V b
    dV0 = np.array([j * 0.0 ** max(j - 1, 0) if j else 0.0 for j in range(nb)])
    dV0[1] = 1.0
    one = np.ones(nb)
    # variables w = [b (6), mu]; minimise mu^2 (+ a small smoothness term: the paper's QP
    # leaves zeta's coefficients free whenever mu = 0 is feasible, so pick the smoothest)
    H = np.zeros((nb + 1, nb + 1))
    H[nb, nb] = 2.0
    dV = np.diff(V, axis=0)
    H[:nb, :nb] = 2e-3 * dV.T @ dV + 1e-9 * np.eye(nb)
    rows, lo, hi = [], [], []
    rows.append(np.r_[V[0], 0.0])
    lo.append(t0)
    hi.append(t0)  # zeta(q0) = tan theta0
    rows.append(np.r_[dV0, 0.0])
    lo.append(dz0)
    hi.append(dz0)  # zeta'(q0)
    rows.append(np.r_[one, -1.0])
    lo.append(tf)
    hi.append(tf)  # zeta(qf) - mu = tan thetaf
    for k in range(len(qk) - 1):
        bound = math.tan(min(phi * D * (qk[k + 1] - qk[k]), 1.2))
        rows.append(np.r_[V[k + 1] - V[k], 0.0])
        lo.append(-bound)
        hi.append(bound)
    A = np.array(rows)
    solver = ca.conic(
        "qp",
        "qrqp",
        {"h": ca.Sparsity.dense(nb + 1, nb + 1), "a": ca.Sparsity.dense(*A.shape)},
        {"print_iter": False, "print_header": False, "print_info": False},
    )
    sol = solver(h=H, g=np.zeros(nb + 1), a=A, lba=np.array(lo), uba=np.array(hi))
    return np.asarray(sol["x"]).ravel()[:nb]


def _x_from_pinv(b: np.ndarray, D: float, dx0: float) -> np.ndarray:
    """Eq. (11): x's coefficients by the pseudo-inverse of the position boundary conditions
    x(0) = 0, x'(0) = dx0, x(1) = D, y(1) = 0 (y(0) = 0 holds for any coefficients)."""
    n = DEG_X + 1
    A = np.zeros((4, n))
    A[0, 0] = 1.0
    A[1, 1] = 1.0
    A[2, :] = 1.0
    for i in range(1, n):
        A[3, i] = sum(i * b[j] / (i + j) for j in range(DEG_ZETA + 1))
    # A weighted pseudo-inverse: the least-norm solution in a norm that grows with the
    # degree, so the guess is the smoothest x(q) meeting the conditions (the plain
    # pseudo-inverse spreads the correction over q^12 and overshoots).
    sw = (1.0 + np.arange(n)) ** -2.0
    a = sw * (np.linalg.pinv(A * sw) @ np.array([0.0, dx0, D, 0.0]))
    # The decoupled guess can make x(q) turn back (zeta from the QP knows nothing of y(1));
    # then the straight x(q) = D q is the better start.
    dx = np.polynomial.polynomial.polyval(
        np.linspace(0, 1, 50), np.polynomial.polynomial.polyder(a)
    )
    if dx.min() < 0.2 * D:
        a = np.zeros(n)
        a[1] = D
    return a


def solve_segment(
    start: tuple[float, float, float],
    goal: tuple[float, float, float],
    phi: float,
    config: PathConfig,
    obstacles: tuple[Obstacle2D, ...] = (),
    initial_heading_rate: float = 0.0,
) -> tuple[PathSegment, dict]:
    """One polynomial piece from start (x, y, theta) to goal (x, y, theta), world frame."""
    sx, sy, s_th = start
    gx, gy, g_th = goal
    length = math.hypot(gx - sx, gy - sy)
    if length < 1e-6:
        raise ValueError("start and goal coincide")
    alpha = math.atan2(gy - sy, gx - sx)
    # Solve in units of the start-goal distance (coefficients of order one), scale back after.
    D = 1.0
    phi = phi * length
    obstacles = tuple(
        Obstacle2D(sx + (o.x - sx) / length, sy + (o.y - sy) / length, o.r / length)
        for o in obstacles
    )
    clearance = config.clearance_m / length
    th0 = _wrap(s_th - alpha)
    thf = _wrap(g_th - alpha)
    t0, tf = math.tan(th0), math.tan(thf)
    dz0 = initial_heading_rate * (1 + t0 * t0)
    dx0 = D
    qk = np.linspace(0.0, 1.0, config.constraint_points)
    b0 = _qp_initial_guess(t0, tf, dz0, phi, D, qk)
    a0 = _x_from_pinv(b0, D, dx0)
    ok_status = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    c, s = math.cos(alpha), math.sin(alpha)
    obs = []
    for ob in obstacles:  # obstacle centres in the goal frame (unit-distance units)
        obs += [
            c * (ob.x - sx) + s * (ob.y - sy),
            -s * (ob.x - sx) + c * (ob.y - sy),
            (ob.r + clearance) ** 2,
        ]
    params = np.array([t0, tf, dz0, dx0, phi, *obs])
    # With obstacles on the straight line the symmetric guess can stall: retry with the
    # guess bent to either side.
    bends = (0.0, 0.8, -0.8) if obstacles else (0.0,)
    for hard in (True, False):
        solver, lbg, ubg = _nlp(
            config.constraint_points,
            len(obstacles),
            config.min_dx,
            config.length_weight,
            config.ipopt_max_iter,
            hard,
        )
        for bend in bends:
            guess_b = b0 + bend * np.array([0.0, 0.0, 1.0, -1.0, 0.0, 0.0])
            res = solver(x0=np.r_[a0, guess_b], p=params, lbg=lbg, ubg=ubg)
            st = solver.stats()
            if st.get("return_status") in ok_status:
                break
        if st.get("return_status") in ok_status:
            break
    w = np.asarray(res["x"]).ravel()
    st = solver.stats()
    seg = PathSegment(w[: DEG_X + 1] * length, w[DEG_X + 1 :], np.array([sx, sy]), alpha, length)
    return seg, {
        "status": st.get("return_status", ""),
        "iterations": int(st.get("iter_count", 0)),
        "qp_b": b0,
        "pinv_a": a0,
    }


@functools.lru_cache(maxsize=32)
def _nlp(
    n_points: int,
    n_obstacles: int,
    min_dx: float,
    length_weight: float,
    max_iter: int,
    hard_goal: bool,
):
    """The NLP (5)-(7) for unit start-goal distance, built once per shape and reused: its
    parameters are [tan theta0, tan thetaf, zeta'(0), x'(0), phi, (ox, oy, (r + c)^2) ...]."""
    a = ca.SX.sym("a", DEG_X + 1)
    b = ca.SX.sym("b", DEG_ZETA + 1)
    p = ca.SX.sym("p", 5 + 3 * n_obstacles)
    t0, tf, dz0, dx0, phi = (p[i] for i in range(5))
    q = ca.SX.sym("q")
    xq = sum(a[i] * q**i for i in range(DEG_X + 1))
    zq = sum(b[j] * q**j for j in range(DEG_ZETA + 1))
    yq = sum(
        i * a[i] * b[j] * q ** (i + j) / (i + j)
        for i in range(1, DEG_X + 1)
        for j in range(DEG_ZETA + 1)
    )
    dxq = ca.jacobian(xq, q)
    dzq = ca.jacobian(zq, q)
    f = ca.Function("f", [a, b, q], [xq, yq, dxq, zq, dzq, dzq / (1 + zq * zq)])
    X0, Y0, DX0, Z0, DZ0, _ = f(a, b, 0.0)
    XF, YF, _, ZF, _, _ = f(a, b, 1.0)
    cons = [X0, Y0, DX0 - dx0, Z0 - t0, DZ0 - dz0, ZF - tf]  # eq. (6)
    if hard_goal:
        cons += [XF - 1.0, YF]
    lbg, ubg = [0.0] * len(cons), [0.0] * len(cons)
    speed2 = 0
    for qv in np.linspace(0.0, 1.0, n_points):
        Xk, Yk, DXk, Zk, _DZk, DTk = f(a, b, float(qv))
        cons.append(DTk**2 - phi**2 * DXk**2 * (1 + Zk**2))  # eq. (7): theta'^2 <= phi^2 s'^2
        lbg.append(-ca.inf)
        ubg.append(0.0)
        cons.append(DXk)  # forward motion in the goal frame
        lbg.append(min_dx)
        ubg.append(ca.inf)
        speed2 = speed2 + DXk**2 * (1 + Zk**2)
        for k in range(n_obstacles):  # beyond the paper: clearance from obstacles
            ox, oy, r2 = p[5 + 3 * k], p[6 + 3 * k], p[7 + 3 * k]
            cons.append((Xk - ox) ** 2 + (Yk - oy) ** 2 - r2)
            lbg.append(0.0)
            ubg.append(ca.inf)
    # Eq. (5), plus a small weight on the mean squared path speed |dp/dq|^2 (at least the
    # squared length): the paper's objective alone leaves the polynomials free to wander.
    # With ``hard_goal`` the goal is a constraint and the objective the speed term alone (the
    # well-posed form); the paper's soft objective is the fallback when that is infeasible.
    obj = (
        length_weight * speed2 / n_points
        if hard_goal
        else (XF - 1.0) ** 2 + YF**2 + length_weight * speed2 / n_points
    )
    opts = {
        "ipopt.print_level": 0,
        "print_time": False,
        "ipopt.max_iter": max_iter,
        "ipopt.sb": "yes",
        "ipopt.tol": 1e-9,
        "ipopt.acceptable_tol": 1e-6,
        "ipopt.acceptable_iter": 5,
    }
    solver = ca.nlpsol(
        "path", "ipopt", {"x": ca.vertcat(a, b), "p": p, "f": obj, "g": ca.vertcat(*cons)}, opts
    )
    return solver, np.array(lbg), np.array(ubg)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def check_heading_rate(path: PlannedPath, n: int) -> float:
    """Largest violation of (7) on a dense grid: max(|dtheta/ds| - phi, 0) / phi."""
    s = path.sample(max(2, n // len(path.segments)))
    return float(max(0.0, (np.abs(s["kappa"]).max() - path.phi) / path.phi))


def plan_path(
    start: tuple[float, float, float],
    goal: tuple[float, float, float],
    phi: float,
    config: PathConfig | None = None,
    obstacles: tuple[Obstacle2D, ...] = (),
) -> PlannedPath:
    """A heading-constrained path from start to goal (x, y, theta; world frame, metres).

    A start (or goal) heading more than ``max_frame_heading_deg`` off the start-goal line
    cannot be expressed with tan(theta) in the goal frame: the path is split at a waypoint
    ahead of the start (or behind the goal) along its heading, the paper's extra waypoints
    for manoeuvres a direct path cannot make.
    """
    config = config or PathConfig()
    t0 = time.perf_counter()
    waypoints = _waypoints(start, goal, phi, config)
    segments, its, statuses = [], 0, []
    for a, b in itertools.pairwise(waypoints):
        seg, info = solve_segment(a, b, phi, config, obstacles)
        segments.append(seg)
        its += info["iterations"]
        statuses.append(info["status"])
    ms = (time.perf_counter() - t0) * 1e3
    end = evaluate(segments[-1], np.array([1.0]))
    goal_err = float(math.hypot(end["x"][0] - goal[0], end["y"][0] - goal[1]))
    ok = (
        all(s in ("Solve_Succeeded", "Solved_To_Acceptable_Level") for s in statuses)
        and goal_err <= config.goal_tolerance_m
    )
    path = PlannedPath(tuple(segments), phi, ok, ", ".join(statuses), ms, goal_err, 0.0, its)
    viol = check_heading_rate(path, config.dense_points)
    message = path.message
    if viol > config.max_violation:  # the bound is broken badly between collocation points
        ok = False
        message += f"; (7) exceeded by {100 * viol:.0f}% of phi between collocation points"
    return PlannedPath(path.segments, phi, ok, message, ms, goal_err, viol, its)


def _waypoints(start, goal, phi, config) -> list[tuple[float, float, float]]:
    lim = math.radians(config.max_frame_heading_deg)
    pts = [start, goal]
    alpha = math.atan2(goal[1] - start[1], goal[0] - start[0])
    radius = 1.0 / max(phi, 1e-6)
    if abs(_wrap(start[2] - alpha)) > lim:
        # far enough for the remaining turn (up to lim) to fit within phi
        d = min(
            max(1.5 * lim * radius, 0.5), 0.45 * math.hypot(goal[0] - start[0], goal[1] - start[1])
        )
        w = (start[0] + d * math.cos(start[2]), start[1] + d * math.sin(start[2]))
        th = math.atan2(goal[1] - w[1], goal[0] - w[0])
        th = start[2] + max(-lim, min(lim, _wrap(th - start[2])))
        pts.insert(1, (w[0], w[1], th))
    alpha = math.atan2(pts[-1][1] - pts[-2][1], pts[-1][0] - pts[-2][0])
    if abs(_wrap(goal[2] - alpha)) > lim:
        d = min(
            max(1.5 * lim * radius, 0.5),
            0.45 * math.hypot(goal[0] - pts[-2][0], goal[1] - pts[-2][1]),
        )
        w = (goal[0] - d * math.cos(goal[2]), goal[1] - d * math.sin(goal[2]))
        th = math.atan2(w[1] - pts[-2][1], w[0] - pts[-2][0])
        th = goal[2] + max(-lim, min(lim, _wrap(th - goal[2])))
        pts.insert(len(pts) - 1, (w[0], w[1], th))
    return pts
