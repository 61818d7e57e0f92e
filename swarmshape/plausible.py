"""Plausibility: what a well-formed message says, judged against what its receiver knows.

:func:`swarmshape.protocol.decode` checks a message's form (types, finiteness, sizes, the sender's id);
a message can pass it and still be hostile: a clock an hour ahead, a mission at 1e308 m/s, a start time
in the year 2050. The checks here take decoded values and the receiver's own knowledge (its clock, its
scenario's robots, the limits stated below) and raise :class:`ProtocolError` with a reason starting
``implausible_`` (counted like any other drop). They are plain functions over decoded values, apart from
the decoder, so either can change without the other. A sender's bad message costs that message: nothing
here keeps state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .protocol import ProtocolError
from .trajectory import Trajectory, Waypoints

TIME_WINDOW_S = 5.0  # a message's own t may differ from the receiver's clock by at most this
MISSION_HORIZON_S = 3600.0  # a mission may start at most this long after the receiver's now
MAX_PENDING_MISSIONS = 8  # missions waiting for their start; more are dropped (agent/robot.py MissionPlan)
MAX_CLOCK_SPEED = 1000.0  # simulated seconds per wall second a world may claim
MAX_POSITION_M = 1e6  # |x|, |y| of a desired shape's centre
MAX_SPREAD_M = 1e4  # s1, s2 of a desired shape
MAX_TURN_RATE = 100.0  # |d theta / dt| of a desired shape (rad/s)
MAX_SPREAD_RATE = 1e3  # |d s / dt| (m/s)
SPAN_SAMPLES = 2001  # a trajectory is evaluated at this many instants of its span (and its waypoints' ends)


@dataclass(frozen=True)
class Limits:
    """What a receiver accepts of a desired trajectory; ``max_speed`` is the centre's speed (m/s)."""

    max_speed: float
    end_s: float  # the mission time the receiver runs to: a trajectory is checked up to here

    @classmethod
    def for_scenario(cls, sc: Any) -> Limits:
        """Four times the vehicles' top speed: a shape moving faster than that cannot be tracked anyway."""
        return cls(max_speed=4.0 * sc.vehicle.max_speed, end_s=sc.duration_s)


def _bad(reason: str, detail: str) -> ProtocolError:
    return ProtocolError(f"implausible_{reason}", detail)


def check_time(t: float, now: float, what: str, window_s: float = TIME_WINDOW_S) -> float:
    """``t`` (a message's own time) within ``window_s`` of the receiver's clock ``now``."""
    if not (math.isfinite(t) and abs(t - now) <= window_s):
        raise _bad("time", f"{what} t = {t:.6g} s, receiver's clock {now:.6g} s (window {window_s:g} s)")
    return t


def check_tick(k: int, k_now: int, ahead: int, behind: int, what: str) -> int:
    """A tick index no further than ``ahead`` ticks ahead of, or ``behind`` ticks behind, the receiver's."""
    if not k_now - behind <= k <= k_now + ahead:
        raise _bad("tick", f"{what} k = {k} at the receiver's tick {k_now}")
    return k


def check_clock(m: dict[str, Any]) -> dict[str, Any]:
    """A clock sample's speed-up factor in (0, MAX_CLOCK_SPEED] (the jump in t is the clock's to judge)."""
    if not 0.0 < m["speed"] <= MAX_CLOCK_SPEED:
        raise _bad("clock", f"speed {m['speed']:.6g} outside (0, {MAX_CLOCK_SPEED:g}]")
    return m


def check_start(start: Any, now: float) -> None:
    """A mission's start within MISSION_HORIZON_S of ``now``, checked on the received map before the trajectory is
    built: building a waypoint path imports scipy.interpolate (some 50 MB), which a refused mission must not cost.
    A start that is not a number is left to the trajectory's own checks."""
    if isinstance(start, (int, float)) and not isinstance(start, bool) and not start <= now + MISSION_HORIZON_S:
        raise _bad("mission", f"start {start:.6g} s is more than {MISSION_HORIZON_S:g} s after now ({now:.6g})")


def check_trajectory(traj: Trajectory, now: float, limits: Limits) -> Trajectory:
    """A mission's trajectory: starts within MISSION_HORIZON_S of ``now`` and is finite and within the stated
    limits over its whole span (from its start, or now if later, to the receiver's end, and to the end of a
    waypoint path)."""
    check_start(traj.start, now)
    t0 = max(traj.start, now)
    t1 = max(limits.end_s, t0 + 1.0)
    t = np.linspace(t0, t1, SPAN_SAMPLES)
    if isinstance(traj, Waypoints):
        t = np.concatenate([t, traj.start + traj.length / traj.speed * np.linspace(0.0, 1.0, SPAN_SAMPLES)])
    zeta, rate = traj.evaluate(t)  # absurd parameters come out not finite, without numpy's warnings
    speed = np.hypot(rate[:, 0], rate[:, 1])
    checks = [
        (np.isfinite(zeta).all() and np.isfinite(rate).all(), "it is not finite"),
        (np.abs(zeta[:, :2]).max() <= MAX_POSITION_M, f"its centre leaves |x|, |y| <= {MAX_POSITION_M:g} m"),
        (((zeta[:, 3:] >= 0) & (zeta[:, 3:] <= MAX_SPREAD_M)).all(), f"a spread leaves [0, {MAX_SPREAD_M:g}] m"),
        (speed.max() <= limits.max_speed, f"its centre moves faster than {limits.max_speed:g} m/s"),
        (np.abs(rate[:, 2]).max() <= MAX_TURN_RATE, f"it turns faster than {MAX_TURN_RATE:g} rad/s"),
        (np.abs(rate[:, 3:]).max() <= MAX_SPREAD_RATE, f"a spread changes faster than {MAX_SPREAD_RATE:g} m/s"),
    ]
    for ok, why in checks:
        if not ok:
            raise _bad("mission", f"{traj.kind} from t = {t0:.6g} to {t1:.6g} s: {why}")
    return traj
