"""``swarm run``: the whole swarm as separate OS processes on this host, supervised, recorded.

With ``--host NAME`` (a scenario with ``[hosts.NAME]`` tables, swarmshape/hosts.py) it runs that host's
share only: its router, listening on the host's address and linked to the other hosts' routers (zenoh
retries them until they are up, so hosts start in any order), the agents and bridges of its robots, and
the world and the recorder if they are on this host. A host without the world ends when the swarm's
clock reaches the scenario's end; only the recorder's host writes the summary and figures. A router that
dies is started again (its clients reconnect), so a host rides out a router restart.

Start order: a zenoh router, the recorder (waited for until it subscribes),
with ``--live`` a ``swarm view`` serving the scene to Foxglove (waited for until it listens),
one agent per robot (and one bridge per MAVLink robot; the world waits until every
bridged vehicle is ready, deploy/launch/vehicles.py), then the world, which
waits for the agents' liveliness tokens before its clock starts. Every
process logs to ``DIR/logs/<name>.log``. The supervisor prints progress from
the swarm's own telemetry, reports any process that dies (exit code and last
log lines), and stops everything on the world's end, on Ctrl-C or on SIGTERM:
agents and bridges first (so vehicles get a stop command), then the recorder
and the view, then the router. Finally it turns the MCAP log into ``summary.json``, the time
series and the figures, exactly as ``swarm sim`` writes them.

A dead router or recorder is restarted, not the end of the run (up to MAX_RESTARTS times each): the
router on the same endpoint (zenoh clients reconnect by themselves), the recorder into a new log segment
(``swarm.1.mcap``, ...; the summary reads every segment and reports the gap). Only the world's death
ends a simulated run. However the run ends, the summary is written from what was recorded. On a host of
several, a router whose routes to another host's robots are lost while the rest of the swarm hears them is
restarted too (deploy/routing/routewatch.py).
"""

from __future__ import annotations

import argparse
import compileall
import importlib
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
from datetime import UTC, datetime, timedelta
from pathlib import Path

import zenoh

from swarmshape import plausible, protocol
from swarmshape.cli import add_scenario_run_args
from swarmshape.clock import SimClock, world_clock
from swarmshape.deploy.launch.vehicles import READY_TIMEOUT_S, VehiclesNotReadyError, bridge_args, wait_until_ready
from swarmshape.deploy.recording.record import KEY_RATE_MAX
from swarmshape.deploy.routing.routewatch import RouteWatch
from swarmshape.hosts import host_of, host_sysctls, local_endpoint, router_endpoints, sysctls_unlike
from swarmshape.operator_stop import StopLatch, latch_path
from swarmshape.protocol import Keys, printable
from swarmshape.radio import LOCKSTEP_TIMEOUT_S
from swarmshape.report import format_summary, write_outputs
from swarmshape.scenario import Scenario, dump_toml, load, load_table, override_table, safety_warnings
from swarmshape.security import (
    LOCAL_ROUTER,
    SecurityError,
    add_keys_argument,
    host_identities,
    identities,
    open_notice,
    secured,
    tls_endpoint,
)
from swarmshape.transport import ZenohOptions, endpoint_address, install_stop_handlers
from swarmshape.world.process import check_lockstep


class DeployError(RuntimeError):
    pass


MAX_RESTARTS = 5  # restarts of the router or the recorder in one run before its death ends the run
# Wall seconds without a clock sample, the world running, that the supervisor reports as a silence: the world's clock
# sends 2.5 samples a second even paced down to its floor (a lock-step world may wait LOCKSTEP_TIMEOUT_S longer).
SILENCE_S = 2.0
RESTARTABLE = ("router", "recorder")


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


def wait_for_port(endpoint: str, timeout: float, proc: subprocess.Popen | None = None) -> bool:
    """Whether something listens on ``endpoint`` within ``timeout`` s (False at once if ``proc`` exits)."""
    host, port = endpoint_address(endpoint)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and (proc is None or proc.poll() is None):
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
    clock: SimClock = field(default_factory=SimClock)  # judges each sample as an agent's clock does (world_clock)
    slowest: float | None = None  # the lowest speed the world's clock ran at (it paces to the agents)

    def saw_clock(self, t: float, speed: float = 1.0) -> None:
        if not self.clock.update(t, speed):  # back, or jumping ahead: not the world's
            return
        self.t = t
        self.slowest = speed if self.slowest is None else min(self.slowest, speed)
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
                 live_port: int | None = None, host: str | None = None, wait_agents_s: float = 30.0,
                 keys: Path | None = None, hold_speed: bool = False, lockstep: bool = False):
        self.sc, self.out, self.speed, self.quiet = sc, out, speed, quiet
        self.lockstep = lockstep  # tick by tick as the agents answer, the radio drawn as the simulator's
        self.hold_speed = hold_speed  # the world keeps --speed even when the agents skip ticks (swarmshape/pace.py)
        self.host = host_of(sc.hosts, host) if host is not None else None  # None: the whole swarm here
        self.keys = keys  # the swarm's keys folder: every link TLS, every process its own identity (security.py)
        if self.host is None:
            self.port = port or free_port()
            self.endpoint = f"tcp/127.0.0.1:{self.port}"
            self.listen, self.connect = self.endpoint, []
        else:
            self.endpoint = local_endpoint(self.host)
            self.listen, self.connect = router_endpoints(sc.hosts, self.host.name)
        if keys:  # TLS only, on every endpoint
            self.endpoint, self.listen = tls_endpoint(self.endpoint), tls_endpoint(self.listen)
            self.connect = [tls_endpoint(c) for c in self.connect]
        self.wait_agents_s = wait_agents_s
        self.logs = out / "logs"
        # the agents keep the operator's latest stop or resume here (swarm stop): a run started again in the same
        # folder, as a host's service is, starts as stopped as it was
        self.latches = out / "latch"
        self.mcap = out / "swarm.mcap"
        self.procs: list[Proc] = []
        self.python = python
        self.progress = Progress(clock=world_clock(sc.rate_hz, sc.duration_s, speed, lockstep))
        self.stop = threading.Event()
        self.failures: list[str] = []
        self.drops = protocol.DropCounter()  # samples the supervisor could not read, by kind and reason
        self.restarts: list[dict] = []  # {process, exit_code, t[, reason]}: each restart of the router or recorder
        self.silences: list[dict] = []  # {t, wall_s, stopped}: each stretch without a clock sample (_watch_silence)
        self._silent_since: float | None = None  # wall time of the last clock sample before the current silence
        # on a host of several, the restart of a router that lost its routes to another host
        # (deploy/routing/routewatch.py)
        self.route_watch = RouteWatch(set(sc.ids) - set(self.host.robots), time.monotonic(),
                                      world_host=next(h.robots for h in sc.hosts if h.world),
                                      world_elsewhere=not self.host.world,
                                      remote_hosts=[h.robots for h in sc.hosts if h.name != self.host.name]) \
            if self.host is not None and len(sc.hosts) > 1 else None
        self.segments: list[Path] = []  # the recorder's log segments, in order
        self._scenario_arg = scenario_path
        self.live_port = live_port  # serve the scene live over Foxglove's WebSocket protocol (swarm view)
        self.ready_timeout_s = READY_TIMEOUT_S  # how long bridged vehicles may take to be ready

    def _agents_running(self) -> list[int]:
        """The robots whose agent processes on this host are running."""
        return [int(p.name.removeprefix("agent")) for p in self.procs
                if p.name.removeprefix("agent").isdigit() and p.popen.poll() is None]

    def _bridge_gone(self, rid: int) -> str | None:
        p = next(p for p in self.procs if p.name == f"bridge{rid}")
        rc = p.popen.poll()
        return None if rc is None else f"exit code {rc}; last lines:\n{p.tail()}"

    def _cli(self, *args: str) -> list[str]:
        return [self.python, "-m", "swarmshape.cli", *args, *(["--keys", str(self.keys)] if self.keys else [])]

    def _spawn(self, name: str, argv: list[str], critical: bool) -> Proc:
        p = Proc(name, argv, self.logs / f"{name}.log", critical)
        self._popen(p, "w")
        self.procs.append(p)
        return p

    def _popen(self, p: Proc, mode: str) -> None:
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        with open(p.log, mode) as f:
            p.popen = subprocess.Popen(p.argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       env=env, start_new_session=True)

    def _recorder_argv(self) -> list[str]:
        """The recorder of the next log segment: ``swarm.mcap``, then ``swarm.1.mcap``, ..."""
        n = len(self.segments)
        path = self.mcap if n == 0 else self.mcap.with_suffix(f".{n}{self.mcap.suffix}")
        self.segments.append(path)
        return self._cli("record", "--name", self.sc.name, "--out", str(path), "--connect", self.endpoint,
                         "--ids", ",".join(str(i) for i in self.sc.ids), "--scenario", self._scenario_arg or "paper",
                         # honest keys carry one sample per tick; a lock-step run goes as fast as it can
                         "--key-rate", str(KEY_RATE_MAX if self.lockstep else int(5 * self.sc.rate_hz)))

    def _restart(self, p: Proc, rc: int | None, why: str | None = None) -> None:
        """Start the router (same endpoint) or recorder (next segment) again, and say so: after it died with exit
        code ``rc``, or after the route watch stopped the router because of ``why`` (not a death: it does not count
        towards MAX_RESTARTS)."""
        if why is None:
            done = sum(1 for r in self.restarts if r["process"] == p.name and "reason" not in r)
            if done >= MAX_RESTARTS:
                raise DeployError(f"run: {p.name} died {done + 1} times (last exit code {rc}); giving up")
        if p.name == "recorder":
            p.argv = self._recorder_argv()
        with open(p.log, "a") as f:
            f.write(f"--- run: restarted after {f'exit code {rc}' if why is None else f'routes lost ({why})'} ---\n")
        self._popen(p, "a")
        if p.name == "router" and self.route_watch is not None:
            # a new router, whatever the cause: its clients reconnect and the links re-form before the watch judges
            # again (a router killed and restarted was once restarted again 0.06 s later, its agents not yet back,
            # which cost the swarm 8 s instead of 1-2)
            self.route_watch.restarted(time.monotonic())
        self.restarts.append({"process": p.name, "exit_code": rc, "t": self.progress.t,
                              **({} if why is None else {"reason": f"routes lost: {why}"})})
        where = f"log segment {self.segments[-1].name}" if p.name == "recorder" else self.endpoint
        what = f"{p.name} exited with code {rc}" if why is None else f"{why}: this host's router lost its routes"
        self.alert(f"run: t = {self.progress.t} s: {what}; restarted it ({where})")

    def _restart_router_for(self, why: str) -> None:
        """Stop this host's router and start it again: it has lost routes, as ``why`` says
        (deploy/routing/routewatch.py)."""
        p = next(p for p in self.procs if p.name == "router")
        p.popen.terminate()
        try:
            p.popen.wait(5.0)
        except subprocess.TimeoutExpired:
            p.popen.kill()
            p.popen.wait()
        self._restart(p, None, why)

    def say(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr, flush=True)

    def alert(self, msg: str) -> None:
        """What the operator must hear even from a quiet run: a process died, the swarm went silent."""
        print(msg, file=sys.stderr, flush=True)

    def _stopped(self) -> list[str]:
        """This run's processes that are stopped (SIGSTOP, a debugger): a frozen process answers nothing."""
        out = []
        for p in self.procs:
            try:
                stat = Path(f"/proc/{p.popen.pid}/stat").read_text()
            except OSError:
                continue
            if stat.rpartition(")")[2].split()[0] in ("T", "t"):
                out.append(p.name)
        return out

    def _watch_silence(self, now: float) -> None:
        """Say when no clock sample has come for SILENCE_S while the world runs (a router frozen, the world
        stalled), naming the processes that are stopped, and when the clock is heard again; each silence goes into
        the summary (``silences``: mission time, wall seconds, the stopped processes)."""
        last = self.progress.last
        if last is None:
            return
        quiet_s, limit = now - last[1], SILENCE_S + (LOCKSTEP_TIMEOUT_S if self.lockstep else 0.0)
        if self._silent_since is None and quiet_s >= limit:
            stopped = self._stopped()
            self._silent_since = last[1]
            self.silences.append({"t": round(last[0], 3), "wall_s": None, "stopped": stopped})
            self.alert(f"run: t = {last[0]:.2f} s: no clock sample for {quiet_s:.1f} s"
                       + (f"; stopped: {', '.join(stopped)}" if stopped else "; no process of this run is stopped"))
        elif self._silent_since is not None and quiet_s < limit:
            self.silences[-1]["wall_s"] = round(last[1] - self._silent_since, 2)
            self.alert(f"run: the clock is heard again after {self.silences[-1]['wall_s']:.1f} s")
            self._silent_since = None

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(exist_ok=True)
        compile_bytecode()
        scen = self._scenario_arg or "paper"
        if self.keys:
            from .keys import check_usable

            run_s = (self.sc.duration_s + self.sc.warmup_s) / self.speed + 600.0  # and start-up and summary
            check_usable(self.keys, self.identities(), until=datetime.now(UTC) + timedelta(seconds=run_s))
            self.say(f"run: secured: TLS only, each process with its own certificate from {self.keys}")
        else:  # even when quiet
            print(f"run: {open_notice(self.endpoint)}", file=sys.stderr, flush=True)
        if self.host is not None:  # the settings swarm deploy writes for /etc/sysctl.d/
            for why in sysctls_unlike(host_sysctls(self.sc.network.tcp_rto_max_ms)):
                print(f"run: warning: {why}: after a radio outage this host's links to the others recover only as "
                      "TCP's backoff allows, seconds later (docs/operations.md, *The hosts' TCP*)",
                      file=sys.stderr, flush=True)
        router = self._spawn("router", self._router_argv(), True)
        # over TLS its own word, not a probe connection: a TLS listener logs a probe that never shakes hands
        up = (wait_for_line(router.log, "router: listening", 30.0, router.popen) if self.keys
              else wait_for_port(self.endpoint, 15.0, router.popen))  # a secured router reads the scenario first
        if not up:
            raise DeployError(f"zenoh router did not come up on {self.endpoint}:\n{router.tail()}")
        if self.host is None or self.host.recorder:
            rec = self._spawn("recorder", self._recorder_argv(), True)
            if not wait_for_line(rec.log, "ready", 20.0, rec.popen):
                raise DeployError(f"recorder did not get ready:\n{rec.tail()}")
        if self.live_port is not None:
            view = self._spawn("view", self._cli("view", "--name", self.sc.name, "--connect", self.endpoint,
                                                 "--port", str(self.live_port),
                                                 "--scenario", self._scenario_arg or "paper"), False)
            if not wait_for_line(view.log, "swarm view: ready", 20.0, view.popen):
                raise DeployError(f"swarm view did not get ready:\n{view.tail()}")
            self.say(f"run: live scene on ws://127.0.0.1:{self.live_port} (Foxglove: Open connection -> "
                     "Foxglove WebSocket; layout docs/foxglove-layout.json)")
        self._say_latched()
        for r in self.robots():
            self._spawn(f"agent{r.id}", self._cli("agent", scen, "--id", str(r.id), "--connect", self.endpoint,
                                                  "--seed", str(self.sc.radio.seed), "--speed", str(self.speed),
                                                  "--latch", str(self.latches),
                                                  *self._lockstep_arg()), False)
            if r.mavlink is not None:
                self._spawn(f"bridge{r.id}", self._cli(*bridge_args(self.sc, r, self.endpoint)), False)
        if self.host is None or self.host.world:  # the mission clock starts once every bridged vehicle can move
            try:
                wait_until_ready(self.sc, self.endpoint, self._bridge_gone, self.say, self.stop, self.ready_timeout_s,
                                 self.keys)
            except VehiclesNotReadyError as exc:
                raise DeployError(str(exc)) from None
        world = ["world", scen, "--connect", self.endpoint, "--speed", str(self.speed),
                 *(["--hold-speed"] if self.hold_speed else []), *self._lockstep_arg()]
        if self.host is None:
            self._spawn("world", self._cli(*world), True)
            self.say(f"run: {len(self.sc.robots)} agents, world, recorder and router on {self.endpoint}; "
                     f"logs in {self.logs}")
            return
        if self.host.world:
            self._spawn("world", self._cli(*world, "--wait-agents", f"{self.wait_agents_s:g}"), True)
        here = [f"{len(self.robots())} agents"] + [w for w, on in (("world", self.host.world),
                                                                     ("recorder", self.host.recorder)) if on]
        self.say(f"run: host {self.host.name}: {', '.join(here)} and router on {self.listen}, linked to "
                 f"{', '.join(self.connect) or 'no other host'}; logs in {self.logs}")

    def _say_latched(self) -> None:
        """Say, even when quiet, that the operator's stop latched in this output folder holds: the agents will
        start stopped (an agent's view of the folder: any robot's latch path reads every file in it)."""
        latched = StopLatch(latch_path(self.latches, self.sc.ids[0]))
        if latched.stopped:
            when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(latched.held.t))
            print(f"run: the operator's stop of {when} holds ({latched.problem or self.latches}): every agent starts "
                  "stopped; swarm resume releases them", file=sys.stderr, flush=True)

    def _lockstep_arg(self) -> list[str]:
        return ["--lockstep"] if self.lockstep else []

    def robots(self) -> list:
        """The robots whose agents (and bridges) run here."""
        return [r for r in self.sc.robots if self.host is None or r.id in self.host.robots]

    def _router_argv(self) -> list[str]:
        """The router's command line: the one place a host's router is configured. Secured, it enforces the
        scenario's permissions as ``router-HOST`` (``router-local`` on one host) and trusts the other hosts'
        routers; its ``tcp+udp`` link is then TLS and QUIC datagrams (swarmshape/transport.py)."""
        connect = [a for c in self.connect for a in ("--connect", c)]
        argv = ["router", "--listen", self.listen, *connect, "--lease-ms", str(self.sc.network.router_lease_ms),
                "--link", self.sc.network.link]
        if not self.keys:
            return self._cli(*argv)
        trust = [a for r in self.routers() if r != self.router_identity() for a in ("--trust-router", r)]
        return self._cli(*argv, "--scenario", self._scenario_arg or "paper", "--identity", self.router_identity(),
                         *trust)

    def router_identity(self) -> str:
        return LOCAL_ROUTER if self.host is None else f"router-{self.host.name}"

    def routers(self) -> list[str]:
        return [LOCAL_ROUTER] if self.host is None else [f"router-{h.name}" for h in self.sc.hosts]

    def identities(self) -> list[str]:
        """The certificates this run needs (security.host_identities on a host of several)."""
        return identities(self.sc) if self.host is None else host_identities(self.sc, self.host)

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

    def _refuse(self, kind: str, err: protocol.ProtocolError) -> None:
        """Count a sample that failed to decode, by kind and reason, and say the first of each: a bad sample
        is no sign of life (the route watch must not take it for one), and is not silently lost either."""
        first = not self.drops.dropped[f"{kind}.{err.reason}"]
        self.drops.drop(kind, err)
        if err.reason == "wrong_kind" and self.keys and self.route_watch is not None:  # only its owner may put
            self.route_watch.misrouted(time.monotonic())  # on a key of a secured swarm: zenoh misrouted it
        if first:
            self.say(f"run: dropped a {kind} sample ({printable(str(err))[:200]}); counting the rest of its kind")

    def _drain(self, subs: list) -> list[str]:
        """Fold what arrived into the progress view; returns new event lines."""
        keys = Keys(self.sc.name)
        pr = self.progress
        clock, tel, events, alive = subs
        configured = set(self.sc.ids)
        new_events = []
        clocked = False
        while (s := clock.try_recv()) is not None:
            try:
                m = plausible.check_clock(protocol.decode("clock", s.payload.to_bytes()))
            except protocol.ProtocolError as err:
                self._refuse("clock", err)
                continue
            pr.saw_clock(m["t"], m["speed"])
            clocked = True
        if clocked and self.route_watch is not None:
            self.route_watch.clock()
        latest = {}  # only each robot's newest sample is decoded: 450 decodes a second were a core's 10 %
        while (s := tel.try_recv()) is not None:
            try:
                latest[keys.robot_id(str(s.key_expr))] = s
            except protocol.ProtocolError as err:
                self._refuse("telemetry", err)
        now = time.monotonic()
        for rid, s in latest.items():
            if rid not in configured:
                continue
            try:
                m = protocol.decode("telemetry", s.payload.to_bytes(), sender=rid)
            except protocol.ProtocolError as err:
                self._refuse("telemetry", err)
                continue
            pr.modes[rid] = m["mode"]
            if self.route_watch is not None:
                self.route_watch.telemetry(rid, m["neighbours"], now, m["mode"] == "stale_state")
        while (s := events.try_recv()) is not None:
            try:
                m = protocol.decode("event", s.payload.to_bytes())
            except protocol.ProtocolError as err:
                self._refuse("event", err)
                continue
            new_events.append(printable(f"t = {m['t']:.2f} s: {m['kind']} {m['detail']}"))
        while (s := alive.try_recv()) is not None:
            try:
                rid = keys.robot_id(str(s.key_expr))
            except protocol.ProtocolError as err:
                self._refuse("liveliness", err)
                continue
            if rid in configured:  # a token for a robot the scenario does not have is no agent of this run
                up = s.kind == zenoh.SampleKind.PUT
                (pr.alive.add if up else pr.alive.discard)(rid)
                if self.route_watch is not None:
                    self.route_watch.token(rid, up, time.monotonic())
        return new_events

    def supervise(self) -> int:
        """Wait for the world to finish (or a stop), reporting progress and deaths; returns the world's code."""
        world = next((p for p in self.procs if p.name == "world"), None)  # None: on another host
        end_t = self.sc.duration_s - 0.5 / self.sc.rate_hz  # the world's last clock sample, give or take a tick
        zopts = secured(ZenohOptions(mode="client", connect=[self.endpoint]), self.keys, "recorder")  # read-only
        wall0 = time.monotonic()
        next_report = wall0 + 2.0
        with zopts.open() as session:
            subs = self._watch(session)
            try:
                while not self.stop.is_set():
                    for p in list(self.procs):
                        rc = p.popen.poll()
                        if rc is not None and p.name in RESTARTABLE and not self.stop.is_set():
                            self._restart(p, rc)
                        elif rc is not None and not p.reported and p is not world:
                            p.reported = True
                            msg = f"run: {p.name} exited unexpectedly with code {rc}; last lines:\n{p.tail()}"
                            self.failures.append(f"{p.name} exited with code {rc}")
                            self.alert(msg)
                            if p.critical:
                                raise DeployError(msg)
                    if world is not None and world.popen.poll() is not None:
                        if world.popen.returncode != 0 and not self.stop.is_set():
                            self.alert(f"run: t = {self.progress.t} s: the world exited with code "
                                       f"{world.popen.returncode}; the run ends here; last lines:\n{world.tail()}")
                        break
                    for e in self._drain(subs):
                        self.say(f"run: event {e}")
                    if world is not None:
                        self._watch_silence(time.monotonic())
                    if self.route_watch is not None and (
                            why := self.route_watch.verdict(time.monotonic(), self._agents_running())):
                        self._restart_router_for(why)
                    if world is None and self.progress.t is not None and self.progress.t >= end_t:
                        break
                    if time.monotonic() >= next_report:
                        self._report(wall0)
                        next_report = time.monotonic() + 5.0
                    self.stop.wait(0.2)
            finally:
                for s in subs:
                    s.undeclare()
        if world is None:
            return 0 if self.progress.t is not None and self.progress.t >= end_t else -1
        return world.popen.returncode if world.popen.poll() is not None else -1

    def _report(self, wall0: float) -> None:
        pr = self.progress
        t, modes, alive = pr.t, Counter(pr.modes.values()), len(pr.alive)
        tt = "waiting for agents" if t is None else f"t = {t:6.1f} / {self.sc.duration_s:g} s"
        if self.host is not None:
            tt = f"host {self.host.name}: {tt}"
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


PROCESS_PACKAGES = ("swarmshape", "swarmshape.agent", "swarmshape.world", "swarmshape.bridge", "swarmshape.deploy")


def compile_bytecode() -> None:
    """Write the bytecode of what the run's processes import, once, before they start. Where none is written (a
    fresh checkout, an editable install, PYTHONDONTWRITEBYTECODE set) every process compiled every module from
    source at its start: 0.1-0.15 s of CPU each, a third of an agent's start-up. Up to date, this only reads the
    files' times; a folder it may not write is left as it is."""
    for name in PROCESS_PACKAGES:
        for folder in importlib.import_module(name).__path__:
            compileall.compile_dir(folder, quiet=2)


def run_deployment(sc: Scenario, scenario_path: str | None, out: Path, *, speed: float = 1.0, port: int | None = None,
                   figures: bool = True, quiet: bool = False, stop: threading.Event | None = None,
                   during: Callable[[Deployment], None] | None = None, live_port: int | None = None,
                   host: str | None = None, wait_agents_s: float = 30.0, keys: Path | None = None,
                   ready_timeout_s: float = READY_TIMEOUT_S, hold_speed: bool = False,
                   lockstep: bool = False, open_swarm: bool = False) -> dict:
    """Run, supervise, stop, summarise; returns the summary dict (also written to ``out/summary.json``).

    ``keys``: the swarm's keys folder (default: the scenario's ``[security] keys``; ``swarm run`` makes one for the
    run when there is none); ``open_swarm``: none, even when the scenario names one.

    ``during(dep)``, if given, runs in a thread once everything is started (tests use it to inject
    faults into a live run: kill an agent, publish garbage).
    """
    from swarmshape.deploy.recording.log_series import series_from_log

    sc.require_swarm()
    if speed != 1.0 and any(r.mavlink is not None for r in sc.robots):
        raise ValueError(f"--speed {speed:g}: a bridged vehicle moves in real time; run with --speed 1")
    if lockstep:
        check_lockstep(sc)
    if lockstep and speed != 1.0:
        raise ValueError("--lockstep runs as fast as the agents answer; leave --speed out")
    dep = Deployment(sc, scenario_path, out, speed=speed, port=port, quiet=quiet, live_port=live_port, host=host,
                     wait_agents_s=wait_agents_s,
                     keys=None if open_swarm else keys if keys is not None else sc.security.keys,
                     hold_speed=hold_speed, lockstep=lockstep)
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
    except DeployError as exc:  # the run ends here, but what was recorded is still summarised
        dep.failures.append(str(exc).splitlines()[0].rstrip(":"))
        dep.say(str(exc))
    finally:
        dep.shutdown()
    wall = time.monotonic() - wall0
    if dep.host is not None and not dep.host.recorder:  # the summary is the recorder's host's
        return {"host": dep.host.name, "processes": dep.exit_codes(), "failures": dep.failures,
                "interrupted": interrupted, "restarts": dep.restarts, "supervisor_dropped": dict(dep.drops.dropped),
                "wall_s": round(wall, 3)}
    logs = [p for p in dep.segments if p.exists()]
    if not logs:
        raise DeployError(f"{'; '.join(dep.failures) or 'the recorder did not run'}; no log was written ({dep.mcap})")
    try:
        series, facts = series_from_log(logs, sc, speed=None if lockstep else speed)
    except ValueError as exc:  # nothing to summarise: say first why the run ended (a vehicle that never got ready)
        if not dep.failures:
            raise
        raise DeployError(f"{'; '.join(dep.failures)}; nothing to summarise ({exc})") from None
    extra = {"mode": "processes", "lockstep": lockstep, "secured": dep.keys is not None, "speed": speed,
             "achieved_speed": dep.progress.achieved_speed(), "slowest_clock_speed": dep.progress.slowest,
             "processes": dep.exit_codes(), "failures": dep.failures, "restarts": dep.restarts,
             "supervisor_dropped": dict(dep.drops.dropped), "silences": dep.silences, "interrupted": interrupted,
             "log": str(dep.mcap), **facts}
    if dep.host is not None:
        extra.update(host=dep.host.name)
    summary = write_outputs(series, sc, out, rate_hz=sc.rate_hz, wall_s=wall, figures=figures,
                            title=f"{sc.name} (processes, {sc.rate_hz:g} Hz)", extra=extra)
    return summary


def before_window(summary: dict) -> str | None:
    """Why a run has no figures, if it ended before its metric window (they would all be NaN), else None."""
    start_s, end_s = summary["metric_window_s"]
    if end_s is not None and end_s >= start_s:
        return None
    at = "no mission time" if end_s is None else f"t = {end_s:.2f} s"
    return (f"the run {'was interrupted' if summary['interrupted'] else 'ended'} at {at}, before the metric window "
            f"(t >= {start_s:g} s): no figures" + "".join(f"; {f}" for f in summary["failures"]))


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the swarm as real processes (router, recorder, agents, world)",
                       description="Start a zenoh router, the recorder, one agent process per robot and the world "
                                   "on this host, supervise them, and write summary.json, the time series and the "
                                   "figures from the MCAP log.")
    add_scenario_run_args(p, "output folder (logs, swarm.mcap, summary, figures)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall second; the world slows its clock to what the agents sustain "
                        "(and says so), back up to this when they keep up")
    p.add_argument("--hold-speed", action="store_true",
                   help="keep --speed even when the agents skip ticks (benchmarks of the tick rate)")
    p.add_argument("--lockstep", action="store_true",
                   help="advance the swarm tick by tick as every agent answers, the radio's losses and delays drawn "
                        "as swarm sim --mode rate draws them: deterministic, as fast as the machine allows, and on "
                        "any scenario equal to swarm sim --mode rate (docs/operations.md)")
    p.add_argument("--port", type=int, default=None, help="router port on 127.0.0.1 (default: a free one)")
    p.add_argument("--host", default=None, metavar="NAME",
                   help="run only host NAME's share of a scenario with [hosts.NAME] tables (docs/operations.md)")
    p.add_argument("--wait-agents", type=float, default=600.0, metavar="S",
                   help="with --host, on the world's host: how long the world waits for every agent's token "
                        "(the other hosts may start later) before its clock starts without them")
    p.add_argument("--live", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                   help="also serve the scene live over Foxglove's WebSocket protocol on 127.0.0.1:PORT "
                        "(default 8765), through a `swarm view` process")
    add_keys_argument(p, "default: the scenario's security.keys, or on one host a new authority for the run, in "
                         "OUT/keys")
    p.add_argument("--open", action="store_true",
                   help="run the swarm open: no certificates, plain TCP, anyone who reaches the router may join "
                        "(docs/security.md)")
    p.set_defaults(func=main)


def run_keys(sc: Scenario, out: Path, args: argparse.Namespace) -> Path | None:
    """The keys folder a run uses: ``--keys``, the scenario's, or (on one host, unless ``--open``) a new authority
    of the run's own in ``OUT/keys`` with every identity the run needs, as ``swarm netlab`` makes one."""
    if args.open and args.keys is not None:
        raise ValueError("--open runs without keys: leave --keys out")
    if args.open or args.keys is not None or sc.security.keys is not None or args.host is not None:
        return args.keys
    from .keys import run_authority

    return run_authority(out / "keys", identities(sc), f"{sc.name} run")


def main(args: argparse.Namespace) -> int:
    sc = load(args.scenario, args.duration, args.loss)
    for w in safety_warnings(sc):
        print(f"run: warning: {w}", file=sys.stderr)
    scenario_path = args.scenario
    if args.duration is not None or args.loss is not None:
        # agents and world read the scenario from a file: write the overridden one into the output folder
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / "scenario.toml"
        table = override_table(load_table(args.scenario), args.duration, args.loss)
        if sc.security.keys is not None:  # relative to the scenario it came from, not to this copy
            table["security"] = {**table["security"], "keys": str(sc.security.keys.absolute())}
        path.write_text(dump_toml(table))
        scenario_path = str(path)
    if not args.speed > 0:
        raise ValueError("--speed must be > 0")
    stop = threading.Event()
    install_stop_handlers(stop)
    if args.live is not None and not 0 < args.live <= 65535:
        raise ValueError(f"--live PORT must be in [1, 65535], got {args.live}")
    if args.host is not None:
        if not sc.hosts:
            raise ValueError(f"--host {args.host}: the scenario has no [hosts.NAME] tables")
        host_of(sc.hosts, args.host)  # an unknown name is an error before anything starts
        if args.port is not None:
            raise ValueError("--port is for a single-host run; with --host the port is in hosts.NAME.listen")
    elif sc.net_faults:
        print("run: the scenario's network faults (net_loss, partition, kill_host, ...) need swarm netlab; "
              "ignored here", file=sys.stderr)
    try:
        keys = run_keys(sc, args.out, args)
        summary = run_deployment(sc, scenario_path, args.out, speed=args.speed, port=args.port,
                                 figures=not args.no_figures, quiet=args.quiet, stop=stop, live_port=args.live,
                                 host=args.host, wait_agents_s=args.wait_agents, keys=keys,
                                 hold_speed=args.hold_speed, lockstep=args.lockstep, open_swarm=args.open)
    except SecurityError as exc:  # what is wrong with the keys, every line of it
        print(f"swarm run: error: {exc}", file=sys.stderr)
        return 1
    except (DeployError, ValueError) as exc:  # one line for the user; the processes' logs have the rest
        print(f"swarm run: error: {str(exc).splitlines()[0]} (logs in {args.out / 'logs'})", file=sys.stderr)
        return 1
    if "tracking_rms" not in summary:
        rec = next((h.name for h in sc.hosts if h.recorder), None)
        print(f"host {args.host}: done; processes {summary['processes']}"
              + (f"; the summary is on host {rec}" if rec else "; no host records this swarm"))
        return 1 if summary["failures"] else 0
    if (short := before_window(summary)) is not None:
        print(f"swarm run: error: {short} (summary.json and swarm.mcap in {args.out}, logs in {args.out / 'logs'})",
              file=sys.stderr)
        return 1
    print(format_summary(summary))
    print(f"wrote {args.out}/summary.json, swarm.mcap, series.npz, CSVs" + ("" if args.no_figures else ", figures"))
    return 1 if summary["failures"] else 0
