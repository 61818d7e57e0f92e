"""The continuous-time reference's ticks, compiled (numba): the same operations as the numpy loop of
:func:`swarmshape.world.sim.simulate` in reference mode, in the same order, on one robot and one edge at a time.

At 1 kHz the reference spends its time in numpy's per-call overhead on 9-element arrays (some 250 calls a
tick, 26 s for the paper's 60 s). The numpy loop stays the definition (``SimOptions(compiled=False)``) and
tests hold the two to 1e-9 of each other and of a stored run of the reference (tests/test_fast_reference.py).

Equal to 1e-9 means equal to the last bit: while the robots stand still in the warm-up, the orientation
estimate is ``arctan2`` of two numbers near zero, so one rounding apart grows to a different start. numpy
computes ``tanh``, ``tan`` and ``arctan2`` with its own vectorised code, which differs from the C library's
(numba's) in the last bit for a few percent of arguments; those three therefore stay numpy calls, on arrays of
the whole swarm, and the compiled stages do everything between them (``cos``, ``sin``, arithmetic: the same
bits). The simulator calls :func:`run_ticks` for spans of ticks with no fault or join in between; those it
applies itself, as before.

Parameters come in one float array, ``P`` (see :func:`params`), so that the compiled signature stays fixed.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from swarmshape.core.control import NOT_STARTED  # a global int: numba compiles it in as a constant
from swarmshape.scenario import Scenario

# indices into P
L_, D_, VMAX, PHIMAX, OMMAX, RHO, C, SETTLE, FLOOR, KCHK, KBAR = range(11)


def params(sc: Scenario) -> np.ndarray:
    vp, ep = sc.vehicle, sc.estimator
    return np.array([vp.wheelbase, vp.lookahead, vp.max_speed, vp.max_steering, vp.max_steering_rate, ep.rho, ep.c,
                     ep.settle_tol, ep.spread_floor, sc.kchk, *sc.kbar], dtype=float)


@njit(cache=True)
def _wrap_axis(a):
    w = np.mod(a + np.pi / 2, np.pi) - np.pi / 2
    return np.pi / 2 if w == -np.pi / 2 else w


@njit(cache=True)
def _edge_sum(ei, ej, xi, out):
    """IdealSwarmEstimator.edge_sum: the sum over the i-ends minus the sum over the j-ends, each in edge order."""
    n = len(out)
    a = np.zeros((n, 6))
    b = np.zeros((n, 6))
    for e in range(len(ei)):
        for c in range(6):
            a[ei[e], c] += xi[e, c]
            b[ej[e], c] += xi[e, c]
    for r in range(n):
        for c in range(6):
            out[r, c] = a[r, c] - b[r, c]


@njit(cache=True)
def _first_stages(q, xs, z, g):
    """core.consensus.estimates up to the orientation: z, g channels 0-3 (numpy's arctan2 comes next)."""
    for r in range(len(q)):
        z[r, 0], z[r, 1] = q[r, 0], q[r, 1]
        g[r, 0], g[r, 1] = q[r, 0] + xs[r, 0], q[r, 1] + xs[r, 1]
        d0, d1 = q[r, 0] - g[r, 0], q[r, 1] - g[r, 1]
        z[r, 2] = 2.0 * d0 * d1
        z[r, 3] = d0 ** 2 - d1 ** 2
        g[r, 2], g[r, 3] = z[r, 2] + xs[r, 2], z[r, 3] + xs[r, 3]


@njit(cache=True)
def begin(x, P, xi, ei, ej, q, xs, z, g):
    """vehicle.output, the edge sums and the first two stages."""
    L, D = P[L_], P[D_]
    for r in range(len(x)):
        X, Y, th, ph = x[r, 0], x[r, 1], x[r, 2], x[r, 3]
        q[r, 0] = X + L * np.cos(th) + D * np.cos(th + ph)
        q[r, 1] = Y + L * np.sin(th) + D * np.sin(th + ph)
    _edge_sum(ei, ej, xi, xs)
    _first_stages(q, xs, z, g)


@njit(cache=True)
def finish(q, xs, z, g, atan, ei, ej, k, targ):
    """The third stage from ``atan = arctan2(g[:, 2], g[:, 3])``, then the argument of each edge's tanh."""
    for r in range(len(q)):
        d0, d1 = q[r, 0] - g[r, 0], q[r, 1] - g[r, 1]
        th = 0.5 * atan[r]
        c, s = np.cos(th), np.sin(th)
        px = c * d0 + s * d1
        py = -s * d0 + c * d1
        z[r, 4], z[r, 5] = px * px, py * py
        g[r, 4], g[r, 5] = z[r, 4] + xs[r, 4], z[r, 5] + xs[r, 5]
    for e in range(len(ei)):
        for c in range(6):
            targ[e, c] = k * (g[ei[e], c] - g[ej[e], c])


@njit(cache=True)
def step_edges(xi, tv, rate, active, ei, ej, q, xs, z, g, more):
    """One sub-step of the edge states from ``tv = tanh(targ)``; with ``more``, the next sub-step's first stages."""
    for e in range(len(ei)):
        mask = 1.0 if active[e] else 0.0
        for c in range(6):
            xi[e, c] += -rate * tv[e, c] * mask
    if more:
        _edge_sum(ei, ej, xi, xs)
        _first_stages(q, xs, z, g)


@njit(cache=True)
def _disagreement(own, other):
    centre = max(abs(own[0] - other[0]), abs(own[1] - other[1]))
    scale = max(own[4] + own[5], 1.0)
    m = abs(own[2] - other[2])
    for c in range(3, 6):
        m = max(m, abs(own[c] - other[c]))
    return max(centre, m / scale)


@njit(cache=True)
def control(tick, dt, P, timeout_ticks, x, q, q_ref, g, atan, tanph, active, ei, ej, alive, start_k, edge_ticks,
            zeta, zeta_dot, est, u, moving, phi_next):
    """The estimator's disagreement, the start rule and robot_command for every robot (``tanph = tan(phi)``);
    ``phi_next`` gets the steering angles the RK4 stages need the tangent of. Returns whether any input saturated."""
    n, L, D, phimax = len(x), P[L_], P[D_], P[PHIMAX]
    t = tick * dt
    degree = np.zeros(n, np.int64)
    worst = np.zeros(n)
    for e in range(len(ei)):
        if active[e]:
            a, b = ei[e], ej[e]
            degree[a] += 1
            degree[b] += 1
            worst[a] = max(worst[a], _disagreement(g[a], g[b]))
            worst[b] = max(worst[b], _disagreement(g[b], g[a]))
    sat_any = False
    for r in range(n):
        if degree[r] == 0:
            worst[r] = np.inf
        gr, e_ = g[r], est[r]
        e_[0], e_[1], e_[2], e_[3], e_[4] = gr[0], gr[1], _wrap_axis(0.5 * atan[r]), gr[5], gr[4]
        deg_ok = worst[r] < np.inf if n > 1 else True
        edge_ticks[r] = edge_ticks[r] + 1 if alive[r] and deg_ok else 0
        settled = worst[r] <= P[SETTLE] or n == 1
        heard = start_k[r]  # in the reference, what a robot hears of the start is its own
        starts = alive[r] and t >= 0 and edge_ticks[r] > 0 and (
            settled or (heard < NOT_STARTED and edge_ticks[r] >= timeout_ticks))
        sk = tick if starts and start_k[r] == NOT_STARTED else start_k[r]
        start_k[r] = min(sk, heard) if sk != NOT_STARTED else sk
        mv = alive[r] and t >= 0 and start_k[r] < NOT_STARTED and deg_ok
        moving[r] = mv
        # control.robot_command: shape_rate_command, reference_velocity, tracking_input, saturate
        w0 = P[KBAR] * (zeta[0] - e_[0]) + zeta_dot[0]
        w1 = P[KBAR + 1] * (zeta[1] - e_[1]) + zeta_dot[1]
        w2 = P[KBAR + 2] * _wrap_axis(zeta[2] - e_[2]) + zeta_dot[2]
        w3 = P[KBAR + 3] * (zeta[3] - e_[3]) + zeta_dot[3]
        w4 = P[KBAR + 4] * (zeta[4] - e_[4]) + zeta_dot[4]
        s1 = max(e_[4], P[FLOOR])
        s2 = max(e_[3], P[FLOOR])
        c_, s_ = np.cos(e_[2]), np.sin(e_[2])
        d0, d1 = q[r, 0] - e_[0], q[r, 1] - e_[1]
        px = d0 * c_ + d1 * s_
        py = d0 * -s_ + d1 * c_
        k_theta = (s1 - s2) / (s1 + s2) * w2
        a2 = py * w3 / (2 * s2)
        a1 = px * w4 / (2 * s1)
        vr0 = w0 + k_theta * (py * c_ + px * -s_) + a2 * -s_ + a1 * c_
        vr1 = w1 + k_theta * (py * s_ + px * c_) + a2 * c_ + a1 * s_
        vb0 = vr0 + P[KCHK] * (q_ref[r, 0] - q[r, 0])
        vb1 = vr1 + P[KCHK] * (q_ref[r, 1] - q[r, 1])
        th, ph = x[r, 2], x[r, 3]
        tt = tanph[r] / L
        sn, cs, sn2, cs2 = np.sin(th), np.cos(th), np.sin(th + ph), np.cos(th + ph)
        m00, m01 = cs - (L * sn + D * sn2) * tt, -D * sn2
        m10, m11 = sn + (L * cs + D * cs2) * tt, D * cs2
        inv_det = np.cos(ph) / D
        u0 = m11 * inv_det * vb0 + -m01 * inv_det * vb1
        u1 = -m10 * inv_det * vb0 + m00 * inv_det * vb1
        v = min(max(u0, -P[VMAX]), P[VMAX])
        om = min(max(u1, -P[OMMAX]), P[OMMAX])
        om = min(max(om, (-phimax - ph) / dt), (phimax - ph) / dt)
        if mv:
            u[r, 0], u[r, 1] = v, om
            sat_any = sat_any or abs(v - u0) > 1e-12 or abs(om - u1) > 1e-12
            q_ref[r, 0] = q_ref[r, 0] + vr0 * dt
            q_ref[r, 1] = q_ref[r, 1] + vr1 * dt
        else:
            u[r, 0], u[r, 1] = 0.0, 0.0
            q_ref[r, 0], q_ref[r, 1] = q[r, 0], q[r, 1]
        # the RK4 stages' steering angles: phi, phi + dt/2 omega (twice: omega is held), phi + dt omega
        phi_next[0, r] = ph + 0.5 * dt * u[r, 1]
        phi_next[1, r] = ph + dt * u[r, 1]
    return sat_any


@njit(cache=True)
def integrate(x, u, dt, P, alive, tanph, tan_next):
    """core.vehicle.integrate (RK4 with u held) of every alive robot, from the tangents of its stages' steering."""
    L, phimax = P[L_], P[PHIMAX]
    for r in range(len(x)):
        if not alive[r]:
            continue
        v, om = u[r, 0], u[r, 1]
        k1x, k1y, k1t = v * np.cos(x[r, 2]), v * np.sin(x[r, 2]), v * tanph[r] / L
        th2 = x[r, 2] + 0.5 * dt * k1t
        k2x, k2y, k2t = v * np.cos(th2), v * np.sin(th2), v * tan_next[0, r] / L
        th3 = x[r, 2] + 0.5 * dt * k2t
        k3x, k3y, k3t = v * np.cos(th3), v * np.sin(th3), v * tan_next[0, r] / L
        th4 = x[r, 2] + dt * k3t
        k4x, k4y, k4t = v * np.cos(th4), v * np.sin(th4), v * tan_next[1, r] / L
        x[r, 0] = x[r, 0] + dt / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
        x[r, 1] = x[r, 1] + dt / 6.0 * (k1y + 2 * k2y + 2 * k3y + k4y)
        x[r, 2] = x[r, 2] + dt / 6.0 * (k1t + 2 * k2t + 2 * k3t + k4t)
        x[r, 3] = min(max(x[r, 3] + dt / 6.0 * (om + 2 * om + 2 * om + om), -phimax), phimax)


class ReferenceTicks:
    """The state the compiled stages work on in place, and the tick loop that strings them together with numpy's
    ``arctan2``, ``tanh`` and ``tan``."""

    def __init__(self, sc: Scenario, edges: np.ndarray, dt: float, substeps: int, timeout_ticks: int):
        n, E = len(sc.robots), len(edges)
        self.P, self.dt, self.substeps, self.timeout_ticks = params(sc), dt, substeps, timeout_ticks
        self.ei, self.ej = edges[:, 0].copy(), edges[:, 1].copy()
        h = dt / substeps
        self.rate = 2.0 * sc.estimator.rho * h  # consensus.step_rate and IdealSwarmEstimator's slope, for h
        self.k = (2.0 * sc.estimator.rho * sc.estimator.c * h) / self.rate
        self.q, self.xs, self.z, self.g, self.g_sub, self.z_sub = (np.empty((n, k)) for k in (2, 6, 6, 6, 6, 6))
        self.targ = np.empty((E, 6))
        self.est, self.u = np.empty((n, 5)), np.empty((n, 2))
        self.moving = np.zeros(n, dtype=bool)
        self.phi_next = np.empty((2, n))

    def run(self, tick0: int, tick1: int, x, q_ref, xi, active, alive, start_k, edge_ticks, zeta_all, zeta_dot_all,
            zeta_tick0: int, record, guard=None) -> int:
        """Ticks ``tick0 .. tick1 - 1``; ``guard(tick, self, q_ref_before)`` (the safety filter: it may change
        ``self.u`` and ``q_ref``), then ``record(tick, self)`` after each tick's command, before the vehicles move.
        Returns the ticks with a saturated input."""
        P, dt, ei, ej, q, xs, z, g, targ = self.P, self.dt, self.ei, self.ej, self.q, self.xs, self.z, self.g, self.targ
        saturated = 0
        for tick in range(tick0, tick1):
            begin(x, P, xi, ei, ej, q, xs, z, g)
            atan = np.arctan2(g[:, 2], g[:, 3])
            finish(q, xs, z, g, atan, ei, ej, self.k, targ)
            for s in range(self.substeps):
                more = s + 1 < self.substeps
                step_edges(xi, np.tanh(targ), self.rate, active, ei, ej, q, xs, self.z_sub, self.g_sub, more)
                if more:
                    gs = self.g_sub
                    finish(q, xs, self.z_sub, gs, np.arctan2(gs[:, 2], gs[:, 3]), ei, ej, self.k, targ)
            tanph = np.tan(x[:, 3])
            zi = tick - zeta_tick0
            q_ref_before = q_ref.copy() if guard is not None else None
            saturated += control(tick, dt, P, self.timeout_ticks, x, q, q_ref, g, atan, tanph, active, ei, ej, alive,
                                 start_k, edge_ticks, zeta_all[zi], zeta_dot_all[zi], self.est, self.u, self.moving,
                                 self.phi_next)
            if guard is not None and guard(tick, self, q_ref_before):  # the RK4 stages' steering of the new inputs
                self.phi_next[0] = x[:, 3] + 0.5 * dt * self.u[:, 1]
                self.phi_next[1] = x[:, 3] + dt * self.u[:, 1]
            record(tick, self)
            integrate(x, self.u, dt, P, alive, tanph, np.tan(self.phi_next))
        return saturated
