"""The simulated radio, as every receiver applies it: the world publishes the model, agents honour it.

A message from ``src`` to ``dst`` is lost if either robot is disabled, if the
link is cut, or at random with the link's (or the global) loss probability;
one that survives is held back by the model's delay, drawn per message from
``delay_s +- jitter_s`` (uniform, never below zero), so messages can overtake
each other. Each receiver draws its own losses, so a broadcast can reach one
neighbour and miss another, as on a real radio.

Losses come in bursts when ``burst_length`` (the mean length of a run of lost
messages) is above 1: a Gilbert-Elliott channel per directed link, a good state
that loses nothing and a bad one that loses everything, with transition
probabilities chosen so that the stationary loss rate is the link's ``loss``
(``P(bad) = loss``, ``P(bad -> good) = 1 / burst_length``). ``burst_length = 1``
is independent loss. :class:`LinkChannels` is that model vectorised over links;
the agents' receive path and the in-process simulator both draw from it.

A message is judged by the model in force when it was sent (its stamp), as the simulator judges a tick's
messages by that tick's model: a robot that fails at ``t`` sends its messages stamped before ``t`` and none after,
to every neighbour alike, however the world's word of the failure and those messages race on the way. Judged by
the model in force on arrival, a neighbour that hears of the failure a moment sooner would drop a message another
still takes, the two ends of an edge would time it out a tick apart, and the swarm's invariant would jump for that
tick.

:class:`SwarmRadio` decides a whole swarm's messages of one tick from one random
stream: the simulator's radio, and the world's in a lock-step run of the real
processes (``swarm run --lockstep``), which tells each agent what its radio let
through, so that run loses and delays exactly the messages the simulator does.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .core.safety import stays_a_body

# How long the lock-step world waits for an agent's command of a tick before it goes on without that agent (a hung
# or dead process), and how long an agent waits for a message the world said would come. The agent's wait is the
# shorter: an agent short of a message still answers in time, counts it, and is not taken for a hung one.
LOCKSTEP_TIMEOUT_S = 5.0
LOCKSTEP_WAIT_S = LOCKSTEP_TIMEOUT_S / 2


class LinkChannels:
    """Loss and delay draws for ``n`` directed links (one Gilbert-Elliott state each), from one random stream."""

    def __init__(self, n: int, rng: np.random.Generator):
        self.rng = rng
        self.bad = np.zeros(n, dtype=bool)

    def lost(self, loss: np.ndarray, burst_length: float, which: np.ndarray | None = None) -> np.ndarray:
        """Whether each message is lost; ``loss`` per link (stationary rate), ``which`` the links that carry one."""
        loss = np.asarray(loss, dtype=float)
        idx = np.arange(len(self.bad)) if which is None else np.asarray(which)
        u = self.rng.random(len(idx))
        if burst_length <= 1.0:
            return u < loss
        # Gilbert-Elliott: bad -> good w.p. 1/L; good -> bad w.p. loss/(L (1 - loss)) keeps P(bad) = loss
        leave = 1.0 / burst_length
        enter = np.where(loss < 1.0, loss * leave / np.maximum(1.0 - loss, 1e-12), 1.0)
        bad = self.bad[idx]
        bad = np.where(bad, u >= leave, u < np.minimum(enter, 1.0))
        self.bad[idx] = bad
        return bad | (loss >= 1.0)

    def delays(self, delay_s: float, jitter_s: float, shape) -> np.ndarray:
        """One-way delay per message, ``delay_s +- jitter_s`` uniform, never negative."""
        if jitter_s <= 0:
            return np.full(shape, float(delay_s))
        return np.maximum(delay_s + self.rng.uniform(-jitter_s, jitter_s, shape), 0.0)


def held_ticks(timeout_ticks: int, delay_s: float, jitter_s: float, rate_hz: float) -> int:
    """How many ticks a message can be old and still count on a live edge: the neighbour timeout, the radio's
    longest delay and two ticks of slack. The simulator keeps that many ticks of what robots said; a lock-step
    receiver holds messages no longer."""
    return timeout_ticks + int(np.ceil((delay_s + jitter_s) * rate_hz)) + 2


class SwarmRadio:
    """One tick's messages of every directed link: which arrive and how many ticks after the next they are first
    used. Links are the edges ``(i, j)`` of a swarm, direction 0 carrying ``i -> j`` and 1 ``j -> i`` (the layout
    of core.edges.SwarmEstimator). Every link draws every tick, carrying a message or not, so the stream, and with
    it a run's losses, does not depend on which robots are alive."""

    def __init__(self, n_edges: int, rate_hz: float, burst_length: float, delay_s: float, jitter_s: float,
                 seed: int):
        self.n_edges, self.rate_hz = n_edges, rate_hz
        self.burst_length, self.delay_s, self.jitter_s = burst_length, delay_s, jitter_s
        self.channels = LinkChannels(2 * n_edges, np.random.default_rng(seed))
        # a message sent in tick k is first used in tick k + 1 + floor(delay / dt), as the agents' receive path does
        self.delay_ticks = int(np.floor(delay_s * rate_hz + 1e-9))

    def draw(self, loss: np.ndarray, live: np.ndarray) -> tuple[np.ndarray, np.ndarray | int]:
        """``loss`` per edge (E,), ``live`` (E,) whether both ends are alive and the link up. Returns ``arrived``
        (E, 2) and the delay in ticks: one int for all, or (E, 2) when messages are delayed each its own."""
        lost = self.channels.lost(np.repeat(loss, 2), self.burst_length).reshape(self.n_edges, 2)
        arrived = np.asarray(live)[:, None] & ~lost
        if self.jitter_s <= 0:
            return arrived, self.delay_ticks
        delay = self.channels.delays(self.delay_s, self.jitter_s, (self.n_edges, 2))
        return arrived, np.floor(delay * self.rate_hz + 1e-9).astype(int)

    @staticmethod
    def arrivals(pairs: list[tuple[int, int]], arrived: np.ndarray, delay: np.ndarray | int, k: int,
                 senders: set[int]) -> dict[int, dict[int, int]]:
        """A draw as each receiver hears of it: robot id -> {sender: the tick its message of tick ``k`` is first
        used in}, for the robots ``pairs`` (the edges as robot ids) join and the messages of ``senders`` only."""
        out: dict[int, dict[int, int]] = {rid: {} for pair in pairs for rid in pair}
        for e, (i, j) in enumerate(pairs):
            for d, (src, dst) in enumerate(((i, j), (j, i))):
                if arrived[e, d] and src in senders:
                    out[dst][src] = k + 1 + int(delay if np.ndim(delay) == 0 else delay[e, d])
        return out


@dataclass
class RadioModel:
    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    burst_length: float = 1.0  # mean run of lost messages; 1: independent losses
    disabled: frozenset[int] = frozenset()
    cut: frozenset[tuple[int, int]] = frozenset()
    link_loss: dict[tuple[int, int], float] = field(default_factory=dict)

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> RadioModel:
        return cls(loss=m["loss"], delay_s=m["delay_s"], jitter_s=m["jitter_s"], burst_length=m["burst_length"],
                   disabled=frozenset(m["disabled"]),
                   cut=frozenset((min(i, j), max(i, j)) for i, j in m["cut"]),
                   link_loss={(min(i, j), max(i, j)): p for i, j, p in m["link_loss"]})

    def to_message(self) -> dict[str, Any]:
        return {"loss": self.loss, "delay_s": self.delay_s, "jitter_s": self.jitter_s,
                "burst_length": self.burst_length, "disabled": sorted(self.disabled),
                "cut": [list(c) for c in sorted(self.cut)],
                "link_loss": [[i, j, p] for (i, j), p in sorted(self.link_loss.items())]}

    def loss_of(self, src: int, dst: int) -> float:
        """Probability that one message from ``src`` to ``dst`` is lost (1 for a dead link)."""
        if src in self.disabled or dst in self.disabled:
            return 1.0
        key = (min(src, dst), max(src, dst))
        if key in self.cut:
            return 1.0
        return self.link_loss.get(key, self.loss)


MODELS_KEPT = 16  # radio models a receiver keeps with the time each came into force (RadioReceiver.model_at)


class RadioReceiver:
    """One robot's receive side: drops by the model in force when a message was sent, then delays what survives
    (thread-safe)."""

    def __init__(self, me: int, seed: int):
        self.me = me
        # (mission time it holds from, model), oldest first: the first model the world says holds from the start
        self._models: deque[tuple[float, RadioModel]] = deque([(-math.inf, RadioModel())], maxlen=MODELS_KEPT)
        self._told = False
        self._seed = seed
        self._channels: LinkChannels | None = None  # made at the first draw (_draws)
        self._link: dict[int, int] = {}  # sender -> its channel
        self._held: list[tuple[float, int, Any]] = []
        self._order = itertools.count()
        self._lock = threading.Lock()
        self.lost = 0

    @property
    def model(self) -> RadioModel:
        """The model in force now: the newest the world said."""
        return self._models[-1][1]

    def set_model(self, model: RadioModel, since: float = -math.inf) -> None:
        """The world's model, in force from mission time ``since`` (its message's time) on."""
        with self._lock:
            if not self._told:  # the first word of the world: the model of the whole run so far
                self._models[0] = (-math.inf, model)
                self._told = True
            elif model != self.model:
                self._models.append((since, model))

    def model_at(self, sent: float) -> RadioModel:
        """The model in force at mission time ``sent``: the oldest kept for a time before all of them."""
        with self._lock:
            for since, model in reversed(self._models):
                if since <= sent + 1e-9:
                    return model
            return self._models[0][1]

    def offer(self, src: int, now: float, item: Any, sent: float | None = None) -> None:
        """A message from ``src`` sent at mission time ``sent`` (now, if not given) arrived at ``now``; keep it if
        the radio in force when it was sent lets it through."""
        model = self.model_at(now if sent is None else sent)
        with self._lock:
            ch = self._link.get(src)
            if ch is None:
                ch = self._link[src] = len(self._link)
                if self._channels is not None:
                    self._channels.bad = np.append(self._channels.bad, False)
            p = model.loss_of(src, self.me)
            # a disabled robot or a cut link (p = 1) loses everything without a draw
            if p >= 1.0 or (p > 0 and self._draws().lost(np.array([p]), model.burst_length, np.array([ch]))[0]):
                self.lost += 1
                return
            # a fixed delay draws nothing: no numpy call on the receive path of every message
            delay = float(self._draws().delays(model.delay_s, model.jitter_s, 1)[0]) if model.jitter_s > 0 \
                else model.delay_s
            heapq.heappush(self._held, (now + delay, next(self._order), item))

    def _draws(self) -> LinkChannels:
        """The random stream, made when the radio model first loses or jitters (the draws are the same as if it
        had been made at the start): numpy.random costs an agent 6 MB of memory, which a clean radio does not need."""
        if self._channels is None:
            self._channels = LinkChannels(len(self._link), np.random.default_rng(self._seed))
        return self._channels

    def due(self, now: float) -> list[Any]:
        """Messages whose delay has passed by mission time ``now``, oldest first."""
        out = []
        with self._lock:
            while self._held and self._held[0][0] <= now + 1e-9:
                out.append(heapq.heappop(self._held)[2])
        return out


class LockstepReceiver:
    """One robot's receive side in a lock-step run: the world's radio (:class:`SwarmRadio`) decides, the receiver
    obeys. The world tells each robot, per tick, which of its neighbours' messages of the tick before arrive and
    in which tick they are first used; messages are held until then, those the radio lost are dropped (counted in
    ``lost``). The loop asks :meth:`ready` before it computes a tick: whether it holds the world's word on the
    tick before and every message that word says arrives. Nothing is kept beyond ``horizon`` ticks of the last
    :meth:`due`, which the agent calls every tick (before it joins too, discarding)."""

    def __init__(self, dt: float, horizon: int):
        self.dt, self.horizon = dt, horizon
        self._msgs: dict[tuple[int, int], Any] = {}  # (sending tick, sender) -> message
        self._word: dict[int, dict[int, int]] = {}  # sending tick -> {sender: tick it is first used in}
        self.lost = 0
        self.refused = 0  # messages or words outside the horizon: no honest world or neighbour sends them
        self._tick: int | None = None  # the newest tick released
        self._gone: set[int] = set()  # senders whose agents' liveliness tokens are gone: their messages are not awaited

    def _near(self, k: int) -> bool:
        return self._tick is None or abs(k - self._tick) <= self.horizon

    def set_model(self, model: RadioModel, since: float = -math.inf) -> None:
        """The world's radio model is the world's to apply in a lock-step run."""

    def decide(self, sent_k: int, arrivals: dict[int, int]) -> None:
        """The world's word on the messages of tick ``sent_k``: sender -> the tick it is first used in."""
        if not (self._near(sent_k) and all(sent_k < due <= sent_k + 1 + self.horizon for due in arrivals.values())):
            self.refused += 1
            return
        self._word[sent_k] = dict(arrivals)

    def offer(self, src: int, now: float, item: Any, sent: float | None = None) -> None:
        """A message of ``src`` (the world's word says whether and when it arrives, whenever it was sent)."""
        if not self._near(item["k"]):
            self.refused += 1
            return
        self._msgs[(item["k"], src)] = item

    def alive(self, src: int, alive: bool) -> None:
        """A neighbour's liveliness token came or went. An agent killed after its command went out but before its
        message did is in the world's word, and its message never comes: waiting for it would stall this agent
        as long as the world waits for a silent one, and the world would then name this agent silent too."""
        (self._gone.discard if alive else self._gone.add)(src)

    def ready(self, k: int) -> bool:
        """Whether tick ``k`` may be computed: the world's word on tick ``k - 1`` and every message it lets through
        (of the senders still alive)."""
        return not self.missing(k)

    def missing(self, k: int) -> list[int]:
        """The senders tick ``k`` still waits for (all of them if the world's word has not come: -1 stands for it)."""
        word = self._word.get(k - 1)
        return [-1] if word is None else sorted(src for src in word
                                                if (k - 1, src) not in self._msgs and src not in self._gone)

    def due(self, now: float) -> list[Any]:
        """The messages first used at mission time ``now``, in the order they are due, older first."""
        tick = int(round(now / self.dt))
        self._tick = tick
        out = []
        for key in sorted(self._msgs):
            sent_k, src = key
            word = self._word.get(sent_k)
            if word is None:
                if sent_k < tick - self.horizon:
                    del self._msgs[key]
                continue
            if src not in word:
                self.lost += 1
                del self._msgs[key]
            elif word[src] <= tick:
                out.append((word[src], sent_k, self._msgs.pop(key)))
        for sent_k in [s for s in self._word if s < tick - self.horizon]:
            del self._word[sent_k]
        return [m for _, _, m in sorted(out, key=lambda e: e[:2])]


DENSE_PAIRS = 64  # up to this many robots a distance matrix finds the pairs near each other faster than a k-d tree


def near_pairs(point: np.ndarray, reach_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Every directed pair (receiver, sender) of points within ``reach_m`` of each other, in a fixed order."""
    if len(point) <= DENSE_PAIRS:
        d = np.hypot(point[:, None, 0] - point[None, :, 0], point[:, None, 1] - point[None, :, 1])
        p = np.argwhere(np.triu(d <= reach_m, 1))
    else:
        from scipy.spatial import cKDTree  # scipy's import costs the agents, which never build a board

        p = cKDTree(point).query_pairs(reach_m, output_type="ndarray")
        p = p[np.lexsort((p[:, 1], p[:, 0]))] if len(p) else p.reshape(0, 2)
    return np.concatenate([p[:, 0], p[:, 1]]), np.concatenate([p[:, 1], p[:, 0]])


class NearBoard:
    """What each robot holds of every other robot's announcements (core.safety.Seen), in the simulator: each robot
    announces every tick to the robots within ``reach_m`` of it (an agent hears the cells around its own: at least
    everyone within one cell) and to its graph neighbours (``graph``, index pairs) wherever they are, lost and
    delayed by the radio's model, from a stream of its own (so the consensus draws of a run are the same with the
    filter on or off). Robot ``i`` holds robot ``j``'s newest announcement that has arrived: ``held[i, j]`` its
    tick (-1: none), ``value[i, j]`` what it said (x, y, vx, vy); and each announcement passes on the robots its
    sender holds that fell silent (unheard for more than ``silent_ticks``), as an agent's does. A graph
    neighbour's silence is always a body (agent.near.NearTable)."""

    def __init__(self, n: int, rate_hz: float, burst_length: float, delay_s: float, jitter_s: float, seed: int,
                 reach_m: float, silent_ticks: float, graph: np.ndarray | None = None):
        self.n, self.rate_hz, self.reach_m, self.silent_ticks = n, rate_hz, reach_m, silent_ticks
        self.burst_length, self.delay_s, self.jitter_s = burst_length, delay_s, jitter_s
        self.channels = LinkChannels(n * n, np.random.default_rng([seed, 0x5AFE]))  # one per directed pair
        self.ring = int(np.floor((delay_s + jitter_s) * rate_hz + 1e-9)) + 2  # ticks an announcement can be on the way
        self.sent = np.full((self.ring, n, 4), np.nan)  # per tick sent: each robot's x, y, vx, vy
        # per tick of arrival: (receivers, senders, the tick sent) of what arrives then
        self.arrive: list[list[tuple[np.ndarray, np.ndarray, int]]] = [[] for _ in range(self.ring)]
        self.held = np.full((n, n), -1)
        self.value = np.full((n, n, 4), np.nan)
        self.deep = np.zeros((n, n), dtype=bool)  # a body once silent (core.safety.stays_a_body)
        self.own = np.full((n, 4), np.nan)  # each robot's own last announcement: where it hears the others from
        self.own_tick = np.zeros(n, dtype=int)  # and its tick
        g = np.zeros((0, 2), dtype=int) if graph is None else np.asarray(graph, dtype=int).reshape(-1, 2)
        self.graph_dst, self.graph_src = np.concatenate([g[:, 0], g[:, 1]]), np.concatenate([g[:, 1], g[:, 0]])
        self.always = np.zeros((n, n), dtype=bool)  # who hears whom wherever they are: the graph's neighbours
        self.always[self.graph_dst, self.graph_src] = True

    def pairs(self, point: np.ndarray, reach_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        return near_pairs(point, reach_m or self.reach_m)

    def kept(self, k: int) -> np.ndarray:
        """(n, n): the announcements each robot counts at tick ``k``: heard lately, or of a robot that fell silent
        where it was heard (not one gone out of earshot), never its own."""
        out = (self.held >= 0) & ((k - self.held <= self.silent_ticks) | self.deep)
        np.fill_diagonal(out, False)
        return out

    def send(self, k: int, point: np.ndarray, velocity: np.ndarray, sending: np.ndarray, loss: float) -> None:
        """The announcements of tick ``k`` of the robots ``sending``: first held at tick ``k + 1 + delay``."""
        self.sent[k % self.ring] = said = np.concatenate([point, velocity], axis=1)
        sending = np.asarray(sending, dtype=bool)
        self.own[sending], self.own_tick[sending] = said[sending], k
        dst, src = self.pairs(point)
        if len(self.graph_dst):  # and the graph's pairs not near
            far = ~np.isin(self.graph_dst * self.n + self.graph_src, dst * self.n + src)
            dst, src = np.concatenate([dst, self.graph_dst[far]]), np.concatenate([src, self.graph_src[far]])
        on = sending[src]
        dst, src = dst[on], src[on]
        if not len(dst):
            return
        lost = self.channels.lost(np.full(len(dst), loss), self.burst_length, dst * self.n + src)
        delay = np.floor(self.channels.delays(self.delay_s, self.jitter_s, len(dst)) * self.rate_hz
                         + 1e-9).astype(int)
        for d in np.unique(delay[~lost]):
            m = ~lost & (delay == d)
            self.arrive[(k + 1 + d) % self.ring].append((dst[m], src[m], k))

    def receive(self, k: int) -> None:
        """Take what arrives at tick ``k`` (the newest of each sender, where several arrive at once)."""
        slot = self.arrive[k % self.ring]
        arrived = sorted(slot, key=lambda a: a[2])  # oldest first: the newest is written last
        # the robots someone holds as fallen silent where it heard them: their last word is passed on
        gone = (self.held >= 0) & (k - self.held > self.silent_ticks) & self.deep
        silent = np.flatnonzero(gone.any(axis=0))
        here = self.own
        silent_s = self.silent_ticks / self.rate_hz
        for dst, src, sent in arrived:
            newer = sent > self.held[dst, src]
            i, j = dst[newer], src[newer]
            self.held[i, j] = sent
            self.value[i, j] = v = self.sent[sent % self.ring, j]
            ahead = (self.own_tick[i] - sent) / self.rate_hz  # the word carried on to the receiver's own (distance_at)
            self.deep[i, j] = self.always[i, j] | stays_a_body(
                np.hypot(v[:, 0] + v[:, 2] * ahead - here[i, 0], v[:, 1] + v[:, 3] * ahead - here[i, 1]),
                np.hypot(v[:, 2] - here[i, 2], v[:, 3] - here[i, 3]), silent_s, self.reach_m)
        for c in silent:  # an announcement passes on the silent robots its sender holds (agent.near)
            for dst, src, _ in arrived:
                # taken if newer than what the receiver holds, or as new as a word it would forget
                passed = gone[src, c] & (dst != c) & ((self.held[src, c] > self.held[dst, c])
                                                      | ((self.held[src, c] == self.held[dst, c]) & ~self.deep[dst, c]))
                self.held[dst[passed], c] = self.held[src[passed], c]
                self.value[dst[passed], c] = self.value[src[passed], c]
                self.deep[dst[passed], c] = True
        slot.clear()


class PerfectBoard:
    """:class:`NearBoard` on a perfect network (the continuous-time reference): every robot holds every other's
    announcement of the tick before, and a silent one's last. Per sender, not per pair: ``held`` and ``value`` are
    views with a receiver axis."""

    def __init__(self, n: int, reach_m: float):
        self.reach_m = reach_m
        self._tick, self._value = np.full(n, -1), np.full((n, 4), np.nan)
        self.held = np.broadcast_to(self._tick, (n, n))
        self.value = np.broadcast_to(self._value, (n, n, 4))

    pairs = NearBoard.pairs

    def kept(self, k: int) -> np.ndarray:
        out = self.held >= 0
        np.fill_diagonal(out, False)
        return out

    def receive(self, k: int) -> None:
        """Nothing is on the way."""

    def send(self, k: int, point: np.ndarray, velocity: np.ndarray, sending: np.ndarray, loss: float) -> None:
        on = np.asarray(sending)
        self._tick[on] = k
        self._value[on] = np.concatenate([point, velocity], axis=1)[on]
