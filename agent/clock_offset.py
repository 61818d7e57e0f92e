"""How far each neighbour's clock is from this agent's, from the consensus messages' timestamps.

A consensus message carries the sender's tick time ``t`` (its mission clock); on arrival this agent reads
its own mission clock. The age ``arrival - t`` is the one-way latency (plus the sender's tick lateness and
compute time, a millisecond or so) plus the offset of this clock from the sender's. Its minimum over a
window (:data:`WINDOW_S`) drops the variable part of the latency: what remains is the offset plus the
fastest path, an upper bound on how far the sender's clock is behind this one (negative: ahead). The
neighbour measures the same the other way round; half the difference of the two is the offset, their mean
the latency. On synced wall clocks it stays at the latency. On the world's simulation clock it is how far
the two agents' views of that clock differ (each follows the world's samples, which take their own path),
so the agent warns only on the wall clock.

Why it matters: on the wall clock every agent runs tick k at mission time k dt of its own clock, so
an offset of more than half a tick makes neighbours pair messages of different ticks (docs/operations.md,
"Clocks across hosts"). :meth:`OffsetMeter.warnings` says so once per neighbour, and only once the window
is full: the first seconds after a start, when a loaded host delivers late, are not a clock's offset.

Arrivals are sampled, one message in :data:`SAMPLE_EVERY` per neighbour, by a subscriber callback (the
drain at the start of a tick cannot tell when a sample arrived); the rest of the receive path is unchanged.
"""

from __future__ import annotations

import math
import threading
from collections import deque

WINDOW_S = 10.0  # minimum over this long (s, on the arrival clock)
BUCKET_S = 1.0  # the window is kept as per-second minima
SAMPLE_EVERY = 10  # one arrival in this many per neighbour is timed (5 Hz at 50 Hz)


class OffsetMeter:
    def __init__(self, dt: float):
        self.dt = dt
        self._n: dict[int, int] = {}
        self._buckets: dict[int, deque[tuple[float, float]]] = {}  # neighbour -> (bucket start, min age)
        self._warned: set[int] = set()
        self._lock = threading.Lock()  # offer runs in a zenoh thread, the rest in the agent's loop

    def due(self, j: int) -> bool:
        """Whether the next arrival from ``j`` is to be timed (counts every call)."""
        n = self._n[j] = self._n.get(j, -1) + 1
        return n % SAMPLE_EVERY == 0

    def offer(self, j: int, sent_t: float, arrival_t: float) -> None:
        if not (math.isfinite(sent_t) and math.isfinite(arrival_t)):
            return
        age = arrival_t - sent_t
        with self._lock:
            self._add(j, age, arrival_t)

    def _add(self, j: int, age: float, arrival_t: float) -> None:
        b = self._buckets.setdefault(j, deque())
        start = math.floor(arrival_t / BUCKET_S) * BUCKET_S
        if b and b[-1][0] == start:
            b[-1] = (start, min(b[-1][1], age))
        else:
            b.append((start, age))
        while b and b[0][0] <= start - WINDOW_S:
            b.popleft()

    @staticmethod
    def _min_ms(bucket: deque) -> float:
        """The minimum age over a neighbour's kept buckets, ms (to the hundredth, as telemetry carries it)."""
        return round(min(a for _, a in bucket) * 1e3, 2)

    def offsets_ms(self) -> dict[str, float]:
        """Per neighbour (id as a string, as telemetry maps want): the minimum age over the window, ms."""
        with self._lock:
            return {str(j): self._min_ms(b) for j, b in self._buckets.items() if b}

    def warnings(self) -> list[str]:
        """A line for each neighbour whose minimum age over a full window first passes half a tick (once each); a
        neighbour back after a gap starts its window over."""
        out = []
        with self._lock:
            full = {j: self._min_ms(b) for j, b in self._buckets.items()
                    if b and b[-1][0] - b[0][0] >= WINDOW_S - BUCKET_S}
        for j, ms in full.items():
            if abs(ms) > 0.5e3 * self.dt and j not in self._warned:
                self._warned.add(j)
                out.append(f"messages from robot {j} arrive {ms:+.1f} ms after their tick time at the "
                           f"least, more than half a tick ({0.5e3 * self.dt:g} ms) from zero: the hosts' clocks "
                           "disagree (sync them: chrony/NTP) or the path is that slow")
        return out
