"""Who is near: the robots an agent hears announce their bodies (protocol kind ``near``), for the safety filter.

Who is near is not who is a neighbour: the consensus graph says whom a robot averages with, safety needs every
robot within range. Each robot announces its point, the velocity it commands that point to and its radius every
tick, on a key that names its cell of the swarm frame (``Keys.near``); a robot subscribes to the cells around its
own (:func:`cells_around`), so a large swarm does not send everything to everyone.

A robot that falls silent stays in the table at its last point: its body is still there. core.safety inflates it
with the age of what was heard. An entry is replaced only by a newer announcement of the same robot.
"""

from __future__ import annotations

import math
from typing import Any

from swarmshape.core.safety import SafetyParams, Seen
from swarmshape.protocol import Order, ProtocolError

MAX_RADIUS_M = 10.0  # a robot's announced radius above this is no robot's
FUTURE_S = 0.5  # an announcement stamped further ahead of the receiver's clock than this is refused


def cell_size(p: SafetyParams) -> float:
    """The side of a cell: the farthest a body can be and still constrain a robot (its range beyond the largest
    separation and the inflation of a silent robot), so the cells around a robot's own hold every such body."""
    return p.range_m + 2 * p.min_separation + p.stop_distance


def cell_of(x: float, y: float, size: float) -> tuple[int, int]:
    return math.floor(x / size), math.floor(y / size)


def cells_around(cell: tuple[int, int]) -> list[tuple[int, int]]:
    return [(cell[0] + dx, cell[1] + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]


class NearTable:
    """The latest announcement of each other robot of the swarm, bounded by the scenario's robots."""

    def __init__(self, rid: int, ids: list[int], p: SafetyParams):
        self.rid, self.ids, self.size = rid, set(ids), cell_size(p)
        self.order = Order()
        self.latest: dict[int, tuple[float, float, float, float, float, float]] = {}  # id -> t, x, y, vx, vy, r

    def take(self, key_cell: tuple[int, int], m: dict[str, Any], now: float) -> None:
        """A validated announcement that came on the key of ``key_cell``; raises ProtocolError if no honest robot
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
        self.latest[j] = (m["t"], m["x"], m["y"], m["vx"], m["vy"], m["radius"])

    def seen(self, now: float) -> list[Seen]:
        return [Seen(j, x, y, vx, vy, r, max(0.0, now - t)) for j, (t, x, y, vx, vy, r) in self.latest.items()]
