"""The paper's heading-constrained path (Sec. III): flat outputs x(q) and tan(theta) = zeta(q).

Each polynomial piece is solved in its own frame: origin at the piece start, +x axis along
the chord to the piece end (world angle ``alpha``), lengths in units of the chord length D:

    x(q)    = sum_{i=0}^{12} a_i q^i,   zeta(q) = tan(theta(q)) = sum_{j=0}^{5} b_j q^j,
    y(q)    = int_0^q x'(s) zeta(s) ds  = sum_{i,j} i a_i b_j q^{i+j} / (i + j)   (eq. 4),

q in [0, 1], theta relative to the chord. The NLP (5)-(7): the end point on the goal (a hard
constraint; the paper's soft objective (5) is the fallback), the boundary conditions (6),
the heading-rate constraint (7) ``theta'(q)^2 <= phi^2 (x'(q)^2 + y'(q)^2)`` at n + 2
points, x'(q) > 0 (forward motion along the chord) and, beyond the paper, clearance from
circular obstacles. The initial guess is the paper's: a QP (8)-(10) on zeta's coefficients
(CasADi ``conic`` with qrqp), then x's coefficients by the pseudo-inverse of the position
boundary conditions (11). The NLP is solved by IPOPT through CasADi. Constraint (7) is
checked on a dense grid afterwards.

The tan(theta) singularity (theta = +-90 deg off the chord) is avoided by splitting the path
(:func:`plan_path`): a Dubins path (shortest path with curvature <= a fraction of phi, in
free space when a test is given) is the skeleton; it is cut wherever its heading would leave
a cone of +-``split_cone_deg`` around the chord of the current piece, and the Dubins pose at
each cut is the boundary condition (heading) of the pieces that meet there. The heading rate
is continuous at a cut: the end curvature of one piece is the start curvature (zeta'(0)) of
the next. These cuts are the paper's "additional waypoints ... to facilitate reversal".

The QP's step bound |zeta(q_{k+1}) - zeta(q_k)| <= tan(phi) is read as a bound on the heading
change over the step: tan(phi * D * (q_{k+1} - q_k)) for a straight-line length D.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.planning.config import PathConfig, PlanningConfig
from vsplam.planning.dubins import DubinsPath, FreeSpace, PathFamily, dubins_paths, skeletons
from vsplam.planning.reeds_shepp import ReedsSheppPath, legs_of, reeds_shepp_paths, trimmed

log = logging.getLogger(__name__)

Pose = tuple[float, float, float]
Skeleton = DubinsPath | ReedsSheppPath
"""A skeleton path: a Dubins word (forward) or a Reeds-Shepp path (legs of either direction)."""

DEG_X, DEG_ZETA = 12, 5
NP = 6  # NLP parameters before the obstacles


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
    direction: int = 1  # +1 driven forward, -1 reversing (the polynomials: heading of travel)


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

    @property
    def cusps(self) -> int:
        """Where the direction of travel changes between consecutive pieces."""
        d = [seg.direction for seg in self.segments]
        return sum(a != b for a, b in itertools.pairwise(d))

    def sample(self, n_per_segment: int = 400) -> dict[str, np.ndarray]:
        """Dense samples: q (global, segment k spans [k, k + 1]), x, y, theta (world; the
        robot's heading), ds/dq, dtheta/dq, kappa, direction (+1 / -1)."""
        keys = ("q", "x", "y", "theta", "ds_dq", "dtheta_dq", "kappa", "direction")
        out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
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
    """Position, heading and derivatives of a segment at q (world frame). ``theta`` is the
    robot's heading: the heading of travel, plus pi on a reversing piece; dtheta/dq and the
    curvature kappa (per metre travelled) are the same for both."""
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
    flip = math.pi if seg.direction < 0 else 0.0
    return {
        "q": q,
        "x": seg.origin[0] + c * x - s * y,
        "y": seg.origin[1] + s * x + c * y,
        "theta": theta + seg.alpha + flip,
        "ds_dq": ds,
        "dtheta_dq": dth,
        "kappa": np.where(ds > 1e-12, dth / np.maximum(ds, 1e-12), 0.0),
        "direction": np.full(np.shape(q), float(seg.direction)),
    }


def _qp_initial_guess(
    t0: float, tf: float, dz0: float, phi: float, D: float, qk: np.ndarray
) -> np.ndarray:
    """Eq. (8)-(10): zeta's coefficients from a QP (CasADi conic, qrqp). t0, tf: tan of the
    start and end headings off the chord; dz0: zeta'(0); phi: curvature bound in units of the
    chord; D: chord length in those units (1); qk: the points of (10)."""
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
    sol = _qp_solver(A.shape[0])(h=H, g=np.zeros(nb + 1), a=A, lba=np.array(lo), uba=np.array(hi))
    return np.asarray(sol["x"]).ravel()[:nb]


@functools.lru_cache(maxsize=8)
def _qp_solver(n_rows: int) -> ca.Function:
    """The QP (8)-(10) solver (CasADi conic, qrqp) for a number of constraint rows, built
    once and reused (its matrices are inputs)."""
    nb = DEG_ZETA + 1
    return ca.conic(
        "qp",
        "qrqp",
        {"h": ca.Sparsity.dense(nb + 1, nb + 1), "a": ca.Sparsity.dense(n_rows, nb + 1)},
        {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
    )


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
    initial_curvature: float = 0.0,
    final_curvature: float | None = None,
    skeleton: tuple[DubinsPath, float, float] | None = None,
) -> tuple[PathSegment, dict]:
    """One polynomial piece from start (x, y, theta) to goal (x, y, theta), world frame
    (metres, radians), with |dtheta/ds| <= phi (rad/m) and the start curvature
    ``initial_curvature`` (rad/m; the paper's dtheta/dq(q0) of (6), here as a curvature so
    that pieces join with a continuous heading rate) and, if given, the end curvature
    ``final_curvature`` (rad/m; beyond the paper, for the cuts of a split path).

    The hard-goal NLP is tried first from the paper's QP + pseudo-inverse guess, then,
    given the piece's ``skeleton`` (Dubins path, s0, s1), from x and zeta fitted to it
    (:func:`_dubins_fit_guess`), or without one, with obstacles, from the QP guess bent to
    either side; the paper's soft objective (5) is the fallback, from the last guess. The
    info dict has the IPOPT status, the iterations of all attempts, the guesses and the
    attempts made (``tried``: hard goal, guess index, status, iterations). The path keeps
    out of each obstacle circle grown by :func:`end_clearance` at the collocation points."""
    sx, sy, s_th = start
    gx, gy, g_th = goal
    length = math.hypot(gx - sx, gy - sy)
    if length < 1e-6:
        raise ValueError("start and goal coincide")
    alpha = math.atan2(gy - sy, gx - sx)
    # Solve in units of the start-goal distance (coefficients of order one), scale back after.
    D = 1.0
    phi_u = phi * length
    th0 = _wrap(s_th - alpha)
    thf = _wrap(g_th - alpha)
    t0, tf = math.tan(th0), math.tan(thf)
    dx0 = D
    # zeta'(0) = (1 + tan^2) dtheta/dq and dtheta/dq = kappa ds/dq, ds/dq = x'(0) sqrt(1 + tan^2)
    dz0 = initial_curvature * length * dx0 * (1 + t0 * t0) ** 1.5
    # at the end x'(1) is free: zeta'(1) = c_f x'(1), linear in the coefficients
    c_f = 0.0 if final_curvature is None else final_curvature * length * (1 + tf * tf) ** 1.5
    qk = np.linspace(0.0, 1.0, config.constraint_points)
    b0 = _qp_initial_guess(t0, tf, dz0, phi_u, D, qk)
    a0 = _x_from_pinv(b0, D, dx0)
    ok_status = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    Tx, Tz = _chebyshev(DEG_X)[1], _chebyshev(DEG_ZETA)[1]
    c, s = math.cos(alpha), math.sin(alpha)
    obs = []
    for ob in obstacles:  # obstacle centres in the piece frame (units of the chord)
        margin = end_clearance(ob, start, goal, config.clearance_m)
        obs += [
            (c * (ob.x - sx) + s * (ob.y - sy)) / length,
            (-s * (ob.x - sx) + c * (ob.y - sy)) / length,
            ((ob.r + margin) / length) ** 2,
        ]
    params = np.array([t0, tf, dz0, dx0, phi_u * (1.0 - config.phi_margin), c_f, *obs])
    # The paper's guess first. When it fails, the guess fitted to the Dubins skeleton of the
    # piece (near-feasible: its curvature is below phi and it clears the obstacles); without
    # a skeleton, with obstacles on the straight line the symmetric guess can stall: retry
    # with the guess bent to either side.
    bend_b = np.array([0.0, 0.0, 1.0, -1.0, 0.0, 0.0])
    guesses = [(a0, b0)]
    if skeleton is not None:
        fit = _dubins_fit_guess(*skeleton, (sx, sy), alpha, length, t0, tf, dz0, dx0, c_f)
        if fit is not None:
            guesses.append(fit)
    elif obstacles:
        guesses += [(a0, b0 + 0.8 * bend_b), (a0, b0 - 0.8 * bend_b)]
    iterations, attempts, tried = 0, 0, []
    for hard in (True, False):
        solver, lbg, ubg = _nlp(
            config.constraint_points,
            len(obstacles),
            config.min_dx,
            config.length_weight,
            config.ipopt_max_iter,
            config.ipopt_tol,
            hard,
            final_curvature is not None,
        )
        # the soft fallback: one attempt, from the last guess
        for k, (ga, gb) in enumerate(guesses if hard else guesses[-1:]):
            x0 = np.r_[np.linalg.solve(Tx, ga), np.linalg.solve(Tz, gb)]  # to Chebyshev
            res = solver(x0=x0, p=params, lbg=lbg, ubg=ubg)
            st = solver.stats()
            iterations += int(st.get("iter_count", 0))
            attempts += 1
            tried.append((hard, k, st.get("return_status"), int(st.get("iter_count", 0))))
            if st.get("return_status") in ok_status:
                break
        if st.get("return_status") in ok_status:
            break
    w = np.asarray(res["x"]).ravel()
    wa, wb = Tx @ w[: DEG_X + 1], Tz @ w[DEG_X + 1 :]
    seg = PathSegment(wa * length, wb, np.array([sx, sy]), alpha, length)
    return seg, {
        "status": st.get("return_status", ""),
        "hard_goal": hard,
        "iterations": iterations,
        "attempts": attempts,
        "tried": tried,
        "qp_b": b0,
        "pinv_a": a0,
    }


def end_clearance(
    obstacle: Obstacle2D,
    start: tuple[float, float, float],
    goal: tuple[float, float, float],
    clearance: float,
) -> float:
    """The clearance (m, beyond the circle's radius) a path from ``start`` to ``goal`` is
    asked to keep from a circle: ``clearance``, or half the clearance of the nearer end
    point where that is less (0 for an end point inside the circle). The end points are
    fixed: a larger clearance would exclude them and make the path NLP infeasible."""
    d = min(
        math.hypot(start[0] - obstacle.x, start[1] - obstacle.y),
        math.hypot(goal[0] - obstacle.x, goal[1] - obstacle.y),
    )
    return min(clearance, 0.5 * max(d - obstacle.r, 0.0))


def _dubins_fit_guess(
    dub: DubinsPath,
    s0: float,
    s1: float,
    origin: tuple[float, float],
    alpha: float,
    length: float,
    t0: float,
    tf: float,
    dz0: float,
    dx0: float,
    c_f: float,
    n: int = 40,
) -> tuple[np.ndarray, np.ndarray] | None:
    """A second initial guess (beyond the paper): x(q) and zeta(q) fitted by least squares
    to the Dubins skeleton of the piece on [s0, s1] (m), in the piece frame (``origin``,
    ``alpha``, units of the chord ``length``), subject to the NLP's linear boundary
    conditions: zeta(0) = t0, zeta'(0) = dz0, zeta(1) = tf (and zeta'(1) = c_f x'(1)); x(0)
    = 0, x'(0) = dx0, x(1) = 1 and y(1) = 0 (given zeta, linear in x's coefficients, as in
    (11)). The skeleton is sampled at s(q) = s0 + (s1 - s0) (c q + (1 - c) q^2), with c set
    so that its x'(0) is dx0. None when the skeleton turns back along the chord."""
    p0 = dub.sample(np.array([s0]))
    span = (s1 - s0) / length
    cos0 = math.cos(float(p0["theta"][0]) - alpha)
    if cos0 <= 0.1:
        return None
    c = min(max(dx0 / (span * cos0), 0.3), 1.7)
    q = np.linspace(0.0, 1.0, n)
    p = dub.sample(s0 + (s1 - s0) * (c * q + (1.0 - c) * q * q))
    ca_, sa_ = math.cos(alpha), math.sin(alpha)
    xs = (ca_ * (p["x"] - origin[0]) + sa_ * (p["y"] - origin[1])) / length
    th = _wrap_arr(p["theta"] - alpha)
    if np.abs(th).max() >= 0.45 * math.pi:
        return None
    nb, na = DEG_ZETA + 1, DEG_X + 1
    Vb = np.vander(q, nb, increasing=True)
    j = np.arange(nb)
    Cb = [np.eye(nb)[0], np.eye(nb)[1], np.ones(nb)]
    db = [t0, dz0, tf]
    if c_f:  # zeta'(1) = c_f x'(1), with x'(1) that of the sampled skeleton
        Cb.append(j.astype(float))
        db.append(c_f * span * math.cos(float(th[-1])) * (2.0 - c))
    b = _constrained_lstsq(Vb, np.tan(th), np.array(Cb), np.array(db))
    i = np.arange(na)
    Ca = np.zeros((4, na))
    Ca[0, 0] = 1.0
    Ca[1, 1] = 1.0
    Ca[2, :] = 1.0
    Ca[3, 1:] = [sum(k * b[m] / (k + m) for m in range(nb)) for k in i[1:]]
    a = _constrained_lstsq(
        np.vander(q, na, increasing=True), xs, Ca, np.array([0.0, dx0, 1.0, 0.0])
    )
    return a, b


def _constrained_lstsq(V: np.ndarray, t: np.ndarray, C: np.ndarray, d: np.ndarray) -> np.ndarray:
    """argmin |V c - t| subject to C c = d (null-space method)."""
    c_p = np.linalg.lstsq(C, d, rcond=None)[0]
    _, sv, vt = np.linalg.svd(C)
    null = vt[int(np.sum(sv > 1e-12 * sv[0])) :].T
    z = np.linalg.lstsq(V @ null, t - V @ c_p, rcond=None)[0]
    return c_p + null @ z


@functools.lru_cache(maxsize=4)
def _chebyshev(deg: int) -> tuple[list[np.polynomial.Chebyshev], np.ndarray]:
    """The Chebyshev polynomials T_0..T_deg shifted to q in [0, 1] and the matrix whose
    column n holds the monomial coefficients of T_n (monomial = matrix @ Chebyshev)."""
    fs = [np.polynomial.Chebyshev.basis(n, domain=[0.0, 1.0]) for n in range(deg + 1)]
    T = np.zeros((deg + 1, deg + 1))
    for n, f in enumerate(fs):
        c = f.convert(kind=np.polynomial.Polynomial).coef
        T[: len(c), n] = c
    return fs, T


@functools.lru_cache(maxsize=256)
def _rows(qv: float) -> tuple[np.ndarray, ...]:
    """At q = qv, the values of the Chebyshev bases of x and zeta and of their derivatives,
    and the matrix M with y(qv) = cx^T M cz (cx, cz: the Chebyshev coefficients)."""
    fx, fz = _chebyshev(DEG_X)[0], _chebyshev(DEG_ZETA)[0]
    dfx = [f.deriv() for f in fx]
    px = np.array([f(qv) for f in fx])
    dpx = np.array([f(qv) for f in dfx])
    pz = np.array([f(qv) for f in fz])
    dpz = np.array([f.deriv()(qv) for f in fz])
    # y(qv) = int_0^qv x'(s) zeta(s) ds, a polynomial of degree 17: Gauss-Legendre with 10
    # nodes is exact
    g, wg = np.polynomial.legendre.leggauss(10)
    s = 0.5 * qv * (g + 1.0)
    M = (np.array([f(s) for f in dfx]) * (0.5 * qv * wg)) @ np.array([f(s) for f in fz]).T
    return px, dpx, pz, dpz, M


@functools.lru_cache(maxsize=256)
def _nlp(
    n_points: int,
    n_obstacles: int,
    min_dx: float,
    length_weight: float,
    max_iter: int,
    tol: float,
    hard_goal: bool,
    end_curvature: bool,
) -> tuple[ca.Function, np.ndarray, np.ndarray]:
    """The NLP (5)-(7) for unit start-goal distance, built once per shape and reused: its
    parameters are [tan theta0, tan thetaf, zeta'(0), x'(0), phi, c_f, (ox, oy, (r + c)^2)
    ...]; with ``end_curvature``, zeta'(1) = c_f x'(1) (a given end curvature).

    The variables are the coefficients of x(q) and zeta(q) in the Chebyshev basis on
    [0, 1] (:func:`_chebyshev`; the same polynomials as the paper's monomials, whose
    degree-12 coefficients are badly conditioned: on the plan bench IPOPT took 20-35% more
    iterations on them, crawling with tiny steps from infeasible starts)."""
    cx = ca.SX.sym("cx", DEG_X + 1)
    cz = ca.SX.sym("cz", DEG_ZETA + 1)
    p = ca.SX.sym("p", NP + 3 * n_obstacles)
    t0, tf, dz0, dx0, phi, c_f = (p[i] for i in range(NP))

    def f(qv: float) -> tuple[ca.SX, ...]:  # x, y, x', zeta, zeta', theta' at q = qv
        px, dpx, pz, dpz, M = _rows(qv)
        xq, dxq = ca.dot(ca.DM(px), cx), ca.dot(ca.DM(dpx), cx)
        zq, dzq = ca.dot(ca.DM(pz), cz), ca.dot(ca.DM(dpz), cz)
        yq = ca.dot(cx, ca.mtimes(ca.DM(M), cz))
        return xq, yq, dxq, zq, dzq, dzq / (1 + zq * zq)

    X0, _Y0, DX0, Z0, DZ0, _ = f(0.0)
    XF, YF, DXF, ZF, DZF, _ = f(1.0)
    # eq. (6); y(0) = 0 holds identically (y is an integral from 0): a zero row would make
    # the constraint Jacobian rank-deficient
    cons = [X0, DX0 - dx0, Z0 - t0, DZ0 - dz0, ZF - tf]
    if end_curvature:
        cons.append(DZF - c_f * DXF)
    if hard_goal:
        cons += [XF - 1.0, YF]
    lbg, ubg = [0.0] * len(cons), [0.0] * len(cons)
    speed2 = 0
    for qv in np.linspace(0.0, 1.0, n_points):
        Xk, Yk, DXk, Zk, _DZk, DTk = f(float(qv))
        cons.append(DTk**2 - phi**2 * DXk**2 * (1 + Zk**2))  # eq. (7): theta'^2 <= phi^2 s'^2
        lbg.append(-ca.inf)
        ubg.append(0.0)
        cons.append(DXk)  # forward motion in the goal frame
        lbg.append(min_dx)
        ubg.append(ca.inf)
        speed2 = speed2 + DXk**2 * (1 + Zk**2)
        for k in range(n_obstacles):  # beyond the paper: clearance from obstacles
            ox, oy, r2 = p[NP + 3 * k], p[NP + 1 + 3 * k], p[NP + 2 + 3 * k]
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
    push = 1e-6  # keep the warm start where it is (IPOPT's defaults move it 1e-2 / 1e-3 in)
    opts = {
        "ipopt.print_level": 0,
        "print_time": False,
        "ipopt.max_iter": max_iter,
        "ipopt.sb": "yes",
        "ipopt.tol": tol,
        "ipopt.acceptable_tol": max(1e-6, 100 * tol),
        "ipopt.acceptable_iter": 5,
        # The guesses are good (the QP + pseudo-inverse, the Dubins fit): start IPOPT there
        # with a small barrier parameter decreased monotonically, instead of the adaptive
        # update from mu = 0.1 (on the bench: half the iterations, each cheaper; the
        # adaptive oracle was half of IPOPT's time)
        "ipopt.mu_strategy": "monotone",
        "ipopt.mu_init": 1e-3,
        "ipopt.warm_start_init_point": "yes",
        "ipopt.bound_push": push,
        "ipopt.bound_frac": push,
        "ipopt.warm_start_bound_push": push,
        "ipopt.warm_start_bound_frac": push,
        "ipopt.warm_start_slack_bound_push": push,
        "ipopt.warm_start_slack_bound_frac": push,
    }
    solver = ca.nlpsol(
        "path", "ipopt", {"x": ca.vertcat(cx, cz), "p": p, "f": obj, "g": ca.vertcat(*cons)}, opts
    )
    return solver, np.array(lbg), np.array(ubg)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def check_heading_rate(path: PlannedPath, n: int) -> float:
    """Largest violation of (7) on a dense grid of about ``n`` points over the path:
    max(|dtheta/ds| - phi, 0) / phi."""
    s = path.sample(max(2, n // len(path.segments)))
    return float(max(0.0, (np.abs(s["kappa"]).max() - path.phi) / path.phi))


OK_STATUS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass
class IterationBudget:
    """IPOPT iterations that several plans share (the tries of one replan, say): each
    round of chains of :func:`plan_path` gets at most what is left, and every solve spends
    from it. Mutable on purpose: the plans that share it spend it. Counted in iterations,
    not seconds, so that a run is the same on any machine."""

    remaining: int
    parent: IterationBudget | None = None  # spent from as well (see :meth:`capped`)

    def spend(self, iterations: int) -> None:
        self.remaining -= iterations
        if self.parent is not None:
            self.parent.spend(iterations)

    def capped(self, cap: int | None) -> IterationBudget:
        """A budget of at most ``cap`` (None: no cap) of what is left here; what it spends
        is spent here too."""
        left = self.remaining if cap is None else min(cap, self.remaining)
        return IterationBudget(left, self)

    @property
    def spent(self) -> bool:
        return self.remaining <= 0


def plan_path(
    start: tuple[float, float, float],
    goal: tuple[float, float, float],
    phi: float,
    config: PathConfig | None = None,
    obstacles: tuple[Obstacle2D, ...] = (),
    free_space: FreeSpace | None = None,
    reverse: bool = PlanningConfig.allow_reverse,
    shared: IterationBudget | None = None,
) -> PlannedPath:
    """A heading-constrained path from start to goal (x, y, theta; world frame, metres and
    radians) with |dtheta/ds| <= phi (rad/m), clear of the obstacle circles and, when
    ``free_space`` is given ((N, 2) world points -> (N,) bool), inside it.

    With ``reverse`` the robot may back up: chains with the shortest Reeds-Shepp path
    (:mod:`vsplam.planning.reeds_shepp`) between two poses are candidates too; their legs are
    cut at the cusps, and each piece is solved in the direction it is driven (the NLP in the
    heading of travel, the same bound (7)). The forward chains (Dubins, shortest first) are
    tried first, and the reversing ones (least camera rotation first, the shorter first
    within ``rotation_tie_deg``) when none of them gives a path, unless the least-rotation
    reversing chain turns the camera at least ``reverse_saving_deg`` less than every forward
    chain: then the reversing chains go first. Without ``reverse`` only the forward chains
    are tried.

    The skeleton is the shortest chain of Dubins paths (direct, or through one detour pose
    beside a blocking circle; :func:`vsplam.planning.dubins.skeletons`) with curvature
    ``f * phi`` for the first of ``dubins_curvature_fractions`` that fits: out of the circles
    grown by the clearance and inside ``free_space`` with ``skeleton_tube_m`` to spare, then
    relaxed. It is split where its heading leaves a +-``split_cone_deg`` cone around the
    piece chord (:func:`split_dubins`), and each piece is one NLP (:func:`solve_segment`,
    warm-started by the paper's QP and pseudo-inverse) from where the previous piece ended
    (its heading and curvature: the heading rate is continuous) to the Dubins pose at the
    next cut, with the Dubins curvature there. A piece whose dense check of (7) exceeds
    ``max_violation`` is re-solved with that excess as margin (``violation_retries``); one
    that still fails (NLP, goal, (7), obstacles, free space) is halved along the skeleton, up
    to ``max_bisections`` deep; then (the chain abandoned there) the next chain is tried
    (up to ``max_words``), all within ``max_total_iterations`` IPOPT iterations (and within
    what is left of ``shared``, which the solves spend; a round starts only while some is
    left, the first always). The result's ``stats`` say which
    skeleton was used, how many pieces, bisections and re-solves, and the CPU time.

    The path keeps ``clearance_m`` beyond each circle, or half the clearance of the nearer
    end point of a piece (or of the query, for the skeleton) where that is less
    (:func:`end_clearance`). Raises InputError when start and goal are the same
    pose (:func:`same_pose`)."""
    config = config or PathConfig()
    if not phi > 0:
        raise ValueError(f"the curvature bound phi must be positive, got {phi}")
    if same_pose(start, goal):
        x, y, th = start
        raise InputError(
            None, f"start and goal are the same pose ({x:.2f}, {y:.2f}, {th:.2f}): nothing to plan"
        )
    t_start, cpu_start = time.perf_counter(), time.process_time()
    grown = tuple(
        (o.x, o.y, o.r + end_clearance(o, start, goal, config.clearance_m)) for o in obstacles
    )
    # rounds of (chain, the test its skeleton search passed, its curvature fraction), each
    # round in trial order and with its own iteration budget; the next round only when no
    # chain of the last one gave a path
    forward = _chains_of(start, goal, phi, config, free_space, grown)
    rounds = [forward]
    if reverse:
        backing = _chains_of(start, goal, phi, config, free_space, grown, reversing=True)
        saving = math.radians(config.reverse_saving_deg)
        least = min((_rotation(c) for c, _, _ in forward), default=math.inf)
        if backing and _rotation(backing[0][0]) + saving <= least:
            rounds = [backing, forward]
        else:
            rounds = [forward, backing]
    best = None
    tried = 0
    for candidates in rounds:
        if best is not None and shared is not None and shared.spent:
            break
        budget = config.max_total_iterations
        if shared is not None:
            budget = min(budget, max(1, shared.remaining))
        for chain, test, fraction in candidates:
            attempt = _solve_along(chain, start, goal, phi, config, obstacles, free_space, budget)
            budget -= attempt["iterations"]
            if shared is not None:
                shared.spend(attempt["iterations"])
            tried += 1
            attempt["stats"]["words_tried"] = tried
            attempt["stats"]["skeleton_test"] = test
            attempt["stats"]["skeleton_curvature_fraction"] = fraction
            if best is None or attempt["score"] < best["score"]:
                best = attempt
            if attempt["ok"] or budget <= 0:
                break
        if best is not None and best["ok"]:
            break
    assert best is not None
    ms = (time.perf_counter() - t_start) * 1e3
    best["stats"]["cpu_ms"] = (time.process_time() - cpu_start) * 1e3  # this process's CPU time
    segments = tuple(best["segments"])
    path = PlannedPath(segments, phi, False, "", ms, best["goal_error"])
    viol = check_heading_rate(path, config.dense_points * len(segments))
    ok = best["ok"] and viol <= config.max_violation
    message = best["message"]
    if viol > config.max_violation:
        message += f"; (7) exceeded by {100 * viol:.1f}% of phi between collocation points"
    return PlannedPath(
        segments, phi, ok, message, ms, best["goal_error"], viol, best["iterations"], best["stats"]
    )


Tagged = list[tuple[list[Skeleton], str, float]]
"""Skeleton chains with the test their search passed and their curvature fraction."""


def _chains_of(
    start: Pose,
    goal: Pose,
    phi: float,
    config: PathConfig,
    free_space: FreeSpace | None,
    grown: tuple[tuple[float, float, float], ...],
    reversing: bool = False,
) -> Tagged:
    """The forward planner's chains (Dubins skeletons, shortest first) or, with
    ``reversing``, the chains that reverse somewhere (Reeds-Shepp legs), least camera
    rotation first."""
    if not reversing:
        chains, test, fraction = _skeleton(start, goal, phi, config, free_space, grown)
        return [(c, test, fraction) for c in chains[: config.max_words]]
    # Chains may mix forward Dubins legs and reversing ones; when the shortest chains of that
    # search all drive forward, the reversing paths alone
    rs = reversing_family(config.min_leg_m, config.max_reverse_m)

    def mixed(a: Pose, b: Pose, radius: float) -> list[Skeleton]:
        return sorted([*dubins_paths(a, b, radius), *rs(a, b, radius)], key=lambda p: p.length)

    tie = math.radians(config.rotation_tie_deg)
    for family in (mixed, rs):
        chains, test, fraction = _skeleton(start, goal, phi, config, free_space, grown, family)
        chains = by_rotation([c for c in chains[: config.max_words] if _reverses(c)], tie)
        if chains:
            return [(c, test, fraction) for c in chains]
    return []


def same_pose(
    a: tuple[float, float, float], b: tuple[float, float, float], tol: float = 1e-6
) -> bool:
    """Whether two poses (x, y, theta; metres, radians) coincide: positions within ``tol``
    metres and headings within ``tol`` radians (modulo 2 pi)."""
    return math.hypot(b[0] - a[0], b[1] - a[1]) <= tol and abs(_wrap(b[2] - a[2])) <= tol


def _skeleton(
    start: tuple[float, float, float],
    goal: tuple[float, float, float],
    phi: float,
    config: PathConfig,
    free_space: FreeSpace | None,
    grown: tuple[tuple[float, float, float], ...],
    family: PathFamily | None = None,
) -> tuple[list[list[Skeleton]], str, float]:
    """Dubins chains for the pieces, the test they pass (see :func:`skeletons`) and their
    curvature as a fraction of phi: the most slack (the first fraction) that gives a chain
    with clearance. Else, at the last fraction, chains without: the ones in the free space
    alone, unless a shorter one out of the circles and in the free space passes through
    detour poses at more distances (``DENSE_DETOURS_M``: tight rooms, where ``detours_m``
    miss the gap); without the former, the best of the latter. Else the direct words.
    ``family`` gives the paths between two poses (default the Dubins words; the reversing
    ones: :func:`reversing_family`)."""
    fractions = config.dubins_curvature_fractions
    limit = config.max_words  # the planner tries no more chains than these
    family = family or dubins_paths
    for f in fractions:
        chains, test = skeletons(
            start,
            goal,
            1.0 / (f * phi),
            free_space,
            grown,
            config.skeleton_tube_m,
            config.detours_m,
            limit,
            family,
        )
        if test in ("circles+tube", "tube"):
            return chains, test, f
    # a tight room: at the least slack, detour poses closer to and farther from the circles
    # (``test``, ``chains``: those of the last fraction, in the free space at best)
    dense, dense_test = skeletons(
        start,
        goal,
        1.0 / (fractions[-1] * phi),
        free_space,
        grown,
        0.0,
        DENSE_DETOURS_M,
        limit,
        family,
    )
    if test == "free" and (dense_test != "circles+tube" or _length(chains[0]) <= _length(dense[0])):
        return chains, test, fractions[-1]
    if dense_test != "none":
        return dense, f"{dense_test} (no tube, dense detours)", fractions[-1]
    chains, test = skeletons(
        start, goal, 1.0 / (fractions[0] * phi), None, grown, 0.0, config.detours_m, limit, family
    )
    return chains, test if test == "none" else "circles only", fractions[0]


def _length(chain: list[Skeleton]) -> float:
    """Length (m) of a chain of skeleton paths."""
    return sum(d.length for d in chain)


def _reverses(chain: list[Skeleton]) -> bool:
    """Whether some leg of the chain is driven backwards."""
    return any(leg.direction < 0 for path in chain for leg in legs_of(path))


def _rotation(chain: list[Skeleton]) -> float:
    """Total heading change (rad) along a chain of skeleton paths."""
    return sum(d.rotation for d in chain)


def reversing_family(min_leg: float, max_reverse: float) -> PathFamily:
    """The skeleton paths that reverse: OMPL's shortest Reeds-Shepp path when it backs up
    somewhere (without end legs shorter than ``min_leg`` metres:
    :func:`vsplam.planning.reeds_shepp.trimmed`) and no leg driven backwards is longer than
    ``max_reverse`` metres."""

    def family(start: Pose, goal: Pose, radius: float) -> list[Skeleton]:
        out: list[Skeleton] = []
        for rs in reeds_shepp_paths(start, goal, radius):
            cut = trimmed(rs, min_leg)
            if cut is not None and all(
                leg.path.length <= max_reverse for leg in cut.legs if leg.direction < 0
            ):
                out.append(cut)
        return out

    return family


def by_rotation(chains: list[list[Skeleton]], tie: float) -> list[list[Skeleton]]:
    """``chains`` in the order the planner tries them: least total heading change (the
    camera's rotation) first; among chains within ``tie`` (rad) of the least one left, the
    shorter first (stable: equal chains keep their order)."""
    left = sorted(chains, key=_rotation)
    out: list[list[Skeleton]] = []
    while left:
        least = _rotation(left[0])
        near = [c for c in left if _rotation(c) <= least + tie]
        near.sort(key=_length)
        out += near
        left = [c for c in left if _rotation(c) > least + tie]
    return out


DENSE_DETOURS_M = (0.15, 0.3, 0.45, 0.6, 0.8, 1.0, 1.3, 1.6)


def split_dubins(dub: DubinsPath, cone_deg: float, step: float = 0.02) -> list[float]:
    """Arc lengths (m) of the cuts of a Dubins path, first 0 and last its length: each piece
    is as long as possible with the path heading within +-cone_deg of the piece chord
    (sampled every ``step`` metres, at most 600 samples)."""
    n = min(max(20, math.ceil(dub.length / step) + 1), 600)
    p = dub.sample(np.linspace(0.0, dub.length, n))
    x, y, th = p["x"], p["y"], p["theta"]
    cone = math.radians(cone_deg)
    cuts, i0 = [0], 0
    while i0 < n - 1:
        # the first candidate end j whose chord the heading leaves on [i0, j], scanned in
        # blocks of candidates (the cut usually comes long before the path's end)
        end = n - 1
        for jb in range(i0 + 1, n, 64):
            j = np.arange(jb, min(jb + 64, n))
            chord = np.arctan2(y[j] - y[i0], x[j] - x[i0])
            cols = np.arange(i0, j[-1] + 1)
            dev = np.abs(_wrap_arr(th[None, cols] - chord[:, None]))  # (candidate end, sample)
            dev = np.where(cols[None, :] <= j[:, None], dev, 0.0)
            bad = np.flatnonzero(dev.max(axis=1) > cone)
            if len(bad):
                end = max(int(j[bad[0]]) - 1, i0 + 1)
                break
        cuts.append(end)
        i0 = end
    s = p["s"][cuts]
    # balance: as many pieces, of equal length, when that also keeps to the cone
    m = len(s) - 1
    if m > 1:
        even = np.linspace(0.0, dub.length, m + 1)
        if all(_within_cone(dub, even[k], even[k + 1], cone, step) for k in range(m)):
            return even.tolist()
    return s.tolist()


def _within_cone(dub: DubinsPath, s0: float, s1: float, cone: float, step: float) -> bool:
    p = dub.sample(np.linspace(s0, s1, max(5, math.ceil((s1 - s0) / step) + 1)))
    chord = math.atan2(p["y"][-1] - p["y"][0], p["x"][-1] - p["x"][0])
    return bool(np.all(np.abs(_wrap_arr(p["theta"] - chord)) <= cone))


def _travel(pose: Pose, direction: int) -> Pose:
    """A robot pose in its heading of travel: turned by pi when reversing."""
    return (pose[0], pose[1], pose[2] + math.pi) if direction < 0 else pose


def _wrap_arr(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _pose_at(dub: DubinsPath, s: float) -> tuple[float, float, float]:
    p = dub.sample(np.array([s]))
    return (float(p["x"][0]), float(p["y"][0]), float(p["theta"][0]))


def _nearby(
    obstacles: tuple[Obstacle2D, ...], dub: DubinsPath, s0: float, s1: float, margin: float
) -> tuple[Obstacle2D, ...]:
    """The obstacles within ``margin`` (m, beyond their radius) of the Dubins path on
    [s0, s1]."""
    if not obstacles:
        return ()
    p = dub.sample(np.linspace(s0, s1, 25))
    return tuple(
        o for o in obstacles if np.min(np.hypot(p["x"] - o.x, p["y"] - o.y)) < o.r + margin
    )


def dub_clears(dub: DubinsPath, s0: float, s1: float, o: Obstacle2D) -> bool:
    """Whether the Dubins path on [s0, s1] keeps out of the circle."""
    p = dub.sample(np.linspace(s0, s1, 50))
    return bool(np.min(np.hypot(p["x"] - o.x, p["y"] - o.y)) >= o.r)


def _solve_along(
    chain: list[Skeleton],
    start: tuple[float, float, float],
    goal: tuple[float, float, float],
    phi: float,
    config: PathConfig,
    obstacles: tuple[Obstacle2D, ...],
    free_space: FreeSpace | None,
    budget: int,
) -> dict:
    """Pieces along a chain of skeleton paths; a failing piece is halved (see
    :func:`plan_path`) while the IPOPT iterations stay within ``budget``.

    Every leg (a run driven in one direction: a Dubins word, or a Reeds-Shepp path between
    its cusps) is cut by :func:`split_dubins` in its heading of travel, and each piece is
    solved there: from the pose where the previous piece ended to the leg's pose at the cut,
    both turned by pi on a reversing leg. The heading rate is continuous between pieces
    driven the same way; at a cusp the robot stops, and the piece after it starts with the
    leg's own curvature.

    Without ``free_space`` the circles are the obstacles: every circle near a piece is a
    constraint of its NLP and every circle is checked. With ``free_space`` (which then must
    include the obstacles) the circles are constraints only where the Dubins skeleton
    clears them (an enclosing circle can close a gap the free space has) and the free-space
    test is the check; a piece is then solved without its circles first, and that solution
    kept when it clears them by the clearance the constraints would impose
    (:func:`end_clearance`; and passes the other checks)."""
    legs = [leg for path in chain for leg in legs_of(path)]
    todo = []
    for i, leg in enumerate(legs):
        cuts = split_dubins(leg.path, config.split_cone_deg)
        todo += [(i, cuts[k], cuts[k + 1], 0) for k in range(len(cuts) - 1)]
    segments, statuses = [], []
    iterations, bisections, failures, retries = 0, 0, 0, 0
    kappa0 = 0.0  # the paper's start condition: dtheta/dq(q0) = 0
    end_pose = start
    ok = True
    while todo:
        i, s0, s1, depth = todo.pop(0)
        dub, direction = legs[i].path, legs[i].direction
        last = i == len(legs) - 1 and s1 >= dub.length
        if segments and segments[-1].direction != direction:  # a cusp: from a standstill
            kappa0 = float(dub.sample(np.array([s0]))["kappa"][0])
        # a piece starts where the previous one ended (its end meets the skeleton's pose
        # only to IPOPT's tolerance), so the path is exactly continuous; on a reversing leg
        # the NLP runs in the heading of travel (the robot's heading + pi)
        a = _travel(start if not segments else end_pose, direction)
        b = _travel(goal, direction) if last else _pose_at(dub, s1)
        margin = config.clearance_m + max(0.5, 0.5 * (s1 - s0))
        if free_space is not None:
            # the free-space check catches the rest: constrain only the circles the skeleton
            # passes close to (each one makes the NLP about twice as slow) and clears
            margin = config.clearance_m + config.near_obstacle_m
        near = _nearby(obstacles, dub, s0, s1, margin)
        if free_space is not None:
            near = tuple(o for o in near if dub_clears(dub, s0, s1, o))
        checked = obstacles if free_space is None else near
        # the Dubins curvature where the piece ends (just before s1: arcs meet lines there)
        kappa1 = None if last else float(dub.sample(np.array([s1 - 1e-9]))["kappa"][0])
        cfg = config
        reason = "not solved"
        if near and free_space is not None:
            # lazily: without the circles first (each one makes the NLP about twice as slow);
            # kept if it clears them by the clearance the constraints would impose
            seg, info = solve_segment(a, b, phi, cfg, (), kappa0, kappa1, (dub, s0, s1))
            seg = replace(seg, direction=direction)
            iterations += info["iterations"]
            grown_near = tuple(
                replace(o, r=o.r + end_clearance(o, a, b, config.clearance_m)) for o in near
            )
            reason, _ = _piece_failure(seg, info, b, phi, config, grown_near, free_space)
        for _retry in range(config.violation_retries + 1 if reason else 0):
            seg, info = solve_segment(a, b, phi, cfg, near, kappa0, kappa1, (dub, s0, s1))
            seg = replace(seg, direction=direction)
            iterations += info["iterations"]
            reason, excess = _piece_failure(seg, info, b, phi, config, checked, free_space)
            if reason != VIOLATION:
                break
            # (7) exceeded between the points: impose it with that much margin, and again
            cfg = replace(cfg, phi_margin=min(0.5, cfg.phi_margin + excess + 0.002))
            retries += 1
        if reason and depth < config.max_bisections and iterations < budget:
            mid = 0.5 * (s0 + s1)
            todo[:0] = [(i, s0, mid, depth + 1), (i, mid, s1, depth + 1)]
            bisections += 1
            continue
        if reason:
            ok = False
            failures += 1
            statuses.append(f"{info['status']} ({reason})")
        else:
            statuses.append(info["status"] if info["hard_goal"] else f"{info['status']} (soft)")
        segments.append(seg)
        if reason and reason != VIOLATION:
            # the next piece would start off the skeleton (or from nonsense, after a failed
            # NLP): give up on this chain and leave the budget to the next one
            if todo:
                statuses.append(f"{len(todo)} more not tried")
            break
        e = evaluate(seg, np.array([1.0]))
        end_pose = (float(e["x"][0]), float(e["y"][0]), float(e["theta"][0]))
        kappa0 = float(e["kappa"][0])  # continuous heading rate
    end = evaluate(segments[-1], np.array([1.0]))
    goal_err = float(math.hypot(end["x"][0] - goal[0], end["y"][0] - goal[1]))
    ok = ok and goal_err <= config.goal_tolerance_m
    counts: dict[str, int] = {}
    for st in statuses:
        counts[st] = counts.get(st, 0) + 1
    words = "+".join(d.word for d in chain)
    length = _length(chain)
    kind = "Reeds-Shepp" if any(isinstance(d, ReedsSheppPath) for d in chain) else "Dubins"
    message = f"{kind} {words} ({length:.2f} m), {len(segments)} pieces: " + ", ".join(
        f"{n} x {st}" if n > 1 else st for st, n in counts.items()
    )
    return {
        "ok": ok,
        "score": (failures, goal_err),
        "segments": segments,
        "goal_error": goal_err,
        "iterations": iterations,
        "message": message,
        "stats": {
            "dubins_word": words,
            "dubins_length_m": length,
            "skeleton_rotation_deg": math.degrees(_rotation(chain)),
            "skeleton_cusps": sum(a.direction != b.direction for a, b in itertools.pairwise(legs)),
            "pieces": len(segments),
            "bisections": bisections,
            "failed_pieces": failures,
            "violation_retries": retries,
        },
    }


VIOLATION = "(7) exceeded between points"


def _piece_failure(
    seg: PathSegment,
    info: dict,
    goal: tuple[float, float, float],
    phi: float,
    config: PathConfig,
    obstacles: tuple[Obstacle2D, ...],
    free_space: FreeSpace | None,
) -> tuple[str, float]:
    """Why a solved piece is not acceptable ('' if it is), and the excess of the largest
    |dtheta/ds| over phi on the dense grid (a fraction of phi)."""
    if info["status"] not in OK_STATUS:
        return "NLP failed", 0.0
    ev = evaluate(seg, np.linspace(0.0, 1.0, config.dense_points))
    err = math.hypot(ev["x"][-1] - goal[0], ev["y"][-1] - goal[1])
    if err > config.goal_tolerance_m:
        return f"end missed by {err:.2f} m", 0.0
    xy = np.c_[ev["x"], ev["y"]][:: max(1, config.dense_points // 200)]
    for o in obstacles:
        if np.min(np.hypot(xy[:, 0] - o.x, xy[:, 1] - o.y)) < o.r:
            return "hits an obstacle", 0.0
    if free_space is not None and not np.all(free_space(xy)):
        return "leaves the free space", 0.0
    excess = float(np.abs(ev["kappa"]).max() / phi - 1.0)
    if excess > config.max_violation:
        return VIOLATION, excess
    return "", max(excess, 0.0)
