"""The simulated radio, as every receiver applies it: the world publishes the model, agents honour it.

A message from ``src`` to ``dst`` is lost if either robot is disabled, if the
link is cut, or at random with the link's (or the global) loss probability;
one that survives is held back by the model's delay. Each receiver draws its
own losses, so a broadcast can reach one neighbour and miss another, as on a
real radio.
"""

from __future__ import annotations

import heapq
import itertools
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class RadioModel:
    loss: float = 0.0
    delay_s: float = 0.0
    disabled: frozenset[int] = frozenset()
    cut: frozenset[tuple[int, int]] = frozenset()
    link_loss: dict[tuple[int, int], float] = field(default_factory=dict)

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> RadioModel:
        return cls(loss=m["loss"], delay_s=m["delay_s"], disabled=frozenset(m["disabled"]),
                   cut=frozenset((min(i, j), max(i, j)) for i, j in m["cut"]),
                   link_loss={(min(i, j), max(i, j)): p for i, j, p in m["link_loss"]})

    def to_message(self) -> dict[str, Any]:
        return {"loss": self.loss, "delay_s": self.delay_s, "disabled": sorted(self.disabled),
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
        self._rng = np.random.default_rng(seed)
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
            p = self.model.loss_of(src, self.me)
            if p > 0 and self._rng.random() < p:
                self.lost += 1
                return
            heapq.heappush(self._held, (now + self.model.delay_s, next(self._order), item))

    def due(self, now: float) -> list[Any]:
        """Messages whose delay has passed by mission time ``now``, oldest first."""
        out = []
        with self._lock:
            while self._held and self._held[0][0] <= now + 1e-9:
                out.append(heapq.heappop(self._held)[2])
        return out
