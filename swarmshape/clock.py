"""Two clocks, one code path: the world's simulation clock, or the wall clock from a shared epoch.

Both give *mission time* (s; negative during warm-up) and let a fixed-rate loop
wait for the next tick's deadline. A loop computes tick ``k`` at mission time
``k dt``, so every process on the same clock agrees on ``k`` without talking.
"""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Callable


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


RESYNC_S = 1.0  # wall seconds a stream of samples the clock refuses must run before the clock takes it
AHEAD_REFILL_S = 10.0  # wall seconds in which a spent ahead budget (SimClock.ahead_budget_s) is whole again


class SimClock(Clock):
    """Mission time from the world's clock samples; ``update`` is called from the clock subscriber.

    Holdover: ``holdover_s`` mission seconds after a sample the clock runs on from it at its speed, up to
    ``end``, so a tick whose sample does not come (lost, the world cut off by the network, or stalled) is
    released ``holdover_s`` late: on a lost sample the loop ticks a little late instead of a tick late;
    cut off, its vehicle state goes stale and it commands stops, its neighbours time out, liveliness
    changes are handled. The next sample sets the clock again, also back: a loop that ticked ahead then
    waits for the world to reach its next tick (ticks never repeat). ``holdover_s=None`` (the default):
    the clock stops while no sample comes. It runs on at most ``run_on_s`` past its latest sample, then stops
    (it ran on to ``end`` once, and one forged sample at speed 1000 took every agent to the scenario's end).
    ``max_speed``: the speed the world was asked for; ``ahead_budget_s``: how far samples may move the clock
    ahead of its reckoning in all (:meth:`_within_budget`). ``wall`` is the monotonic wall clock it reckons
    with (a test's own). :func:`world_clock` is the one configuration every process of a swarm uses.
    """

    def __init__(self, holdover_s: float | None = None, end: float | None = None, max_jump_s: float = 1.0,
                 resync_after: int = 100, wall: Callable[[], float] = time.monotonic, max_speed: float | None = None,
                 run_on_s: float | None = None, ahead_budget_s: float | None = None) -> None:
        self._t: float | None = None
        self._arrived = 0.0  # monotonic wall time of the latest sample
        self._wall = wall
        # the furthest any taken sample says the clock is, projected to _reach_wall: a sample that came late moves
        # the clock (back, maybe) but not this, so the fresh samples behind it are not taken for a jump ahead
        self._reach, self._reach_wall = 0.0, 0.0
        self._cv = threading.Condition()
        self.speed = 1.0
        self.holdover_s = holdover_s
        self.run_on_s = run_on_s  # in holdover the clock runs on at most this far past its latest sample, then stops
        self.end = end
        self.max_jump_s, self.resync_after = max_jump_s, resync_after
        self.max_speed = max_speed  # a sample claiming a faster clock is refused (the speed the world was asked for)
        # how far, in all, taken samples may put the clock ahead of its reckoning; refilled over AHEAD_REFILL_S
        self.ahead_budget_s = ahead_budget_s
        self._ahead_left, self._ahead_wall = ahead_budget_s or 0.0, wall()
        self.rejected = 0  # samples not taken: backwards, or jumping ahead
        self.refusal = ""  # why the latest sample refused was: a drop reason (implausible_speed, implausible_jump)
        # the samples refused since the last one taken, as a running clock: (samples, since, t, wall)
        self._stream: tuple[int, float, float, float] | None = None

    def _now(self, wall: float) -> float | None:
        if self._t is None or self.holdover_s is None:
            return self._t
        run_on = (wall - self._arrived) * self.speed - self.holdover_s
        if run_on <= 0:
            return self._t
        if self.run_on_s is not None:
            run_on = min(run_on, self.run_on_s)
        t = self._t + run_on
        return t if self.end is None else max(self._t, min(t, self.end))

    def update(self, t: float, speed: float) -> bool:
        """Take a sample unless it goes back, or jumps by more than ``max_jump_s`` ahead of where the samples
        taken say the clock is now (a forged or stale world): a sample that is not taken changes nothing. A
        world's own samples never jump (it cannot run faster than its speed times the wall time). Where the
        clock is, is reckoned from the furthest sample taken, not the latest: after a stall the samples held up
        on the way come in a burst, and the fresh ones right after them are seconds ahead of the late ones (the
        first version reckoned from the latest, took a late one and then refused every fresh sample as a jump:
        in a netlab run at 30 % loss an agent ticked 1.2-1.8 s behind its neighbours, which refused its messages,
        for the rest of the run). A world slower than the speed it announces (a lock-step run's waits for its
        agents) leaves that reckoning ahead of its clock by what it lags, which loosens the check by as much and
        admits no honest sample it refused before. Refused samples are taken only as a stream that runs as a
        world's clock does: ``resync_after`` samples in a row, none taken between, each after the one before it
        and within ``max_jump_s`` of where that one says the clock is, over at least :data:`RESYNC_S` of wall
        time. Behind the clock, such a stream is the world when the sample the clock started from was a forged
        one. Ahead of it, a world that sped up while this clock heard nothing of it (its pace rule restores the
        asked speed) is ahead of any reckoning from before; the first version refused such a world for good,
        and a partitioned host's agents ticked behind their neighbours to the end of a netlab run. A flood of
        one forged time, or of jumps at once, is never taken. A stream behind was once taken on its count alone:
        in a fresh-clone run of the hostile tests 100 samples of a forged flood of one time 10 s behind came in
        a row, and the supervisor's clock went back 10 s. Returns whether it was."""
        with self._cv:
            wall = self._wall()
            if self.max_speed is not None and speed > self.max_speed:
                self.rejected += 1
                self.refusal = "implausible_speed"
                return False
            reach = t
            if self._t is not None:
                expected = self._reckon(self._reach, self._reach_wall, wall, self.speed)
                if not (self._t < t <= expected + self.max_jump_s and self._within_budget(t - expected, wall)):
                    self.rejected += 1
                    if not self._in_stream(t, speed, wall):
                        self.refusal = "implausible_jump"
                        return False
                else:
                    reach = max(t, expected)
            self._t, self._arrived, self.speed = t, wall, speed
            self._reach, self._reach_wall = reach, wall
            self._stream = None
            self._cv.notify_all()
            return True

    def _within_budget(self, ahead: float, wall: float) -> bool:
        """Whether a sample ``ahead`` of the reckoning fits the ahead budget (which it then spends). One forged
        sample moves the clock ahead at most by the budget, and a ratchet of them, each just inside the jump,
        by no more in all (the first version took each: 60 samples each 0.45 s ahead put every agent's clock at
        the scenario's end). A world's own samples are ahead of the reckoning only by how much faster one came
        than the fastest before it."""
        if self.ahead_budget_s is None or ahead <= 0:
            return True
        self._ahead_left = min(self.ahead_budget_s, self._ahead_left
                               + (wall - self._ahead_wall) * self.ahead_budget_s / AHEAD_REFILL_S)
        self._ahead_wall = wall
        if ahead > self._ahead_left:
            return False
        self._ahead_left -= ahead
        return True

    @staticmethod
    def _reckon(t: float, since: float, wall: float, speed: float) -> float:
        """Where a sample of ``t``, taken at wall time ``since``, says the clock is at ``wall``."""
        return t + (wall - since) * speed

    def _in_stream(self, t: float, speed: float, wall: float) -> bool:
        """Count ``t``, refused, into the stream of such samples; whether the stream is now taken."""
        a = self._stream
        if a is not None and a[2] < t <= self._reckon(a[2], a[3], wall, speed) + self.max_jump_s:
            n, since = a[0] + 1, a[1]
        else:
            n, since = 1, wall
        self._stream = (n, since, t, wall)
        return n >= self.resync_after and wall - since >= RESYNC_S

    def now(self) -> float | None:
        with self._cv:
            return self._now(self._wall())

    def wait_until(self, t: float, stop: threading.Event, timeout: float = 1.0) -> bool:
        deadline = self._wall() + timeout
        with self._cv:
            while True:
                wall = self._wall()
                now = self._now(wall)
                if now is not None and now >= t - 1e-9:
                    break
                left = deadline - wall
                if left <= 0 or stop.is_set():
                    return False
                wait = min(left, 0.05)
                if now is not None and self.holdover_s is not None and (self.end is None or t <= self.end) \
                        and (self.run_on_s is None or t <= self._t + self.run_on_s):
                    # holdover may reach t before a sample comes: wake then
                    due = self._arrived + (self.holdover_s + t - self._t) / max(self.speed, 1e-9) - wall
                    wait = min(wait, max(due, 0.0005))
                self._cv.wait(wait)
        return not stop.is_set()

    def lateness(self, t: float) -> float:
        """Since the latest clock sample arrived (the one that released tick ``t``, unless the loop fell behind);
        in holdover, since the clock ran past ``t``."""
        with self._cv:
            wall = self._wall()
            now = self._now(wall)
            if now is not None and self._t is not None and now > self._t:
                return max(now - t, 0.0) / max(self.speed, 1e-9)
            behind = 0.0 if self._t is None else max(self._t - t, 0.0) / max(self.speed, 1e-9)
            return wall - self._arrived + behind


HOLDOVER_TICKS = 0.25  # on the world's clock, a sample this late (in ticks) is taken as lost: the clock runs on
# Cut off from the world, the clock runs on this long and stops: long enough that its vehicle state goes stale and the
# agent commands stops, its neighbours time out, the samples of a world it refuses come as a stream and are taken
# (100 at 50 Hz: 2 s) before it stops, and a host cut off for a few seconds keeps its agents ticking (commanding
# stops, judging their links) until it is back.
RUN_ON_S = 10.0
# How far samples may put the clock ahead of where it reckons the world is, in all (refilled over AHEAD_REFILL_S), and
# one sample at most: a world's own samples come at most that much sooner than the soonest before them.
MAX_AHEAD_S = 0.25


def world_clock(rate_hz: float, end: float, speed: float, lockstep: bool = False,
                wall: Callable[[], float] = time.monotonic) -> SimClock:
    """The clock every process of a simulated run keeps from the world's samples, by one rule (the agents, and the
    supervisor of ``swarm run``): no sample faster than ``speed`` (the speed the world was asked for), no more
    than MAX_AHEAD_S ahead; in holdover it runs on up to RUN_ON_S (never past ``end``). A lock-step clock moves
    only when the world says, and its world runs as fast as its agents answer: no holdover, no ahead budget."""
    max_speed = speed * (1.0 + 1e-9)
    if lockstep:
        return SimClock(max_speed=max_speed, wall=wall)
    return SimClock(holdover_s=HOLDOVER_TICKS / rate_hz, end=end, max_jump_s=MAX_AHEAD_S, max_speed=max_speed,
                    run_on_s=RUN_ON_S, ahead_budget_s=MAX_AHEAD_S, wall=wall)


def freeze_startup_objects() -> None:
    """Before a fixed-rate loop: collect once, then keep every object alive now (modules, classes, the scenario,
    the sessions: some 45 000 in an agent) out of the garbage collector's reach (``gc.freeze``). A full collection
    of them cost an agent 30-40 ms of CPU, and it came at the same tick in every agent of a swarm (they allocate
    alike), so on a shared host it stalled them all at once for a few hundred milliseconds. What a loop allocates
    after is young and short-lived, and collecting it stays cheap."""
    gc.collect()
    gc.freeze()
