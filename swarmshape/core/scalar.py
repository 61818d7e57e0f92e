"""One robot's tick in plain floats: the scalar twins of the vectorised core, for an agent process.

An agent runs the core for one robot, on arrays of 2 to 12 numbers, where numpy's cost per call is the whole
cost; the simulator runs the same functions over N robots, where numpy pays. So the per-robot path has its own
functions here, each the twin of a vectorised one (named alike: ``scalar.estimates`` is
:func:`swarmshape.core.consensus.estimates` for one robot), on floats and tuples.

Each twin does the same float operations in the same order as its vectorised function, so that an agent equals
the simulator to the last bit (tests/test_agent_controller.py, tests/test_lockstep.py), and property tests hold
every pair equal over random inputs (tests/test_scalar.py). ``+ - * /``, ``sqrt``, ``%``, ``sin`` and ``cos``
of ``math`` give numpy's bits; ``tanh``, ``tan`` and ``arctan2`` do not (numpy has its own vectorised code for
them, different in the last bit for a few percent of arguments), so those three are numpy's ufuncs called on
floats (:func:`tan`, :func:`atan2`; the estimator's tanh, one call a tick for all its edges): a microsecond each,
a handful per tick.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .control import MOTION_MODES, NOT_STARTED
from .frame import SPREAD_FLOOR
from .shape import MU_X, MU_Y, S1, S2, THETA
from .shape import wrap_axis_float as wrap_axis
from .vehicle import VehicleParams

Vec = tuple[float, ...]
Point = tuple[float, float]
Matrix = tuple[float, float, float, float]  # 2x2, row-major

IDENTITY: Matrix = (1.0, 0.0, 0.0, 1.0)


def tan(v: float) -> float:
    return float(np.tan(v))


def atan2(y: float, x: float) -> float:
    return float(np.arctan2(y, x))


# core.consensus

def estimates(q: Point, xi_sum: Vec) -> tuple[Vec, Vec]:
    """:func:`~swarmshape.core.consensus.estimates` of one robot: ``(z, gamma)``."""
    g0, g1 = q[0] + xi_sum[0], q[1] + xi_sum[1]
    d0, d1 = q[0] - g0, q[1] - g1
    z2, z3 = 2.0 * d0 * d1, d0 * d0 - d1 * d1
    g2, g3 = z2 + xi_sum[2], z3 + xi_sum[3]
    th = 0.5 * atan2(g2, g3)
    c, s = math.cos(th), math.sin(th)
    px = c * d0 + s * d1
    py = -s * d0 + c * d1
    z4, z5 = px * px, py * py
    return (q[0], q[1], z2, z3, z4, z5), (g0, g1, g2, g3, z4 + xi_sum[4], z5 + xi_sum[5])


def disagreement(own: Vec, other: Vec) -> float:
    """:func:`~swarmshape.core.consensus.disagreement` of two estimates."""
    centre = max(abs(own[0] - other[0]), abs(own[1] - other[1]))
    scale = max(own[4] + own[5], 1.0)
    moments = max(abs(own[2] - other[2]), abs(own[3] - other[3]), abs(own[4] - other[4]),
                  abs(own[5] - other[5])) / scale
    return max(centre, moments)


# core.frame

def to_frame(q: Point, T: Matrix, centre: Point) -> Point:
    """:func:`~swarmshape.core.frame.to_frame` of one point."""
    d0, d1 = q[0] - centre[0], q[1] - centre[1]
    a, b, c, e = T
    det = a * e - b * c
    return (e * d0 - b * d1) / det, (a * d1 - c * d0) / det


def shape_from_frame(gamma: Vec, T: Matrix, centre: Point) -> Vec:
    """:func:`~swarmshape.core.frame.shape_from_frame` of one robot's estimates."""
    trace = gamma[4] + gamma[5]
    cxx, cyy, cxy = 0.5 * (trace + gamma[3]), 0.5 * (trace - gamma[3]), 0.5 * gamma[2]
    a, b, c, e = T
    # T C_y, then (T C_y) T^T
    m00, m01, m10, m11 = a * cxx + b * cxy, a * cxy + b * cyy, c * cxx + e * cxy, c * cxy + e * cyy
    sxx, sxy, syy = m00 * a + m01 * b, m00 * c + m01 * e, m10 * c + m11 * e
    th = wrap_axis(0.5 * atan2(2 * sxy, sxx - syy))
    cs, sn = math.cos(th), math.sin(th)
    s1 = cs * cs * sxx + 2 * cs * sn * sxy + sn * sn * syy
    s2 = sn * sn * sxx - 2 * cs * sn * sxy + cs * cs * syy
    return (a * gamma[0] + b * gamma[1] + centre[0], c * gamma[0] + e * gamma[1] + centre[1], th, s2, s1)


def anchor_due(estimate: Vec, nominal: Vec, tol: float) -> bool:
    """:func:`~swarmshape.core.frame.anchor_due` of one robot."""
    n2, n1 = max(nominal[S2], SPREAD_FLOOR), max(nominal[S1], SPREAD_FLOOR)
    off = max(abs(estimate[S2] - n2) / n2, abs(estimate[S1] - n1) / n1)
    turn = abs(wrap_axis(estimate[THETA] - nominal[THETA]))
    return estimate[S2] > 0 and estimate[S1] > 0 and (off > tol or turn > tol)


# core.vehicle

def output(x: Sequence[float], vp: VehicleParams) -> Point:
    """:func:`~swarmshape.core.vehicle.output` of one vehicle state."""
    X, Y, th, ph = x[0], x[1], x[2], x[3]
    L, D = vp.wheelbase, vp.lookahead
    return X + L * math.cos(th) + D * math.cos(th + ph), Y + L * math.sin(th) + D * math.sin(th + ph)


def tracking_input(x: Sequence[float], q_ref: Point, qdot_ref: Point, gain: float, vp: VehicleParams,
                   q: Point) -> Point:
    """:func:`~swarmshape.core.vehicle.tracking_input` of one vehicle (``Delta^-1`` as decoupling_inverse)."""
    vb0, vb1 = qdot_ref[0] + gain * (q_ref[0] - q[0]), qdot_ref[1] + gain * (q_ref[1] - q[1])
    th, ph = x[2], x[3]
    L, D = vp.wheelbase, vp.lookahead
    t = tan(ph) / L
    s, c, s2, c2 = math.sin(th), math.cos(th), math.sin(th + ph), math.cos(th + ph)
    m00, m01, m10, m11 = c - (L * s + D * s2) * t, -D * s2, s + (L * c + D * c2) * t, D * c2
    inv_det = math.cos(ph) / D
    i00, i01, i10, i11 = m11 * inv_det, -m01 * inv_det, -m10 * inv_det, m00 * inv_det
    return i00 * vb0 + i01 * vb1, i10 * vb0 + i11 * vb1


def saturate(u: Point, x: Sequence[float], dt: float, vp: VehicleParams) -> tuple[Point, bool]:
    """:func:`~swarmshape.core.vehicle.saturate` of one command."""
    v = min(max(u[0], -vp.max_speed), vp.max_speed)
    om = min(max(u[1], -vp.max_steering_rate), vp.max_steering_rate)
    ph = x[3]
    om = min(max(om, (-vp.max_steering - ph) / dt), (vp.max_steering - ph) / dt)
    return (v, om), abs(v - u[0]) > 1e-12 or abs(om - u[1]) > 1e-12


def integrate(x: Sequence[float], u: Point, dt: float, vp: VehicleParams) -> tuple[float, float, float, float]:
    """:func:`~swarmshape.core.vehicle.integrate` of one vehicle: one RK4 step on ``u`` held, the steering clipped
    at its stop."""
    v, om, L = u[0], u[1], vp.wheelbase

    def derivative(th: float, ph: float) -> tuple[float, float, float, float]:
        return v * math.cos(th), v * math.sin(th), v * tan(ph) / L, om

    h = 0.5 * dt
    k1 = derivative(x[2], x[3])
    k2 = derivative(x[2] + h * k1[2], x[3] + h * k1[3])
    k3 = derivative(x[2] + h * k2[2], x[3] + h * k2[3])
    k4 = derivative(x[2] + dt * k3[2], x[3] + dt * k3[3])
    w = dt / 6.0
    out = [x[i] + w * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) for i in range(4)]
    return out[0], out[1], out[2], min(max(out[3], -vp.max_steering), vp.max_steering)


# core.control

def shape_rate_command(zeta: Vec, zeta_dot: Vec, estimate: Vec, gain: Vec) -> Vec:
    """:func:`~swarmshape.core.control.shape_rate_command` of one robot."""
    z, zd, e, g = zeta, zeta_dot, estimate, gain  # written out per entry: a loop cost more than the arithmetic
    return (g[MU_X] * (z[MU_X] - e[MU_X]) + zd[MU_X], g[MU_Y] * (z[MU_Y] - e[MU_Y]) + zd[MU_Y],
            g[THETA] * wrap_axis(z[THETA] - e[THETA]) + zd[THETA], g[S2] * (z[S2] - e[S2]) + zd[S2],
            g[S1] * (z[S1] - e[S1]) + zd[S1])


def reference_velocity(q: Point, estimate: Vec, w: Vec, spread_floor: float) -> Point:
    """:func:`~swarmshape.core.control.reference_velocity` of one robot."""
    if not spread_floor > 0:
        raise ValueError("spread_floor must be > 0")
    th = estimate[THETA]
    s1, s2 = max(estimate[S1], spread_floor), max(estimate[S2], spread_floor)
    c, s = math.cos(th), math.sin(th)
    d0, d1 = q[0] - estimate[MU_X], q[1] - estimate[MU_Y]
    px, py = d0 * c + d1 * s, d0 * -s + d1 * c
    k_theta = (s1 - s2) / (s1 + s2) * w[THETA]
    a2, a1 = py * w[S2] / (2 * s2), px * w[S1] / (2 * s1)
    return (w[MU_X] + k_theta * (py * c + px * -s) + a2 * -s + a1 * c,
            w[MU_Y] + k_theta * (py * s + px * c) + a2 * c + a1 * s)


def may_start(t: float, settled: bool, neighbour_started: bool, edge_ticks: int, patience_ticks: int) -> bool:
    """:func:`~swarmshape.core.control.may_start` of one robot."""
    return t >= 0 and edge_ticks > 0 and (settled or (neighbour_started and edge_ticks >= patience_ticks))


def swarm_start(start_k: int, starts_now: bool, heard_start: int, tick: int) -> int:
    """:func:`~swarmshape.core.control.swarm_start` of one robot."""
    if starts_now and start_k == NOT_STARTED:
        start_k = tick
    return min(start_k, heard_start) if start_k != NOT_STARTED else start_k


def motion_mode(t: float, fresh: bool, vehicle_ok: bool, started: bool, has_edges: bool) -> str:
    """:func:`~swarmshape.core.control.motion_mode` of one robot."""
    warmup, stale_state, vehicle_fault, settling, isolated, tracking = MOTION_MODES
    if t < 0:
        return warmup
    if not fresh:
        return stale_state
    if not vehicle_ok:
        return vehicle_fault
    if not started:
        return settling
    return tracking if has_edges else isolated


def robot_command(x: Sequence[float], q_ref: Point, estimate: Vec, zeta: Vec, zeta_dot: Vec, moving: bool,
                  kbar: Vec, kchk: float, spread_floor: float, vp: VehicleParams, dt: float,
                  q: Point) -> tuple[Point, Point, Point, bool]:
    """:func:`~swarmshape.core.control.robot_command` of one robot: ``(u, q_ref_next, v_ref, saturated)``."""
    w = shape_rate_command(zeta, zeta_dot, estimate, kbar)
    v_ref = reference_velocity(q, estimate, w, spread_floor)
    u, saturated = saturate(tracking_input(x, q_ref, v_ref, kchk, vp, q), x, dt, vp)
    if not moving:
        return (0.0, 0.0), q, (0.0, 0.0), False
    return u, (q_ref[0] + v_ref[0] * dt, q_ref[1] + v_ref[1] * dt), v_ref, saturated
