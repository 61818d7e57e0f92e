"""``swarm run``: the whole swarm as separate OS processes on this host, supervised, recorded.

Start order: a zenoh router, the recorder (waited for until it subscribes),
with ``--live`` a ``swarm view`` serving the scene to Foxglove (waited for until it listens),
one agent per robot (and one bridge per MAVLink robot; the world waits until every
bridged vehicle is ready, deploy/vehicles.py), then the world, which
waits for the agents' liveliness tokens before its clock starts. Every
process logs to ``DIR/logs/<name>.log``. The supervisor prints progress from
the swarm's own telemetry, reports any process that dies (exit code and last
log lines), and stops everything on the world's end, on Ctrl-C or on SIGTERM:
agents and bridges first (so vehicles get a stop command), then the recorder
and the view, then the router. Finally it turns the MCAP log into ``summary.json``, the time
series and the figures, exactly as ``swarm sim`` writes them.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from swarmshape import protocol
from swarmshape.cli import add_scenario_run_args
from swarmshape.deploy.vehicles import READY_TIMEOUT_S, VehiclesNotReadyError, bridge_args, wait_until_ready
from swarmshape.protocol import Keys, printable
from swarmshape.report import format_summary, write_outputs
from swarmshape.scenario import Scenario, dump_toml, load, load_table, override_table
from swarmshape.transport import ZenohOptions, install_stop_handlers


class DeployError(RuntimeError):
    pass


@dataclass
class Proc:
    name: str
    argv: list[str]
    log: Path
    critical: bool  # the run cannot go on without it
    popen: subprocess.Popen | None = None
    reported: bool = False

    def tail(self, n: int = 8) -> str:
        try:
            lines = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join("    | " + ln for ln in lines[-n:])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _endpoint_port(endpoint: str) -> tuple[str, int]:
    host, _, port = endpoint.split("/", 1)[1].rpartition(":")
    return host.strip("[]"), int(port)


def wait_for_port(endpoint: str, timeout: float) -> bool:
    host, port = _endpoint_port(endpoint)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def wait_for_line(path: Path, needle: str, timeout: float, proc: subprocess.Popen) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and needle in path.read_text(errors="replace"):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


@dataclass
class Progress:
    """What the supervisor sees of the swarm (from its own zenoh client)."""

    t: float | None = None
    first: tuple[float, float] | None = None  # (mission time, wall time) of the first clock seen
    last: tuple[float, float] | None = None
    modes: dict[int, str] = field(default_factory=dict)
    alive: set[int] = field(default_factory=set)

    def saw_clock(self, t: float) -> None:
        self.t = t
        self.last = (t, time.monotonic())
        if self.first is None:
            self.first = self.last

    def achieved_speed(self) -> float | None:
        """Simulated seconds per wall second over the run, as the supervisor saw the clock."""
        if self.first is None or self.last is None or self.last[1] - self.first[1] < 1.0:
            return None
        return round((self.last[0] - self.first[0]) / (self.last[1] - self.first[1]), 3)


class Deployment:
    def __init__(self, sc: Scenario, scenario_path: str | None, out: Path, speed: float = 1.0,
                 port: int | None = None, python: str = sys.executable, quiet: bool = False,
                 live_port: int | None = None):
        self.sc, self.out, self.speed, self.quiet = sc, out, speed, quiet
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.logs = out / "logs"
        self.mcap = out / "swarm.mcap"
        self.procs: list[Proc] = []
        self.python = python
        self.progress = Progress()
        self.stop = threading.Event()
        self.failures: list[str] = []
        self._scenario_arg = scenario_path
        self.live_port = live_port  # serve the scene live over Foxglove's WebSocket protocol (swarm view)
        self.ready_timeout_s = READY_TIMEOUT_S  # how long bridged vehicles may take to be ready

    def _bridge_gone(self, rid: int) -> str | None:
        p = next(p for p in self.procs if p.name == f"bridge{rid}")
        rc = p.popen.poll()
        return None if rc is None else f"exit code {rc}; last lines:\n{p.tail()}"

    def _cli(self, *args: str) -> list[str]:
        return [self.python, "-m", "swarmshape.cli", *args]

    def _spawn(self, name: str, argv: list[str], critical: bool) -> Proc:
        p = Proc(name, argv, self.logs / f"{name}.log", critical)
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        with open(p.log, "w") as f:
            p.popen = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       env=env, start_new_session=True)
        self.procs.append(p)
        return p

    def say(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr, flush=True)

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(exist_ok=True)
        scen = self._scenario_arg or "paper"
        router = self._spawn("router", self._cli("router", "--listen", self.endpoint,
                                                 "--lease-ms", str(self.sc.network.lease_ms)), True)
        if not wait_for_port(self.endpoint, 15.0):
            raise DeployError(f"zenoh router did not come up on {self.endpoint}:\n{router.tail()}")
        rec = self._spawn("recorder", self._cli("record", "--name", self.sc.name, "--out", str(self.mcap),
                                                "--connect", self.endpoint), True)
        if not wait_for_line(rec.log, "ready", 20.0, rec.popen):
            raise DeployError(f"recorder did not get ready:\n{rec.tail()}")
        if self.live_port is not None:
            view = self._spawn("view", self._cli("view", "--name", self.sc.name, "--connect", self.endpoint,
                                                 "--port", str(self.live_port)), False)
            if not wait_for_line(view.log, "swarm view: ready", 20.0, view.popen):
                raise DeployError(f"swarm view did not get ready:\n{view.tail()}")
            self.say(f"run: live scene on ws://127.0.0.1:{self.live_port} (Foxglove: Open connection -> "
                     "Foxglove WebSocket; layout docs/foxglove-layout.json)")
        for r in self.sc.robots:
            self._spawn(f"agent{r.id}", self._cli("agent", scen, "--id", str(r.id), "--connect", self.endpoint,
                                                  "--seed", str(self.sc.radio.seed)), False)
            if r.mavlink is not None:
                self._spawn(f"bridge{r.id}", self._cli(*bridge_args(self.sc, r, self.endpoint)), False)
        try:
            wait_until_ready(self.sc, self.endpoint, self._bridge_gone, self.say, self.stop, self.ready_timeout_s)
        except VehiclesNotReadyError as exc:
            raise DeployError(str(exc)) from None
        self._spawn("world", self._cli("world", scen, "--connect", self.endpoint, "--speed", str(self.speed)), True)
        self.say(f"run: {len(self.sc.robots)} agents, world, recorder and router on {self.endpoint}; "
                 f"logs in {self.logs}")

    # ------------------------------------------------------------------ watch
    def _watch(self, session: zenoh.Session) -> list:
        """Subscriptions for progress, as ring channels drained by the supervisor loop (no callback threads)."""
        keys = Keys(self.sc.name)

        def fifo():
            return zenoh.handlers.RingChannel(4096)

        return [session.declare_subscriber(keys.clock, fifo()),
                session.declare_subscriber(f"{keys.prefix}/robot/*/telemetry", fifo()),
                session.declare_subscriber(keys.events, fifo()),
                session.liveliness().declare_subscriber(f"{keys.prefix}/alive/*", fifo(), history=True)]

    def _drain(self, subs: list) -> list[str]:
        """Fold what arrived into the progress view; returns new event lines."""
        keys = Keys(self.sc.name)
        pr = self.progress
        clock, tel, events, alive = subs
        configured = set(self.sc.ids)
        new_events = []
        while (s := clock.try_recv()) is not None:
            with contextlib.suppress(protocol.ProtocolError):
                pr.saw_clock(protocol.decode("clock", s.payload.to_bytes())["t"])
        while (s := tel.try_recv()) is not None:
            with contextlib.suppress(protocol.ProtocolError):
                rid = keys.robot_id(str(s.key_expr))
                if rid in configured:
                    pr.modes[rid] = protocol.decode("telemetry", s.payload.to_bytes(), sender=rid)["mode"]
        while (s := events.try_recv()) is not None:
            with contextlib.suppress(protocol.ProtocolError):
                m = protocol.decode("event", s.payload.to_bytes())
                new_events.append(printable(f"t = {m['t']:.2f} s: {m['kind']} {m['detail']}"))
        while (s := alive.try_recv()) is not None:
            with contextlib.suppress(protocol.ProtocolError):
                rid = keys.robot_id(str(s.key_expr))
                if rid in configured:  # a token for a robot the scenario does not have is no agent of this run
                    (pr.alive.add if s.kind == zenoh.SampleKind.PUT else pr.alive.discard)(rid)
        return new_events

    def supervise(self) -> int:
        """Wait for the world to finish (or a stop), reporting progress and deaths; returns the world's code."""
        world = next(p for p in self.procs if p.name == "world")
        zopts = ZenohOptions(mode="client", connect=[self.endpoint])
        wall0 = time.monotonic()
        next_report = wall0 + 2.0
        with zopts.open() as session:
            subs = self._watch(session)
            try:
                while not self.stop.is_set():
                    for p in self.procs:
                        rc = p.popen.poll()
                        if rc is not None and not p.reported and p is not world:
                            p.reported = True
                            msg = f"run: {p.name} exited unexpectedly with code {rc}; last lines:\n{p.tail()}"
                            self.failures.append(f"{p.name} exited with code {rc}")
                            self.say(msg)
                            if p.critical:
                                raise DeployError(msg)
                    if world.popen.poll() is not None:
                        break
                    for e in self._drain(subs):
                        self.say(f"run: event {e}")
                    if time.monotonic() >= next_report:
                        self._report(wall0)
                        next_report = time.monotonic() + 5.0
                    self.stop.wait(0.2)
            finally:
                for s in subs:
                    s.undeclare()
        return world.popen.returncode if world.popen.poll() is not None else -1

    def _report(self, wall0: float) -> None:
        pr = self.progress
        t, modes, alive = pr.t, Counter(pr.modes.values()), len(pr.alive)
        tt = "waiting for agents" if t is None else f"t = {t:6.1f} / {self.sc.duration_s:g} s"
        self.say(f"run: {tt}  wall {time.monotonic() - wall0:5.1f} s  agents alive {alive}/{len(self.sc.robots)}  "
                 + "  ".join(f"{printable(k)} {v}" for k, v in sorted(modes.items())))

    # ------------------------------------------------------------------ stop
    def shutdown(self, grace: float = 10.0) -> None:
        order = [[p for p in self.procs if p.name.startswith(("agent", "bridge", "world"))],
                 [p for p in self.procs if p.name in ("recorder", "view")],
                 [p for p in self.procs if p.name == "router"]]
        for group in order:
            for p in group:
                if p.popen.poll() is None:
                    p.popen.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + grace
            for p in group:
                try:
                    p.popen.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.say(f"run: {p.name} ignored SIGTERM for {grace:g} s; killing it")
                    p.popen.kill()
                    p.popen.wait()

    def exit_codes(self) -> dict[str, int | None]:
        return {p.name: p.popen.returncode for p in self.procs}


def run_deployment(sc: Scenario, scenario_path: str | None, out: Path, *, speed: float = 1.0, port: int | None = None,
                   figures: bool = True, quiet: bool = False, stop: threading.Event | None = None,
                   during: Callable[[Deployment], None] | None = None, live_port: int | None = None,
                   ready_timeout_s: float = READY_TIMEOUT_S) -> dict:
    """Run, supervise, stop, summarise; returns the summary dict (also written to ``out/summary.json``).

    ``during(dep)``, if given, runs in a thread once everything is started (tests use it to inject
    faults into a live run: kill an agent, publish garbage).
    """
    from .log_series import series_from_log

    sc.require_swarm()
    if speed != 1.0 and any(r.mavlink is not None for r in sc.robots):
        raise ValueError(f"--speed {speed:g}: a bridged vehicle moves in real time; run with --speed 1")
    dep = Deployment(sc, scenario_path, out, speed=speed, port=port, quiet=quiet, live_port=live_port)
    dep.ready_timeout_s = ready_timeout_s
    if stop is not None:
        dep.stop = stop
    wall0 = time.monotonic()
    interrupted = False
    try:
        dep.start()
        if during is not None:
            threading.Thread(target=during, args=(dep,), daemon=True).start()
        code = dep.supervise()
        interrupted = dep.stop.is_set()
        if code not in (0, -1):
            dep.failures.append(f"world exited with code {code}")
    finally:
        dep.shutdown()
    wall = time.monotonic() - wall0
    if not dep.mcap.exists():
        raise DeployError(f"no log was written ({dep.mcap}); see {dep.logs}")
    series, facts = series_from_log(dep.mcap, sc)
    extra = {"mode": "processes", "speed": speed, "achieved_speed": dep.progress.achieved_speed(),
             "processes": dep.exit_codes(), "failures": dep.failures,
             "interrupted": interrupted, "log": str(dep.mcap), **facts}
    summary = write_outputs(series, sc, out, rate_hz=sc.rate_hz, wall_s=wall, figures=figures,
                            title=f"{sc.name} (processes, {sc.rate_hz:g} Hz)", extra=extra)
    return summary


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the swarm as real processes (router, recorder, agents, world)",
                       description="Start a zenoh router, the recorder, one agent process per robot and the world "
                                   "on this host, supervise them, and write summary.json, the time series and the "
                                   "figures from the MCAP log.")
    add_scenario_run_args(p, "output folder (logs, swarm.mcap, summary, figures)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--port", type=int, default=None, help="router port on 127.0.0.1 (default: a free one)")
    p.add_argument("--live", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                   help="also serve the scene live over Foxglove's WebSocket protocol on 127.0.0.1:PORT "
                        "(default 8765), through a `swarm view` process")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    sc = load(args.scenario, args.duration, args.loss)
    scenario_path = args.scenario
    if args.duration is not None or args.loss is not None:
        # agents and world read the scenario from a file: write the overridden one into the output folder
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / "scenario.toml"
        path.write_text(dump_toml(override_table(load_table(args.scenario), args.duration, args.loss)))
        scenario_path = str(path)
    if not args.speed > 0:
        raise ValueError("--speed must be > 0")
    stop = threading.Event()
    install_stop_handlers(stop)
    if args.live is not None and not 0 < args.live <= 65535:
        raise ValueError(f"--live PORT must be in [1, 65535], got {args.live}")
    try:
        summary = run_deployment(sc, scenario_path, args.out, speed=args.speed, port=args.port,
                                 figures=not args.no_figures, quiet=args.quiet, stop=stop, live_port=args.live)
    except DeployError as exc:
        print(f"swarm run: error: {exc}", file=sys.stderr)
        return 1
    print(format_summary(summary))
    print(f"wrote {args.out}/summary.json, swarm.mcap, series.npz, CSVs" + ("" if args.no_figures else ", figures"))
    return 1 if summary["failures"] else 0
