"""Velocity profile by non-linear time scaling (Sec. IV, eq. 12-16).

Along the path parameter q, the speed is v(t) = (dq/dt) * ds/dq and the turn rate
omega(t) = (dq/dt) * dtheta/dq (eq. 14). The largest admissible scaling is

    s_max(q) = min(v_max(q) / |ds/dq|, omega_max / |dtheta/dq|)

(the paper's s_min), and the profile dq/dt = k1 exp(-k2 q) is built on sub-intervals
[q1, q2] through the values s1, s2 at their ends (eq. 16: k2 = ln(s1 / s2) / (q2 - q1),
k1 = s1 exp(k2 q1)). Choosing every node value as the minimum of s_max over the two
intervals that meet there keeps the exponential, which is monotone between s1 and s2, below
s_max everywhere (eq. 15). Time follows in closed form: on an interval,
t(q) = t1 + (exp(k2 q) - exp(k2 q1)) / (k1 k2)  (or (q - q1) / k1 when k2 = 0).

Beyond the paper: on a path that reverses, the robot stops at every cusp (and starts from
rest when it backs up first). The speed is
capped by sqrt(2 a_max d), d the distance (m, along the path) to the nearest cusp, so it
brakes at a_max into the cusp and pulls away at a_max out of it; between samples where the
cap holds the time is that of constant acceleration, dt = 2 ds / (v_i + v_(i+1)). The speed
``v`` is signed: negative where the robot reverses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Profile:
    """A time-parametrised path: arrays over the dense q grid."""

    q: np.ndarray
    t: np.ndarray  # seconds from the start
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    v: np.ndarray  # m/s
    omega: np.ndarray  # rad/s
    scale: np.ndarray  # dq/dt
    s_max: np.ndarray  # the admissible scaling (the paper's s_min)
    k1: np.ndarray  # per sub-interval
    k2: np.ndarray

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def rotation(self) -> float:
        """The camera's total rotation (rad): the integral of |omega| dt, as the sum of the
        heading changes between samples."""
        return float(np.sum(np.abs(np.diff(np.unwrap(self.theta)))))

    @property
    def cusps(self) -> int:
        """Where the robot reverses: changes of the sign of v."""
        sign = np.sign(self.v[self.v != 0])
        return int(np.sum(sign[1:] != sign[:-1]))


def time_scale(
    samples: dict[str, np.ndarray],
    v_max: np.ndarray,
    omega_max: float,
    intervals: int = 20,
    a_max: float | None = None,
) -> Profile:
    """Profile for dense path samples (from ``PlannedPath.sample``) and a speed limit per
    sample (m/s); ``intervals`` sub-intervals of q carry one exponential each. Where the
    samples' ``direction`` changes (a cusp) the robot stops, braking at ``a_max`` (m/s^2;
    required then)."""
    q = samples["q"]
    ds = np.abs(samples["ds_dq"])
    dth = np.abs(samples["dtheta_dq"])
    with np.errstate(divide="ignore"):
        s_max = np.minimum(
            np.where(ds > 1e-12, v_max / ds, np.inf), np.where(dth > 1e-12, omega_max / dth, np.inf)
        )
    if not np.all(np.isfinite(s_max)):
        s_max = np.where(
            np.isfinite(s_max), s_max, np.nanmax(np.where(np.isfinite(s_max), s_max, 0)) or 1.0
        )
    edges = np.linspace(q[0], q[-1], intervals + 1)
    idx = np.clip(np.searchsorted(edges, q, side="right") - 1, 0, intervals - 1)
    seg_min = np.array([s_max[idx == k].min() for k in range(intervals)])
    nodes = np.empty(intervals + 1)
    nodes[0], nodes[-1] = seg_min[0], seg_min[-1]
    nodes[1:-1] = np.minimum(seg_min[:-1], seg_min[1:])
    q1, q2 = edges[:-1], edges[1:]
    s1, s2 = nodes[:-1], nodes[1:]
    k2 = np.log(s1 / s2) / (q2 - q1)  # eq. (16)
    k1 = s1 * np.exp(k2 * q1)
    scale = k1[idx] * np.exp(-k2[idx] * q)  # eq. (13)
    # time: closed form per interval
    t_edges = np.zeros(intervals + 1)
    dt_int = np.where(
        np.abs(k2) > 1e-12,
        (np.exp(k2 * q2) - np.exp(k2 * q1)) / (k1 * np.where(np.abs(k2) > 1e-12, k2, 1.0)),
        (q2 - q1) / k1,
    )
    t_edges[1:] = np.cumsum(dt_int)
    kk2 = k2[idx]
    t = t_edges[idx] + np.where(
        np.abs(kk2) > 1e-12,
        (np.exp(kk2 * q) - np.exp(kk2 * q1[idx]))
        / (k1[idx] * np.where(np.abs(kk2) > 1e-12, kk2, 1.0)),
        (q - q1[idx]) / k1[idx],
    )
    speed = scale * ds
    direction = samples.get("direction", np.ones_like(q))
    cusps = np.flatnonzero(direction[1:] != direction[:-1]) + 1  # the first sample after
    if len(direction) and direction[0] < 0:  # a robot that backs up first starts from rest
        cusps = np.r_[0, cusps]
    if len(cusps):
        if a_max is None or not a_max > 0:
            raise ValueError("a path with cusps needs the braking acceleration a_max > 0")
        step = np.hypot(np.diff(samples["x"]), np.diff(samples["y"]))
        arc = np.r_[0.0, np.cumsum(step)]
        to_cusp = np.min(np.abs(arc[:, None] - arc[cusps][None, :]), axis=1)
        cap = np.sqrt(2.0 * a_max * to_cusp)
        capped = cap < speed
        speed = np.minimum(speed, cap)
        dt = np.diff(t)
        ramp = capped[1:] | capped[:-1]
        dt[ramp] = 2.0 * step[ramp] / np.maximum(speed[1:] + speed[:-1], 1e-12)[ramp]
        t = np.r_[0.0, np.cumsum(dt)]
        scale = np.where(ds > 1e-12, speed / np.maximum(ds, 1e-12), scale)
    return Profile(
        q,
        t,
        samples["x"],
        samples["y"],
        samples["theta"],
        direction * speed,
        scale * samples["dtheta_dq"],
        scale,
        s_max,
        k1,
        k2,
    )
