"""``swarm status``: the operator's view of a running swarm, in a terminal (over SSH on a field laptop, too).

A read-only zenoh client like ``swarm view`` (identity ``recorder`` in a secured swarm): it hears the agents'
telemetry (mode, tick, loop statistics, the neighbours each one hears), their liveliness tokens, the bridges'
vehicle status, the world's events and its clock, and draws one table, refreshed in place. Without a terminal
(a pipe, a script, a test) or with ``--once`` it listens for ``--wait`` seconds and prints one snapshot (or at
once, of what it heard so far, on Ctrl-C or SIGTERM).

Everything it reads is untrusted: each sample goes through ``protocol.decode`` and the sender order check, what
fails is dropped and counted by kind and reason (the table's footer), text is escaped with
``protocol.printable``, and what it keeps is bounded (at most MAX_ROBOTS rows, MAX_NEIGHBOURS remembered links
per robot, the last ``--events`` events). Subscriptions are ring channels drained by the drawing loop; of each
robot's telemetry only the newest sample of a drain is decoded (the table shows nothing older).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from swarmshape import plausible, protocol
from swarmshape.protocol import VEHICLE_STATUS_TIMEOUT_S, DropCounter, Keys, Order, ProtocolError, printable
from swarmshape.security import add_keys_argument, secured
from swarmshape.transport import ZenohOptions, install_stop_handlers, options_from_env

RING_DEPTH = 4096  # samples a subscription holds between two drains (telemetry: 9 agents at 50 Hz for 9 s)
MAX_ROBOTS = 1024  # rows of the table; samples of further robot ids are dropped (reason too_many_robots)
MAX_NEIGHBOURS = 64  # neighbours remembered per robot, to show a link that was heard and is now lost
SILENT_AFTER_S = 1.0  # a robot whose telemetry is older than this is shown silent (agents send it every tick)
CLOCK_SILENT_S = 1.0  # likewise the world's clock (sent every tick)
EVENT_CHARS = 160  # an event's detail is cut to this many characters
ANSI_HOME, ANSI_CLEAR_LINE, ANSI_CLEAR_BELOW = "\x1b[H", "\x1b[K", "\x1b[J"
ANSI_ALT_SCREEN, ANSI_MAIN_SCREEN = "\x1b[?1049h\x1b[?25l", "\x1b[?25h\x1b[?1049l"


def _count(stats: Any, name: str) -> int | None:
    """A counter of a telemetry ``stats`` map (a map whose content the schema leaves open): None unless it is a
    non-negative integer (a float such as 3.0 is taken; a string, a bool or a negative number is not)."""
    v = stats.get(name) if isinstance(stats, dict) else None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < 2**63 or v != int(v):
        return None
    return int(v)


@dataclass
class RobotRow:
    """What the board knows of one robot; times are the board's monotonic clock."""

    rid: int
    alive: bool | None = None  # its liveliness token: held, gone, or never seen
    heard_at: float | None = None  # its newest telemetry's arrival
    mode: str = ""
    k: int | None = None
    hears: tuple[int, ...] = ()  # the neighbours its newest telemetry says it hears
    heard_once: set[int] = field(default_factory=set)  # every neighbour it was heard to hear, up to MAX_NEIGHBOURS
    skipped: int | None = None
    dropped: int | None = None
    vehicle: dict[str, Any] | None = None
    vehicle_at: float | None = None


class StatusBoard:
    """The swarm as the operator's table: fed decoded messages, drawn as lines of text."""

    def __init__(self, name: str, roster: Iterable[int] = (), graph: dict[int, set[int]] | None = None,
                 events: int = 8):
        self.keys = Keys(name)
        self.roster = frozenset(roster)  # the scenario's robots (empty: whichever are heard)
        self.graph = graph  # the scenario's neighbours of each robot (None: the ones heard)
        self.rows: dict[int, RobotRow] = {i: RobotRow(i) for i in sorted(self.roster)}
        self.events: deque[str] = deque(maxlen=events)
        self.clock: tuple[float, float, float] | None = None  # (t, speed, arrival)
        self.counter = DropCounter()
        self.order = Order()

    # ------------------------------------------------------------------ feeding
    def row(self, rid: int) -> RobotRow:
        """The row of ``rid``, made on first sight; raises ProtocolError for a robot the board does not take."""
        row = self.rows.get(rid)
        if row is None:
            if self.roster:
                raise ProtocolError("unknown_robot", f"robot {rid} is not in the scenario")
            if len(self.rows) >= MAX_ROBOTS:
                raise ProtocolError("too_many_robots", f"robot {rid}: the table holds {MAX_ROBOTS} robots")
            row = self.rows[rid] = RobotRow(rid)
        return row

    def telemetry(self, rid: int, m: dict[str, Any], now: float) -> None:
        row = self.row(rid)
        self.order.check(("telemetry", rid), m)
        row.heard_at, row.mode, row.k = now, m["mode"], m["k"]
        row.hears = tuple(j for j in m["neighbours"][:MAX_NEIGHBOURS] if j != rid)
        for j in row.hears:
            if len(row.heard_once) < MAX_NEIGHBOURS:
                row.heard_once.add(j)
        row.skipped, row.dropped = _count(m["stats"], "skipped"), _count(m["stats"], "dropped")

    def alive(self, rid: int, up: bool) -> None:
        self.row(rid).alive = up

    def vehicle(self, rid: int, m: dict[str, Any], now: float) -> None:
        row = self.row(rid)
        self.order.check(("vehicle", rid), m)
        row.vehicle, row.vehicle_at = m, now

    def event(self, m: dict[str, Any]) -> None:
        detail = printable(m["detail"])
        if len(detail) > EVENT_CHARS:
            detail = detail[:EVENT_CHARS - 3] + "..."
        self.events.append(f"t = {m['t']:8.2f} s  {printable(m['kind'])[:40]}  {detail}")

    def heard_clock(self, m: dict[str, Any], now: float) -> None:
        m = plausible.check_clock(m)
        self.clock = (m["t"], m["speed"], now)

    @property
    def heard_anything(self) -> bool:
        return self.clock is not None or any(r.heard_at is not None or r.alive is not None
                                             for r in self.rows.values())

    # ------------------------------------------------------------------ drawing
    def _links(self, row: RobotRow, now: float) -> str:
        """Each neighbour's link as this robot sees it: ok (both hear each other), one-way (it hears the neighbour,
        the neighbour's newest telemetry does not list it) or lost (a neighbour it does not hear)."""
        expected = self.graph.get(row.rid, set()) if self.graph is not None else row.heard_once
        if row.heard_at is None or now - row.heard_at > SILENT_AFTER_S:
            return "-"
        ok, one_way = [], []
        for j in row.hears:
            other = self.rows.get(j)
            fresh = other is not None and other.heard_at is not None and now - other.heard_at <= SILENT_AFTER_S
            (ok if fresh and row.rid in other.hears else one_way).append(j)
        lost = sorted(set(expected) - set(row.hears))
        parts = [f"ok {_ids(ok)}" if ok else "", f"one-way {_ids(one_way)}" if one_way else "",
                 f"lost {_ids(lost)}" if lost else ""]
        return "  ".join(p for p in parts if p) or "none"

    def _vehicle(self, row: RobotRow, now: float) -> str:
        v = row.vehicle
        if v is None:
            return ""
        if now - row.vehicle_at > VEHICLE_STATUS_TIMEOUT_S:
            return f"silent {now - row.vehicle_at:.0f} s"
        ready = printable(v.get("ready") or "")[:12]
        text = (f"{ready + ' ' if ready else ''}{printable(v['mode'])[:16]} "
                f"{'armed' if v['armed'] else 'disarmed'}{'' if v['heartbeat_ok'] else ' NO HEARTBEAT'}")
        refusal = v.get("refusal")
        return text + (f" refused: {printable(refusal)[:40]}" if refusal else "")

    def lines(self, now: float) -> list[str]:
        """The table as lines of text (no escape codes), as of monotonic time ``now``."""
        alive = sum(r.alive is True for r in self.rows.values())
        if self.clock is None:
            clock = "no clock heard"
        else:
            t, speed, at = self.clock
            clock = f"t = {t:.1f} s  x{speed:.2f}" + (f"  (silent {now - at:.0f} s)" if now - at > CLOCK_SILENT_S
                                                     else "")
        out = [f"swarm {self.keys.name}  {clock}  robots alive {alive}/{len(self.rows)}", "",
               f"{'robot':>5}  {'alive':5}  {'mode':14}  {'tick':>7}  {'skipped':>7}  {'dropped':>7}  links"]
        vehicles = []
        for rid in sorted(self.rows):
            r = self.rows[rid]
            token = {True: "yes", False: "GONE", None: "?"}[r.alive]
            if r.heard_at is None:
                mode = "never heard"
            elif now - r.heard_at > SILENT_AFTER_S:
                mode = f"SILENT {now - r.heard_at:.0f} s"
            else:
                mode = printable(r.mode)[:14]
            out.append(f"{rid:>5}  {token:5}  {mode:14}  {_num(r.k):>7}  {_num(r.skipped):>7}  {_num(r.dropped):>7}"
                       f"  {self._links(r, now)}")
            if r.vehicle is not None:
                vehicles.append(f"{rid:>5}  {self._vehicle(r, now)}")
        if vehicles:
            out += ["", "vehicles (bridged rovers)", *vehicles]
        out += ["", "events (newest last)", *(self.events or ["none yet"])]
        got = sum(self.counter.accepted.values())
        bad = ", ".join(f"{printable(k)} {v}" for k, v in sorted(self.counter.dropped.items()))
        out += ["", f"received {got} messages; dropped {self.counter.total_dropped}" + (f" ({bad})" if bad else "")]
        return out


def _ids(ids: Iterable[int]) -> str:
    return ",".join(str(i) for i in ids)


def _num(v: int | None) -> str:
    return "-" if v is None else str(v)


# ----------------------------------------------------------------------------- zenoh
class StatusReader:
    """The board's subscriptions: ring channels, drained into the board by the drawing loop."""

    def __init__(self, board: StatusBoard, session: zenoh.Session):
        self.board = board
        k = board.keys

        def ring() -> zenoh.handlers.RingChannel:
            return zenoh.handlers.RingChannel(RING_DEPTH)

        self.subs = {"telemetry": session.declare_subscriber(f"{k.prefix}/robot/*/telemetry", ring()),
                     "vehicle": session.declare_subscriber(f"{k.prefix}/robot/*/vehicle", ring()),
                     "event": session.declare_subscriber(k.events, ring()),
                     "clock": session.declare_subscriber(k.clock, ring()),
                     "alive": session.liveliness().declare_subscriber(f"{k.prefix}/alive/*", ring(), history=True)}

    def close(self) -> None:
        for s in self.subs.values():
            s.undeclare()

    def drain(self) -> None:
        """Fold what arrived into the board; a sample that fails is counted by kind and reason and skipped."""
        board, now = self.board, time.monotonic()
        newest: dict[int, zenoh.Sample] = {}
        for kind, sub in self.subs.items():
            while (s := sub.try_recv()) is not None:
                try:
                    if kind == "telemetry":
                        newest[board.keys.robot_id(str(s.key_expr))] = s
                        continue
                    self._take(kind, s, now)
                except ProtocolError as err:
                    board.counter.drop(kind, err)
                else:
                    board.counter.ok(kind)
        for rid, s in newest.items():
            try:
                board.telemetry(rid, protocol.decode("telemetry", s.payload.to_bytes(), sender=rid), now)
            except ProtocolError as err:
                board.counter.drop("telemetry", err)
            else:
                board.counter.ok("telemetry")

    def _take(self, kind: str, s: zenoh.Sample, now: float) -> None:
        board = self.board
        if kind == "alive":
            board.alive(board.keys.robot_id(str(s.key_expr)), s.kind == zenoh.SampleKind.PUT)
        elif kind == "vehicle":
            rid = board.keys.robot_id(str(s.key_expr))
            if str(s.key_expr) != board.keys.vehicle_status(rid):
                raise ProtocolError("unknown_key", printable(str(s.key_expr))[:80])
            board.vehicle(rid, protocol.decode(kind, s.payload.to_bytes(), sender=rid), now)
        elif kind == "event":
            board.event(protocol.decode(kind, s.payload.to_bytes()))
        else:
            board.heard_clock(protocol.decode(kind, s.payload.to_bytes()), now)


def fit(lines: list[str], size: os.terminal_size) -> list[str]:
    """``lines`` cut to the terminal: each to its width, and to its height less one line (a full screen would
    scroll), the last one left saying how many did not fit."""
    lines = [line[:size.columns] for line in lines]
    room = max(1, size.lines - 1)
    if len(lines) <= room:
        return lines
    return [*lines[:room - 1], f"... {len(lines) - room + 1} more lines: a taller terminal, or --once"[:size.columns]]


def watch(board: StatusBoard, options: ZenohOptions, stop: threading.Event, *, once_after: float | None,
          rate_hz: float, out=sys.stdout, on_ready=None) -> None:
    """Draw ``board`` until ``stop`` is set, in place on a terminal; with ``once_after`` seconds, print one
    snapshot after listening that long instead. ``on_ready()`` runs once the subscriptions are declared."""
    with options.open() as session:
        reader = StatusReader(board, session)
        try:
            if on_ready:
                on_ready()
            if once_after is not None:
                deadline = time.monotonic() + once_after
                while not stop.is_set() and time.monotonic() < deadline:
                    reader.drain()
                    stop.wait(min(0.1, max(0.0, deadline - time.monotonic())))
                reader.drain()
                out.write("\n".join(board.lines(time.monotonic())) + "\n")
                out.flush()
                return
            out.write(ANSI_ALT_SCREEN)
            try:
                while not stop.is_set():
                    reader.drain()
                    text = "".join(line + ANSI_CLEAR_LINE + "\n" for line in fit(board.lines(time.monotonic()),
                                                                                shutil.get_terminal_size()))
                    out.write(ANSI_HOME + text + ANSI_CLEAR_BELOW)
                    out.flush()
                    stop.wait(1.0 / rate_hz)
            finally:
                out.write(ANSI_MAIN_SCREEN)
                out.flush()
        finally:
            reader.close()


# ----------------------------------------------------------------------------- command line
def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "status", help="a running swarm's robots, links, vehicles and events in the terminal",
        description="Join a running swarm as a read-only observer and show every robot's mode, liveliness token, "
                    "tick, skipped ticks, dropped messages and links to its neighbours, the bridged rovers' "
                    "vehicle status, the world's clock and the latest events, refreshed in place. Without a "
                    "terminal, or with --once, print one snapshot after --wait seconds, or on Ctrl-C or SIGTERM "
                    "(exit code 1 if nothing of the swarm was heard).")
    p.add_argument("scenario", nargs="?", type=Path, default=None,
                   help="the swarm's scenario TOML: its name, its robots (a robot never heard is listed too), its "
                        "graph (a link never heard shows lost) and its security.keys")
    p.add_argument("--name", default=None, help="swarm name (keys under swarm/NAME); default: the scenario's")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh router to connect to, repeatable (default: $SWARM_ZENOH_CONNECT or tcp/127.0.0.1:7447)")
    p.add_argument("--once", action="store_true", help="print one snapshot and exit (also when not on a terminal)")
    p.add_argument("--wait", type=float, default=2.0, metavar="S",
                   help="with --once: listen this long before the snapshot (default 2 s)")
    p.add_argument("--rate", type=float, default=2.0, help="redraws per second on a terminal (default 2)")
    p.add_argument("--events", type=int, default=8, metavar="N", help="latest events shown (default 8)")
    add_keys_argument(p, "identity recorder: a read-only observer; default: the scenario's security.keys")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from swarmshape.cli import UsageError

    if not 0 < args.wait <= 3600 or not 0 < args.rate <= 50 or not 1 <= args.events <= 1000:
        raise UsageError("--wait must be in (0, 3600] s, --rate in (0, 50], --events in [1, 1000]")
    name, roster, graph, keys = args.name, (), None, args.keys
    if args.scenario is not None:
        from swarmshape.scenario import load  # only then: the scenario's numpy is no cost of a plain status

        sc = load(args.scenario)
        if name not in (None, sc.name):
            raise UsageError(f"--name {name} but the scenario's swarm is {sc.name}")
        name, roster, graph = sc.name, sc.ids, {i: set(sc.neighbours(i)) for i in sc.ids}
        keys = keys if keys is not None else sc.security.keys
    if name is None:
        raise UsageError("name the swarm: a scenario file or --name NAME")
    board = StatusBoard(name, roster, graph, events=args.events)
    options = secured(ZenohOptions(connect=args.connect) if args.connect else options_from_env(), keys, "recorder")
    stop = threading.Event()
    install_stop_handlers(stop)
    once = args.once or not sys.stdout.isatty()

    def ready() -> None:
        if once:
            print(f"swarm status: listening to swarm {name} for {args.wait:g} s", file=sys.stderr, flush=True)

    try:
        watch(board, options, stop, once_after=args.wait if once else None, rate_hz=args.rate, on_ready=ready)
    except zenoh.ZError as exc:
        print(f"swarm status: error: zenoh: {exc}", file=sys.stderr)
        return 1
    if once and not board.heard_anything:
        print(f"swarm status: heard nothing of swarm {name} in {args.wait:g} s on {options.connect}", file=sys.stderr)
        return 1
    return 0
