"""The operator's stop (``swarm stop`` / ``swarm resume``): which order wins, and the latch that keeps it.

An order is ``(t, seq, stop)``: ``t`` the operator's wall clock (Unix seconds) when it was given, ``seq`` what
breaks a tie of ``t``. Every receiver keeps the newest order it took (:func:`newest`, a pure rule) and a robot
moves only while that order is not a stop. An agent also keeps it in a latch file (:class:`StopLatch`), written
atomically when it changes, and starts from the newest order of its host's latch files, so an agent that
restarts comes back as stopped as it was.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .plausible import TIME_WINDOW_S

# An order stamped further than this ahead of the receiver's wall clock is dropped: taken, a resume from an hour
# ahead would make every real stop of that hour "older" and ignored. The operator's console and the robots' hosts
# must agree on the time within it, as the bridges' states (Unix time) must already.
MAX_AHEAD_S = TIME_WINDOW_S
REASON_CHARS = 256  # as protocol strings

TAKEN, DUPLICATE, NOT_NEWER = "taken", "duplicate", "not_newer"  # verdicts of newest() on a well-formed order


@dataclass(frozen=True)
class StopOrder:
    """One order: stop every robot (``stop``) or release them, given at operator time ``t``."""

    t: float
    seq: int
    stop: bool
    reason: str = ""

    @property
    def rank(self) -> tuple[float, int, bool]:
        """What orders two orders: ``t``, then ``seq``, then a stop above a resume (two orders that tie on
        ``t`` and ``seq`` but disagree are resolved to the safe one, whatever order they arrive in)."""
        return (self.t, self.seq, self.stop)

    @classmethod
    def from_message(cls, m: dict[str, Any]) -> StopOrder:
        """From a decoded ``stop`` message."""
        return cls(t=m["t"], seq=m["seq"], stop=m["stop"], reason=m.get("reason", ""))

    def to_dict(self) -> dict[str, Any]:
        return {"t": self.t, "seq": self.seq, "stop": self.stop, "reason": self.reason}


def order_problem(order: StopOrder, now: float) -> str | None:
    """Why ``order`` may not be taken by a receiver whose wall clock says ``now`` (a drop reason), or None."""
    if not (isinstance(order.t, (int, float)) and not isinstance(order.t, bool) and math.isfinite(order.t)):
        return "bad_field"
    if not (isinstance(order.seq, int) and not isinstance(order.seq, bool) and order.seq >= 0):
        return "bad_field"
    if not isinstance(order.stop, bool) or not (isinstance(order.reason, str) and len(order.reason) <= REASON_CHARS):
        return "bad_field"
    if order.t > now + MAX_AHEAD_S:
        return "implausible_future"
    return None


def newest(held: StopOrder | None, offered: StopOrder, now: float) -> tuple[StopOrder | None, str]:
    """The order a receiver holds after ``offered`` arrives, and the verdict on it: TAKEN, DUPLICATE (the same
    rank again: a copy), NOT_NEWER, or the reason it is malformed (:func:`order_problem`; the held order stays).

    Assumes ``held`` was itself taken by this rule. Then the order held after any sequence of arrivals is the one
    of highest :attr:`StopOrder.rank` among the well-formed ones, whatever order they came in; a copy changes
    nothing; and nothing from the past can displace a newer order. The only time-dependent check is the bound on
    the future (MAX_AHEAD_S): an order dropped for it now is not reconsidered later."""
    problem = order_problem(offered, now)
    if problem is not None:
        return held, problem
    if held is None or offered.rank > held.rank:
        return offered, TAKEN
    return held, DUPLICATE if offered.rank == held.rank else NOT_NEWER


# ----------------------------------------------------------------------------- the latch file
class LatchError(ValueError):
    """A latch file that cannot be read or written."""


def read_latch(path: Path) -> StopOrder | None:
    """The order kept in ``path``; None when there is no file (no order was ever taken there). Raises LatchError
    for a file that is there but is no order."""
    try:
        d = json.loads(path.read_text())
        order = StopOrder(t=d["t"], seq=d["seq"], stop=d["stop"], reason=d.get("reason", ""))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise LatchError(f"latch {path}: {type(exc).__name__}: {exc}") from None
    if problem := order_problem(order, math.inf):  # the future bound was checked when it was taken
        raise LatchError(f"latch {path}: not an order ({problem})")
    return order


def write_latch(path: Path, order: StopOrder) -> None:
    """Keep ``order`` in ``path``: written beside it and renamed over it, so a crash leaves the old or the new."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w") as f:
            json.dump(order.to_dict(), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise LatchError(f"latch {path}: {exc}") from None


def unreadable(path: Path) -> StopOrder:
    """What a latch file that cannot be read counts as: a stop as new as the newest order it can have held. That
    order was taken by the time the file was last written, and no further than MAX_AHEAD_S ahead of its host's
    clock then, so only an order given after that releases it."""
    try:
        written = path.stat().st_mtime
    except OSError:
        written = time.time()
    return StopOrder(t=written + MAX_AHEAD_S, seq=0, stop=True, reason="latch file unreadable")


LATCH_SUFFIX = ".stop"


def latch_path(folder: Path, rid: int) -> Path:
    """Robot ``rid``'s latch file in its host's latch folder."""
    return folder / f"agent-{rid}{LATCH_SUFFIX}"


class StopLatch:
    """The order one receiver holds, kept in its latch file when it has one (``path``).

    At start-up it holds the newest order of every latch file in that file's folder, its own and those of the
    other agents of its host: an agent that was not running when an order came learns it from them. A latch file
    that is there but unreadable counts as a stop as new as any order it can have held (:func:`unreadable`): an
    agent that cannot tell whether it was stopped does not move until the operator resumes it afresh."""

    def __init__(self, path: Path | None = None):
        self.path = path
        self.problem = ""  # what went wrong with a latch file, if anything
        self.held: StopOrder | None = None
        self._unsaved = False  # an order taken since the last save
        for p in [] if path is None else sorted({path, *path.parent.glob(f"*{LATCH_SUFFIX}")}):
            try:
                order = read_latch(p)
            except LatchError as exc:
                order, self.problem = unreadable(p), str(exc)
            if order is not None:
                self.held, _ = newest(self.held, order, math.inf)  # each was checked when it was taken

    @property
    def stopped(self) -> bool:
        return self.held is not None and self.held.stop

    def offer(self, order: StopOrder, now: float) -> str:
        """Apply :func:`newest`; returns the verdict. A taken order waits for :meth:`save`."""
        self.held, verdict = newest(self.held, order, now)
        self._unsaved = self._unsaved or verdict == TAKEN
        return verdict

    def save(self) -> str:
        """Write the order held to the file if it changed (the agent: once a tick, so a flood of orders costs one
        write a tick, not one each). Returns why the write failed, or "". A file that cannot be written costs the
        latch across a restart, not the order: it is held all the same."""
        if not self._unsaved or self.path is None or self.held is None:
            return ""
        self._unsaved = False
        try:
            write_latch(self.path, self.held)
        except LatchError as exc:
            self.problem = str(exc)
            return self.problem
        self.problem = ""
        return ""
