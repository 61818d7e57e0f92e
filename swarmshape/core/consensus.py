"""Three-stage edge-based dynamic average consensus of the shape (docs/method.md section 4).

Robot ``i`` feeds six signals ``z_i`` and estimates their swarm averages as
``gamma_i = z_i + sum_j xi_ij``. Stage 1 averages the points (the centre),
stage 2 the second moments about robot i's own centre estimate (the
orientation), stage 3 the variances along robot i's own axis estimate (the
spreads). The edge states change by ``xi_ij' = -2 rho tanh(c (gamma_i -
gamma_j))``; with ``xi_ij = -xi_ji`` the sum of the estimates equals the sum of
the inputs at every instant (the invariant).

Discrete time. A step of length ``dt`` changes an edge by
``-A tanh((kappa / A) (gamma_i - gamma_j))`` with ``A = 2 rho dt`` (the paper's
largest rate per step, kept) and ``kappa`` the step's slope at zero. The
paper's own slope is ``2 rho c dt``; whenever that is too steep for stability
the slope is capped at a Metropolis-Hastings weight ``beta / (1 + max(d_i,
d_j))``, which needs only the two ends' degrees. Since ``tanh(x)/x <= 1``
every edge's effective gain lies in ``[0, kappa]``, so the weighted Laplacian
``W`` of one step has eigenvalues in ``[0, 2 beta d/(1+d)] < [0, 2 beta)``.
Over a network a robot steps with what it heard one tick ago, ``x(k+1) = x(k)
- W x(k-1)``, which is stable exactly when the eigenvalues of ``W`` are in
``[0, 1)``: ``beta <= 0.5`` is stable by construction at any rate and any
degree. (Measured on the paper's scenario at 50 Hz: 0.7 still converges, 0.8
diverges.) At the limit the fastest modes ring (a root of modulus
``sqrt(lambda)`` per tick, up to 0.89 on a grid), and on large swarms at 20 Hz
that ringing reaches the controller: the default ``beta = 0.4`` keeps a margin
(docs/network.md, the gain rule).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .shape import stack_last, wrap_axis

N_CHANNELS = 6
FRAMES = ("formation", "world")


@dataclass(frozen=True)
class EstimatorParams:
    rho: float = 79.0
    c: float = 2.0
    beta: float = 0.4  # Metropolis cap on the per-step slope: 0.5 is the limit at one tick of delay (docs/network.md)
    settle_tol: float = 0.05  # see disagreement(): m for the centre, fraction of the spread for the rest
    spread_floor: float = 0.05  # m^2, the smallest s1, s2 the controller divides by
    frame: str = "formation"  # inputs in the formation frame (core.frame) or as they are ("world")
    anchor_interval_s: float = 2.0  # the least time between anchors of the formation frame (0: never anchor)
    anchor_tol: float = 0.02  # estimate vs the frame's nominal shape: spreads (fraction) or orientation (rad)

    def __post_init__(self) -> None:
        if not self.rho > 0 or not self.c > 0:
            raise ValueError("estimator.rho and estimator.c must be > 0")
        if not 0 < self.beta <= 1:
            raise ValueError(f"estimator.beta must be in (0, 1], got {self.beta}")
        if not self.settle_tol > 0 or not self.spread_floor > 0:
            raise ValueError("estimator.settle_tol and estimator.spread_floor must be > 0")
        if not self.anchor_interval_s >= 0 or not self.anchor_tol > 0:
            raise ValueError("estimator.anchor_interval_s must be >= 0 and estimator.anchor_tol > 0")
        if self.frame not in FRAMES:
            raise ValueError(f"estimator.frame must be one of {FRAMES}, got {self.frame!r}")


def step_rate(params: EstimatorParams, dt: float) -> float:
    """``A = 2 rho dt``: the largest change of one edge in one step."""
    return 2.0 * params.rho * dt


def delay_safe_beta(beta: float, lag) -> np.ndarray:
    """The Metropolis cap for a neighbour sample ``lag`` ticks old (>= 1).

    ``x(k+1) = x(k) - W x(k-d)`` is stable when the eigenvalues of ``W`` stay below
    ``2 sin(pi / (2 (2d + 1)))``: 1 for d = 1 (so beta = 0.5), 0.62 for d = 2, 0.45 for d = 3.
    Capping ``beta`` at half of that keeps a slow or delayed link stable too: that is the estimator's own
    stability limit. The closed loop adds a path the bound does not see (the controller moves the robots, and so
    the estimator's inputs, within the loop delay), and on long delays it needs a margin: the cap is scaled by
    :func:`closed_loop_margin`, 1 on a fast link, 0.7 on a slow one.
    """
    d = np.maximum(np.asarray(lag, dtype=float), 1.0)
    return np.minimum(beta, closed_loop_margin(d) * np.sin(np.pi / (2.0 * (2.0 * d + 1.0))))


def closed_loop_margin(d) -> np.ndarray:
    """The fraction of the estimator's delay limit the closed loop uses at loop delay ``d`` ticks (>= 1).

    Measured on the paper's scenario (docs/network.md): with the full limit the swarm is stable to 100 ms of
    delay but diverges after the robot failure at 150-250 ms; at 0.7 of it, it holds at 200 and 250 ms and
    estimates better at 100 ms, while on a fast link (d = 1) 0.7 would cost accuracy (estimator error 0.026 ->
    0.044 m) for nothing. So the margin goes smoothly from 1 at d = 1 to 0.7 for long delays.
    """
    return 0.7 + 0.3 * np.exp(-(np.asarray(d, dtype=float) - 1.0) / 4.0)


def step_slope(params: EstimatorParams, dt: float, deg_i, deg_j, lag=1) -> np.ndarray:
    """Slope at zero of one step: the paper's ``2 rho c dt``, capped by the (delay-safe) Metropolis weight."""
    paper = 2.0 * params.rho * params.c * dt
    metropolis = delay_safe_beta(params.beta, lag) / (1.0 + np.maximum(deg_i, deg_j))
    return np.minimum(paper, metropolis)


def paper_substeps(params: EstimatorParams, dt: float, lambda_max: float, margin: float = 1.0) -> int:
    """Sub-steps so that the paper's law stepped explicitly has ``2 rho c h lambda_max <= margin``."""
    return max(1, int(np.ceil(2.0 * params.rho * params.c * dt * lambda_max / margin)))


def edge_increment(gamma_i: np.ndarray, gamma_j: np.ndarray, rate, slope) -> np.ndarray:
    """Change of ``xi_ij`` in one step; antisymmetric in (i, j) by construction."""
    rate, slope = (np.asarray(v, dtype=float) for v in (rate, slope))
    rate, slope = (v[..., None] if v.ndim else v for v in (rate, slope))  # per edge -> per channel
    return -rate * np.tanh((slope / rate) * (gamma_i - gamma_j))


def estimates(q: np.ndarray, xi_sum: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The three stages for points ``q`` (..., 2) and edge sums ``xi_sum`` (..., 6).

    Returns ``(z, gamma)``, each (..., 6). Stage 2 uses the centre estimate of
    stage 1 and stage 3 the orientation estimate of stage 2, both the robot's own.
    """
    z = np.empty(q.shape[:-1] + (N_CHANNELS,))
    gamma = np.empty_like(z)
    z[..., 0:2] = q
    gamma[..., 0:2] = q + xi_sum[..., 0:2]
    d = q - gamma[..., 0:2]
    z[..., 2] = 2.0 * d[..., 0] * d[..., 1]
    z[..., 3] = d[..., 0] ** 2 - d[..., 1] ** 2
    gamma[..., 2:4] = z[..., 2:4] + xi_sum[..., 2:4]
    th = 0.5 * np.arctan2(gamma[..., 2], gamma[..., 3])
    c, s = np.cos(th), np.sin(th)
    px = c * d[..., 0] + s * d[..., 1]
    py = -s * d[..., 0] + c * d[..., 1]
    z[..., 4] = px * px
    z[..., 5] = py * py
    gamma[..., 4:6] = z[..., 4:6] + xi_sum[..., 4:6]
    return z, gamma


def shape_estimate(gamma: np.ndarray) -> np.ndarray:
    """``abar = (mu_x, mu_y, theta, s2, s1)`` from a robot's six estimates (unfloored)."""
    th = wrap_axis(0.5 * np.arctan2(gamma[..., 2], gamma[..., 3]))
    return stack_last(gamma[..., 0], gamma[..., 1], th, gamma[..., 5], gamma[..., 4])


class EdgeScatter:
    """Sums per-edge rows onto robots, ``out[r] = sum of rows of edges whose given end is r``.

    A matrix product with the (dense for small swarms, sparse for large) end-indicator
    matrix; ``np.add.at`` costs far more per call, and this runs several times a tick.
    """

    def __init__(self, n: int, ends: np.ndarray):
        ends = np.asarray(ends, dtype=int)
        if n <= 64:
            self._m = np.zeros((n, len(ends)))
            self._m[ends, np.arange(len(ends))] = 1.0
        else:
            from scipy.sparse import csr_matrix

            self._m = csr_matrix((np.ones(len(ends)), (ends, np.arange(len(ends)))), shape=(n, len(ends)))

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        return np.asarray(self._m @ rows)


def disagreement(own: np.ndarray, other: np.ndarray) -> np.ndarray:
    """How far two robots' estimates differ, in units the settle tolerance is given in.

    Centre channels in metres; the four moment channels relative to the spread
    ``s1 + s2`` (own estimate, at least 1 m^2), so one tolerance means the same at
    start-up (spread 0) and on the road (spread 25 m^2). Shape (...,).
    """
    centre = np.max(np.abs(own[..., :2] - other[..., :2]), axis=-1)
    scale = np.maximum(own[..., 4] + own[..., 5], 1.0)
    moments = np.max(np.abs(own[..., 2:] - other[..., 2:]), axis=-1) / scale
    return np.maximum(centre, moments)


def laplacian_lambda_max(n: int, edges: np.ndarray) -> float:
    """Largest eigenvalue of the unweighted graph Laplacian (for the reference's sub-step count)."""
    if len(edges) == 0:
        return 0.0
    Lap = np.zeros((n, n))
    i, j = edges[:, 0], edges[:, 1]
    np.add.at(Lap, (i, j), -1.0)
    np.add.at(Lap, (j, i), -1.0)
    np.add.at(Lap, (i, i), 1.0)
    np.add.at(Lap, (j, j), 1.0)
    if n > 400:  # Gershgorin bound: cheap and safe for large swarms
        return float(2 * np.max(np.diag(Lap)))
    return float(np.max(np.linalg.eigvalsh(Lap)))
