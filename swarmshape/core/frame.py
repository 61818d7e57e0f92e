"""The formation frame: coordinates in which a swarm that tracks its desired shape stands still.

Dynamic average consensus lags signals that change, by about their rate of change
over the consensus bandwidth, and the bandwidth shrinks with delay (the delay-safe
gain). A common motion of all robots costs nothing: each edge steps on the
difference of two estimates at the same tick, where a common term cancels. What
lags is the *differential* motion: robots at different places in a turning or
growing formation move at different velocities.

That motion is known in advance. When every robot tracks the minimum-norm
reference and the shape follows ``zeta``, each robot's offset ``d = q - mu`` moves
by the flow ``d' = B(t) d`` with

    B = k theta' R F R^T + R diag(s1' / (2 s1), s2' / (2 s2)) R^T,
    k = (s1 - s2) / (s1 + s2),  F = [[0, 1], [1, 0]],  R = R(theta),

from ``zeta`` and ``zetadot`` alone (``B`` is symmetric: the min-norm flow is a pure
strain, it never rotates the points rigidly). Every robot knows ``zeta`` and runs
tick ``k`` at mission time ``k dt``, so every robot can integrate the same
``T' = B T``, ``T = I`` until the swarm starts (the earliest start tick any robot
heard of, carried in the consensus messages), and feed the estimator
``y = T^-1 (q - mu_d)`` instead of ``q``: for a tracking swarm ``y`` is constant, and the consensus lags only what is
left, the tracking error. The estimate maps back exactly: averages and second
moments transform with the affine map (``mu = mu_d + T gamma_y``, ``C = T C_y T^T``).

``B`` is unchanged by ``theta -> theta + pi``, so the orientation's wrap never shows.
Until the swarm starts the frame holds still (``T = I``; its centre ``mu_d(t)`` moves with ``zeta``, a
common motion, which costs the consensus nothing).

**Anchors.** The nominal closed loop cannot know of what the missions do not say: a robot that fails or joins
changes the swarm's spreads, and the robots then move in the frame until the spreads re-converge, at the shape
gains' slow pace. A started robot whose estimate has drifted from the frame's nominal shape proposes an
:class:`Anchor`: "from tick ``k`` on, the frame is ``T`` and the nominal shape is my estimate". The anchor
travels in the consensus messages; every robot adopts the newest it hears, so the swarm ends up in one frame
again, and since the anchor carries ``T`` itself, a robot that joins late adopts the very frame of the others.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .shape import S1, S2, THETA, shape_error, stack_last, wrap_axis, wrap_axis_float

SPREAD_FLOOR = 1e-3  # m^2: the flow's spread terms divide by the desired spreads
FLOW_SPEED_SHARE = 0.5  # of the vehicles' top speed: the fastest nominal flow the frame follows


def _flow(th, th_dot, s1, s2, s1_dot, s2_dot, cos, sin):
    """The entries ``(b00, b11, b01)`` of ``B`` from the shape's orientation and (floored) spreads and their rates:
    plain arithmetic, so one definition serves arrays (``cos, sin`` numpy's) and one robot's floats (``math``'s,
    for the frame's tick-by-tick integration, where numpy's per-call cost on 2x2 matrices dominated)."""
    k = (s1 - s2) / (s1 + s2)
    g1, g2 = s1_dot / (2 * s1), s2_dot / (2 * s2)
    c2, s2t = cos(2 * th), sin(2 * th)
    # R F R^T = [[-sin 2th, cos 2th], [cos 2th, sin 2th]];  R diag(g1, g2) R^T in closed form
    mean, half = 0.5 * (g1 + g2), 0.5 * (g1 - g2)
    return -k * th_dot * s2t + mean + half * c2, k * th_dot * s2t + mean - half * c2, k * th_dot * c2 + half * s2t


def flow_matrix(zeta: np.ndarray, zeta_dot: np.ndarray) -> np.ndarray:
    """``B(t)`` of the minimum-norm flow for desired shapes ``zeta`` and rates ``zeta_dot`` (..., 5) -> (..., 2, 2)."""
    s1 = np.maximum(zeta[..., S1], SPREAD_FLOOR)
    s2 = np.maximum(zeta[..., S2], SPREAD_FLOOR)
    b00, b11, b01 = _flow(zeta[..., THETA], zeta_dot[..., THETA], s1, s2, zeta_dot[..., S1], zeta_dot[..., S2],
                          np.cos, np.sin)
    b = np.empty(np.shape(b00) + (2, 2))
    b[..., 0, 0], b[..., 1, 1] = b00, b11
    b[..., 0, 1] = b[..., 1, 0] = b01
    return b


class FormationFrame:
    """The frame at the ticks of one rate, integrated forward (RK4 at the tick rate) and cached: an agent asks tick
    by tick, one that starts late integrates the ticks it missed once.

    The flow is that of the *nominal* closed loop: the shape ``a_nom`` that an exact estimator and exact tracking
    would give, ``a_nom' = Kbar (zeta - a_nom) + zetadot`` from the initial shape ``a0``, so that the frame also
    follows the spreads while they converge. Any frame that all robots share is correct; the closer its flow is to
    the swarm's real motion, the less the consensus has to track. Deterministic: robots that hold the same
    missions, initial shape and gains compute the same matrices.
    """

    # Ticks integrated at a time: a slice every few ticks, not a burst. Every robot integrates the same ticks at the
    # same moment, and 256 at once (10-14 ms of CPU each) stalled all sixteen agents of a run on two cores for one
    # 300-450 ms tick, every 256 ticks. The numbers do not depend on it (each step's times are exact half-ticks).
    AHEAD = 16
    KEEP = 256  # ticks kept behind the one asked for; older ones are dropped

    def __init__(self, dt: float, a0: np.ndarray, kbar, origin: int = 0, T0: np.ndarray | None = None,
                 max_speed: float = math.inf):
        self.dt, self.kbar, self.origin = dt, np.asarray(kbar, dtype=float), max(int(origin), 0)
        self._kbar = self.kbar.tolist()
        self._flow_speed = FLOW_SPEED_SHARE * float(max_speed)
        self._a0 = np.asarray(a0, dtype=float).copy()
        self._T0 = np.eye(2) if T0 is None else np.asarray(T0, dtype=float).copy()
        self._restart()

    def _restart(self) -> None:
        self._first = 0  # steps since the origin of matrices[0]
        self.matrices = self._T0[None].copy()  # T at steps _first, _first + 1, ...
        self._nominal = self._a0[None].copy()  # a_nom at the same steps

    def matrix(self, tick: int, trajectory_at) -> np.ndarray:
        """``T`` at ``tick`` (``T0`` up to the origin: the tick the swarm started moving, or an anchor's tick);
        ``trajectory_at(t)`` is the trajectory in force at mission time ``t``. Memory stays bounded on a mission
        of any length: a tick older than the kept window is integrated again from the origin."""
        i = self._step(tick, trajectory_at)  # first: it may replace the arrays
        return self.matrices[i]

    def nominal(self, tick: int, trajectory_at) -> np.ndarray:
        """The nominal closed loop's shape ``a_nom`` at ``tick`` (the initial shape up to the origin)."""
        i = self._step(tick, trajectory_at)
        return self._nominal[i]

    def _step(self, tick: int, trajectory_at) -> int:
        """The index of ``tick`` in the kept window, integrating up to it first."""
        m = tick - self.origin
        if m <= 0:
            m = 0
        if m < self._first:
            self._restart()
        if m >= self._first + len(self.matrices):
            have = self._first + len(self.matrices) - 1
            T, a = self._integrate(have, max(m, have + self.AHEAD), trajectory_at)
            drop = max(0, m - self.KEEP - self._first)
            self.matrices = np.concatenate([self.matrices, T])[drop:]
            self._nominal = np.concatenate([self._nominal, a])[drop:]
            self._first += drop
        return m - self._first

    def forget_after(self, tick: int) -> None:
        """Drop what was integrated beyond ``tick`` (a mission that takes over there changes the flow)."""
        keep = max(int(tick) - self.origin, 0) + 1 - self._first
        if keep <= 0:
            self._restart()
        else:
            self.matrices, self._nominal = self.matrices[:keep], self._nominal[:keep]

    def _rates(self, zeta, zeta_dot, a, T):
        """``(a_nom', T')`` as tuples of floats (zeta, zeta_dot, a: 5; T: 2x2 row-major 4): one RK4 stage."""
        kb = self._kbar  # written out per entry (THETA = 2: wrapped): a loop cost more than the arithmetic
        a_dot = (kb[0] * (zeta[0] - a[0]) + zeta_dot[0], kb[1] * (zeta[1] - a[1]) + zeta_dot[1],
                 kb[2] * wrap_axis_float(zeta[2] - a[2]) + zeta_dot[2], kb[3] * (zeta[3] - a[3]) + zeta_dot[3],
                 kb[4] * (zeta[4] - a[4]) + zeta_dot[4])
        s1, s2 = max(a[S1], SPREAD_FLOOR), max(a[S2], SPREAD_FLOOR)
        b00, b11, b01 = _flow(a[THETA], a_dot[THETA], s1, s2, a_dot[S1], a_dot[S2], math.cos, math.sin)
        # The nominal loop knows no actuator limit. Where its flow would move a robot at the RMS radius
        # sqrt(s1 + s2) faster than a share of the top speed (far from the desired shape, e.g. robots that
        # rejoined far behind), following it compounded in T and the estimates ran away; the frame holds still
        # there instead (docs/network.md, "Where the frame holds still"). |B| is its spectral radius.
        if (abs(0.5 * (b00 + b11)) + math.hypot(0.5 * (b00 - b11), b01)) * math.sqrt(s1 + s2) > self._flow_speed:
            b00 = b11 = b01 = 0.0
        t00, t01, t10, t11 = T
        return a_dot, (b00 * t00 + b01 * t10, b00 * t01 + b01 * t11, b01 * t00 + b11 * t10, b01 * t01 + b11 * t11)

    def _integrate(self, have: int, upto: int, trajectory_at) -> tuple[np.ndarray, np.ndarray]:
        """``(T, a_nom)`` at ticks ``origin + have + 1 .. origin + upto``; zeta at ticks and midpoints, from the
        trajectory in force at the start of each step."""
        dt, n = self.dt, upto - have
        t = (self.origin + have + np.arange(2 * n + 1) / 2) * dt
        # per step: zeta at its start, midpoint and end, from the trajectory in force at its start
        zeta, zeta_dot = np.empty((n, 3, 5)), np.empty((n, 3, 5))
        first = 0
        while first < n:  # one vectorised evaluation per run of steps under one trajectory
            traj = trajectory_at(t[2 * first])
            last = first + 1
            while last < n and trajectory_at(t[2 * last]) is traj:
                last += 1
            z, zd = traj.evaluate(t[2 * first:2 * last + 1])
            steps = 2 * np.arange(last - first)[:, None] + np.arange(3)
            zeta[first:last], zeta_dot[first:last] = z[steps], zd[steps]
            first = last
        T_out, a_out = [], []
        T, a = self.matrices[-1].reshape(4).tolist(), self._nominal[-1].tolist()
        zeta, zeta_dot = zeta.tolist(), zeta_dot.tolist()
        h, h2, h6, rates = dt, 0.5 * dt, dt / 6.0, self._rates

        def ahead5(x, step, k):
            return x[0] + step * k[0], x[1] + step * k[1], x[2] + step * k[2], x[3] + step * k[3], x[4] + step * k[4]

        def ahead4(x, step, k):
            return x[0] + step * k[0], x[1] + step * k[1], x[2] + step * k[2], x[3] + step * k[3]

        def rk4(x, k1, k2, k3, k4, i):
            return x[i] + h6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i])

        for m in range(n):
            (z0, zh, z1), (d0, dh, d1) = zeta[m], zeta_dot[m]
            ka1, kt1 = rates(z0, d0, a, T)
            ka2, kt2 = rates(zh, dh, ahead5(a, h2, ka1), ahead4(T, h2, kt1))
            ka3, kt3 = rates(zh, dh, ahead5(a, h2, ka2), ahead4(T, h2, kt2))
            ka4, kt4 = rates(z1, d1, ahead5(a, h, ka3), ahead4(T, h, kt3))
            a = (rk4(a, ka1, ka2, ka3, ka4, 0), rk4(a, ka1, ka2, ka3, ka4, 1), rk4(a, ka1, ka2, ka3, ka4, 2),
                 rk4(a, ka1, ka2, ka3, ka4, 3), rk4(a, ka1, ka2, ka3, ka4, 4))
            T = (rk4(T, kt1, kt2, kt3, kt4, 0), rk4(T, kt1, kt2, kt3, kt4, 1), rk4(T, kt1, kt2, kt3, kt4, 2),
                 rk4(T, kt1, kt2, kt3, kt4, 3))
            T_out.append(T)
            a_out.append(a)
        return np.array(T_out).reshape(n, 2, 2), np.array(a_out)


@dataclass(frozen=True)
class Anchor:
    """From tick ``k`` on the frame is integrated from ``T`` with the nominal shape ``a`` (proposed by robot
    ``by``). Anchors are ordered by ``(k, by)``: every robot adopts the newest it hears."""

    k: int
    by: int
    T: tuple[float, float, float, float]  # row-major
    a: tuple[float, float, float, float, float]

    @property
    def key(self) -> tuple[int, int]:
        return (self.k, self.by)

    @classmethod
    def make(cls, k: int, by: int, T: np.ndarray, a: np.ndarray) -> Anchor:
        return cls(int(k), int(by), tuple(float(v) for v in np.ravel(T)), tuple(float(v) for v in a))

    def to_wire(self) -> list[float]:
        return [self.k, self.by, *self.T, *self.a]

    @classmethod
    def from_wire(cls, v: list) -> Anchor:
        return cls(int(v[0]), int(v[1]), tuple(float(x) for x in v[2:6]), tuple(float(x) for x in v[6:11]))


MAX_CONDITION = 1e3  # a frame more anisotropic than this is no frame a tracking swarm can reach
MAX_SPREAD = 1e8  # m^2


def anchor_problem(anchor: Anchor, k_msg: int) -> str | None:
    """Why a received anchor is implausible (None if it is not): from the future of its message (which the
    receiver bounds by its own tick), a singular or wildly anisotropic ``T``, or a shape with spreads outside
    ``(0, MAX_SPREAD]``. A neighbour may be a few ticks ahead of a late receiver, and so may its anchor: the
    receiver adopts it once it has reached that tick."""
    if not 0 <= anchor.k <= k_msg or anchor.by < 0:
        return f"anchor of tick {anchor.k} by {anchor.by} in a message of tick {k_msg}"
    T = np.reshape(anchor.T, (2, 2))
    sv = np.linalg.svd(T, compute_uv=False) if np.all(np.isfinite(T)) else np.zeros(2)
    if not (sv[-1] > 0 and sv[0] <= MAX_CONDITION * sv[-1] and sv[0] <= MAX_CONDITION):
        return "anchor frame singular or too anisotropic"
    spreads = np.array([anchor.a[S2], anchor.a[S1]])
    if not (np.all(np.isfinite(anchor.a)) and np.all((spreads > 0) & (spreads <= MAX_SPREAD))):
        return "anchor shape outside its bounds"
    return None


def anchor_age_limit(rate_hz: float, interval_ticks: int) -> int:
    """The oldest anchor a robot adopts, in ticks: adopting one integrates the frame over its age. Anchors that
    honest robots propose reach everyone within a few hops' delay; an old one is either a partitioned part of
    the swarm rejoining (the next anchor unifies the frames) or a peer's forgery."""
    return max(int(round(30.0 * rate_hz)), 4 * interval_ticks)


def anchor_due(estimate: np.ndarray, nominal: np.ndarray, tol: float) -> np.ndarray:
    """Whether a robot proposes an anchor, given its estimate and its frame's nominal shape (..., 5); the caller
    asks only for started robots whose estimate has settled and whose frame is at least the anchor interval old.
    True when the estimate's spreads differ from the nominal's by more than the fraction ``tol``, or its
    orientation by more than ``tol`` rad: those are what the frame's flow depends on, the centre does not enter
    it. An estimate with a spread <= 0 is no shape to anchor on."""
    estimate, nominal = np.asarray(estimate), np.asarray(nominal)
    nominal_s = np.maximum(nominal[..., [S2, S1]], SPREAD_FLOOR)
    off = np.max(np.abs(estimate[..., [S2, S1]] - nominal_s) / nominal_s, axis=-1)
    turn = np.abs(shape_error(estimate, nominal)[..., THETA])
    return np.all(estimate[..., [S2, S1]] > 0, axis=-1) & ((off > tol) | (turn > tol))


class FrameBook:
    """The frames a robot (or the simulator, for every robot) is in, by what anchors them: the swarm's start tick
    (``T = I``, the scenario's initial shape) or an :class:`Anchor`. Robots with the same anchor share one frame;
    a few recent frames are kept so that robots adopting a newer anchor one after the other cost one integration
    each, and memory stays bounded."""

    KEEP = 4

    def __init__(self, dt: float, a0: np.ndarray, kbar, max_speed: float = math.inf):
        self.dt, self.a0, self.kbar = dt, np.asarray(a0, dtype=float), np.asarray(kbar, dtype=float)
        self.max_speed = max_speed
        self._frames: OrderedDict[tuple, FormationFrame] = OrderedDict()

    def frame(self, start_k: int, anchor: Anchor | None) -> FormationFrame:
        key = ("start", int(start_k)) if anchor is None else ("anchor", *anchor.key)
        f = self._frames.get(key)
        if f is None:
            f = (FormationFrame(self.dt, self.a0, self.kbar, origin=start_k, max_speed=self.max_speed)
                 if anchor is None else
                 FormationFrame(self.dt, np.array(anchor.a), self.kbar, origin=anchor.k,
                                T0=np.reshape(anchor.T, (2, 2)), max_speed=self.max_speed))
            self._frames[key] = f
            while len(self._frames) > self.KEEP:
                self._frames.popitem(last=False)
        self._frames.move_to_end(key)
        return f

    def forget_after(self, tick: int) -> None:
        """A mission that takes over at ``tick`` changes the flow of every frame from there on."""
        for f in self._frames.values():
            f.forget_after(tick)


def to_frame(q: np.ndarray, T: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``y = T^-1 (q - mu_d)`` for points ``q`` (..., 2); ``T`` (2, 2) for all, or (..., 2, 2) one per point."""
    d = np.asarray(q, dtype=float) - centre
    a, b, c, e = T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1]  # T^-1 in closed form (2x2)
    det = a * e - b * c
    return stack_last((e * d[..., 0] - b * d[..., 1]) / det, (a * d[..., 1] - c * d[..., 0]) / det)


def shape_from_frame(gamma: np.ndarray, T: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The abstract shape ``(mu_x, mu_y, theta, s2, s1)`` from estimates ``gamma`` (..., 6) made in the frame.

    The second moments are read without any robot's own axis: channels 2 and 3 are ``2 sxy`` and ``sxx - syy``,
    and the sum of channels 4 and 5 is the trace ``sxx + syy`` whatever axis each robot projected on (``p_x^2 +
    p_y^2 = |d|^2``), so the covariance is an average of the robots' inputs and nothing else. (Reading ``s1, s2``
    from channels 4 and 5 alone, as the paper does, mixes variances along every robot's own axis estimate, which
    is ill-conditioned whenever the shape is nearly round.) The covariance then maps back with ``C = T C_y T^T``.

    The products are written out, not ``T @ C_y @ T^T``: the BLAS behind ``@`` fuses multiply-adds (an FMA, with
    its own rounding), which one robot's floats (core.scalar.shape_from_frame, an agent's) cannot repeat.
    """
    trace = gamma[..., 4] + gamma[..., 5]
    cxx, cyy, cxy = 0.5 * (trace + gamma[..., 3]), 0.5 * (trace - gamma[..., 3]), 0.5 * gamma[..., 2]
    a, b, c, e = T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1]
    m00, m01, m10, m11 = a * cxx + b * cxy, a * cxy + b * cyy, c * cxx + e * cxy, c * cxy + e * cyy  # T C_y
    sxx, sxy, syy = m00 * a + m01 * b, m00 * c + m01 * e, m10 * c + m11 * e  # (T C_y) T^T
    th = wrap_axis(0.5 * np.arctan2(2 * sxy, sxx - syy))
    cs, sn = np.cos(th), np.sin(th)
    s1 = cs * cs * sxx + 2 * cs * sn * sxy + sn * sn * syy
    s2 = sn * sn * sxx - 2 * cs * sn * sxy + cs * cs * syy
    return stack_last(a * gamma[..., 0] + b * gamma[..., 1] + centre[..., 0],
                      c * gamma[..., 0] + e * gamma[..., 1] + centre[..., 1], th, s2, s1)
