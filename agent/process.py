"""``swarm agent``: one robot as its own OS process, talking only to its neighbours over zenoh.

The shell around :class:`agent.robot.RobotController`: a fixed-rate loop on the
simulation or wall clock (deadline-based: tick ``k`` runs at mission time
``k dt``, late ticks are counted and skipped, never bunched), the receive path
(validation, the radio model, liveliness), and the publishers. It subscribes
to its own vehicle's keys (or, with ``[vehicle] simulated_by = "agent"``, integrates
its vehicle itself and publishes the state: swarmshape/vehicle_sim.py), the
swarm-wide mission/stop/clock/radio keys and, of other robots, only its graph
neighbours' consensus keys and liveliness tokens.

Received samples wait in bounded rings (swarmshape/ring.py: the callback appends, nothing more) and are decoded at the
start of each tick, in the loop's own thread: no handling in zenoh's threads contending for the interpreter
(measured: that contention made agents miss ticks on a loaded 2-core machine), and no locks around the
controller. A ring, not a FIFO: a full FIFO channel blocks zenoh's receive path, so one slow agent would stop
hearing even its clock; what the ring pushes out unread is counted ("overflow"). Only the simulation clock is
handled in its callback, since it is what wakes the loop.
"""

from __future__ import annotations

import argparse
import math
import random
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from swarmshape import plausible, protocol
from swarmshape.clock import Clock, SimClock, WallClock, freeze_startup_objects, world_clock
from swarmshape.core.safety import ANNOUNCE_EVERY, Seen
from swarmshape.operator_stop import DUPLICATE, TAKEN, StopLatch, StopOrder, latch_path
from swarmshape.protocol import DropCounter, Keys, Order, ProtocolError
from swarmshape.radio import LOCKSTEP_WAIT_S, LockstepReceiver, RadioModel, RadioReceiver, held_ticks
from swarmshape.ring import CountingRing
from swarmshape.scenario import MAX_CONSENSUS_COPIES, Scenario, load, safety_warnings
from swarmshape.security import add_keys_argument, secured
from swarmshape.trajectory import TrajectoryError
from swarmshape.trajectory import from_dict as trajectory_from_dict
from swarmshape.transport import (
    LOCKSTEP_QOS,
    ZenohOptions,
    direct,
    install_stop_handlers,
    latest_value_qos,
    lean_runtime,
)
from swarmshape.vehicle_sim import LOCKSTEP_NEEDS_WORLD, OnboardVehicle, carried_on, command_hold_s

from .clock_offset import OffsetMeter
from .near import Cleared, NearTable, cell_of, cells_around
from .robot import RobotController

# On the world's clock a tick can come late only because its clock sample was lost on the way: the loop then runs
# the ticks it missed one after the other, up to this many, instead of skipping them (a skipped tick sends nothing,
# which to the neighbours is one more lost message). On the wall clock a late tick is a slow loop: it skips.
CATCH_UP_TICKS = 2
# Samples of one subscription decoded per tick: honest senders send about one per tick. A flood on one key costs
# that key: the latest ones are decoded, the older rest taken off the ring and counted as dropped ("flood").
DRAIN_BUDGET = 8
BACKLOG_BUDGET = 3 * DRAIN_BUDGET  # more after a stall: one honest sample per tick missed, up to this many
MISSION_BUDGET = 3  # a mission is checked over its whole span (about a millisecond); `swarm mission` sends 3 copies
SENT_CMDS = 8  # its last commands, to carry a late state on to its tick (_carried_on): longer than a state is used
NEAR_TWICE_WITHIN = 4  # a graph neighbour's announcement, heard on two keys, comes again within this many of its own


def neighbours_elsewhere(sc: Scenario, rid: int) -> set[int]:
    """The neighbours of ``rid`` whose agents run on another host: all of them when the scenario lists no hosts
    (agents started by hand, or a field swarm of one host per robot)."""
    neighbours = set(sc.neighbours(rid))
    if not sc.hosts:
        return neighbours
    here = next(h for h in sc.hosts if rid in h.robots)
    return neighbours - set(here.robots)


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    caught_up: int = 0  # ticks run late, right after the one before (a lost clock sample)
    near_lost: int = 0  # announcements of robots near that the simulated radio lost
    jitter_ms: list[float] = field(default_factory=list)  # lateness of each tick in the last window
    compute_ms_max: float = 0.0
    published: int = 0
    tick_errors: int = 0  # ticks whose own work raised: the robot commanded a stop instead
    lockstep_timeouts: int = 0  # lock-step ticks computed without a message the world said would come
    copies_redundant: int = 0  # consensus copies that came after the message they copy (network.consensus_copies)
    states_carried: int = 0  # ticks computed from the world's state of a tick before, carried on to theirs

    _cached: dict[str, float] = field(default_factory=dict)

    def window(self) -> dict[str, float]:
        """The counters as they are, and jitter percentiles over the last 500 ticks, recomputed every 50 ticks (they
        are not free; the counters are, and the world paces its clock on the skipped ones: swarmshape/pace.py)."""
        if not self._cached or not self.ticks % 50:
            j = np.array(self.jitter_ms[-500:]) if self.jitter_ms else np.zeros(1)
            self._cached = {"jitter_p50_ms": float(np.percentile(j, 50)),
                            "jitter_p99_ms": float(np.percentile(j, 99)), "jitter_max_ms": float(j.max())}
        return {**self._cached, "overruns": self.overruns, "skipped": self.skipped, "caught_up": self.caught_up,
                "compute_max_ms": self.compute_ms_max, "tick_errors": self.tick_errors,
                "lockstep_timeouts": self.lockstep_timeouts}


class Agent:
    """All the I/O of one robot; ``run`` blocks until ``stop`` is set or the clock stops."""

    def __init__(self, sc: Scenario, rid: int, zopts: ZenohOptions, clock: Clock, seed: int = 0,
                 lockstep: bool = False, latch: Path | None = None):
        self.sc, self.rid, self.zopts, self.clock = sc, rid, zopts, clock
        self.keys = Keys(sc.name)
        self.controller = RobotController(sc, rid)
        self.latch = StopLatch(latch)  # the operator's newest order, as this robot last took it (swarm stop)
        self.controller.operator_stopped = self.latch.stopped
        self.neighbours = self.controller.neighbours
        self.lockstep = lockstep
        if lockstep:  # the world's radio decides (swarmshape/radio.py); held no longer than a message can be late
            horizon = held_ticks(self.controller.timeout_ticks, sc.radio.delay_s, sc.radio.jitter_s, sc.rate_hz)
            self.radio: RadioReceiver | LockstepReceiver = LockstepReceiver(1.0 / sc.rate_hz, horizon)
        else:
            self.radio = RadioReceiver(rid, seed=seed * 1000 + rid)
        # copies of each consensus message (network.consensus_copies; none in a lock-step run, where the world's
        # radio decides): sent on a key of their own, heard from the neighbours on other hosts
        self.copies = 1 if lockstep else sc.network.consensus_copies
        self.copied_from = neighbours_elsewhere(sc, rid) if self.copies > 1 else set()
        self._taken: dict[int, deque[int]] = {j: deque(maxlen=2 * MAX_CONSENSUS_COPIES) for j in self.copied_from}
        self._woken = threading.Event()  # a sample arrived: a lock-step tick waiting for its inputs looks again
        self.counter = DropCounter()
        self.order = Order()  # per key: a replayed or overtaken state, vehicle report, mission or radio is dropped
        self.stats = LoopStats()
        self.offsets = OffsetMeter(1.0 / sc.rate_hz)
        self.declared_keys: list[str] = []
        self._state: tuple[dict, float] | None = None  # latest state and its arrival (mission time)
        # [vehicle] simulated_by = "agent": this loop integrates its own vehicle, whose state it sends
        self.onboard = OnboardVehicle(sc.robot(rid).state, sc.vehicle, 1.0 / sc.rate_hz, command_hold_s(sc)) \
            if sc.simulates_onboard(rid) else None
        if self.onboard is not None and lockstep:
            raise ValueError(LOCKSTEP_NEEDS_WORLD)
        self._vehicle: tuple[bool, float] | None = None  # latest heartbeat_ok of the bridge and its arrival
        self.limits = plausible.Limits.for_scenario(sc)
        self.last_tick_error = ""
        self.seq = 0
        self._last_drain: float | None = None  # monotonic time of the last drain of the subscriptions
        # the robots near it (agent/near.py): one ring for the cells it hears, re-declared as it moves between cells
        # (in a lock-step run the world says what it holds of them, as the simulator draws it: _on_step)
        self.cleared = Cleared(sc.ids)  # the operator's clears of silent robots' bodies (swarm clear)
        self.near = NearTable(rid, sc.ids, sc.safety, self.cleared, frozenset(self.neighbours)) \
            if sc.safety.enabled and not lockstep else None
        self._step_seen: tuple[int, list] | None = None  # lock-step: the tick and the world's word on who is near
        self._near_ring = CountingRing(2 * len(sc.ids) + DRAIN_BUDGET)
        self._near_subs: dict[tuple[int, int], Any] = {}
        self._near_cell: tuple[int, int] | None = None
        self._near_pub: zenoh.Publisher | None = None
        self._here = (math.nan,) * 5  # its own last announcement (t, x, y, vx, vy): where it heard the others from
        self._ids = set(sc.ids)
        # the simulated radio's losses of announcements: Python's own generator (numpy.random costs 6 MB)
        self._near_rng = random.Random(f"near {seed} {rid}")
        self._near_said: dict[int, deque] = {}  # each robot's last announcements delivered: (t, seq)
        self._sent_cmds: deque[tuple[float, dict]] = deque(maxlen=SENT_CMDS)  # (mission time, command) it sent

    # ------------------------------------------------------------------ receive path (zenoh threads)
    def _handle(self, kind: str, handler, sample: zenoh.Sample, now: float) -> None:
        try:
            handler(sample, now)
        except ProtocolError as exc:
            self.counter.drop(kind, exc)
        except Exception as exc:  # never let a peer's message stop the loop
            self.counter.drop(kind, ProtocolError("handler_error", f"{type(exc).__name__}: {exc}"))

    def _now(self) -> float:
        t = self.clock.now()
        return -math.inf if t is None else t

    def _on_state(self, sample: zenoh.Sample, now: float) -> None:
        m = protocol.decode("state", sample.payload.to_bytes(), sender=self.rid)
        # a bridge stamps its states with Unix time, the world with mission time
        plausible.check_time(m["t"], time.time() if m.get("source") == "bridge" else now, "state")
        self.order.check("state", m)
        self.counter.ok("state")
        self._state = (m, now)

    def _on_vehicle(self, sample: zenoh.Sample, now: float) -> None:
        m = protocol.decode("vehicle", sample.payload.to_bytes(), sender=self.rid)
        self.order.check("vehicle", m)
        self.counter.ok("vehicle")
        # a vehicle that cannot move (arming, handed off) is no healthy one: hold still, not counted as tracking
        self._vehicle = (m["heartbeat_ok"] and m.get("ready", "ready") in protocol.VEHICLE_CAN_MOVE, now)

    def _vehicle_ok(self, t: float) -> bool:
        """The latest vehicle status, while fresh: one packet saying the vehicle failed cannot keep it failed."""
        v = self._vehicle
        return v is None or v[0] or t - v[1] > protocol.VEHICLE_STATUS_TIMEOUT_S

    def _on_consensus(self, j: int, kind: str = "consensus"):
        taken = self._taken.get(j)  # the ticks of j's latest messages taken, where j sends copies of them
        copy = kind == "consensus_copy"

        def handler(sample: zenoh.Sample, now: float) -> None:
            m = protocol.decode("consensus", sample.payload.to_bytes(), sender=j)
            if taken is not None:
                # a message taken already, or a copy overtaken by a newer message (jitter reorders them): no
                # news, and the radio draws once per message. Only a copy is judged by the newest tick taken: a
                # forged tick far ahead can make copies look old until it leaves ``taken``, never j's messages
                if m["k"] in taken or (copy and taken and m["k"] < max(taken)):
                    self.stats.copies_redundant += 1
                    return
                taken.append(m["k"])
            self.counter.ok(kind)
            self.radio.offer(j, now, m, sent=m["t"])
        return handler

    def _on_alive(self, sample: zenoh.Sample, now: float) -> None:
        j = self.keys.robot_id(str(sample.key_expr))
        if j not in self.neighbours:
            return
        gone = sample.kind == zenoh.SampleKind.DELETE
        if gone:
            self.controller.estimator.forget(j)
        if isinstance(self.radio, LockstepReceiver):
            self.radio.alive(j, not gone)

    def _on_near(self, sample: zenoh.Sample, now: float) -> None:
        key = str(sample.key_expr)
        parts = key.split("/")
        j = self.keys.robot_id(key)
        m = protocol.decode("near", sample.payload.to_bytes(), sender=j)
        said = (m["t"], m["seq"])
        if j in self._ids:  # a graph neighbour's is heard on its cell's key and on its own: one word
            recent = self._near_said.setdefault(j, deque(maxlen=NEAR_TWICE_WITHIN))
            if said in recent:
                return
            recent.append(said)
        # the simulated radio carries these too: nothing from a failed robot, each lost at its link's rate
        if j != self.rid and self._near_rng.random() < self.radio.model_at(m["t"]).loss_of(j, self.rid):
            self.stats.near_lost += 1
            return
        self.near.take((int(parts[3]), int(parts[4])), m, now, self._here)
        self.counter.ok("near")

    def _hear_cells_around(self, session: zenoh.Session, cell: tuple[int, int]) -> None:
        """Subscribe to the announcements of the cells around ``cell`` (and no others)."""
        want = set(cells_around(cell))
        for c in set(self._near_subs) - want:
            self._near_subs.pop(c).undeclare()
        for c in want - set(self._near_subs):
            self._near_subs[c] = session.declare_subscriber(self.keys.near_cell(c), direct(self._near_ring))
        self._near_cell = cell

    def _on_mission(self, sample: zenoh.Sample, now: float) -> None:
        m = protocol.decode("mission", sample.payload.to_bytes())
        plausible.check_start(m["trajectory"].get("start", 0.0), now)
        try:
            traj = trajectory_from_dict(m["trajectory"], where="mission.trajectory")
        except TrajectoryError as exc:
            raise ProtocolError("bad_mission", str(exc)) from None
        self.order.check("mission", m)
        self.controller.add_mission(plausible.check_trajectory(traj, now, self.limits))
        self.counter.ok("mission")
        for w in safety_warnings(self.sc, traj):  # what the robots cannot do while they keep apart (docs/safety.md)
            print(f"agent {self.rid}: mission starting at t = {traj.start:g} s: {w}", file=sys.stderr, flush=True)

    def _on_stop(self, sample: zenoh.Sample, now: float) -> None:
        """The operator's stop or resume: the newest order holds from this tick on (swarmshape/operator_stop.py)."""
        order = StopOrder.from_message(protocol.decode("stop", sample.payload.to_bytes()))
        verdict = self.latch.offer(order, time.time())
        if verdict not in (TAKEN, DUPLICATE):
            raise ProtocolError(verdict, f"stop order t = {order.t:.3f}, seq {order.seq}")
        self.counter.ok("stop")
        if verdict == TAKEN:
            self.controller.operator_stopped = self.latch.stopped
            what = "stop" if order.stop else "resume"
            print(f"agent {self.rid}: t = {now:.2f} s: the operator's {what} of {order.t:.3f} "
                  f"({protocol.printable(order.reason)[:80] or 'no reason given'})", file=sys.stderr, flush=True)

    def _on_clear(self, sample: zenoh.Sample, now: float) -> None:
        """The operator's clear of a silent robot's body (agent/near.py Cleared)."""
        j = self.cleared.take(protocol.decode("clear", sample.payload.to_bytes()), now, time.time())
        if self.near is not None:
            self.near.forget_cleared()
        self.counter.ok("clear")
        print(f"agent {self.rid}: t = {now:.2f} s: the operator cleared robot {j}'s body", file=sys.stderr,
              flush=True)

    def _on_step(self, sample: zenoh.Sample, now: float) -> None:
        m = protocol.decode("step", sample.payload.to_bytes(), sender=self.rid)
        self.order.check("step", m)
        self.counter.ok("step")
        assert isinstance(self.radio, LockstepReceiver)
        self.radio.decide(m["k"] - 1, {j: due for j, due in m["arrivals"].items() if j in self.neighbours})
        if "near" in m:
            self._step_seen = (m["k"], m["near"])

    def _on_radio(self, sample: zenoh.Sample, now: float) -> None:
        m = protocol.decode("radio", sample.payload.to_bytes())
        self.order.check("radio", m)
        self.counter.ok("radio")
        self.radio.set_model(RadioModel.from_message(m), since=m["t"])

    def _on_clock(self, sample: zenoh.Sample) -> None:
        """The one callback: it runs in a zenoh thread and wakes the loop. It decodes the one sample and hands it
        to the clock, which keeps only the latest it takes (a flood costs a decode per sample, nothing more)."""
        try:
            m = plausible.check_clock(protocol.decode("clock", sample.payload.to_bytes()))
            assert isinstance(self.clock, SimClock)
            if not self.clock.update(m["t"], m["speed"]):
                raise ProtocolError(self.clock.refusal, f"clock t = {m['t']:.6g} s, speed {m['speed']:.6g}")
        except ProtocolError as exc:
            self.counter.drop("clock", exc)

    def _timed(self, j: int):
        """A callback timing the arrival of some of j's consensus messages (agent/clock_offset.py)."""
        def cb(sample: zenoh.Sample) -> None:
            if not self.offsets.due(j):
                return
            arrival = self.clock.now()
            try:
                sent = protocol.decode("consensus", sample.payload.to_bytes(), sender=j)["t"]
            except ProtocolError:
                return  # counted where the sample is used, in the drain
            if arrival is not None:
                self.offsets.offer(j, sent, arrival)
        return cb

    # ------------------------------------------------------------------ the loop
    def _subscribe(self, session: zenoh.Session) -> list:
        """Declare every subscription; returns [(subscriber, ring, kind, handler)] for the tick-time drain."""
        subs = []

        def sub(key: str, kind: str, handler, on_sample=None, liveliness: bool = False) -> None:
            # a ring as deep as the most the drain takes from it: older samples would be counted as a flood anyway,
            # and a flood of large ones (57 kB missions) held 256 deep cost an agent 40 MB it did not give back
            if self.lockstep:
                on_sample = self._waking(on_sample)
            ring = CountingRing(MISSION_BUDGET if kind == "mission" else DRAIN_BUDGET + BACKLOG_BUDGET, on_sample)
            if liveliness:
                subscriber = session.liveliness().declare_subscriber(key, direct(ring), history=True)
            else:
                subscriber = session.declare_subscriber(key, direct(ring))
            subs.append((subscriber, ring, kind, handler))
            self.declared_keys.append(key)

        if self.onboard is None:  # a vehicle of its own has no state or status to hear
            sub(self.keys.state(self.rid), "state", self._on_state)
            sub(self.keys.vehicle_status(self.rid), "vehicle", self._on_vehicle)
        sub(self.keys.mission, "mission", self._on_mission)
        sub(self.keys.stop, "stop", self._on_stop)
        if self.sc.safety.enabled:
            sub(self.keys.clear, "clear", self._on_clear)
        if self.lockstep:
            sub(self.keys.step(self.rid), "step", self._on_step)
        sub(self.keys.radio, "radio", self._on_radio)
        if isinstance(self.clock, SimClock):
            subs.append((session.declare_subscriber(self.keys.clock, direct(self._on_clock)), None, "clock", None))
            self.declared_keys.append(self.keys.clock)
        if self.near is not None:
            subs.append((None, self._near_ring, "near", self._on_near))
            for j in self.neighbours:  # heard wherever they are (agent/near.py): into the ring of the cells heard
                heard = session.declare_subscriber(self.keys.near_any_cell(j), direct(self._near_ring))
                subs.append((heard, None, "near", None))
                self.declared_keys.append(self.keys.near_any_cell(j))
        for j in self.neighbours:
            sub(self.keys.consensus(j), "consensus", self._on_consensus(j), on_sample=self._timed(j))
            if j in self.copied_from:
                sub(self.keys.consensus_copy(j), "consensus_copy", self._on_consensus(j, "consensus_copy"))
            sub(self.keys.alive(j), "alive", self._on_alive, liveliness=True)
        return subs

    def _waking(self, on_sample):
        def cb(sample: zenoh.Sample) -> None:
            if on_sample is not None:
                on_sample(sample)
            self._woken.set()
        return cb

    def _gather(self, subs: list, k: int, t: float, stop: threading.Event) -> None:
        """A lock-step tick's inputs: drain until the world's word on the tick before, every message it lets
        through and the vehicle state of this tick are here, or LOCKSTEP_WAIT_S has passed (then the tick goes
        on without what is missing, counted and said once)."""
        deadline = time.monotonic() + LOCKSTEP_WAIT_S
        assert isinstance(self.radio, LockstepReceiver)
        while True:
            self._woken.clear()
            self._drain(subs, t)
            fresh = self._state is not None and abs(self._state[0]["t"] - t) < 1e-6  # the world's state of tick k
            if self.radio.ready(k) and fresh:
                return
            left = deadline - time.monotonic()
            if left <= 0 or stop.is_set():
                break
            self._woken.wait(left)
        self.stats.lockstep_timeouts += 1
        if self.stats.lockstep_timeouts == 1 or self.stats.lockstep_timeouts % 100 == 0:
            missing = ["the world's word" if j < 0 else f"robot {j}'s message" for j in self.radio.missing(k)]
            if not fresh:
                missing.append("the vehicle state")
            print(f"agent {self.rid}: tick {k}: {', '.join(missing)} still missing after {LOCKSTEP_WAIT_S:g} s; "
                  f"going on without ({self.stats.lockstep_timeouts} such ticks)", file=sys.stderr, flush=True)

    def _drain(self, subs: list, now: float) -> None:
        """The latest few samples of each subscription handled (its budget), the older rest counted as a flood, and
        what the ring pushed out unread as an overflow. The budget grows with the wall time since the last drain: a
        loop that stalled finds one honest sample per tick it missed on each key, which is a backlog, not a flood."""
        wall = time.monotonic()
        missed = 0 if self._last_drain is None else int((wall - self._last_drain) * self.sc.rate_hz)
        self._last_drain = wall
        for _, ring, kind, handler in subs:
            if ring is None:
                continue
            samples, overflowed = ring.take()
            if overflowed:
                self.counter.drop(kind, ProtocolError("overflow", f"{overflowed} samples pushed out of the ring"),
                                  overflowed)
            budget = MISSION_BUDGET if kind == "mission" else DRAIN_BUDGET + min(missed, BACKLOG_BUDGET)
            if kind == "near":  # one ring for every robot near: one announcement each per tick
                budget = self._near_ring.depth
            if len(samples) > budget:
                self.counter.drop(kind, ProtocolError("flood", f"{len(samples)} samples on one key in a tick"),
                                  len(samples) - budget)
            for sample in samples[-budget:]:
                self._handle(kind, handler, sample, now)
        if problem := self.latch.save():
            print(f"agent {self.rid}: {problem}: restarted, it would not know the operator's latest order",
                  file=sys.stderr, flush=True)

    def _publish(self, pub: zenoh.Publisher, kind: str, body: dict[str, Any], t: float) -> None:
        self.seq += 1
        pub.put(protocol.encode(kind, {"id": self.rid, "t": t, "seq": self.seq, **body}))
        self.stats.published += 1

    def run(self, stop: threading.Event, on_tick=None) -> LoopStats:
        sc, dt = self.sc, 1.0 / self.sc.rate_hz
        join_at = sc.robot(self.rid).join_at
        with self.zopts.open() as session:
            subs = self._subscribe(session)
            # only the latest command and consensus message count: best-effort, so a router link of TCP and
            # UDP (swarmshape/transport.py) carries them on UDP, where a lost one does not hold up the next
            latest = latest_value_qos(self.lockstep)
            pub_cmd = session.declare_publisher(self.keys.cmd(self.rid), **latest)
            pub_cons = session.declare_publisher(self.keys.consensus(self.rid), **latest)
            pub_copy = session.declare_publisher(self.keys.consensus_copy(self.rid), **latest) if self.copies > 1 \
                else None
            pub_tel = session.declare_publisher(self.keys.telemetry(self.rid), **(LOCKSTEP_QOS if self.lockstep
                                                                                 else {}))
            pub_state = session.declare_publisher(self.keys.state(self.rid), **latest) if self.onboard else None
            # a robot that joins later shows itself only when it joins
            token = None if join_at is not None else session.liveliness().declare_token(self.keys.alive(self.rid))
            k: int | None = None
            last_clock_wall = time.monotonic()
            catch_up = CATCH_UP_TICKS if isinstance(self.clock, SimClock) else 0
            freeze_startup_objects()
            try:
                while not stop.is_set():
                    now = self.clock.now()
                    if now is None:  # the world's clock has not started
                        self.clock.wait_until(-math.inf, stop, timeout=0.2)
                        continue
                    if k is None:
                        k = math.ceil(now / dt - 1e-9)
                    if not self.clock.wait_until(k * dt, stop, timeout=1.0):
                        if isinstance(self.clock, SimClock) and time.monotonic() - last_clock_wall > 5.0:
                            print(f"agent {self.rid}: no clock for 5 s, still waiting", file=sys.stderr)
                            last_clock_wall = time.monotonic()
                        continue
                    last_clock_wall = released = time.monotonic()
                    now = self.clock.now()
                    behind = math.floor(now / dt + 1e-9) - k  # whole ticks late
                    if behind > catch_up:  # missed too many: run the latest one, count the rest
                        self.stats.overruns += 1
                        self.stats.skipped += behind
                        k += behind
                    elif behind > 0:
                        self.stats.caught_up += 1
                    t = k * dt
                    if join_at is not None and t < join_at:  # not joined: what the radio would deliver is let go
                        self._drain(subs, t)
                        self.radio.due(t)
                        k += 1
                        continue
                    if token is None:
                        token = session.liveliness().declare_token(self.keys.alive(self.rid))
                    if self.lockstep:
                        self._gather(subs, k, t, stop)
                    c0 = time.perf_counter()
                    if not self.lockstep:
                        self._drain(subs, t)
                        if (ahead := self._world_ahead(k)) > 0:  # the world's state of a later tick came: this
                            self.stats.skipped += ahead  # one is over, and a command for it would come late
                            k, behind = k + ahead, behind + ahead
                            t = k * dt
                    try:
                        out = self._tick(k, t)
                        self.stats.compute_ms_max = max(self.stats.compute_ms_max,
                                                        (time.perf_counter() - c0) * 1e3)
                        self.stats.ticks += 1
                        if self.stats.ticks == 1:  # what start-up cost (swarm bench reads it from the log)
                            print(f"agent {self.rid}: first tick {k} after {time.process_time():.3f} s of CPU",
                                  file=sys.stderr, flush=True)
                        self.stats.jitter_ms.append(self.clock.lateness(t) * 1e3)
                        del self.stats.jitter_ms[:-1000]
                        sent = self._send_tick(out, t, pub_cmd, pub_cons, pub_tel, pub_state)
                        self._sent_cmds.append((t, out.cmd))
                        if self.near is not None and out.near is not None and k % ANNOUNCE_EVERY == 0:
                            self._announce(session, out.near, t)
                        if pub_copy is not None and sent is not None and behind <= 0:  # a late loop sends none
                            self._send_copies(pub_copy, sent, released, dt, stop)
                    except Exception as exc:  # noqa: BLE001 - the loop's own error: stop the vehicle, go on ticking
                        out = None
                        self._tick_failed(k, t, exc, pub_cmd)
                    if k % 50 == 0 and isinstance(self.clock, WallClock):  # hosts' clocks matter on this one
                        for w in self.offsets.warnings():
                            print(f"agent {self.rid}: {w}", file=sys.stderr, flush=True)
                    if on_tick and out is not None:
                        on_tick(k, out)
                    k += 1
            finally:
                t_end = self._now()
                stop_body = self.controller.stop_command("agent stopping")
                self._publish(pub_cmd, "cmd", stop_body, t_end if math.isfinite(t_end) else 0.0)
                if token is not None:
                    token.undeclare()
                for s, _, _, _ in subs:
                    if s is not None:
                        s.undeclare()
                for s in self._near_subs.values():
                    s.undeclare()
        return self.stats

    def _announce(self, session: zenoh.Session, body: dict[str, Any], t: float) -> None:
        """Where this robot's body is, on its cell's key; the cells it hears follow it."""
        cell = cell_of(body["x"], body["y"], self.near.size)
        if cell != self._near_cell:
            self._hear_cells_around(session, cell)
            if self._near_pub is not None:
                self._near_pub.undeclare()
            self._near_pub = session.declare_publisher(self.keys.near(cell, self.rid),
                                                       **latest_value_qos(self.lockstep))
        self._here = (t, body["x"], body["y"], body["vx"], body["vy"])
        silent = self.near.silent(t, body["x"], body["y"])
        self._publish(self._near_pub, "near", {**body, "silent": silent} if silent else body, t)

    def _send_tick(self, out, t: float, pub_cmd, pub_cons, pub_tel, pub_state) -> bytes | None:
        """Encode everything first, then publish: a message that fails to encode sends none of the tick's.
        Returns the consensus message sent, if any."""
        msgs = [(pub_cmd, "cmd", out.cmd)]
        if pub_state is not None:  # its own vehicle's state of this tick, for the recorder and the world's view
            msgs.insert(0, (pub_state, "state", self.onboard.state()))
        if out.consensus is not None:
            msgs.append((pub_cons, "consensus", out.consensus))
        if out.telemetry is not None:
            tel = out.telemetry
            tel["stats"] = {**tel["stats"], **self.stats.window(), "radio_lost": self.radio.lost,
                            "rx": sum(self.counter.accepted.values()), "dropped": self.counter.total_dropped,
                            "stop_order": None if (held := self.latch.held) is None else list(held.rank),
                            "bodies": [] if self.near is None else self.near.bodies(t),
                            "cleared": sorted(self.cleared.until),
                            "clock_offset_ms": self.offsets.offsets_ms()}
            if self.copies > 1:  # how often a copy stood in for a lost message, and how often it was not needed
                tel["stats"].update(copies_used=self.counter.accepted["consensus_copy"],
                                    copies_redundant=self.stats.copies_redundant)
            msgs.append((pub_tel, "telemetry", tel))
        payloads = [(pub, protocol.encode(kind, {"id": self.rid, "t": t, "seq": self.seq + n + 1, **body}))
                    for n, (pub, kind, body) in enumerate(msgs)]
        for pub, data in payloads:
            pub.put(data)
        self.seq += len(payloads)
        self.stats.published += len(payloads)
        return next((data for pub, data in payloads if pub is pub_cons), None)

    def _send_copies(self, pub: zenoh.Publisher, payload: bytes, released: float, dt: float,
                     stop: threading.Event) -> None:
        """The tick's consensus message again, ``copies - 1`` times, spread evenly over the tick from its release
        (wall time): each one crosses a lossy link in a datagram of its own, so the newest sample a neighbour
        holds is lost only when every copy is (docs/network.md, *Over a real, lossy link*)."""
        step = dt / max(getattr(self.clock, "speed", 1.0), 1e-9) / self.copies
        for n in range(1, self.copies):
            wait = released + n * step - time.monotonic()
            if wait > 0 and stop.wait(wait):
                return
            pub.put(payload)
            self.stats.published += 1

    def _tick_failed(self, k: int, t: float, exc: Exception, pub_cmd) -> None:
        """Command a stop that says why (the recorder logs it), and tell the operator once per kind of error."""
        self.stats.tick_errors += 1
        why = protocol.printable(f"tick_error: {type(exc).__name__}: {exc}")[:200]
        if why != self.last_tick_error:
            print(f"agent {self.rid}: tick {k}: {why}; commanding a stop", file=sys.stderr, flush=True)
            self.last_tick_error = why
        stop = self.controller.stop_command(why)
        if self.onboard is not None:
            self.onboard.command(stop, t)
        self._publish(pub_cmd, "cmd", stop, t)
        self._sent_cmds.append((t, stop))

    def _world_ahead(self, k: int) -> int:
        """How many ticks the world's newest state of this robot is past tick ``k`` (at most CATCH_UP_TICKS + 1, so
        that no message moves the loop far ahead of its clock), on the world's clock. A loop that fell behind the
        world (its process starved, its clock's samples taken late) otherwise runs the ticks it missed one after
        the other, and their commands reach the world ticks after the states they were judged on, with little or
        nothing left of their hold (vehicle_sim.command_hold_s): the paper's swarm asked x4 sent one command in two
        a tick late or more. Skipped instead, they count where the world's pace reads them. On the wall clock the
        world's time is another clock's, and a bridge's states are stamped in Unix time: neither is judged so."""
        if self._state is None or not isinstance(self.clock, SimClock) or self.onboard is not None \
                or self._state[0].get("source") == "bridge":
            return 0
        return min(CATCH_UP_TICKS + 1, max(0, round(self._state[0]["t"] * self.sc.rate_hz) - k))

    def _tick(self, k: int, t: float):
        for m in self.radio.due(t):
            try:
                if not self.controller.receive(m, k):  # not newer than the neighbour's last: replayed or overtaken
                    self.counter.drop("consensus", ProtocolError("not_newer", f"k = {m['k']} from {m['id']}"))
            except ProtocolError as exc:
                self.counter.drop("consensus", exc)
        if self.onboard is not None:
            x = self.onboard.advance(t, disabled=self.rid in self.radio.model.disabled)
            out = self.controller.step(k, x, True, self._seen(t))
            self.onboard.command(out.cmd, t)
            return out
        state = self._state
        x, age = None, 0.0
        if state is not None and t - state[1] <= self.sc.network.state_timeout_s:
            m = state[0]
            x = (m["x"], m["y"], m["heading"], m["steering"])
            # how old it is now, on the world's clock (a loop late on its tick computes from a state the vehicle has
            # driven on from meanwhile; a bridge's states are stamped in Unix time: since it came); a lock-step
            # world waits for the command before it moves on
            if not self.lockstep:
                since = m["t"] if m.get("source") != "bridge" else state[1]
                if m.get("source") != "bridge" and since < t - 1e-9:  # the world's state of a tick before this one
                    x, since = self._carried_on(x, since, t), t
                age = max(0.0, self._now() - since)
        return self.controller.step(k, x, self._vehicle_ok(t), self._seen(t), age)

    def _carried_on(self, x: tuple, t_state: float, t: float) -> tuple:
        """The world's state of ``t_state`` driven on to ``t`` by the commands this agent sent meanwhile: the loop
        woke on its tick before the world's state of that tick came, and a filter judging the car at its old
        heading would steer it where it did not mean."""
        self.stats.states_carried += 1
        if self.rid in self.radio.model.disabled:  # a failed robot stands
            return x
        return carried_on(x, t_state, t, self._sent_cmds, self.sc.vehicle_of(self.rid), 1.0 / self.sc.rate_hz,
                          command_hold_s(self.sc))

    def _seen(self, t: float) -> list[Seen]:
        """The other robots as last heard (agent.near), aged to now (a loop late on its tick: they drove on
        meanwhile); in a lock-step run as the world says this robot holds them at this tick."""
        if self.near is not None:
            return self.near.seen(max(t, self._now()))
        k = round(t * self.sc.rate_hz)
        if self._step_seen is None or self._step_seen[0] != k or not self.sc.safety.enabled:
            return []
        dt = 1.0 / self.sc.rate_hz
        return [Seen(j, x, y, vx, vy, self.sc.vehicle_of(j).radius, (k - sent) * dt)
                for j, sent, x, y, vx, vy in self._step_seen[1]
                if j in self._ids and j != self.rid and not self.cleared.refuses(j, sent * dt)]


# ---------------------------------------------------------------------------- command line
def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agent", help="run one robot's agent process",
                       description="One robot: estimator, swarm controller and tracking controller at the "
                                   "scenario's rate, talking to its graph neighbours over zenoh.")
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML (default: the paper's)")
    p.add_argument("--id", type=int, required=True, help="robot id")
    p.add_argument("--connect", default=None, help="zenoh router endpoint (default: the scenario's network.router)")
    p.add_argument("--clock", choices=("sim", "wall"), default="sim",
                   help="tick on the world's simulation clock or on the wall clock from --epoch")
    p.add_argument("--epoch", type=float, default=None, help="Unix time of mission t = 0 (wall clock)")
    p.add_argument("--seed", type=int, default=0, help="seed of this receiver's simulated radio losses")
    p.add_argument("--lockstep", action="store_true",
                   help="compute tick k only with the neighbours' messages of tick k - 1 that the world's radio "
                        "lets through (swarm world --lockstep decides which, and when they are used)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="the speed the world was asked for (swarm world --speed): clock samples claiming a faster "
                        "clock are refused")
    p.add_argument("--latch", type=Path, default=None, metavar="DIR",
                   help="the host's latch folder: keep the operator's latest stop or resume in DIR/agent-ID.stop and "
                        "start from the newest order of every agent's file there (swarm stop: a restarted agent "
                        "comes back stopped); swarm run gives its agents OUT/latch")
    add_keys_argument(p, "identity agent-ID; default: the scenario's security.keys")
    p.set_defaults(func=main)


def make_clock(kind: str, epoch: float | None, warmup_s: float, sc: Scenario | None = None,
               lockstep: bool = False, speed: float = 1.0) -> Clock:
    if kind == "sim":
        # a clock sample overdue was lost (or the world is cut off): run on at the world's speed. A lost sample then
        # costs this tick a little lateness, not a whole tick (waiting for the next sample sent this robot's message
        # a tick late, which to its neighbours is one more lost message); cut off, the loop keeps ticking, sees its
        # state go stale and commands stops, then the clock stops (swarmshape/clock.py world_clock)
        if sc is None:
            return SimClock()
        return world_clock(sc.rate_hz, sc.duration_s, speed, lockstep)
    return WallClock(epoch if epoch is not None else time.time() + warmup_s)


def main(args: argparse.Namespace) -> int:
    sc = load(Path(args.scenario) if args.scenario else None)
    if args.id not in sc.ids:
        raise ValueError(f"--id {args.id}: scenario {sc.name!r} has robots {sc.ids}")
    sc.require_swarm()
    endpoint = args.connect or sc.network.router
    zopts = secured(ZenohOptions(mode="client", connect=[endpoint], lease_ms=sc.network.lease_ms),
                    args.keys or sc.security.keys, f"agent-{args.id}")
    stop = threading.Event()
    install_stop_handlers(stop)
    if args.lockstep and args.clock != "sim":
        raise ValueError("--lockstep ticks on the world's clock: leave --clock wall out")
    lean_runtime()
    latch = None
    if args.latch is not None:
        try:
            args.latch.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"--latch {args.latch}: {exc.strerror}") from None
        latch = latch_path(args.latch, args.id)
    clock = make_clock(args.clock, args.epoch, sc.warmup_s, sc, args.lockstep, args.speed)
    agent = Agent(sc, args.id, zopts, clock, seed=args.seed, lockstep=args.lockstep, latch=latch)
    print(f"agent {args.id}: neighbours {agent.neighbours}, {sc.rate_hz:g} Hz, {args.clock} clock, "
          f"router {endpoint}", file=sys.stderr, flush=True)
    if agent.latch.stopped:
        print(f"agent {args.id}: starts stopped: the operator's stop of {agent.latch.held.t:.3f} holds "
              f"({agent.latch.problem or f'latched in {args.latch}'}); swarm resume releases it", file=sys.stderr,
              flush=True)
    stats = agent.run(stop)
    print(f"agent {args.id}: stopped after {stats.ticks} ticks; {stats.window()}; "
          f"received {dict(agent.counter.accepted)}, dropped {dict(agent.counter.dropped)}, "
          f"radio lost {agent.radio.lost}, states carried on {stats.states_carried}", file=sys.stderr, flush=True)
    return 0
