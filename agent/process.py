"""``swarm agent``: one robot as its own OS process, talking only to its neighbours over zenoh.

The shell around :class:`agent.robot.RobotController`: a fixed-rate loop on the
simulation or wall clock (deadline-based: tick ``k`` runs at mission time
``k dt``, late ticks are counted and skipped, never bunched), the receive path
(validation, the radio model, liveliness), and the publishers. It subscribes
to its own vehicle's keys, the swarm-wide mission/clock/radio keys and, of
other robots, only its graph neighbours' consensus keys and liveliness tokens.
"""

from __future__ import annotations

import argparse
import math
import queue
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


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    jitter_ms: list[float] = field(default_factory=list)  # lateness of each tick in the last window
    compute_ms_max: float = 0.0
    published: int = 0

    def window(self) -> dict[str, float]:
        j = np.array(self.jitter_ms[-500:]) if self.jitter_ms else np.zeros(1)
        return {"jitter_p50_ms": float(np.percentile(j, 50)), "jitter_p99_ms": float(np.percentile(j, 99)),
                "jitter_max_ms": float(j.max()), "overruns": self.overruns, "skipped": self.skipped,
                "compute_max_ms": self.compute_ms_max}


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
        self._events: queue.SimpleQueue = queue.SimpleQueue()  # (kind, payload) for the tick loop
        self._lock = threading.Lock()
        self.seq = 0

    # ------------------------------------------------------------------ receive path (zenoh threads)
    def _guard(self, kind: str, handler):
        def callback(sample: zenoh.Sample) -> None:
            try:
                handler(sample)
            except ProtocolError as exc:
                self.counter.drop(kind, exc)
            except Exception as exc:  # never let a peer's message kill a zenoh thread
                self.counter.drop(kind, ProtocolError("handler_error", f"{type(exc).__name__}: {exc}"))
        return callback

    def _now(self) -> float:
        t = self.clock.now()
        return -math.inf if t is None else t

    def _on_state(self, sample: zenoh.Sample) -> None:
        m = protocol.decode("state", sample.payload.to_bytes(), sender=self.rid)
        self.counter.ok("state")
        with self._lock:
            self._state = (m, self._now())

    def _on_vehicle(self, sample: zenoh.Sample) -> None:
        m = protocol.decode("vehicle", sample.payload.to_bytes(), sender=self.rid)
        self.counter.ok("vehicle")
        self._vehicle_ok = m["heartbeat_ok"]

    def _on_consensus(self, j: int):
        def handler(sample: zenoh.Sample) -> None:
            m = protocol.decode("consensus", sample.payload.to_bytes(), sender=j)
            self.counter.ok("consensus")
            self.radio.offer(j, self._now(), m)
        return handler

    def _on_alive(self, sample: zenoh.Sample) -> None:
        j = self.keys.robot_id(str(sample.key_expr))
        if sample.kind == zenoh.SampleKind.DELETE and j in self.neighbours:
            self._events.put(("forget", j))

    def _on_mission(self, sample: zenoh.Sample) -> None:
        m = protocol.decode("mission", sample.payload.to_bytes())
        try:
            traj = trajectory_from_dict(m["trajectory"], where="mission.trajectory")
        except TrajectoryError as exc:
            raise ProtocolError("bad_mission", str(exc)) from None
        self.counter.ok("mission")
        self._events.put(("mission", traj))

    def _on_radio(self, sample: zenoh.Sample) -> None:
        m = protocol.decode("radio", sample.payload.to_bytes())
        self.counter.ok("radio")
        self.radio.set_model(RadioModel.from_message(m))

    def _on_clock(self, sample: zenoh.Sample) -> None:
        m = protocol.decode("clock", sample.payload.to_bytes())
        assert isinstance(self.clock, SimClock)
        self.clock.update(m["t"], m["speed"])

    # ------------------------------------------------------------------ the loop
    def _subscribe(self, session: zenoh.Session) -> list:
        subs = []

        def sub(key: str, kind: str, handler) -> None:
            subs.append(session.declare_subscriber(key, self._guard(kind, handler)))
            self.declared_keys.append(key)

        sub(self.keys.state(self.rid), "state", self._on_state)
        sub(self.keys.vehicle_status(self.rid), "vehicle", self._on_vehicle)
        sub(self.keys.mission, "mission", self._on_mission)
        sub(self.keys.radio, "radio", self._on_radio)
        if isinstance(self.clock, SimClock):
            sub(self.keys.clock, "clock", self._on_clock)
        for j in self.neighbours:
            sub(self.keys.consensus(j), "consensus", self._on_consensus(j))
            subs.append(session.liveliness().declare_subscriber(self.keys.alive(j), self._guard("alive", self._on_alive),
                                                                history=True))
            self.declared_keys.append(self.keys.alive(j))
        return subs

    def _publish(self, pub: zenoh.Publisher, kind: str, body: dict[str, Any], t: float) -> None:
        self.seq += 1
        pub.put(protocol.encode(kind, {"id": self.rid, "t": t, "seq": self.seq, **body}))
        self.stats.published += 1

    def run(self, stop: threading.Event, on_tick=None) -> LoopStats:
        sc, dt = self.sc, 1.0 / self.sc.rate_hz
        join_at = sc.robot(self.rid).join_at
        with self.zopts.open() as session:
            subs = self._subscribe(session)
            pub_cmd = session.declare_publisher(self.keys.cmd(self.rid))
            pub_cons = session.declare_publisher(self.keys.consensus(self.rid))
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
                    late = now - k * dt
                    if late >= dt:  # missed whole ticks: run the latest one, count the rest
                        k_now = math.floor(now / dt + 1e-9)
                        self.stats.overruns += 1
                        self.stats.skipped += k_now - k
                        k = k_now
                        late = now - k * dt
                    t = k * dt
                    if join_at is not None and t < join_at:
                        k += 1
                        continue
                    if token is None:
                        token = session.liveliness().declare_token(self.keys.alive(self.rid))
                    c0 = time.perf_counter()
                    out = self._tick(k, t)
                    self.stats.compute_ms_max = max(self.stats.compute_ms_max, (time.perf_counter() - c0) * 1e3)
                    self.stats.ticks += 1
                    self.stats.jitter_ms.append(late * 1e3 / max(getattr(self.clock, "speed", 1.0), 1e-9))
                    del self.stats.jitter_ms[:-1000]
                    self._publish(pub_cmd, "cmd", out.cmd, t)
                    if out.consensus is not None:
                        self._publish(pub_cons, "consensus", out.consensus, t)
                    if out.telemetry is not None:
                        tel = out.telemetry
                        tel["stats"] = {**tel["stats"], **self.stats.window(), "rx": sum(self.counter.accepted.values()),
                                        "dropped": self.counter.total_dropped, "radio_lost": self.radio.lost}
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
                for s in subs:
                    s.undeclare()
        return self.stats

    def _tick(self, k: int, t: float):
        est = self.controller.estimator
        while True:
            try:
                kind, payload = self._events.get_nowait()
            except queue.Empty:
                break
            if kind == "forget":
                est.forget(payload)
            elif kind == "mission":
                self.controller.mission.add(payload)
        for m in self.radio.due(t):
            est.receive(m["id"], m["k"], m["gamma"], m["degree"], m["edges"], m["peers"])
        with self._lock:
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


def make_clock(kind: str, epoch: float | None, warmup_s: float) -> Clock:
    if kind == "sim":
        return SimClock()
    return WallClock(epoch if epoch is not None else time.time() + warmup_s)


def main(args: argparse.Namespace) -> int:
    sc = load(Path(args.scenario) if args.scenario else None)
    if args.id not in sc.ids:
        raise ValueError(f"--id {args.id}: scenario {sc.name!r} has robots {sc.ids}")
    endpoint = args.connect or sc.network.router
    zopts = ZenohOptions(mode="client", connect=[endpoint], lease_ms=sc.network.lease_ms)
    stop = threading.Event()
    install_stop_handlers(stop)
    agent = Agent(sc, args.id, zopts, make_clock(args.clock, args.epoch, sc.warmup_s), seed=args.seed)
    print(f"agent {args.id}: neighbours {agent.neighbours}, {sc.rate_hz:g} Hz, {args.clock} clock, "
          f"router {endpoint}", file=sys.stderr, flush=True)
    stats = agent.run(stop)
    print(f"agent {args.id}: stopped after {stats.ticks} ticks; {stats.window()}; "
          f"received {dict(agent.counter.accepted)}, dropped {dict(agent.counter.dropped)}, "
          f"radio lost {agent.radio.lost}", file=sys.stderr, flush=True)
    return 0
