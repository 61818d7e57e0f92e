"""Swarm controller: from the shape error to each robot's reference velocity (docs/method.md section 3).

``w = Kbar (zeta - abar) + zetadot`` is the rate the shape should move at; each
robot takes its block of the minimum-norm solution ``pinv(J) w`` of
``J v = w``, where ``J`` is the Jacobian of ``Phi``. Because the Gram matrix
``J J^T`` is diagonal and depends on the shape alone, that block needs only the
robot's own point and its own shape estimate.
"""

from __future__ import annotations

import numpy as np

from .shape import MU_X, MU_Y, S1, S2, THETA, shape_error, stack_last
from .vehicle import VehicleParams, output, saturate, tracking_input


def shape_rate_command(zeta: np.ndarray, zeta_dot: np.ndarray, estimate: np.ndarray,
                       gain: np.ndarray) -> np.ndarray:
    """``w = Kbar (zeta - abar) + zetadot`` with the orientation error wrapped modulo pi."""
    return np.asarray(gain) * shape_error(zeta, estimate) + zeta_dot


def reference_velocity(q: np.ndarray, estimate: np.ndarray, w: np.ndarray, spread_floor: float) -> np.ndarray:
    """Robot ``i``'s block of ``pinv(J) w`` from its point ``q`` (..., 2) and its estimate (..., 5).

    ``s1, s2`` are floored at ``spread_floor`` (> 0) so a zero start-up spread never divides by
    zero; the orientation term carries ``(s1 - s2)``, so it vanishes as the shape turns circular.
    """
    if not spread_floor > 0:
        raise ValueError("spread_floor must be > 0")
    th = estimate[..., THETA]
    s1 = np.maximum(estimate[..., S1], spread_floor)
    s2 = np.maximum(estimate[..., S2], spread_floor)
    c, s = np.cos(th), np.sin(th)
    e1 = stack_last(c, s)
    e2 = stack_last(-s, c)
    d = q - estimate[..., [MU_X, MU_Y]]
    px = np.sum(d * e1, axis=-1)
    py = np.sum(d * e2, axis=-1)
    k_theta = (s1 - s2) / (s1 + s2) * w[..., THETA]
    return (w[..., [MU_X, MU_Y]]
            + k_theta[..., None] * (py[..., None] * e1 + px[..., None] * e2)
            + (py * w[..., S2] / (2 * s2))[..., None] * e2
            + (px * w[..., S1] / (2 * s1))[..., None] * e1)


def may_start(t, settled, neighbour_started, edge_ticks, patience_ticks: int) -> np.ndarray:
    """Whether a robot that has not started yet starts now (it then stays started).

    The mission has started, the robot has had a live edge for ``edge_ticks`` ticks, and either its estimate has
    settled (disagreement with every neighbour under the tolerance) or a neighbour it hears has started and its own
    edges have been up for ``patience_ticks``. The second way out is what keeps a robot from being locked out: a
    robot whose neighbours move can wait for ever for a disagreement that only its own standing still keeps up
    (its input runs away from the formation's), while the swarm is stationary before anyone starts, so there the
    estimates do settle. Since the graph is connected, once one robot starts every robot starts within a few
    ticks per hop. Works on scalars and arrays (the simulator); an agent runs core.scalar.may_start.
    """
    edges_up = np.asarray(edge_ticks) > 0
    waited = np.asarray(edge_ticks) >= patience_ticks
    return (np.asarray(t) >= 0) & edges_up & (np.asarray(settled) | (np.asarray(neighbour_started) & waited))


NOT_STARTED = 1 << 62  # "the swarm has not started", as a start tick (every real tick is smaller)


def swarm_start(start_k, starts_now, heard_start, tick: int):
    """The tick the swarm started, as a robot knows it: its own start tick, or the earliest one a neighbour's message
    said, once it has started itself. Every robot of a connected swarm ends up with the first robot's start tick,
    which anchors the formation frame (core.frame) for all of them alike. Scalars or arrays."""
    start_k = np.where(starts_now & (np.asarray(start_k) == NOT_STARTED), tick, start_k)
    return np.where(start_k != NOT_STARTED, np.minimum(start_k, heard_start), start_k)


MOTION_MODES = ("warmup", "stale_state", "vehicle_fault", "settling", "isolated", "tracking")
_MODE_LABELS = np.array(MOTION_MODES)
OPERATOR_STOPPED = "stopped"  # a robot the operator stopped (swarm stop): above every mode of motion_mode


def motion_mode(t, fresh, vehicle_ok, started, has_edges) -> np.ndarray:
    """Why a robot may not move, as a label per robot ("tracking" when it may): docs/method.md.

    The mission has started, its vehicle state is fresh, its vehicle is healthy, it has started (see
    :func:`may_start`), and it has a live edge; the first of these that fails names the mode. Works on scalars
    and arrays (the simulator); an agent runs core.scalar.motion_mode.
    """
    code = np.where(np.asarray(has_edges), 5, 4)  # np.select on strings cost ~100 us a call: a chain of wheres
    for i, ok in ((3, started), (2, vehicle_ok), (1, fresh)):
        code = np.where(np.asarray(ok), code, i)
    return _MODE_LABELS[np.where(np.asarray(t) < 0, 0, code)]


def robot_command(x: np.ndarray, q_ref: np.ndarray, estimate: np.ndarray, zeta: np.ndarray, zeta_dot: np.ndarray,
                  moving: np.ndarray, kbar, kchk: float, spread_floor: float, params: VehicleParams,
                  dt: float, q: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One control tick of one robot or many: swarm controller, then tracking controller.

    Returns ``(u, q_ref_next, v_ref, saturated)``. A robot that is not ``moving`` (warm-up,
    unsettled estimate, no neighbours, stale inputs) is commanded to stand still and its
    reference is reset to its own point, so it starts from ``q_d = q`` when it may move.
    ``q`` is ``output(x)`` when the caller has it already.
    """
    q = output(x, params) if q is None else q
    w = shape_rate_command(zeta, zeta_dot, estimate, kbar)
    v_ref = reference_velocity(q, estimate, w, spread_floor)
    u_raw = tracking_input(x, q_ref, v_ref, kchk, params, q)
    u, saturated = saturate(u_raw, x, dt, params)
    moving = np.asarray(moving, dtype=bool)
    u = np.where(moving[..., None], u, 0.0)
    v_ref = np.where(moving[..., None], v_ref, 0.0)
    q_ref_next = np.where(moving[..., None], q_ref + v_ref * dt, q)
    return u, q_ref_next, v_ref, saturated & moving
