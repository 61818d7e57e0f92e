"""Two clocks, one code path: the world's simulation clock, or the wall clock from a shared epoch.

Both give *mission time* (s; negative during warm-up) and let a fixed-rate loop
wait for the next tick's deadline. A loop computes tick ``k`` at mission time
``k dt``, so every process on the same clock agrees on ``k`` without talking.
"""

from __future__ import annotations

import threading
import time


class Clock:
    def now(self) -> float | None:
        raise NotImplementedError

    def wait_until(self, t: float, stop: threading.Event, timeout: float = 1.0) -> bool:
        """Block until mission time ``t`` (True) or until ``stop`` or ``timeout`` wall seconds (False)."""
        raise NotImplementedError

    def lateness(self, t: float) -> float:
        """Wall seconds since mission time ``t`` came: a loop's tick jitter."""
        raise NotImplementedError


class WallClock(Clock):
    """Mission time = wall time - ``epoch`` (Unix seconds); processes share the epoch (NTP/GPS-synced hosts)."""

    def __init__(self, epoch: float):
        self.epoch = epoch

    def now(self) -> float:
        return time.time() - self.epoch

    def wait_until(self, t: float, stop: threading.Event, timeout: float = 1.0) -> bool:
        delay = t - self.now()
        if delay > timeout:
            stop.wait(timeout)
            return False
        if delay > 0 and stop.wait(delay):
            return False
        return not stop.is_set()

    def lateness(self, t: float) -> float:
        return self.now() - t


class SimClock(Clock):
    """Mission time from the world's clock samples; ``update`` is called from the clock subscriber."""

    def __init__(self) -> None:
        self._t: float | None = None
        self._arrived = 0.0  # monotonic wall time of the latest sample
        self._cv = threading.Condition()
        self.speed = 1.0

    def update(self, t: float, speed: float) -> None:
        with self._cv:
            if self._t is None or t > self._t:
                self._t = t
                self._arrived = time.monotonic()
                self.speed = speed
                self._cv.notify_all()

    def now(self) -> float | None:
        return self._t

    def wait_until(self, t: float, stop: threading.Event, timeout: float = 1.0) -> bool:
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._t is None or self._t < t - 1e-9:
                left = deadline - time.monotonic()
                if left <= 0 or stop.is_set():
                    return False
                self._cv.wait(min(left, 0.05))
        return not stop.is_set()

    def lateness(self, t: float) -> float:
        """Since the latest clock sample arrived (the one that released tick ``t``, unless the loop fell behind)."""
        with self._cv:
            behind = 0.0 if self._t is None else max(self._t - t, 0.0) / max(self.speed, 1e-9)
            return time.monotonic() - self._arrived + behind
