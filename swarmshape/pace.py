"""The simulation clock slowed to what the agents sustain, and sped up again when they keep up.

A simulated run asks for a speed (``swarm run --speed``). When the machine cannot run every agent's tick in
time at that speed, the agents skip ticks (a skipped tick sends no command and no consensus message: to the
neighbours it looks like a lossy link, and at ``--speed 4`` on two cores the swarm flew apart). The world
reads the agents' own counts of skipped ticks from their telemetry and paces its clock: :class:`Pace` is the
rule, a pure step over explicit state, so that it is tested without processes.

No one robot's report moves the clock alone: the share paced on is the worst robot's, but at most CORROBORATION times
the second-worst's (:meth:`SkipMeter.share`), so telemetry forged on one robot's key in an open swarm (1200 such
messages once slowed a world from x0.69 to x0.17) does not slow the whole swarm, while a machine that cannot keep up
makes every agent skip (they share its cores) and is paced on its worst.

The rule is multiplicative decrease, slow increase, with a memory: once that share has been more than
``SLOW_ABOVE`` of its ticks in ``OVER_WINDOWS`` windows in a row, each such window cuts the speed in proportion
(by the share skipped, at most by half; a single window's spike, such as a host's processes starting, is no
overload) and sets the clock's limit to ``HOLD_BELOW`` of the speed that proved too fast. After ``QUIET_WINDOWS``
windows in a row below ``FAST_BELOW`` the clock grows by ``SPEED_UP`` up to that limit and no further, so that it
settles below what overloaded the machine instead of climbing back into it every few windows. The machine's
load may fall, so after ``probe_after`` quiet windows at the limit it probes: the limit rises by ``SPEED_UP``
(never beyond the speed asked). A probe that overloads puts the limit back where it held and doubles the wait
before the next (up to ``MAX_PROBE_WINDOWS``); one that holds ``PROBE_WINDOWS`` windows is the new limit. Between
the two thresholds the clock holds, so that it does not hunt. The agents' timeouts are in mission time, so a
slower clock gives a slow agent more wall time and no neighbour drops it for being slow.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# Share of its ticks the worst agent skipped in a window that says "cannot keep up". Not every skip is overload:
# on a loaded 2-core machine the paper's agents skip 1.5-6 % of their ticks at speed 1 (wake-ups collide), and that
# share hardly falls with the speed; pacing on it only drove the clock down (x0.35 for a run asked x4).
SLOW_ABOVE = 0.10
FAST_BELOW = 0.01  # ... and that says "keeps up easily"
QUIET_WINDOWS = 2
OVER_WINDOWS = 2  # windows in a row over SLOW_ABOVE before the clock slows (then each further one slows it)
SPEED_UP = 1.25
HOLD_BELOW = 0.9  # after a cut the clock rises to this share of the speed that proved too fast, and holds there
PROBE_WINDOWS = 10  # quiet windows in a row at the limit before the first probe above it
MAX_PROBE_WINDOWS = 80  # the longest wait between probes, after probes that failed
MIN_SHARE = 0.05  # the clock never goes below this share of the speed asked
CORROBORATION = 2.0  # the share paced on is at most this many times the second-worst robot's


@dataclass
class Pace:
    asked: float
    speed: float = field(init=False)
    limit: float = field(init=False)  # the fastest the clock rises to: below the last speed that proved too fast
    quiet: int = field(default=0, init=False)  # windows in a row under FAST_BELOW
    over: int = field(default=0, init=False)  # windows in a row over SLOW_ABOVE
    probe_after: int = field(default=PROBE_WINDOWS, init=False)
    held: float | None = field(default=None, init=False)  # while a probe is on: the limit that held before it

    def __post_init__(self) -> None:
        if not self.asked > 0:
            raise ValueError(f"speed must be > 0, got {self.asked}")
        self.speed = self.limit = self.asked

    def update(self, skip_share: float) -> float:
        """The speed after a window whose agents skipped ``skip_share`` of their ticks (:meth:`SkipMeter.share`)."""
        floor = self.asked * MIN_SHARE
        if skip_share > SLOW_ABOVE:
            self.quiet = 0
            self.over += 1
            if self.over >= OVER_WINDOWS:  # sustained: one window's spike (start-up, a host restarting) is not
                if self.held is not None:  # the probe overloaded: back to what held, and wait longer for the next
                    self.limit, self.held = self.held, None
                    self.probe_after = min(MAX_PROBE_WINDOWS, 2 * self.probe_after)
                else:
                    self.limit = max(floor, HOLD_BELOW * self.speed)
                self.speed = min(self.limit, max(floor, self.speed * max(0.5, 1.0 - skip_share)))
            return self.speed
        self.over = 0
        if skip_share >= FAST_BELOW or self.speed >= self.asked:
            self.quiet = 0
            return self.speed
        self.quiet += 1
        if self.speed < self.limit:
            if self.quiet >= QUIET_WINDOWS:
                self.quiet = 0
                self.speed = min(self.limit, self.speed * SPEED_UP)
            return self.speed
        if self.held is not None and self.quiet >= PROBE_WINDOWS:  # the probe held: its limit is the machine's
            self.held, self.probe_after = None, PROBE_WINDOWS
        if self.quiet >= self.probe_after:
            self.quiet = 0
            self.held = self.limit
            self.speed = self.limit = min(self.asked, self.limit * SPEED_UP)
        return self.speed


class SkipMeter:
    """Each agent's skipped ticks between two reads, from the cumulative counts in its telemetry."""

    def __init__(self, rate_hz: float):
        self.rate_hz = rate_hz
        self._last: dict[int, tuple[float, int]] = {}  # robot -> (mission time, skipped) at the last read

    def share(self, latest: dict[int, tuple[float, int]]) -> float | None:
        """The share of ticks skipped since the last read by the worst robot, at most CORROBORATION times the
        second-worst's (the one robot's, when only one reports); ``latest``: robot -> (mission time, cumulative
        skipped) of its newest telemetry. None until some robot has two reads a tick or more apart."""
        shares = []
        for rid, (t, skipped) in latest.items():
            prev = self._last.get(rid)
            if prev is not None and t > prev[0] and skipped >= prev[1]:
                ticks = (t - prev[0]) * self.rate_hz
                if ticks >= 1.0:
                    shares.append(min(1.0, (skipped - prev[1]) / ticks))
            if prev is None or t > prev[0] or skipped < prev[1]:  # a restarted agent counts from 0 again
                self._last[rid] = (t, skipped)
        if not shares:
            return None
        shares.sort()
        return min(shares[-1], CORROBORATION * shares[-2]) if len(shares) > 1 else shares[0]
