"""The consensus estimator over a lossy network: one robot's side, and all robots at once.

SPEC.md section 5: if both ends of an edge step their own copy from what each
last heard, a lost or late packet makes ``xi_ij + xi_ji`` drift and the estimate
carries a bias forever. Here each edge state has **one owner**, the end with the
smaller id; it alone integrates ``xi_ij`` and sends the value with every
message; the other end uses ``xi_ji = -xi_ij`` as last received. The invariant
``sum gamma = sum z`` is then exact whenever the latest message got through,
and a loss only delays the mirror by the ticks missed: bounded, never
accumulated.

A late message is handled the same way: the owner counts, in its own estimate,
the edge state it sent ``lag`` ticks ago, the value the other end holds now.
Every message echoes, per neighbour heard, the tick of that neighbour's message
it holds, so the owner measures the delay *towards* the other end (links are
not symmetric: a TCP stream stalls one way while the other flows). ``lag`` is
the smallest such forward age over the last ``age_window`` ticks (one tick on
a fast link, one plus the delay on a slow one; a lost message does not raise
the minimum). When the latest echo shows the other end stuck on an older
message (a stall, more than one tick beyond ``lag``), the owner counts that
older value, the one the other end holds until the stall ends, and stops
stepping the edge: a step that neither end's estimate shows would only wind
the edge up and land on the other end all at once when the stall ends. Both
ends then use the same value at the same tick: a constant delay costs the
invariant nothing, a stall only the few steps taken before it was noticed (and
those only until the echo comes back), and losses a residue of a tick or two.

One tick ``k`` of robot ``i``:
1. decide which edges are active: a neighbour heard within ``timeout`` ticks
   whose own latest message lists ``i`` as heard (a two-way check, so both ends
   agree an edge exists; a robot that joins, or a link that comes back, starts
   that edge at zero);
2. ``gamma_i(k) = stages(q_i, sum of active edge states)``;
3. for each owned active edge with a neighbour sample ``gamma_j(k')`` not used
   yet, step the edge with the time-paired difference ``gamma_i(k') -
   gamma_j(k')`` (a consistent snapshot: moving robots do not bias it);
4. send ``gamma_i(k)``, the degree, the owned edge states and, per neighbour heard, the tick of its
   message this tick used (the heard list, and the owner's echo).

:class:`RobotEstimator` is what an agent process runs; :class:`SwarmEstimator`
is the same protocol vectorised over every edge for the in-process simulator,
with the radio deciding which directed messages arrive. Both are pure: no
clocks, no sockets; ticks are integers.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .consensus import (
    N_CHANNELS,
    EdgeScatter,
    EstimatorParams,
    disagreement,
    edge_increment,
    estimates,
    step_rate,
    step_slope,
)

HISTORY_TICKS = 64  # own estimates and sent edge states kept; older neighbour samples are not used
AGE_WINDOW = 25  # fewest ticks over which the smallest forward age estimates a link's delay
STALL_SLACK = 1  # ticks an echo may lag beyond the link's delay (one lost message) before it counts as a stall
NEVER = -(1 << 62)  # "no tick yet": ticks are mission time / dt and are negative during warm-up
_NO_AGE = 1 << 30  # an empty slot of the vectorised age window


def age_window(timeout_ticks: int) -> int:
    """Ticks of forward ages kept: longer than a neighbour timeout, so that a stall ends (the edge times out)
    before its growing ages become the link's delay estimate."""
    return max(AGE_WINDOW, 2 * timeout_ticks)


def loop_delay(age_back, age_out):
    """Ticks from an edge update to its first effect on the next update, minus one, for a neighbour
    sample ``age_back`` ticks old on a link whose other end holds our value ``age_out`` ticks old: the
    update shows in both ends' estimates ``age_out`` ticks later (the owner counts the lagged value
    too), and comes back another ``age_back`` ticks later. 1 on a fast link."""
    return np.maximum(age_back, 1) + np.maximum(age_out, 1) - 1


@dataclass
class _Link:
    owned: bool
    xi: np.ndarray = field(default_factory=lambda: np.zeros(N_CHANNELS))  # owner's xi_(min,max)
    heard_tick: int = NEVER  # own tick that first uses the latest message
    k: int = NEVER  # the neighbour's tick of that message
    gamma: np.ndarray = field(default_factory=lambda: np.zeros(N_CHANNELS))
    degree: int = 0
    hears_me: bool = False
    used_k: int = NEVER
    active: bool = False
    since: int = NEVER  # tick the edge became active
    sent: deque = field(default_factory=deque)  # owned: (tick, value sent) of the recent ticks, oldest first
    echo_k: int = NEVER  # owned: the other end's tick of its latest message ...
    echo_m: int = NEVER  # ... and the tick of our message it held then
    ages: deque = field(default_factory=deque)  # owned: forward age of the latest echo, one per tick
    in_use: np.ndarray = field(default_factory=lambda: np.zeros(N_CHANNELS))  # xi_ij in this tick's gamma

    def reset(self) -> None:
        self.xi = np.zeros(N_CHANNELS)
        self.in_use = np.zeros(N_CHANNELS)
        self.used_k = NEVER
        self.active = False
        self.sent.clear()
        self.ages.clear()
        self.echo_k = self.echo_m = NEVER

    def forward_lag(self) -> int:
        """Owned edge: ticks from our message to its use at the other end (>= 1), over the age window."""
        return max(1, min(self.ages)) if self.ages else 1

    def stalled(self) -> bool:
        """Owned edge: the latest echo shows the other end stuck on an older value of ours (not stepped then)."""
        return self.echo_k != NEVER and self.echo_k - self.echo_m > self.forward_lag() + STALL_SLACK

    def value_mirrored(self, tick: int) -> np.ndarray:
        """Owned edge: the value the other end uses now: the latest sent ``lag`` ticks ago, or during a stall
        the older one its latest echo says it holds (a value older than the history: the current one)."""
        m = tick - self.forward_lag()
        if self.stalled():
            m = min(m, self.echo_m)
        if m < self.since:
            return np.zeros(N_CHANNELS)
        # the latest value sent by tick m: a tick this robot skipped (a late loop) sent nothing
        for sent_tick, value in reversed(self.sent):
            if sent_tick <= m:
                return value
        return self.xi


@dataclass
class EstimatorOutput:
    z: np.ndarray
    gamma: np.ndarray
    disagreement: float  # largest time-paired consensus.disagreement over active edges (inf if none)
    degree: int
    message: dict  # the consensus message body (protocol kind "consensus" minus v, t, seq, id)


class RobotEstimator:
    """Robot ``rid``'s side of the edge protocol, for an agent process."""

    def __init__(self, rid: int, neighbours, params: EstimatorParams, dt: float, timeout_ticks: int):
        if timeout_ticks < 1:
            raise ValueError("timeout_ticks must be >= 1")
        self.rid = rid
        self.params = params
        self.dt = dt
        self.timeout_ticks = timeout_ticks
        window = age_window(timeout_ticks)
        self.links: dict[int, _Link] = {j: _Link(owned=rid < j, ages=deque(maxlen=window))
                                        for j in neighbours if j != rid}
        self._history: dict[int, np.ndarray] = {}
        self._tick = 0

    def receive(self, j: int, k: int, gamma, degree: int, edges: dict, peers: dict) -> bool:
        """Take a validated consensus message of neighbour ``j`` (``peers``: robot id -> tick of its message
        ``j`` held); False if ``j`` is not a neighbour or the message is not newer than the last."""
        link = self.links.get(j)
        if link is None or k <= link.k:
            return False  # not a neighbour, or an old/duplicate sample
        link.heard_tick = self._tick + 1  # the tick that will first use it
        link.k = k
        link.gamma = np.asarray(gamma, dtype=float)
        link.degree = int(degree)
        link.hears_me = self.rid in peers
        if link.owned and link.hears_me:
            link.echo_k, link.echo_m = k, int(peers[self.rid])
        if not link.owned:
            xi = edges.get(self.rid)
            link.xi = np.zeros(N_CHANNELS) if xi is None else np.asarray(xi, dtype=float)
        return True

    def forget(self, j: int) -> None:
        """Drop the edge to ``j`` now (its liveliness token vanished or the link was cut)."""
        link = self.links.get(j)
        if link is not None:
            link.reset()
            link.heard_tick = NEVER
            link.k = NEVER
            link.hears_me = False

    def _heard(self, link: _Link, tick: int) -> bool:
        return link.heard_tick != NEVER and tick - link.heard_tick <= self.timeout_ticks

    def step(self, tick: int, q) -> EstimatorOutput:
        self._tick = tick
        for link in self.links.values():
            active = self._heard(link, tick) and link.hears_me
            if link.active and not active:
                link.reset()
            if active and not link.active:
                link.since = tick
            link.active = active
        active = [(j, link) for j, link in self.links.items() if link.active]
        xi_sum = np.zeros(N_CHANNELS)
        for _, link in active:
            if link.owned:
                if link.echo_k != NEVER:
                    link.ages.append(link.echo_k - link.echo_m)
                link.in_use = link.value_mirrored(tick)
            else:
                link.in_use = -link.xi
            xi_sum += link.in_use
        z, gamma = estimates(np.asarray(q, dtype=float), xi_sum)
        self._history[tick] = gamma  # ticks in order (dicts keep it); skipped ticks have no entry
        while (oldest := next(iter(self._history))) <= tick - HISTORY_TICKS:
            del self._history[oldest]
        degree = len(active)
        rate = step_rate(self.params, self.dt)
        worst = np.inf if not active else 0.0
        for _, link in active:
            own = self._history.get(link.k)
            if own is None:
                continue
            worst = max(worst, float(disagreement(own, link.gamma)))
            if link.owned and link.k > link.used_k and not link.stalled():
                slope = step_slope(self.params, self.dt, degree, link.degree,
                                   lag=loop_delay(tick - link.k, link.forward_lag()))
                link.xi = link.xi + edge_increment(own, link.gamma, rate, slope)
                link.used_k = link.k
        for _, link in active:
            if link.owned:
                link.sent.append((tick, link.xi))
                while link.sent[0][0] <= tick - HISTORY_TICKS:
                    link.sent.popleft()
        message = {
            "k": tick,
            "gamma": gamma.tolist(),
            "degree": degree,
            "edges": {j: link.xi.tolist() for j, link in active if link.owned},
            "peers": {j: link.k for j, link in self.links.items() if self._heard(link, tick)},
        }
        return EstimatorOutput(z, gamma, worst, degree, message)

    def edge_states(self) -> dict[int, np.ndarray]:
        """``xi_ij`` as this robot used it in its latest estimate, per active neighbour."""
        return {j: link.in_use for j, link in self.links.items() if link.active}


class SwarmEstimator:
    """The same protocol for all robots at once, vectorised over edges (the simulator's estimator).

    Edges are given as index pairs ``(i, j)`` with ``i < j`` into the robot arrays; ``i`` owns the
    edge. Direction 0 carries messages ``i -> j``, direction 1 ``j -> i``. The caller decides with
    :meth:`deliver` which directed messages of this tick arrive (the radio model).
    """

    def __init__(self, n: int, edges: np.ndarray, params: EstimatorParams, dt: float, timeout_ticks: int):
        edges = np.asarray(edges, dtype=int).reshape(-1, 2)
        if np.any(edges[:, 0] >= edges[:, 1]):
            raise ValueError("SwarmEstimator edges must be (i, j) with i < j")
        self.n, self.edges, self.params, self.dt = n, edges, params, dt
        self.timeout_ticks = timeout_ticks
        E = len(edges)
        self.xi = np.zeros((E, N_CHANNELS))  # owner's value
        self.mirror = np.zeros((E, N_CHANNELS))  # non-owner's copy
        self.heard_tick = np.full((E, 2), NEVER)
        self.rx_k = np.full((E, 2), NEVER)
        self.rx_gamma = np.zeros((E, 2, N_CHANNELS))
        self.rx_degree = np.zeros((E, 2), dtype=int)
        self.rx_hears = np.zeros((E, 2), dtype=bool)
        self.used_k = np.full(E, NEVER)
        self.active = np.zeros((E, 2), dtype=bool)  # [:, 0] at the owner, [:, 1] at the other end
        self.history = np.zeros((HISTORY_TICKS, n, N_CHANNELS))
        self.history_tick = np.full(HISTORY_TICKS, NEVER)
        self._sent: dict | None = None
        self._in_flight: list[tuple[int, dict, np.ndarray]] = []  # (release tick, what was sent, arrived)
        self.sent_xi = np.zeros((HISTORY_TICKS, E, N_CHANNELS))  # owner: the edge value sent at each tick
        self.sent_tick = np.full(HISTORY_TICKS, NEVER)
        self.echo_k = np.full(E, NEVER)  # owner: the other end's tick of its latest echo ...
        self.echo_m = np.full(E, NEVER)  # ... and the tick of the owner's message it held then
        self.ages = np.full((age_window(timeout_ticks), E), _NO_AGE)  # owner: forward age of the latest echo
        self.since = np.full(E, NEVER)  # owner: tick the edge became active
        self.in_use = np.zeros((E, N_CHANNELS))  # owner: xi_ij in this tick's gamma
        self._at_i, self._at_j = EdgeScatter(n, edges[:, 0]), EdgeScatter(n, edges[:, 1])

    def step(self, tick: int, q: np.ndarray) -> EstimatorOutput:
        while self._in_flight and self._in_flight[0][0] <= tick:
            at, sent, arrived = self._in_flight.pop(0)
            self._apply(sent, arrived, at)
        i, j = self.edges[:, 0], self.edges[:, 1]
        heard = (self.heard_tick != NEVER) & (tick - self.heard_tick <= self.timeout_ticks)  # [:,0]: j heard i
        # the owner i listens on direction 1, the other end j on direction 0
        active = np.stack([heard[:, 1] & self.rx_hears[:, 1], heard[:, 0] & self.rx_hears[:, 0]], axis=1)
        lost_owner = self.active[:, 0] & ~active[:, 0]
        self.xi[lost_owner] = 0.0
        self.used_k[lost_owner] = NEVER
        self.ages[:, lost_owner] = _NO_AGE
        self.echo_k[lost_owner] = self.echo_m[lost_owner] = NEVER
        self.since[active[:, 0] & ~self.active[:, 0]] = tick
        self.mirror[self.active[:, 1] & ~active[:, 1]] = 0.0
        self.active = active
        # owner: count the value the other end holds now, the one sent `lag` ticks ago (or, in a stall, the
        # older one the latest echo shows)
        echoed = self.echo_k != NEVER
        self.ages[tick % len(self.ages)] = np.where(active[:, 0] & echoed, self.echo_k - self.echo_m, _NO_AGE)
        lag = self.ages.min(axis=0)
        lag = np.where(lag == _NO_AGE, 1, np.maximum(lag, 1))
        m = tick - lag
        stalled = echoed & (self.echo_k - self.echo_m > lag + STALL_SLACK)
        m = np.where(stalled, np.minimum(m, self.echo_m), m)
        slot_m = m % HISTORY_TICKS
        in_hist = self.sent_tick[slot_m] == m
        self.in_use = np.where(in_hist[:, None], self.sent_xi[slot_m, np.arange(len(m))], self.xi)
        self.in_use[m < self.since] = 0.0
        z, gamma = estimates(q, self.edge_sum())
        slot = tick % HISTORY_TICKS
        self.history[slot] = gamma
        self.history_tick[slot] = tick
        degree = np.bincount(i[active[:, 0]], minlength=self.n) + np.bincount(j[active[:, 1]], minlength=self.n)

        # time-paired own estimates for each active end that has a usable sample
        worst = np.zeros(self.n)
        for end, (me, d) in enumerate(((i, 1), (j, 0))):
            k_rx = self.rx_k[:, d]
            usable = active[:, end] & (k_rx != NEVER) & (self.history_tick[k_rx % HISTORY_TICKS] == k_rx)
            own = self.history[k_rx % HISTORY_TICKS, me]
            diff = disagreement(own, self.rx_gamma[:, d])
            np.maximum.at(worst, me[usable], diff[usable])
            if end == 0:
                upd = usable & (k_rx > self.used_k) & ~stalled
                slope = step_slope(self.params, self.dt, degree[i[upd]], self.rx_degree[upd, 1],
                                   lag=loop_delay(tick - k_rx[upd], lag[upd]))
                self.xi[upd] += edge_increment(own[upd], self.rx_gamma[upd, 1], step_rate(self.params, self.dt),
                                               slope)
                self.used_k[upd] = k_rx[upd]
        worst[degree == 0] = np.inf
        self.sent_xi[slot] = self.xi * active[:, :1]
        self.sent_tick[slot] = tick
        # what each end would send this tick: gamma, degree, owned states, whom it hears
        self._sent = {"tick": tick, "gamma": gamma.copy(), "degree": degree, "xi": self.xi.copy(),
                      "hears": heard.copy(), "held": self.rx_k.copy()}
        return EstimatorOutput(z, gamma, worst, int(degree.sum()), {})

    def deliver(self, arrived: np.ndarray, delay_ticks: int = 0) -> None:
        """This tick's messages that arrive, ``arrived`` (E, 2) by direction, ``delay_ticks`` after the
        next tick (0: in time for it, as on a fast link)."""
        if self._sent is None:
            return
        if delay_ticks <= 0:
            self._apply(self._sent, arrived, self._sent["tick"] + 1)
        else:
            self._in_flight.append((self._sent["tick"] + 1 + delay_ticks, self._sent, arrived.copy()))

    def _apply(self, sent: dict, arrived: np.ndarray, at_tick: int) -> None:
        i, j = self.edges[:, 0], self.edges[:, 1]
        for d, sender in enumerate((i, j)):
            a = arrived[:, d]
            self.heard_tick[a, d] = at_tick
            self.rx_k[a, d] = sent["tick"]
            self.rx_gamma[a, d] = sent["gamma"][sender[a]]
            self.rx_degree[a, d] = sent["degree"][sender[a]]
            # the sender lists the receiver if it heard the receiver (on the opposite direction)
            self.rx_hears[a, d] = sent["hears"][a, 1 - d]
        self.mirror[arrived[:, 0]] = sent["xi"][arrived[:, 0]]
        # the other end's echo: the tick of the owner's message it held when it sent this one
        echo = arrived[:, 1] & sent["hears"][:, 0]
        self.echo_k[echo] = sent["tick"]
        self.echo_m[echo] = sent["held"][echo, 0]

    def held_ticks(self) -> np.ndarray:
        """(E, 2): the tick of the latest message each end holds of the other ([:, 0] i's at j, [:, 1] j's at i)."""
        return self.rx_k

    def edge_sum(self) -> np.ndarray:
        """Per robot, the sum of edge states it uses now (xi_ij, with its sign)."""
        return (self._at_i(self.in_use * self.active[:, :1]) - self._at_j(self.mirror * self.active[:, 1:]))


class IdealSwarmEstimator:
    """The paper's estimator on a perfect network: synchronous, ``xi_ji = -xi_ij`` held exactly.

    This is the continuous-time reference. The paper's gains are integrated with
    ``substeps`` explicit sub-steps per call so that the linearised step stays well inside
    the stability bound (see :func:`swarmshape.core.consensus.paper_substeps`).
    """

    def __init__(self, n: int, edges: np.ndarray, params: EstimatorParams, dt: float, substeps: int):
        self.n, self.edges, self.params = n, np.asarray(edges, dtype=int).reshape(-1, 2), params
        self.h = dt / substeps
        self.substeps = substeps
        self.xi = np.zeros((len(self.edges), N_CHANNELS))  # zero on every inactive edge
        self.active = np.zeros(len(self.edges), dtype=bool)
        self._scatter = EdgeScatter(n, self.edges[:, 0]), EdgeScatter(n, self.edges[:, 1])
        self._mask = np.zeros((len(self.edges), 1))
        self._live = self.edges[:0]
        self._degree = np.zeros(n, dtype=int)

    def set_active(self, active: np.ndarray) -> None:
        """Edges that exist now; an edge that goes loses its state at both ends, one that comes starts at 0."""
        if np.array_equal(active, self.active):
            return
        self.xi[self.active & ~active] = 0.0
        self.active = active.copy()
        self._mask = active[:, None].astype(float)
        self._live = self.edges[active]
        self._degree = np.bincount(self._live[:, 0], minlength=self.n) + np.bincount(self._live[:, 1],
                                                                                     minlength=self.n)

    def edge_sum(self) -> np.ndarray:
        return self._scatter[0](self.xi) - self._scatter[1](self.xi)

    def step(self, tick: int, q: np.ndarray) -> EstimatorOutput:
        i, j = self.edges[:, 0], self.edges[:, 1]
        rate = step_rate(self.params, self.h)
        slope = 2.0 * self.params.rho * self.params.c * self.h  # the paper's law, exactly
        z, gamma = estimates(q, self.edge_sum())
        out_gamma = gamma
        for s in range(self.substeps):
            if s:
                _, gamma = estimates(q, self.edge_sum())
            self.xi += edge_increment(gamma[i], gamma[j], rate, slope) * self._mask
        li, lj = self._live[:, 0], self._live[:, 1]
        worst = np.zeros(self.n)
        np.maximum.at(worst, li, disagreement(out_gamma[li], out_gamma[lj]))
        np.maximum.at(worst, lj, disagreement(out_gamma[lj], out_gamma[li]))
        worst[self._degree == 0] = np.inf
        return EstimatorOutput(z, out_gamma, worst, int(self._degree.sum()), {})
