"""Car-like robot (rear-wheel drive): kinematics, virtual-point output, tracking law.

State ``x = (X, Y, theta, phi)`` (rear axle, heading, steering angle), input
``u = (v, omega)`` (forward speed, steering rate). Every function takes arrays
whose last axis is the state or input, so one robot and a whole swarm use the
same code (docs/method.md section 1); an agent's tick runs their twins in plain
floats (core.scalar).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .shape import stack_last


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and actuator limits of one robot; every robot of a swarm shares them."""

    wheelbase: float = 0.2  # L (m); the paper gives none; 0.2 is this project's default
    lookahead: float = 0.05  # D (m), the virtual point ahead of the front axle
    max_speed: float = 5.0  # |v| (m/s)
    max_steering: float = 1.2  # |phi| (rad); must stay below pi/2 where Delta is singular
    max_steering_rate: float = 5.0  # |omega| (rad/s)
    radius: float = 0.3  # m: the disc around the virtual point that holds the whole vehicle (core.safety)

    def __post_init__(self) -> None:
        if not self.wheelbase > 0:
            raise ValueError(f"vehicle.wheelbase_m must be > 0, got {self.wheelbase}")
        if self.lookahead == 0:
            raise ValueError("vehicle.lookahead_m must be non-zero (the decoupling matrix is singular at D = 0)")
        if not 0 < self.max_steering < np.pi / 2:
            raise ValueError(f"vehicle.max_steering_rad must be in (0, pi/2), got {self.max_steering}")
        if not self.radius > 0:
            raise ValueError(f"vehicle.radius_m must be > 0, got {self.radius}")
        if not self.max_speed > 0 or not self.max_steering_rate > 0:
            raise ValueError("vehicle.max_speed_mps and vehicle.max_steering_rate_radps must be > 0")


def state_derivative(x: np.ndarray, u: np.ndarray, params: VehicleParams) -> np.ndarray:
    """``xdot = g(x) u`` of docs/method.md section 1."""
    th, ph = x[..., 2], x[..., 3]
    v, om = u[..., 0], u[..., 1]
    return stack_last(v * np.cos(th), v * np.sin(th), v * np.tan(ph) / params.wheelbase, om)


def integrate(x: np.ndarray, u: np.ndarray, dt: float, params: VehicleParams) -> np.ndarray:
    """One RK4 step with ``u`` held constant (a zero-order hold, as a fixed-rate controller applies)."""
    k1 = state_derivative(x, u, params)
    k2 = state_derivative(x + 0.5 * dt * k1, u, params)
    k3 = state_derivative(x + 0.5 * dt * k2, u, params)
    k4 = state_derivative(x + dt * k3, u, params)
    out = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    # the steering actuator cannot pass its stop, whatever the rate said
    out[..., 3] = np.clip(out[..., 3], -params.max_steering, params.max_steering)
    return out


def output(x: np.ndarray, params: VehicleParams) -> np.ndarray:
    """Virtual point ``q = P_v`` at distance ``D`` ahead of the front axle along the wheel."""
    X, Y, th, ph = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    L, D = params.wheelbase, params.lookahead
    return stack_last(X + L * np.cos(th) + D * np.cos(th + ph), Y + L * np.sin(th) + D * np.sin(th + ph))


def rear_axle_from_output(q: np.ndarray, heading: np.ndarray, steering: np.ndarray,
                          params: VehicleParams) -> np.ndarray:
    """Inverse of :func:`output` for known heading and steering (places a robot by its virtual point)."""
    L, D = params.wheelbase, params.lookahead
    return np.stack([q[..., 0] - L * np.cos(heading) - D * np.cos(heading + steering),
                     q[..., 1] - L * np.sin(heading) - D * np.sin(heading + steering)], axis=-1)


def decoupling_matrix(x: np.ndarray, params: VehicleParams) -> np.ndarray:
    """``Delta(x)`` with ``qdot = Delta u``; shape (..., 2, 2)."""
    th, ph = x[..., 2], x[..., 3]
    L, D = params.wheelbase, params.lookahead
    t = np.tan(ph) / L
    s, c, s2, c2 = np.sin(th), np.cos(th), np.sin(th + ph), np.cos(th + ph)
    M = np.empty(np.shape(th) + (2, 2))
    M[..., 0, 0], M[..., 0, 1] = c - (L * s + D * s2) * t, -D * s2
    M[..., 1, 0], M[..., 1, 1] = s + (L * c + D * c2) * t, D * c2
    return M


def decoupling_inverse(x: np.ndarray, params: VehicleParams) -> np.ndarray:
    """Closed-form ``Delta^-1``, using ``det Delta = D / cos(phi)``."""
    M = decoupling_matrix(x, params)
    inv_det = np.cos(x[..., 3]) / params.lookahead
    out = np.empty_like(M)
    out[..., 0, 0] = M[..., 1, 1] * inv_det
    out[..., 0, 1] = -M[..., 0, 1] * inv_det
    out[..., 1, 0] = -M[..., 1, 0] * inv_det
    out[..., 1, 1] = M[..., 0, 0] * inv_det
    return out


def tracking_input(x: np.ndarray, q_ref: np.ndarray, qdot_ref: np.ndarray, gain: float,
                   params: VehicleParams, q: np.ndarray | None = None) -> np.ndarray:
    """Input-output linearising law ``u = Delta^-1 (qdot_d + Kchk (q_d - q))`` (unsaturated);
    ``q`` is ``output(x)`` when the caller has it already."""
    vbar = qdot_ref + gain * (q_ref - (output(x, params) if q is None else q))
    return np.einsum("...ij,...j->...i", decoupling_inverse(x, params), vbar)


def saturate(u: np.ndarray, x: np.ndarray, dt: float, params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Clip ``u`` to the actuator limits; returns (u, saturated flag per robot).

    The steering rate is also limited so that one step of length ``dt`` cannot carry
    ``phi`` past ``max_steering`` (the decoupling matrix is singular at pi/2).
    """
    v = np.clip(u[..., 0], -params.max_speed, params.max_speed)
    om = np.clip(u[..., 1], -params.max_steering_rate, params.max_steering_rate)
    ph = x[..., 3]
    om = np.clip(om, (-params.max_steering - ph) / dt, (params.max_steering - ph) / dt)
    out = stack_last(v, om)
    flag = np.any(np.abs(out - u) > 1e-12, axis=-1)
    return out, flag
