"""The consensus estimator over a lossy network: one implementation for an agent and for the simulator.

docs/method.md section 6: if both ends of an edge step their own copy from what each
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
the smallest such forward age over the last ``age_window`` ticks the robot ran
(one tick on a fast link, one plus the delay on a slow one; a lost message does
not raise the minimum). When the latest echo shows the other end stuck on an older
message (a stall, more than one tick beyond ``lag``), the owner counts that
older value, the one the other end holds until the stall ends, and stops
stepping the edge: a step that neither end's estimate shows would only wind
the edge up and land on the other end all at once when the stall ends. Both
ends then use the same value at the same tick: a constant delay costs the
invariant nothing, a stall only the few steps taken before it was noticed (and
those only until the echo comes back), and losses a residue of a tick or two.
Messages that overtake each other (delays that differ per message) are taken
newest first: a message not newer than the one held is dropped, so what an end
holds is the newest that arrived, whatever the order, and reordering costs a
residue bounded by how far the edge moved over the delays.

One tick ``k`` of robot ``i``:
1. decide which edges are active: a neighbour heard within ``timeout`` ticks
   whose own latest message lists ``i`` as heard (a two-way check, so both ends
   agree an edge exists; a robot that joins, or a link that comes back, starts
   that edge at zero). Heard counts from the tick after the one its latest
   message was sent at, not from when that message came: when a robot falls
   silent both ends hold messages of the same tick from each other, and one
   that came a tick late does not keep its end of the edge a tick longer;
2. ``gamma_i(k) = stages(q_i, sum of active edge states)``;
3. for each owned active edge with a neighbour sample ``gamma_j(k')`` not used
   yet, step the edge with the time-paired difference ``gamma_i(k') -
   gamma_j(k')`` (a consistent snapshot: moving robots do not bias it);
4. send ``gamma_i(k)``, the degree, the owned edge states and, per neighbour heard, the tick of its
   message this tick used (the heard list, and the owner's echo).

The protocol is defined in :class:`EdgeEnds`, vectorised over *edge
ends*: one row per (robot, neighbour) pair, its state the latest message taken
from that neighbour and, at the owner, the edge state, the values it sent over
the last ``HISTORY_TICKS`` ticks (a tick the robot skipped sent nothing: the
latest value sent by then) and its forward ages; per robot, its estimates of
those ticks. What one end knows of the other comes only through the message
fields: gamma, degree, the owner's edge state, the heard list and its ticks.

- :class:`RobotEstimator`, what an agent process runs, holds the rows of its
  own edges and fills them from decoded zenoh messages (:meth:`~RobotEstimator.receive`);
  its step returns the wire message. It is EdgeEnds of one robot in plain floats
  (core.scalar): on a handful of rows numpy's per-call cost was the whole cost of
  an agent's tick. The same rows, the same operations in the same order: it gives
  the simulator's bits, and tests/test_scalar.py holds the two together.
- :class:`SwarmEstimator`, the in-process simulator's, holds all ``2 E`` rows
  and fills them from the radio's decisions (:meth:`~SwarmEstimator.deliver`:
  which directed messages arrive, and how many ticks late, one delay per message).

Both are pure: no clocks, no sockets; ticks are integers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import scalar
from .consensus import (
    N_CHANNELS,
    EdgeScatter,
    EstimatorParams,
    delay_safe_beta,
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
class EstimatorOutput:
    z: np.ndarray | tuple[float, ...]  # per robot (..., 6); one robot's tuple from a RobotEstimator
    gamma: np.ndarray | tuple[float, ...]
    disagreement: float  # largest time-paired consensus.disagreement over active edges (inf if none)
    degree: int
    message: dict  # the consensus message body (protocol kind "consensus" minus v, t, seq, id)
    live: list[int] = field(default_factory=list)  # one robot's neighbours with an active edge, in their order


@dataclass(slots=True)
class Tick:
    """One tick of an :class:`EdgeEnds`: per robot its estimates, and the consensus message each then sends, as
    arrays (a row's fields are what its robot says about that neighbour)."""

    tick: int
    z: np.ndarray  # (robots, 6)
    gamma: np.ndarray  # (robots, 6), sent
    disagreement: np.ndarray  # (robots,) largest time-paired disagreement over active edges (inf if none)
    degree: np.ndarray  # (robots,) active edges, sent
    xi: np.ndarray  # (owning rows, 6) the owner's edge state, sent (0 on an inactive edge: not sent)
    heard: np.ndarray  # (rows,) the neighbour was heard within the timeout: listed in the peers ...
    held: np.ndarray  # (rows,) ... with the tick of its latest message held (the echo)


class EdgeEnds:
    """The edge protocol over a set of edge ends: one row per (robot, neighbour) pair of the robots held.

    An agent holds the rows of its own edges (one robot), the simulator all ``2 E`` rows (every robot).
    ``robot[r]`` is the index into ``ids`` of row ``r``'s robot and ``other[r]`` the id of its neighbour;
    the row owns its edge when the robot's id is the smaller. Owning rows come first (``[:n_owned]``) so that
    what only an owner keeps (its edge state, the values it sent, its delay estimate) is kept for those only.

    A row knows of the other end only the latest message it took (:meth:`receive`): from it come the mirror
    ``xi_ji = -xi_ij`` and the echo (an edge is active only while that message lists this robot, so the echo
    is always that message's). :meth:`step` runs one tick of every robot held.
    """

    def __init__(self, ids, robot, other, params: EstimatorParams, dt: float, timeout_ticks: int):
        ids, robot, other = (np.asarray(a, dtype=int).reshape(-1) for a in (ids, robot, other))
        if timeout_ticks < 1:
            raise ValueError("timeout_ticks must be >= 1")
        if robot.shape != other.shape:
            raise ValueError(f"robot and other must have one entry per row, got {robot.shape} and {other.shape}")
        if len(robot) and (robot.min() < 0 or robot.max() >= len(ids)):
            raise ValueError(f"robot indices must be in [0, {len(ids)})")
        me = ids[robot]
        if np.any(me == other):
            raise ValueError("an edge end must lead to another robot")
        owned = me < other
        self.n_owned = O = int(owned.sum())
        if not owned[:O].all():
            raise ValueError("rows that own their edge (robot id < neighbour id) must come first")
        self.n, self.robot, self.other = len(ids), robot, other
        self.params, self.dt, self.timeout_ticks = params, dt, timeout_ticks
        self._rate = step_rate(params, dt)
        R = len(robot)
        # every row: the latest message of its neighbour ...
        # the tick after the latest message's own, the tick it is first used on a fast link: both ends of an edge
        # time it out at the same tick when their last messages are of the same tick, however late or early each
        # came (a sender ahead on its tick: one tick at most; a message from further ahead counts as of that tick)
        self.heard_tick = np.full(R, NEVER)
        self.rx_k = np.full(R, NEVER)  # the neighbour's tick of it
        self.rx_gamma = np.zeros((R, N_CHANNELS))
        self.rx_degree = np.zeros(R, dtype=int)
        self.rx_xi = np.zeros((R, N_CHANNELS))  # the owner's edge state in it (0 from the other end)
        self.rx_hears = np.zeros(R, dtype=bool)  # it lists this robot as heard ...
        self.rx_held = np.full(R, NEVER)  # ... holding this robot's message of that tick
        # ... and the edge
        self.active = np.zeros(R, dtype=bool)
        self.in_use = np.zeros((R, N_CHANNELS))  # xi_ij (with its sign) in this tick's gamma; 0 when inactive
        # owning rows only
        self.xi = np.zeros((O, N_CHANNELS))  # the owner's xi_ij: 0 while inactive; replaced, never changed in place
        self.used_k = np.full(O, NEVER)  # the neighbour tick last stepped with
        self.since = np.full(O, NEVER)  # tick the edge became active
        self.ages = np.full((age_window(timeout_ticks), O), _NO_AGE)  # forward age of the echo, one per step
        # the edge value sent by each of the last HISTORY_TICKS ticks (at the latest tick: the current value),
        # and a last slot of zeros
        self.sent_xi = np.zeros((HISTORY_TICKS + 1, O, N_CHANNELS))
        self.sent_tick = np.full(HISTORY_TICKS, NEVER)
        # per robot: its own estimates of the last HISTORY_TICKS ticks (a skipped tick has none)
        self.history = np.zeros((HISTORY_TICKS, self.n, N_CHANNELS))
        self.history_tick = np.full(HISTORY_TICKS, NEVER)
        # owning rows and the others summed apart, then added: the same rounding as the owner's and the mirror's
        # sums kept apart (a run's numbers do not depend on how rows are laid out)
        self._scatter = EdgeScatter(self.n, robot[:O]), EdgeScatter(self.n, robot[O:])
        self._owned_rows = np.arange(O)
        self._robot_owned = robot[:O]
        self._tick = 0  # the latest tick stepped (a message received now is first used by the next)
        self._steps = 0

    def receive(self, rows, k, gamma, degree, xi, hears, held):
        """Messages from the neighbours of ``rows``: the sender's tick ``k``, its ``gamma`` and ``degree``, its
        state ``xi`` of the edge (0 if it sent none), whether it ``hears`` this robot and the tick of this robot's
        message it ``held`` then. Either arrays along ``rows``, or one row (an int) and one message's values.
        A message not newer than the one a row holds is dropped (late, reordered or duplicate). Returns which
        were taken."""
        new = k > self.rx_k[rows]
        if new.ndim == 0:  # one row
            if not new:
                return new
        elif not new.all():
            rows, k, gamma, degree, xi, hears, held = (a[new] for a in (rows, k, gamma, degree, xi, hears, held))
        self.heard_tick[rows] = np.minimum(k, self._tick + 1) + 1
        self.rx_k[rows] = k
        self.rx_gamma[rows] = gamma
        self.rx_degree[rows] = degree
        self.rx_xi[rows] = xi
        self.rx_hears[rows] = hears
        self.rx_held[rows] = held
        return new

    def forget(self, rows) -> None:
        """Drop the edges of ``rows`` now, and what they heard (the neighbour is gone or the link was cut)."""
        mask = np.zeros(len(self.robot), dtype=bool)
        mask[rows] = True
        self._reset(mask[:self.n_owned])
        self.heard_tick[mask] = self.rx_k[mask] = NEVER
        self.rx_hears[mask] = self.active[mask] = False
        self.in_use[mask] = 0.0

    def _reset(self, owned: np.ndarray) -> None:
        """An owned edge that goes loses its state; it starts again at zero (``owned``: a mask over owning rows)."""
        self.xi = np.where(owned[:, None], 0.0, self.xi)
        self.used_k[owned] = NEVER
        self.ages[:, owned] = _NO_AGE

    def step(self, tick: int, q: np.ndarray) -> Tick:
        """One tick of every robot held, ``q`` (robots, 2) their points."""
        if self._steps and tick <= self._tick:
            raise ValueError(f"tick {tick} after tick {self._tick}: ticks must increase")
        O, H = self.n_owned, HISTORY_TICKS
        # 1. active edges: heard within the timeout, and the neighbour's latest message lists this robot
        heard = tick - self.heard_tick <= self.timeout_ticks  # never heard: NEVER is older than any timeout
        active = heard & self.rx_hears
        mine, was = active[:O], self.active[:O]
        if np.count_nonzero(mine ^ was):
            self._reset(was & ~mine)
            self.since[mine & ~was] = tick
        self.active = active
        # the owner counts the value the other end holds now: the one sent `lag` ticks ago (the smallest
        # forward age of the echoes over the age window), or in a stall the older one the latest echo shows
        k_rx, k_o, held_o = self.rx_k, self.rx_k[:O], self.rx_held[:O]
        age = k_o - held_o
        self.ages[self._steps % len(self.ages)] = np.where(mine, np.maximum(age, 1), _NO_AGE)
        lag = self.ages.min(axis=0)  # an active row has this step's age (its neighbour lists it); others: unused
        stalled = mine & (age > lag + STALL_SLACK)
        m = tick - lag
        np.minimum(m, held_o, out=m, where=stalled)
        if self._steps and tick - self._tick > 1:
            # skipped ticks sent nothing: the latest value sent by each of them is the one of the tick before
            skipped = np.arange(max(self._tick + 1, tick - H), tick)
            self.sent_xi[skipped % H] = self.sent_xi[self._tick % H].copy()
            self.sent_tick[skipped % H] = skipped
        slot_m = m % H
        # older than the history: the latest value sent (the current one); before the edge came up: zero
        slot_m = np.where(self.sent_tick[slot_m] == m, slot_m, self._tick % H)
        slot_m[~mine | (m < self.since)] = H
        in_use = np.empty((len(self.robot), N_CHANNELS))
        in_use[:O] = self.sent_xi[slot_m, self._owned_rows]
        in_use[O:] = np.negative(self.rx_xi[O:]) * active[O:, None]  # the other end: xi_ji = -xi_ij as received
        self.in_use = in_use
        # 2. the estimates
        z, gamma = estimates(q, self.edge_sum())
        slot = tick % H
        self.history[slot] = gamma
        self.history_tick[slot] = tick
        degree = np.bincount(self.robot[active], minlength=self.n)
        # 3. time-paired own estimate for each active row with a sample of a tick this robot ran (an active
        # row has heard, so rx_k is a tick); owners step their edges with it, once per sample
        hslot = k_rx % H
        usable = active & (self.history_tick[hslot] == k_rx)
        own = self.history[hslot, self.robot]
        diff = disagreement(own, self.rx_gamma)
        worst = np.where(degree > 0, 0.0, np.inf)
        np.maximum.at(worst, self.robot[usable], diff[usable])
        upd = usable[:O] & (k_o > self.used_k) & ~stalled
        slope = step_slope(self.params, self.dt, degree[self._robot_owned], self.rx_degree[:O],
                           lag=loop_delay(tick - k_o, lag))
        self.xi = self.xi + edge_increment(own[:O], self.rx_gamma[:O], self._rate, slope) * upd[:, None]
        np.copyto(self.used_k, k_o, where=upd)
        # 4. the message: gamma, degree, owned edge states and, per neighbour heard, the tick of its message held
        self.sent_xi[slot] = self.xi  # an inactive edge's is 0: it was reset when it went and is not stepped
        self.sent_tick[slot] = tick
        self._tick, self._steps = tick, self._steps + 1
        return Tick(tick, z, gamma, worst, degree, self.xi, heard, k_rx.copy())

    def edge_sum(self) -> np.ndarray:
        """Per robot, the sum of edge states it uses now (xi_ij, with its sign)."""
        return self._scatter[0](self.in_use[:self.n_owned]) + self._scatter[1](self.in_use[self.n_owned:])


class RobotEstimator:
    """Robot ``rid``'s side of the edge protocol, for an agent process: the rows of its own edges, filled from
    decoded consensus messages.

    :class:`EdgeEnds` of one robot in plain floats (core.scalar): the same rows in the same order, the same
    operations, the same bits (tests/test_scalar.py holds the two together). ``z`` and ``gamma`` of its output
    are tuples."""

    def __init__(self, rid: int, neighbours, params: EstimatorParams, dt: float, timeout_ticks: int):
        if timeout_ticks < 1:
            raise ValueError("timeout_ticks must be >= 1")
        self.rid = int(rid)
        self.neighbours = tuple(dict.fromkeys(int(j) for j in neighbours if j != rid))
        rows = sorted(self.neighbours, key=lambda j: j < self.rid)  # owned edges first, each kept in order
        self._row = {j: r for r, j in enumerate(rows)}
        self._order = [self._row[j] for j in self.neighbours]  # rows in the order the neighbours were given
        self._other = rows
        self.params, self.dt, self.timeout_ticks = params, dt, timeout_ticks
        self._rate = step_rate(params, dt)
        self._paper_slope = 2.0 * params.rho * params.c * dt  # consensus.step_slope's uncapped slope
        self._beta: dict[int, float] = {}  # delay_safe_beta by lag (numpy's exp: math.exp differs in the last bit)
        R = len(rows)
        self.n_owned = O = sum(j > self.rid for j in rows)
        zero = (0.0,) * N_CHANNELS
        self._zero = zero
        # every row: the latest message of its neighbour (as EdgeEnds) ...
        self.heard_tick, self.rx_k, self.rx_held = [NEVER] * R, [NEVER] * R, [NEVER] * R
        self.rx_gamma, self.rx_xi = [zero] * R, [zero] * R
        self.rx_degree, self.rx_hears = [0] * R, [False] * R
        self.active = [False] * R
        # ... owning rows only
        self.xi, self.used_k, self.since = [zero] * O, [NEVER] * O, [NEVER] * O
        self.ages = [[_NO_AGE] * age_window(timeout_ticks) for _ in range(O)]  # by row: its window
        self.sent_xi = [[zero] * O for _ in range(HISTORY_TICKS + 1)]  # the last slot stays zeros
        self.sent_tick = [NEVER] * HISTORY_TICKS
        self.history, self.history_tick = [zero] * HISTORY_TICKS, [NEVER] * HISTORY_TICKS
        self._tick = 0
        self._steps = 0

    def receive(self, j: int, k: int, gamma, degree: int, edges: dict, peers: dict) -> bool:
        """Take a validated consensus message of neighbour ``j`` (``peers``: robot id -> tick of its message
        ``j`` held); False if ``j`` is not a neighbour or the message is not newer than the last."""
        row = self._row.get(j)
        if row is None or not k > self.rx_k[row]:
            return False
        xi = edges.get(self.rid)
        held = peers.get(self.rid)
        self.heard_tick[row] = min(int(k), self._tick + 1) + 1
        self.rx_k[row] = int(k)
        self.rx_gamma[row] = tuple(map(float, gamma))
        self.rx_degree[row] = int(degree)
        self.rx_xi[row] = self._zero if xi is None else tuple(map(float, xi))
        self.rx_hears[row] = held is not None
        self.rx_held[row] = NEVER if held is None else int(held)
        return True

    def forget(self, j: int) -> None:
        """Drop the edge to ``j`` now (its liveliness token vanished or the link was cut)."""
        row = self._row.get(j)
        if row is None:
            return
        if row < self.n_owned:
            self._reset(row)
        self.heard_tick[row] = self.rx_k[row] = NEVER
        self.rx_hears[row] = self.active[row] = False

    def _reset(self, row: int) -> None:
        """An owned edge that goes loses its state; it starts again at zero."""
        self.xi[row], self.used_k[row] = self._zero, NEVER
        self.ages[row] = [_NO_AGE] * len(self.ages[row])

    def _slope(self, deg_i: int, deg_j: int, lag: int) -> float:
        """consensus.step_slope of one edge."""
        beta = self._beta.get(lag)
        if beta is None:
            beta = self._beta[lag] = float(delay_safe_beta(self.params.beta, lag))
        return min(self._paper_slope, beta / (1.0 + max(deg_i, deg_j)))

    def step(self, tick: int, q) -> EstimatorOutput:
        """EdgeEnds.step of this robot, at its point ``q``."""
        if self._steps and tick <= self._tick:
            raise ValueError(f"tick {tick} after tick {self._tick}: ticks must increase")
        O, H, T = self.n_owned, HISTORY_TICKS, self.timeout_ticks
        rx_k, rx_held = self.rx_k, self.rx_held
        # 1. active edges
        heard = [tick - h <= T for h in self.heard_tick]
        active = [h and e for h, e in zip(heard, self.rx_hears, strict=True)]
        if self._steps and tick - self._tick > 1:
            last = self.sent_xi[self._tick % H]
            for skipped in range(max(self._tick + 1, tick - H), tick):
                self.sent_xi[skipped % H] = list(last)
                self.sent_tick[skipped % H] = skipped
        # per owned edge, in one pass: its age window, the delay and stall it shows, the value counted
        lag, stalled = [], []
        owned_sum = other_sum = None
        for r, window in enumerate(self.ages):
            if active[r] != self.active[r]:
                if active[r]:
                    self.since[r] = tick
                else:
                    self._reset(r)
                    window = self.ages[r]
            if not active[r]:
                window[self._steps % len(window)] = _NO_AGE
                lag.append(min(window))
                stalled.append(False)
                continue
            age = rx_k[r] - rx_held[r]
            window[self._steps % len(window)] = max(age, 1)
            lag_r = min(window)
            lag.append(lag_r)
            stalled.append(age > lag_r + STALL_SLACK)
            m = tick - lag_r
            if stalled[r]:
                m = min(m, rx_held[r])
            if m < self.since[r]:
                continue  # before the edge came up: zero
            slot = m % H
            if self.sent_tick[slot] != m:
                slot = self._tick % H  # older than the history: the latest value sent
            v = self.sent_xi[slot][r]
            owned_sum = v if owned_sum is None else _add(owned_sum, v)
        self.active = active
        rx_xi = self.rx_xi
        for r in range(O, len(active)):
            if active[r]:
                v = rx_xi[r]  # the other end: xi_ji = -xi_ij as received
                other_sum = (-v[0], -v[1], -v[2], -v[3], -v[4], -v[5]) if other_sum is None else _sub(other_sum, v)
        zero = self._zero
        xi_sum = _add(owned_sum or zero, other_sum or zero)
        # 2. the estimates
        z, gamma = scalar.estimates((float(q[0]), float(q[1])), xi_sum)
        slot = tick % H
        self.history[slot], self.history_tick[slot] = gamma, tick
        live_rows = [r for r, is_active in enumerate(active) if is_active]
        degree = len(live_rows)
        # 3. time-paired: owners step their edges with each sample not used yet
        worst = 0.0 if degree > 0 else math.inf
        stepped, tanh_args = [], []  # the owned edges stepped now and tanh's arguments: one numpy call for all
        history, history_tick = self.history, self.history_tick
        for r in live_rows:
            k_r = rx_k[r]
            if history_tick[k_r % H] != k_r:
                continue
            own, other = history[k_r % H], self.rx_gamma[r]
            worst = max(worst, scalar.disagreement(own, other))
            if r < O and k_r > self.used_k[r] and not stalled[r]:
                ratio = self._slope(degree, self.rx_degree[r], max(tick - k_r, 1) + max(lag[r], 1) - 1) / self._rate
                stepped.append(r)
                tanh_args += (ratio * (own[0] - other[0]), ratio * (own[1] - other[1]), ratio * (own[2] - other[2]),
                              ratio * (own[3] - other[3]), ratio * (own[4] - other[4]), ratio * (own[5] - other[5]))
                self.used_k[r] = k_r
        if stepped:
            t, nrate = np.tanh(tanh_args).tolist(), -self._rate  # consensus.edge_increment
            for n, r in enumerate(stepped):
                x, i = self.xi[r], 6 * n
                self.xi[r] = (x[0] + nrate * t[i], x[1] + nrate * t[i + 1], x[2] + nrate * t[i + 2],
                              x[3] + nrate * t[i + 3], x[4] + nrate * t[i + 4], x[5] + nrate * t[i + 5])
        # 4. the message
        self.sent_xi[slot] = list(self.xi)
        self.sent_tick[slot] = tick
        self._tick, self._steps = tick, self._steps + 1
        other, xi = self._other, self.xi
        message = {
            "k": tick,
            "gamma": list(gamma),
            "degree": degree,
            "edges": {other[r]: list(xi[r]) for r in self._order if r < O and active[r]},
            "peers": {other[r]: rx_k[r] for r in self._order if heard[r]},
        }
        live = [other[r] for r in self._order if active[r]]
        return EstimatorOutput(z, gamma, worst, degree, message, live)


def _add(a: tuple, b: tuple) -> tuple:
    return a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5]


def _sub(a: tuple, b: tuple) -> tuple:
    """``a + (-b)``, as the vectorised sum adds the negated rows (the same bits: x - y is x + (-y))."""
    return a[0] - b[0], a[1] - b[1], a[2] - b[2], a[3] - b[3], a[4] - b[4], a[5] - b[5]


class SwarmEstimator:
    """The protocol for all robots at once (the simulator's estimator): an :class:`EdgeEnds` of all ``2 E`` rows,
    filled from the radio's decisions.

    Edges are given as index pairs ``(i, j)`` with ``i < j`` into the robot arrays; ``i`` owns the
    edge. Direction 0 carries messages ``i -> j``, direction 1 ``j -> i``. The caller decides with
    :meth:`deliver` which directed messages of this tick arrive, and when.
    """

    def __init__(self, n: int, edges: np.ndarray, params: EstimatorParams, dt: float, timeout_ticks: int):
        edges = np.asarray(edges, dtype=int).reshape(-1, 2)
        if np.any(edges[:, 0] >= edges[:, 1]):
            raise ValueError("SwarmEstimator edges must be (i, j) with i < j")
        if len(edges) and (edges.min() < 0 or edges.max() >= n):
            raise ValueError(f"SwarmEstimator edges must index robots 0 .. {n - 1}")
        self.n, self.edges = n, edges
        E = len(edges)
        # row e is edge e at its owner i, row E + e the same edge at j
        self.ends = EdgeEnds(np.arange(n), np.concatenate([edges[:, 0], edges[:, 1]]),
                             np.concatenate([edges[:, 1], edges[:, 0]]), params, dt, timeout_ticks)
        self._to = np.concatenate([np.arange(E, 2 * E), np.arange(E)])  # a row's message goes to the other end
        self._sent: Tick | None = None
        self._in_flight: dict[int, list[tuple[Tick, np.ndarray]]] = {}  # release tick -> (sent, sending rows)

    def step(self, tick: int, q: np.ndarray) -> EstimatorOutput:
        for at in sorted(at for at in self._in_flight if at <= tick):
            for sent, rows in self._in_flight.pop(at):
                self._receive(sent, rows)
        out = self.ends.step(tick, q)
        self._sent = out
        return EstimatorOutput(out.z, out.gamma, out.disagreement, int(out.degree.sum()), {})

    def deliver(self, arrived: np.ndarray, delay_ticks: int | np.ndarray = 0) -> None:
        """This tick's messages that arrive, ``arrived`` (E, 2) by direction, ``delay_ticks`` (an int, or an
        (E, 2) int array: one per message) after the next tick (0: in time for it, as on a fast link).
        Messages delayed differently can overtake each other: a receiver drops one older than what it holds."""
        if self._sent is None:
            return
        E = len(self.edges)
        arrived = np.asarray(arrived)
        if arrived.shape != (E, 2) or arrived.dtype != bool:
            raise ValueError(f"arrived must be a bool array of shape ({E}, 2), got {arrived.dtype} {arrived.shape}")
        delay = np.asarray(delay_ticks)
        if delay.shape not in ((), (E, 2)) or not np.issubdtype(delay.dtype, np.integer):
            raise ValueError(f"delay_ticks must be an int or an int array of shape ({E}, 2), "
                             f"got {delay.dtype} {delay.shape}")
        if np.any(delay < 0):
            raise ValueError("delay_ticks must be >= 0")
        rows = np.flatnonzero(arrived.T)  # direction 0 is sent by rows [0, E), direction 1 by rows [E, 2E)
        at = self._sent.tick + 1 + (delay if delay.ndim == 0 else delay.T.reshape(-1)[rows])
        for release in np.unique(at):
            batch = rows if delay.ndim == 0 else rows[at == release]
            self._in_flight.setdefault(int(release), []).append((self._sent, batch))

    def _receive(self, sent: Tick, rows: np.ndarray) -> None:
        """Messages sent by ``rows`` arrive at the other ends."""
        sender, E = self.ends.robot[rows], len(self.edges)
        xi = np.zeros((len(rows), N_CHANNELS))
        owner = rows < E
        xi[owner] = sent.xi[rows[owner]]  # the owner's edge state, to the other end (none the other way)
        self.ends.receive(self._to[rows], np.full(len(rows), sent.tick), sent.gamma[sender], sent.degree[sender],
                          xi, sent.heard[rows], sent.held[rows])

    def held_ticks(self) -> np.ndarray:
        """(E, 2): the tick of the latest message each end holds of the other ([:, 0] i's at j, [:, 1] j's at i)."""
        E = len(self.edges)
        return np.stack([self.ends.rx_k[E:], self.ends.rx_k[:E]], axis=1)

    def active_ends(self) -> np.ndarray:
        """(E, 2): whether each edge is live at its owner i ([:, 0]) and at j ([:, 1])."""
        E = len(self.edges)
        return np.stack([self.ends.active[:E], self.ends.active[E:]], axis=1)

    def edge_sum(self) -> np.ndarray:
        """Per robot, the sum of edge states it uses now (xi_ij, with its sign)."""
        return self.ends.edge_sum()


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
