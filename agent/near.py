"""Who is near: the robots an agent hears announce their bodies (protocol kind ``near``), for the safety filter.

Who is near is not who is a neighbour: the consensus graph says whom a robot averages with, safety needs every
robot within range. Each robot announces its point, the velocity it commands that point to and its radius every
tick, on a key that names its cell of the swarm frame (``Keys.near``); a robot subscribes to the cells around its
own (:func:`cells_around`), so a large swarm does not send everything to everyone, and to its graph neighbours'
announcements wherever they are (``Keys.near_any_cell``): the graph is connected, so every robot is heard by
someone, and a graph neighbour that falls silent has stopped, not gone out of earshot.

A robot that falls silent stays in the table at its last point: its body is still there. core.safety inflates it
with the age of what was heard. Each announcement passes on the silent robots its sender holds, so a robot that
comes near one after it fell silent knows of it too. An entry is replaced only by a newer word of the same robot.
It goes when the operator clears it (``swarm clear``: the body was carried off): no word of that robot said before
the order is taken again, heard or passed on, and a word said after it (the robot is back) is.
"""

from __future__ import annotations

import math
from typing import Any

from swarmshape.core.safety import SafetyParams, Seen, distance_at, stays_a_body
from swarmshape.plausible import TIME_WINDOW_S
from swarmshape.protocol import MAX_SILENT, Order, ProtocolError

MAX_RADIUS_M = 10.0  # a robot's announced radius above this is no robot's
FUTURE_S = 0.5  # an announcement stamped further ahead of the receiver's clock than this is refused
CLEAR_FRESH_S = 30.0  # an operator's clear given longer ago than this (by the wall clock) is a replay: refused


def cell_of(x: float, y: float, size: float) -> tuple[int, int]:
    return math.floor(x / size), math.floor(y / size)


def cells_around(cell: tuple[int, int]) -> list[tuple[int, int]]:
    return [(cell[0] + dx, cell[1] + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]


class Cleared:
    """The operator's clears: for each robot cleared, the swarm time up to which its words are no body (the
    time the order was heard: a silent robot said nothing after). One entry per robot of the scenario at most."""

    def __init__(self, ids: list[int]):
        self.ids = set(ids)
        self.until: dict[int, float] = {}

    def take(self, m: dict[str, Any], now: float, wall: float) -> int:
        """An operator's ``clear`` message heard at swarm time ``now`` and wall time ``wall``: the robot it clears;
        raises ProtocolError for a robot not of the swarm or an order from the future or long ago (a replay)."""
        j = m["robot"]
        if j not in self.ids:
            raise ProtocolError("unknown_robot", f"clear of robot {j}")
        if not -CLEAR_FRESH_S <= m["t"] - wall <= TIME_WINDOW_S:
            raise ProtocolError("implausible_time", f"clear given at {m['t']:.3f}, {wall - m['t']:.1f} s ago")
        self.until[j] = max(self.until.get(j, -math.inf), now)
        return j

    def refuses(self, j: int, t: float) -> bool:
        """Whether a word of robot ``j`` said at ``t`` is one the operator cleared."""
        return t <= self.until.get(j, -math.inf)


class NearTable:
    """The latest announcement of each other robot of the swarm, bounded by the scenario's robots."""

    def __init__(self, rid: int, ids: list[int], p: SafetyParams, cleared: Cleared | None = None,
                 neighbours: frozenset[int] = frozenset()):
        """``neighbours``: the robots it hears wherever they are (its graph neighbours): their silence is a body."""
        self.rid, self.ids, self.size, self.silent_after_s = rid, set(ids), p.cell_m, p.silent_after_s
        self.neighbours = neighbours
        self.order = Order()
        self.cleared = cleared or Cleared(ids)
        # id -> t, x, y, vx, vy, r, and whether its silence would mean it stopped there (core.safety.stays_a_body)
        self.latest: dict[int, tuple[float, float, float, float, float, float, bool]] = {}

    def take(self, key_cell: tuple[int, int], m: dict[str, Any], now: float,
             here: tuple[float, float, float, float, float] = (math.nan,) * 5) -> None:
        """A validated announcement that came on the key of ``key_cell``, heard ``here`` (this robot's own last
        announcement: t, x, y, vx, vy); raises ProtocolError if no honest robot
        sends it (not a robot of the swarm, from the future, an absurd radius, a point outside its key's
        cell: a robot announces in the cell it is in)."""
        j = m["id"]
        if j == self.rid:  # its own, heard in its own cell
            return
        if j not in self.ids:
            raise ProtocolError("unknown_robot", f"near from robot {j}")
        if m["t"] > now + FUTURE_S:
            raise ProtocolError("implausible_time", f"near t = {m['t']:.3f} s at {now:.3f} s")
        if not 0 < m["radius"] <= MAX_RADIUS_M:
            raise ProtocolError("implausible_radius", f"near radius {m['radius']:.3g} m")
        if cell_of(m["x"], m["y"], self.size) != key_cell:
            raise ProtocolError("wrong_cell", f"near ({m['x']:.2f}, {m['y']:.2f}) on the key of cell {key_cell}")
        self.order.check(j, m)
        if self.cleared.refuses(j, m["t"]):
            raise ProtocolError("cleared", f"near of robot {j} at t = {m['t']:.3f} s, cleared by the operator")
        ht, hx, hy, hvx, hvy = here
        word = (m["x"], m["y"], m["vx"], m["vy"])
        deep = j in self.neighbours or stays_a_body(distance_at(word, (hx, hy), ht - m["t"]),
                                                    math.hypot(m["vx"] - hvx, m["vy"] - hvy), self.silent_after_s,
                                                    self.size)
        self.latest[j] = (m["t"], m["x"], m["y"], m["vx"], m["vy"], m["radius"], deep)
        for s, x, y, vx, vy, r, t in m.get("silent", ()):  # robots the sender holds that fell silent
            held = self.latest.get(s)  # taken if newer than what it holds, or as new as a word it would forget
            if s != self.rid and s in self.ids and t <= m["t"] and 0 < r <= MAX_RADIUS_M and not \
                    self.cleared.refuses(s, t) and (held is None or held[0] < t or (held[0] == t and not held[6])):
                self.latest[s] = (t, x, y, vx, vy, r, True)

    def forget_cleared(self) -> None:
        """Drop what the operator cleared (Cleared.take)."""
        for j in [j for j, e in self.latest.items() if self.cleared.refuses(j, e[0])]:
            del self.latest[j]

    def bodies(self, now: float) -> list[int]:
        """The robots it holds as fallen silent where it heard them, at most protocol.MAX_SILENT (its telemetry
        says them, for the operator)."""
        return sorted(e[0] for e in self.silent(now, 0.0, 0.0))

    def seen(self, now: float) -> list[Seen]:
        """The robots it counts: heard lately, or fallen silent where it heard them (not gone out of earshot)."""
        return [Seen(j, x, y, vx, vy, r, max(0.0, now - t)) for j, (t, x, y, vx, vy, r, deep) in self.latest.items()
                if deep or now - t <= self.silent_after_s]

    def silent(self, now: float, x: float, y: float) -> list[list]:
        """The robots it holds that fell silent where it heard them (unheard for ``silent_after_s``), nearest first,
        at most protocol.MAX_SILENT: its announcements pass them on, so a robot that comes near one later knows it
        is there."""
        out = sorted(((x - bx) ** 2 + (y - by) ** 2, [j, bx, by, vx, vy, r, t])
                     for j, (t, bx, by, vx, vy, r, deep) in self.latest.items()
                     if deep and now - t > self.silent_after_s)
        return [e for _, e in out[:MAX_SILENT]]
