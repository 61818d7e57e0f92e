"""A bounded ring of received samples that counts what it pushes out.

zenoh's own ``RingChannel`` drops its oldest sample silently when full, so a flood on a key left no trace in an
agent's counters. This ring is the subscription's callback: the zenoh thread appends (a lock and a deque, no
decoding), the loop takes the samples at its tick, and every sample pushed out unread is counted. ``on_sample``,
when given, also sees each sample as it arrives (the clock-offset meter times consensus arrivals there; a
lock-step agent wakes its loop there). It is called once the sample is in the ring: a loop it wakes finds the
sample, and does not go back to sleep on an empty ring with the sample still to come.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Any


class CountingRing:
    def __init__(self, depth: int, on_sample: Callable[[Any], None] | None = None):
        self._items: deque = deque(maxlen=depth)
        self._lock = threading.Lock()
        self._on_sample = on_sample
        self.arrived = 0
        self._overflowed = 0

    def __call__(self, sample: Any) -> None:
        with self._lock:
            self.arrived += 1
            if len(self._items) == self._items.maxlen:
                self._overflowed += 1
            self._items.append(sample)
        if self._on_sample is not None:
            self._on_sample(sample)

    @property
    def depth(self) -> int:
        return self._items.maxlen

    def take(self) -> tuple[list, int]:
        """Everything waiting, oldest first, and how many samples were pushed out unread since the last take."""
        if not self._items and not self._overflowed:  # most rings, most ticks; one arriving now waits for the next
            return [], 0
        with self._lock:
            items, self._items = list(self._items), deque(maxlen=self._items.maxlen)
            overflowed, self._overflowed = self._overflowed, 0
        return items, overflowed
