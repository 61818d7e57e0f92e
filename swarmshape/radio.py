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
"""

from __future__ import annotations

import heapq
import itertools
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np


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


class RadioReceiver:
    """One robot's receive side: drops by the model, then delays what survives (thread-safe)."""

    def __init__(self, me: int, seed: int):
        self.me = me
        self.model = RadioModel()
        self._channels = LinkChannels(0, np.random.default_rng(seed))
        self._link: dict[int, int] = {}  # sender -> its channel
        self._held: list[tuple[float, int, Any]] = []
        self._order = itertools.count()
        self._lock = threading.Lock()
        self.lost = 0

    def set_model(self, model: RadioModel) -> None:
        with self._lock:
            self.model = model

    def offer(self, src: int, now: float, item: Any) -> None:
        """A message from ``src`` arrived at mission time ``now``; keep it if the radio lets it through."""
        with self._lock:
            ch = self._link.get(src)
            if ch is None:
                ch = self._link[src] = len(self._link)
                self._channels.bad = np.append(self._channels.bad, False)
            p = self.model.loss_of(src, self.me)
            if p > 0 and self._channels.lost(np.array([p]), self.model.burst_length, np.array([ch]))[0]:
                self.lost += 1
                return
            delay = float(self._channels.delays(self.model.delay_s, self.model.jitter_s, 1)[0])
            heapq.heappush(self._held, (now + delay, next(self._order), item))

    def due(self, now: float) -> list[Any]:
        """Messages whose delay has passed by mission time ``now``, oldest first."""
        out = []
        with self._lock:
            while self._held and self._held[0][0] <= now + 1e-9:
                out.append(heapq.heappop(self._held)[2])
        return out
