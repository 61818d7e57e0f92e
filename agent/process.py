"""``swarm agent``: one robot as its own OS process, talking only to its neighbours over zenoh.

The shell around :class:`agent.robot.RobotController`: a fixed-rate loop on the
simulation or wall clock (deadline-based: tick ``k`` runs at mission time
``k dt``, late ticks are counted and skipped, never bunched), the receive path
(validation, the radio model, liveliness), and the publishers. It subscribes
to its own vehicle's keys, the swarm-wide mission/clock/radio keys and, of
other robots, only its graph neighbours' consensus keys and liveliness tokens.

Received samples wait in zenoh ring channels and are drained at the start of
each tick, in the loop's own thread: no callback thread per subscription
contending for the interpreter (measured: that contention made agents miss
ticks on a loaded 2-core machine), and no locks around the controller. Ring,
not FIFO: a full FIFO channel blocks zenoh's receive path, so one slow agent
would stop hearing even its clock. Only the simulation clock arrives by
callback, since it is what wakes the loop.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from swarmshape import protocol
from swarmshape.clock import Clock, SimClock, WallClock
from swarmshape.protocol import DropCounter, Keys, ProtocolError
from swarmshape.radio import RadioModel, RadioReceiver
from swarmshape.scenario import Scenario, load
from swarmshape.trajectory import TrajectoryError
from swarmshape.trajectory import from_dict as trajectory_from_dict
from swarmshape.transport import ZenohOptions, install_stop_handlers

from .robot import RobotController

FIFO_DEPTH = 256  # samples a subscription holds between two ticks (oldest dropped beyond): many ticks' worth


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    jitter_ms: list[float] = field(default_factory=list)  # lateness of each tick in the last window
    compute_ms_max: float = 0.0
    published: int = 0

    _cached: dict[str, float] = field(default_factory=dict)

    def window(self) -> dict[str, float]:
        """Jitter percentiles over the last 500 ticks, recomputed every 50 ticks (it is not free)."""
        if self._cached and self.ticks % 50:
            return self._cached
        j = np.array(self.jitter_ms[-500:]) if self.jitter_ms else np.zeros(1)
        self._cached = {"jitter_p50_ms": float(np.percentile(j, 50)), "jitter_p99_ms": float(np.percentile(j, 99)),
                "jitter_max_ms": float(j.max()), "overruns": self.overruns, "skipped": self.skipped,
                "compute_max_ms": self.compute_ms_max}
        return self._cached


class Agent:
    """All the I/O of one robot; ``run`` blocks until ``stop`` is set or the clock stops."""

    def __init__(self, sc: Scenario, rid: int, zopts: ZenohOptions, clock: Clock, seed: int = 0):
        self.sc, self.rid, self.zopts, self.clock = sc, rid, zopts, clock
        self.keys = Keys(sc.name)
        self.controller = RobotController(sc, rid)
        self.neighbours = self.controller.neighbours
        self.radio = RadioReceiver(rid, seed=seed * 1000 + rid)
        self.counter = DropCounter()
        self.stats = LoopStats()
        self.declared_keys: list[str] = []
        self._state: tuple[dict, float] | None = None  # latest state and its arrival (mission time)
        self._vehicle_ok = True
        self.seq = 0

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
        self.counter.ok("state")
        self._state = (m, now)

    def _on_vehicle(self, sample: zenoh.Sample, now: float) -> None:
        m = protocol.decode("vehicle", sample.payload.to_bytes(), sender=self.rid)
        self.counter.ok("vehicle")
        # a vehicle that cannot move (arming, handed off) is no healthy one: hold still, not counted as tracking
        self._vehicle_ok = m["heartbeat_ok"] and m.get("ready", "ready") in protocol.VEHICLE_CAN_MOVE

    def _on_consensus(self, j: int):
        def handler(sample: zenoh.Sample, now: float) -> None:
            m = protocol.decode("consensus", sample.payload.to_bytes(), sender=j)
            self.counter.ok("consensus")
            self.radio.offer(j, now, m)
        return handler

    def _on_alive(self, sample: zenoh.Sample, now: float) -> None:
        j = self.keys.robot_id(str(sample.key_expr))
        if sample.kind == zenoh.SampleKind.DELETE and j in self.neighbours:
            self.controller.estimator.forget(j)

    def _on_mission(self, sample: zenoh.Sample, now: float) -> None:
        m = protocol.decode("mission", sample.payload.to_bytes())
        try:
            traj = trajectory_from_dict(m["trajectory"], where="mission.trajectory")
        except TrajectoryError as exc:
            raise ProtocolError("bad_mission", str(exc)) from None
        self.counter.ok("mission")
        self.controller.add_mission(traj)

    def _on_radio(self, sample: zenoh.Sample, now: float) -> None:
        m = protocol.decode("radio", sample.payload.to_bytes())
        self.counter.ok("radio")
        self.radio.set_model(RadioModel.from_message(m))

    def _on_clock(self, sample: zenoh.Sample) -> None:
        """The one callback: it runs in a zenoh thread and wakes the loop."""
        try:
            m = protocol.decode("clock", sample.payload.to_bytes())
        except ProtocolError as exc:
            self.counter.drop("clock", exc)
            return
        assert isinstance(self.clock, SimClock)
        self.clock.update(m["t"], m["speed"])

    # ------------------------------------------------------------------ the loop
    def _subscribe(self, session: zenoh.Session) -> list:
        """Declare every subscription; returns [(subscriber, kind, handler)] for the tick-time drain."""
        subs = []

        def fifo():
            return zenoh.handlers.RingChannel(FIFO_DEPTH)

        def sub(key: str, kind: str, handler) -> None:
            subs.append((session.declare_subscriber(key, fifo()), kind, handler))
            self.declared_keys.append(key)

        sub(self.keys.state(self.rid), "state", self._on_state)
        sub(self.keys.vehicle_status(self.rid), "vehicle", self._on_vehicle)
        sub(self.keys.mission, "mission", self._on_mission)
        sub(self.keys.radio, "radio", self._on_radio)
        if isinstance(self.clock, SimClock):
            subs.append((session.declare_subscriber(self.keys.clock, self._on_clock), "clock", None))
            self.declared_keys.append(self.keys.clock)
        for j in self.neighbours:
            sub(self.keys.consensus(j), "consensus", self._on_consensus(j))
            live = session.liveliness().declare_subscriber(self.keys.alive(j), fifo(), history=True)
            subs.append((live, "alive", self._on_alive))
            self.declared_keys.append(self.keys.alive(j))
        return subs

    def _drain(self, subs: list, now: float) -> None:
        for subscriber, kind, handler in subs:
            if handler is None:
                continue
            for _ in range(FIFO_DEPTH):
                sample = subscriber.try_recv()
                if sample is None:
                    break
                self._handle(kind, handler, sample, now)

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
            be = zenoh.Reliability.BEST_EFFORT
            pub_cmd = session.declare_publisher(self.keys.cmd(self.rid), reliability=be)
            pub_cons = session.declare_publisher(self.keys.consensus(self.rid), reliability=be)
            pub_tel = session.declare_publisher(self.keys.telemetry(self.rid))
            # a robot that joins later shows itself only when it joins
            token = None if join_at is not None else session.liveliness().declare_token(self.keys.alive(self.rid))
            k: int | None = None
            last_clock_wall = time.monotonic()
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
                    last_clock_wall = time.monotonic()
                    now = self.clock.now()
                    if now - k * dt >= dt:  # missed whole ticks: run the latest one, count the rest
                        k_now = math.floor(now / dt + 1e-9)
                        self.stats.overruns += 1
                        self.stats.skipped += k_now - k
                        k = k_now
                    t = k * dt
                    if join_at is not None and t < join_at:
                        self._drain(subs, t)
                        k += 1
                        continue
                    if token is None:
                        token = session.liveliness().declare_token(self.keys.alive(self.rid))
                    c0 = time.perf_counter()
                    self._drain(subs, t)
                    out = self._tick(k, t)
                    self.stats.compute_ms_max = max(self.stats.compute_ms_max, (time.perf_counter() - c0) * 1e3)
                    self.stats.ticks += 1
                    self.stats.jitter_ms.append(self.clock.lateness(t) * 1e3)
                    del self.stats.jitter_ms[:-1000]
                    self._publish(pub_cmd, "cmd", out.cmd, t)
                    if out.consensus is not None:
                        self._publish(pub_cons, "consensus", out.consensus, t)
                    if out.telemetry is not None:
                        tel = out.telemetry
                        tel["stats"] = {**tel["stats"], **self.stats.window(), "radio_lost": self.radio.lost,
                                        "rx": sum(self.counter.accepted.values()),
                                        "dropped": self.counter.total_dropped}
                        self._publish(pub_tel, "telemetry", tel, t)
                    if on_tick:
                        on_tick(k, out)
                    k += 1
            finally:
                t_end = self._now()
                stop_body = self.controller.stop_command("agent stopping")
                self._publish(pub_cmd, "cmd", stop_body, t_end if math.isfinite(t_end) else 0.0)
                if token is not None:
                    token.undeclare()
                for s, _, _ in subs:
                    s.undeclare()
        return self.stats

    def _tick(self, k: int, t: float):
        for m in self.radio.due(t):
            try:
                self.controller.receive(m, k)
            except ProtocolError as exc:
                self.counter.drop("consensus", exc)
        state = self._state
        x = None
        if state is not None and t - state[1] <= self.sc.network.state_timeout_s:
            m = state[0]
            x = np.array([m["x"], m["y"], m["heading"], m["steering"]])
        return self.controller.step(k, x, self._vehicle_ok)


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
    p.set_defaults(func=main)


def make_clock(kind: str, epoch: float | None, warmup_s: float, sc: Scenario | None = None) -> Clock:
    if kind == "sim":
        # cut off from the world's clock for as long as a vehicle state may be old, run on: the loop keeps
        # ticking, sees its state go stale and commands stops (the clock stops at the scenario's end)
        if sc is None:
            return SimClock()
        return SimClock(holdover_s=sc.network.state_timeout_s, end=sc.duration_s)
    return WallClock(epoch if epoch is not None else time.time() + warmup_s)


def main(args: argparse.Namespace) -> int:
    sc = load(Path(args.scenario) if args.scenario else None)
    if args.id not in sc.ids:
        raise ValueError(f"--id {args.id}: scenario {sc.name!r} has robots {sc.ids}")
    sc.require_swarm()
    endpoint = args.connect or sc.network.router
    zopts = ZenohOptions(mode="client", connect=[endpoint], lease_ms=sc.network.lease_ms)
    stop = threading.Event()
    install_stop_handlers(stop)
    agent = Agent(sc, args.id, zopts, make_clock(args.clock, args.epoch, sc.warmup_s, sc), seed=args.seed)
    print(f"agent {args.id}: neighbours {agent.neighbours}, {sc.rate_hz:g} Hz, {args.clock} clock, "
          f"router {endpoint}", file=sys.stderr, flush=True)
    stats = agent.run(stop)
    print(f"agent {args.id}: stopped after {stats.ticks} ticks; {stats.window()}; "
          f"received {dict(agent.counter.accepted)}, dropped {dict(agent.counter.dropped)}, "
          f"radio lost {agent.radio.lost}", file=sys.stderr, flush=True)
    return 0
