"""The MAVLink bridge end to end: real MAVLink bytes (pymavlink) over loopback TCP to the Rover
emulator, and a real zenoh router with client sessions on loopback. Every port is picked free per
test; every wait is on a condition with a timeout.

Tolerances: the emulator reports lat/lon in 1e-7 degree steps (1.1 cm), so a stopped vehicle's
state must match the truth within 2 cm; while driving at 1 m/s with 20 Hz telemetry the state is up
to one telemetry period (5 cm) plus a loop tick old, so 15 cm.
"""

from __future__ import annotations

import itertools
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmshape import protocol
from swarmshape.bench.bridge_stop import CommandStream
from swarmshape.bridge import ardurover as ar
from swarmshape.bridge.core import DROP_FIXES
from swarmshape.bridge.geodesy import Datum
from swarmshape.bridge.mavlink_bridge import Bridge, BridgeConfig, BridgeError
from swarmshape.cli import main as swarm_main
from swarmshape.protocol import Keys, decode, encode
from swarmshape.tools.rover_emulator import RoverConfig, RoverEmulator
from swarmshape.transport import ZenohOptions, client_options, router_options

REPO = Path(__file__).resolve().parents[1]
HOME = (-35.363261, 149.165230, 584.0)  # SITL's CMAC
DATUM = Datum(*HOME)
KEY = bytes(range(1, 33))
SWARM = "bridgetest"
FAST = {"init_s": 0.2, "ekf_ready_s": 0.6, "accel_max": 2.0}  # a quick-booting, brisk emulated rover


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], Any], timeout: float, what: str | Callable[[], str]) -> Any:
    """``predicate()`` once truthy; on timeout an error naming ``what`` (called then, if a function)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what() if callable(what) else what}")


def held_still(read: Callable[[], float], span: float = 0.2) -> float | None:
    """``read()`` if it gives the same value ``span`` seconds apart, else None."""
    before = read()
    time.sleep(span)
    return before if read() == before else None


def truth_enu(emu: RoverEmulator, datum: Datum = DATUM) -> tuple[float, float, float]:
    """(x, y, heading) of the emulated vehicle in the swarm frame."""
    t = emu.truth()
    e, n, _ = datum.to_enu(t.lat, t.lon, t.alt)
    return e, n, datum.heading_from_local(t.lat, t.lon, t.heading)


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


class Swarm:
    """The agents' side of the zenoh network: records state and vehicle messages, publishes commands."""

    def __init__(self, session: Any):
        self.session = session
        self.keys = Keys(SWARM)
        self.lock = threading.Lock()
        self.states: dict[int, list[dict[str, Any]]] = {}
        self.vehicles: dict[int, list[dict[str, Any]]] = {}
        self.agents: list[CommandStream] = []
        self.subscribers = [session.declare_subscriber(f"{self.keys.prefix}/robot/*/{kind}",
                                                       self._recorder(kind, store))
                            for kind, store in (("state", self.states), ("vehicle", self.vehicles))]

    def _recorder(self, kind: str, store: dict[int, list[dict[str, Any]]]) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            rid = self.keys.robot_id(str(sample.key_expr))
            msg = decode(kind, sample.payload.to_bytes(), sender=rid)
            with self.lock:
                store.setdefault(rid, []).append(msg)
        return on_sample

    def last_state(self, rid: int) -> dict[str, Any] | None:
        with self.lock:
            return self.states[rid][-1] if self.states.get(rid) else None

    def n_states(self, rid: int) -> int:
        with self.lock:
            return len(self.states.get(rid, []))

    def last_vehicle(self, rid: int) -> dict[str, Any] | None:
        with self.lock:
            return self.vehicles[rid][-1] if self.vehicles.get(rid) else None

    def agent(self, rid: int) -> CommandStream:
        a = CommandStream(self.session.declare_publisher(self.keys.cmd(rid)), rid)
        self.agents.append(a)
        return a


class RunningBridge:
    """A Bridge in a thread, as its process would run it."""

    def __init__(self, cfg: BridgeConfig):
        self.lines: list[str] = []
        self.bridge = Bridge(cfg, log=self.lines.append)
        self.error: BaseException | None = None
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.bridge.run(self.stop_event)
        except BaseException as exc:  # handed to the test
            self.error = exc

    def running(self) -> bool:
        if self.error is not None:
            raise AssertionError(f"bridge failed: {self.error}")
        return self.bridge.phase == "running"

    def stop(self) -> None:
        self.stop_event.set()
        self.thread.join(timeout=10)
        assert not self.thread.is_alive(), "bridge did not stop"


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    """One zenoh router for the module (opening one takes 0.5 s); each test uses its own swarm name."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with router_options(endpoint).open():
        yield endpoint


@pytest.fixture(autouse=True)
def swarm_name(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    name = f"bt{abs(hash(request.node.nodeid)) % 10**8}"
    monkeypatch.setattr(sys.modules[__name__], "SWARM", name)
    return name


@pytest.fixture
def swarm(router: str) -> Iterator[Swarm]:
    with client_options(router).open() as session:
        s = Swarm(session)
        yield s
        for a in s.agents:
            a.close()


@pytest.fixture
def emulators() -> Iterator[Callable[..., RoverEmulator]]:
    started: list[RoverEmulator] = []

    def make(links: int = 1, **kw: Any) -> RoverEmulator:
        emu = RoverEmulator(RoverConfig(**{**FAST, **kw}), ["tcp:127.0.0.1:0"] * links).start()
        started.append(emu)
        return emu

    yield make
    for emu in started:
        emu.stop()


@pytest.fixture
def bridges(router: str) -> Iterator[Callable[..., RunningBridge]]:
    started: list[RunningBridge] = []

    def make(emu: RoverEmulator, rid: int = 0, link: int = 0, **kw: Any) -> RunningBridge:
        options = {"datum": DATUM, "rate_hz": 20.0, "cmd_timeout_s": 0.3, "epoch": 0.0,
                   "heartbeat_timeout_s": 1.2, "connect_timeout_s": 5.0, "arm_timeout_s": 5.0,
                   "mode_timeout_s": 5.0, **kw}
        cfg = BridgeConfig(robot_id=rid, swarm=SWARM, mavlink=f"tcp:127.0.0.1:{emu.ports[link]}",
                           zenoh=client_options(router), **options)
        rb = RunningBridge(cfg)
        started.append(rb)
        return rb

    yield make
    for rb in started:
        rb.stop()


def start_commanding(swarm: Swarm, rb: RunningBridge, rid: int = 0) -> CommandStream:
    """Start-up done, an agent sending 1 m/s straight."""
    wait_for(rb.running, 5, "bridge start-up")
    agent = swarm.agent(rid)
    agent.set(1.0, 0.0)
    return agent


def start_driving(swarm: Swarm, emu: RoverEmulator, rb: RunningBridge, rid: int = 0) -> CommandStream:
    """Arm-and-GUIDED start-up done, agent sending 1 m/s straight, vehicle up to speed."""
    agent = start_commanding(swarm, rb, rid)
    wait_for(lambda: emu.truth().mode == "GUIDED" and emu.truth().speed > 0.95, 5, "vehicle at 1 m/s in GUIDED")
    return agent


# ----------------------------------------------------------------------------- tests
def test_happy_path_drives_and_reports_in_the_swarm_frame(swarm: Swarm, emulators: Any, bridges: Any) -> None:
    # facing east (swarm heading 0); like SITL, the RC mode switch selects MANUAL just after boot, and
    # arming is refused until the EKF is ready
    emu = emulators(heading_deg=90.0, ekf_ready_s=3.0, rc_mode=ar.MANUAL, rc_delay_s=0.7)
    rb = bridges(emu, arm=True)
    wait_for(rb.running, 6, "bridge start-up")
    assert emu.truth().armed and any("PreArm: " in line for line in rb.lines), "arming retried past a refusal"
    assert any("left GUIDED for MANUAL during start-up" in line for line in rb.lines), "GUIDED selected again"
    x0, y0, _ = truth_enu(emu)
    agent = start_driving(swarm, emu, rb)
    x1, y1, h1 = truth_enu(emu)
    assert x1 - x0 > 0.3 and abs(y1 - y0) < 0.02, "1 m/s straight ahead moves the rover east"

    state = wait_for(lambda: (s := swarm.last_state(0)) and abs(s["speed"] - 1.0) < 0.02 and s, 5, "state at 1 m/s")
    x, y, h = truth_enu(emu)
    assert state["source"] == "bridge" and math.hypot(state["x"] - x, state["y"] - y) < 0.15
    assert angle_diff(state["heading"], h) < 0.01

    agent.set(1.0, 0.5)  # steer left at 0.5 rad/s until phi ~ 0.3, then hold it
    wait_for(lambda: rb.bridge.steering > 0.3, 3, "steering angle up")
    agent.set(1.0, 0.0)
    # the bridge integrates the old rate until the new command arrives: read phi once it holds still
    phi = wait_for(lambda: held_still(lambda: rb.bridge.steering), 3, "steering held")
    expected = 1.0 * math.tan(phi) / 0.63
    wait_for(lambda: abs(emu.truth().yaw_rate - expected) < 0.05, 3, f"yaw rate v tan(phi)/L = {expected:.2f}")
    wait_for(lambda: (s := swarm.last_state(0)) and abs(s["steering"] - phi) < 1e-9, 5, "steering in state")

    agent.pause()  # stale: brake, then HOLD
    wait_for(lambda: emu.truth().mode == "HOLD" and abs(emu.truth().speed) < 0.05, 5, "stopped in HOLD")
    n = swarm.n_states(0)
    wait_for(lambda: swarm.n_states(0) > n + 2, 5, "fresh states of the stopped vehicle")
    state, (x, y, h) = swarm.last_state(0), truth_enu(emu)
    assert state is not None
    assert math.hypot(state["x"] - x, state["y"] - y) < 0.02 and angle_diff(state["heading"], h) < 0.002
    vehicle = swarm.last_vehicle(0)
    assert vehicle is not None and vehicle["heartbeat_ok"] and vehicle["mode"] == "HOLD" and vehicle["armed"]


def test_two_vehicles_with_different_ekf_origins_agree_in_one_frame(
        swarm: Swarm, emulators: Any, bridges: Any) -> None:
    datum = Datum(-35.3630, 149.1650, 584.0)  # neither vehicle's start nor EKF origin
    a_start, b_start = DATUM.to_geodetic(5.0, -3.0), DATUM.to_geodetic(35.0, 12.0)
    far_origin = DATUM.to_geodetic(-150.0, 80.0)
    emu_a = emulators(links=2, lat=a_start[0], lon=a_start[1], heading_deg=30.0)  # origin: its own start
    emu_b = emulators(lat=b_start[0], lon=b_start[1], heading_deg=200.0, origin=(far_origin[0], far_origin[1], 584.0))
    bridges(emu_a, rid=0, datum=datum)
    bridges(emu_b, rid=1, datum=datum)
    wait_for(lambda: swarm.n_states(0) > 3 and swarm.n_states(1) > 3, 5, "states of both vehicles")
    sa, sb = swarm.last_state(0), swarm.last_state(1)
    assert sa is not None and sb is not None
    (xa, ya, ha), (xb, yb, hb) = truth_enu(emu_a, datum), truth_enu(emu_b, datum)
    assert math.hypot(sa["x"] - xa, sa["y"] - ya) < 0.02 and math.hypot(sb["x"] - xb, sb["y"] - yb) < 0.02
    assert angle_diff(sa["heading"], ha) < 0.002 and angle_diff(sb["heading"], hb) < 0.002
    assert math.hypot((sb["x"] - sa["x"]) - 30.0, (sb["y"] - sa["y"]) - 15.0) < 0.03, "true relative position"

    # what LOCAL_POSITION_NED would have given: each vehicle's EKF origin differs, and only the
    # conversion through GPS_GLOBAL_ORIGIN puts it in the shared frame
    wait_for(lambda: emu_a.ekf_origin is not None and emu_b.ekf_origin is not None, 3, "EKF origins")
    assert emu_a.ekf_origin is not None and emu_b.ekf_origin is not None
    raw = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    with socket.create_connection(("127.0.0.1", emu_a.ports[1]), timeout=2) as sock:
        for msg_id in (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN):
            sock.sendall(raw.command_long_encode(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 100_000,
                                                 0, 0, 0, 0, 0).pack(raw))
        got: dict[str, Any] = {}
        end = time.monotonic() + 3
        while len(got) < 2 and time.monotonic() < end:
            for m in raw.parse_buffer(sock.recv(4096)) or []:
                if m.get_type() in ("LOCAL_POSITION_NED", "GPS_GLOBAL_ORIGIN"):
                    got[m.get_type()] = m
    lpn, origin = got["LOCAL_POSITION_NED"], got["GPS_GLOBAL_ORIGIN"]
    origin_datum = Datum(origin.latitude * 1e-7, origin.longitude * 1e-7, origin.altitude * 1e-3)
    lat, lon, alt = origin_datum.to_geodetic(lpn.y, lpn.x, -lpn.z)
    xl, yl, _ = datum.to_enu(lat, lon, alt)
    assert math.hypot(xl - sa["x"], yl - sa["y"]) < 0.03
    b_origin_offset = datum.to_enu(emu_b.ekf_origin.lat, emu_b.ekf_origin.lon, 584.0)
    assert math.hypot(*b_origin_offset[:2]) > 100, "vehicle B's LOCAL_POSITION_NED is relative to a far origin"


class Sampler:
    """The emulated vehicle's truth (time, mode, speed, position) at 100 Hz from a thread."""

    def __init__(self, emu: RoverEmulator):
        self.emu, self.rows, self._stop = emu, [], threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            t = self.emu.truth()
            x, y, _ = truth_enu(self.emu)
            self.rows.append((time.monotonic(), t.mode, abs(t.speed), x, y))

    def close(self) -> list[tuple[float, str, float, float, float]]:
        self._stop.set()
        self._thread.join(timeout=2)
        return self.rows


def check_braked_stop(rows: list[tuple[float, str, float, float, float]], since: float, bound_s: float) -> dict:
    """The stop after ``since``: GUIDED (braking) until slow, then HOLD, within ``bound_s``; returns its numbers."""
    after = [r for r in rows if r[0] >= since]
    hold = next((r for r in after if r[1] == "HOLD"), None)
    assert hold is not None, "never selected HOLD"
    before = [r for r in after if r[0] < hold[0]]
    assert before and all(r[1] == "GUIDED" for r in before), "braking happens in GUIDED, before HOLD"
    assert hold[2] < 0.12, f"HOLD selected at {hold[2]:.3f} m/s: it would have coasted"
    assert hold[0] - since < bound_s, f"HOLD {hold[0] - since:.2f} s after the trigger"
    start = after[0]
    return {"time_to_hold_s": hold[0] - since, "distance_m": math.hypot(hold[3] - start[3], hold[4] - start[4])}


@pytest.mark.parametrize("trigger", ["stale", "agent_stop", "agent_lost"])
def test_stops_brake_in_guided_then_hold(trigger: str, swarm: Swarm, emulators: Any, bridges: Any) -> None:
    """Each stop trigger: zero-velocity GUIDED setpoints brake the rover (ATC_ACCEL_MAX 2 m/s^2 here) from
    1 m/s to below the 0.1 m/s threshold, and only then HOLD, in which the emulator (like SITL) coasts."""
    emu = emulators()
    rb = bridges(emu, arm=True)
    token = swarm.session.liveliness().declare_token(swarm.keys.alive(0))
    wait_for(rb.running, 5, "bridge start-up")
    agent = start_driving(swarm, emu, rb)
    sampler = Sampler(emu)
    t0 = time.monotonic()
    if trigger == "stale":
        agent.pause()
        t0 += 0.3  # the command timeout
    elif trigger == "agent_stop":
        agent.set(0.0, 0.0, stop=True)
    else:
        token.undeclare()  # the agent's session is gone; its commands still come (a hung publisher)
    wait_for(lambda: sampler.rows and sampler.rows[-1][1] == "HOLD", 5, "HOLD")
    stop = check_braked_stop(sampler.close(), t0, bound_s=2.0)
    assert stop["distance_m"] < 0.6, f"braked stop took {stop['distance_m']:.2f} m from 1 m/s (coasting: 2 m)"
    reason = {"stale": "stale command", "agent_stop": "stopped by the agent", "agent_lost": "agent lost"}[trigger]
    wait_for(lambda: (v := swarm.last_vehicle(0)) and v["mode"] == "HOLD" and reason in v["detail"]
             and v["ready"] == "ready", 5, "HOLD reported, the vehicle still ready")
    assert ar.GUIDED_TIMEOUT_TEXT not in emu.texts, "the bridge stopped it, not Rover's 3 s timeout"
    if trigger == "agent_lost":
        token = swarm.session.liveliness().declare_token(swarm.keys.alive(0))
    agent.set(1.0, 0.0)  # fresh commands again (the agent back): GUIDED and moving
    wait_for(lambda: emu.truth().mode == "GUIDED" and emu.truth().speed > 0.5, 4, "driving again")
    token.undeclare()


def test_forged_and_out_of_limit_commands_are_dropped_not_clipped(swarm: Swarm, emulators: Any,
                                                                   bridges: Any) -> None:
    """Issue 10's: a command with t = 0, a constant seq and speed 1e9 drove the rover to 2.44 m/s against
    --max-speed 2. Each kind is dropped and counted; the vehicle never moves on them."""
    emu = emulators(speed_max=5.0)
    rb = bridges(emu, arm=True, max_speed=2.0)
    wait_for(rb.running, 5, "bridge start-up")
    # reliable and blocking: under a loaded machine a dropping publisher may shed one of the burst in its own
    # queue (zenoh's default congestion control), which is zenoh's choice, not the bridge's drop under test
    pub = swarm.session.declare_publisher(swarm.keys.cmd(0), congestion_control=zenoh.CongestionControl.BLOCK,
                                          reliability=zenoh.Reliability.RELIABLE)

    def put(t: float, seq: int, speed: float, steer_rate: float = 0.0) -> None:
        pub.put(encode("cmd", {"t": t, "seq": seq, "id": 0, "speed": speed, "steer_rate": steer_rate,
                               "stop": False}))

    end = time.monotonic() + 1.5
    seq, fastest, replayed = 0, 0.0, time.time()
    while time.monotonic() < end:
        seq += 1
        put(0.0, seq, 1.0)  # mission time far off the bridge's clock
        put(replayed, 7, 1.0)  # one command replayed (first accepted once at most)
        put(time.time(), 10_000 + seq, 1e9)  # beyond the speed limit
        put(time.time(), 20_000 + seq, 1.0, steer_rate=50.0)  # beyond the steering-rate limit
        time.sleep(0.05)
        fastest = max(fastest, abs(emu.truth().speed))
    drops = rb.bridge.drops.dropped
    assert drops["cmd.time_off_clock"] >= 20 and drops["cmd.speed_beyond_limit"] >= 20
    assert drops["cmd.steer_rate_beyond_limit"] >= 1 and drops["cmd.not_newer"] >= 1
    assert rb.bridge.drops.accepted["cmd"] == 1, "only the first of the replayed command was good"
    # the status carries the drops by reason, and the log says once per reason what would fix it
    status = wait_for(lambda: (v := swarm.last_vehicle(0)) and v.get("drops", {}).get("cmd.speed_beyond_limit", 0)
                      >= 20 and v, 3, "drops by reason in the vehicle status")
    assert {"cmd.time_off_clock", "cmd.not_newer", "cmd.steer_rate_beyond_limit"} <= set(status["drops"])
    for reason in ("time_off_clock", "not_newer", "speed_beyond_limit", "steer_rate_beyond_limit"):
        said = [line for line in rb.lines if f"counting the rest as cmd.{reason}" in line]
        assert len(said) == 1 and DROP_FIXES[reason] in said[0], (reason, said)
    assert fastest < 1.0 + 1e-6, f"{fastest:.2f} m/s: only that 1 m/s command, for a command timeout, moved it"


def test_a_forged_seq_far_ahead_costs_the_honest_agent_half_a_second_at_most(swarm: Swarm, emulators: Any,
                                                                             bridges: Any) -> None:
    """Issue 34: one forged command with seq 1e9 and plausible values (an open swarm) was taken, and every later
    command of the honest agent was dropped as not newer for the rest of the run: the rover braked and stayed in
    HOLD. Commands are now ordered by t first, bounded by the command window (0.5 s): a forged command put as far
    ahead as the window allows outranks the honest agent's (20 Hz) for at most 0.5 s, 10 commands."""
    emu = emulators()
    rb = bridges(emu, arm=True, cmd_timeout_s=0.5)
    agent = start_driving(swarm, emu, rb)
    forger = swarm.session.declare_publisher(swarm.keys.cmd(0), congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE)
    taken = rb.bridge.drops.accepted["cmd"]
    forger.put(encode("cmd", {"t": time.time() + 0.45, "seq": 10**9, "id": 0, "speed": 1.0, "steer_rate": 0.0,
                              "stop": False}))
    forger.put(encode("cmd", {"t": time.time() + 3600.0, "seq": 10**12, "id": 0, "speed": 1.0, "steer_rate": 0.0,
                              "stop": False}))
    wait_for(lambda: rb.bridge.drops.accepted["cmd"] > taken + 25, 5, "honest commands taken again")
    dropped = rb.bridge.drops.dropped
    assert dropped["cmd.time_off_clock"] == 1, "the far-future one was refused outright"
    assert dropped["cmd.not_newer"] <= 10, f"{dropped['cmd.not_newer']} honest commands refused (0.5 s at 20 Hz: 10)"
    assert emu.truth().mode == "GUIDED" and emu.truth().speed > 0.9, "the honest agent still drives the rover"
    forger.undeclare()
    agent.pause()


def test_a_bridge_without_a_clock_says_why_it_takes_no_command(swarm: Swarm, emulators: Any, bridges: Any) -> None:
    """Issue 34: the docs' hand-made commands to a bridge without --epoch were all dropped, and neither the status
    nor the log said why, while the status said ready. Now the status says refusing, with the drops by reason, and
    the log says once what fixes it."""
    emu = emulators()
    rb = bridges(emu, arm=True, epoch=None)  # no --epoch, and no world publishing a clock
    agent = start_commanding(swarm, rb)
    status = wait_for(lambda: (v := swarm.last_vehicle(0)) and v["drops"].get("cmd.no_clock", 0) >= 10 and v, 5,
                      "no_clock drops in the status")
    assert status["ready"] == "refusing" and abs(emu.truth().speed) < 1e-3, "standing, and saying why"
    said = [line for line in rb.lines if "counting the rest as cmd.no_clock" in line]
    assert len(said) == 1 and DROP_FIXES["no_clock"] in said[0], said
    agent.pause()
    wait_for(lambda: (v := swarm.last_vehicle(0)) and v["ready"] == "ready", 3, "merely waiting once they stop")


def test_the_operators_stop_brakes_holds_and_latches_until_resumed(swarm: Swarm, emulators: Any,
                                                                   bridges: Any) -> None:
    """``swarm/<name>/operator/stop`` from a plain session: the rover brakes, then holds, and its agent's commands
    (still coming) do not move it until a resume newer than the stop."""
    emu = emulators()
    rb = bridges(emu, arm=True)
    agent = start_driving(swarm, emu, rb)
    operator = swarm.session.declare_publisher(swarm.keys.stop, congestion_control=zenoh.CongestionControl.BLOCK,
                                               reliability=zenoh.Reliability.RELIABLE)
    sampler = Sampler(emu)
    t0, stopped_at = time.monotonic(), time.time()
    operator.put(encode("stop", {"t": stopped_at, "seq": 1, "stop": True, "reason": "test"}))
    wait_for(lambda: sampler.rows and sampler.rows[-1][1] == "HOLD", 5, "HOLD")
    check_braked_stop(sampler.rows[:], t0, bound_s=2.0)
    held_from = time.monotonic()
    time.sleep(1.0)  # the agent commands 1 m/s all along: 20 commands, none taken
    rows = [r for r in sampler.close() if r[0] >= held_from]
    assert rows and all(r[1] == "HOLD" for r in rows), "held"
    # in HOLD it only coasts down from below the 0.1 m/s brake threshold: never faster, never further than that
    assert all(b[2] <= a[2] + 1e-3 for a, b in itertools.pairwise(rows)), "the agent's commands did not speed it up"
    assert math.hypot(rows[-1][3] - rows[0][3], rows[-1][4] - rows[0][4]) <= rows[0][2] * 1.0 + 0.01
    status = wait_for(lambda: (v := swarm.last_vehicle(0)) and v["drops"].get("cmd.operator_stop", 0) >= 10 and v,
                      3, "the drops in the status")
    assert status["ready"] == "refusing" and "operator stop: HOLD" in status["detail"]
    assert any("operator stop: braking, then HOLD until resumed (test)" in line for line in rb.lines)
    operator.put(encode("stop", {"t": time.time() + 3600.0, "seq": 2, "stop": False}))  # forged, far ahead
    wait_for(lambda: rb.bridge.drops.dropped["stop.resume_off_clock"] == 1, 3, "the forged resume refused")
    assert emu.truth().mode == "HOLD"
    operator.put(encode("stop", {"t": time.time(), "seq": 4, "stop": False}))
    wait_for(lambda: emu.truth().mode == "GUIDED" and emu.truth().speed > 0.5, 4, "driving again after the resume")
    operator.undeclare()
    agent.pause()


def test_autopilot_heartbeat_loss_is_reported_and_state_stops(swarm: Swarm, emulators: Any, bridges: Any) -> None:
    emu = emulators()
    rb = bridges(emu, arm=True)
    start_driving(swarm, emu, rb)
    emu.silence(True)  # the downlink is cut; the uplink still carries the bridge's setpoints
    wait_for(lambda: (v := swarm.last_vehicle(0)) and not v["heartbeat_ok"], 3, "heartbeat_ok False")
    n = swarm.n_states(0)
    wait_for(lambda: abs(emu.truth().speed) <= 0.1, 3, "the bridge's zero setpoints brake the vehicle")
    assert swarm.n_states(0) == n, "no state while the vehicle is not heard"
    assert any("heartbeat lost" in line for line in rb.lines)
    emu.silence(False)
    wait_for(lambda: (v := swarm.last_vehicle(0)) and v["heartbeat_ok"], 3, "heartbeat_ok again")
    wait_for(lambda: swarm.n_states(0) > n + 3, 3, "states again")
    wait_for(lambda: emu.truth().speed > 0.5, 4, "driving again on the agent's fresh commands")


def test_udp_link(swarm: Swarm, router: str) -> None:
    with RoverEmulator(RoverConfig(**FAST), ["udp:127.0.0.1:0"]) as emu:
        cfg = BridgeConfig(robot_id=0, swarm=SWARM, mavlink=f"udpout:127.0.0.1:{emu.ports[0]}",
                           zenoh=client_options(router), datum=DATUM, connect_timeout_s=5.0)
        rb = RunningBridge(cfg)
        try:
            wait_for(rb.running, 5, "bridge start-up over UDP")
            wait_for(lambda: swarm.n_states(0) > 3, 3, "states over UDP")
        finally:
            rb.stop()


def test_vehicle_reboot_reconnects_and_hands_off_until_guided(swarm: Swarm, emulators: Any, bridges: Any) -> None:
    emu = emulators(links=2)
    port = emu.ports[0]
    rb = bridges(emu, arm=True)
    start_driving(swarm, emu, rb)
    emu.stop()  # the autopilot reboots: TCP closed, port silent
    wait_for(lambda: (v := swarm.last_vehicle(0)) and not v["heartbeat_ok"], 3, "heartbeat lost")
    with RoverEmulator(RoverConfig(**FAST), [f"tcp:127.0.0.1:{port}", "tcp:127.0.0.1:0"]) as again:
        wait_for(lambda: (v := swarm.last_vehicle(0)) and v["heartbeat_ok"] and "hands off" in v["detail"], 5,
                 "reconnected, and hands off the rebooted vehicle")
        assert rb.bridge.link.counters["connects"] == 2
        n = again.counters["rx_COMMAND_LONG"]  # just the stream requests after the reconnect
        wait_for(lambda: again.truth().mode == "MANUAL", 5, "rebooted into MANUAL")
        # an operator selects GUIDED on another link: the bridge drives again
        raw = mavlink2.MAVLink(None, srcSystem=250, srcComponent=190)
        with socket.create_connection(("127.0.0.1", again.ports[1]), timeout=2) as sock:
            sock.sendall(raw.command_long_encode(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, ar.GUIDED,
                                                 0, 0, 0, 0, 0).pack(raw))
            wait_for(lambda: again.counters["setpoints"] > 10, 5, "setpoints to the rebooted vehicle in GUIDED")
            wait_for(lambda: (v := swarm.last_vehicle(0)) and v["ready"] == "arming", 3, "disarmed: not ready")
            assert again.truth().speed == 0.0
            sock.sendall(raw.command_long_encode(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0,
                                                 0, 0, 0, 0, 0).pack(raw))
            wait_for(lambda: again.truth().speed > 0.5, 5, "armed by the operator: the bridge drives")
        assert again.counters["rx_COMMAND_LONG"] == n + 2, "the operator's mode and arm commands only"


def test_wrong_vehicle_type_is_refused_before_any_command(router: str, emulators: Any) -> None:
    emu = emulators(vehicle_type=mavlink2.MAV_TYPE_QUADROTOR)
    cfg = BridgeConfig(robot_id=0, swarm=SWARM, mavlink=f"tcp:127.0.0.1:{emu.ports[0]}",
                       zenoh=client_options(router), connect_timeout_s=5.0)
    with pytest.raises(BridgeError, match=r"system 1 is a MAV_TYPE_QUADROTOR \(2\), not a ground rover"):
        Bridge(cfg).run(threading.Event())
    assert emu.counters["rx_COMMAND_LONG"] == 0 and emu.counters["rx_SET_POSITION_TARGET_LOCAL_NED"] == 0


def test_wrong_sysid_is_a_clear_error(router: str, emulators: Any) -> None:
    emu = emulators(sysid=2)
    cfg = BridgeConfig(robot_id=0, swarm=SWARM, mavlink=f"tcp:127.0.0.1:{emu.ports[0]}",
                       zenoh=client_options(router), sysid=1, connect_timeout_s=1.5)
    with pytest.raises(BridgeError, match=r"no heartbeat from system 1 .*heard vehicle\(s\) with system id 2"):
        Bridge(cfg).run(threading.Event())
    assert emu.counters["rx_COMMAND_LONG"] == 0


def _forged(msg: Any, key: bytes | None = None, src: tuple[int, int] = (255, 190)) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.link_id, mav.signing.timestamp = 7, ar.signing_timestamp(time.time())
    return bytes(msg.pack(mav))


def test_signing_setup_then_unsigned_and_forged_traffic_is_rejected(
        swarm: Swarm, emulators: Any, bridges: Any) -> None:
    emu = emulators(links=2)  # SERIAL0 for the bridge, SERIAL1 for an attacker
    rb = bridges(emu, arm=True, signing_key=KEY, setup_signing=True, require_signed=True)
    start_driving(swarm, emu, rb)
    assert emu.counters["setup_signing"] == 1 and rb.bridge.vehicle.signed
    assert rb.bridge.link.counters["signed"] > 20, "the vehicle signs what it sends"

    # SERIAL1 is not SERIAL0: unsigned or wrongly signed commands are ignored
    with socket.create_connection(("127.0.0.1", emu.ports[1]), timeout=2) as attacker:
        to_manual = mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, ar.MANUAL,
                                                          0, 0, 0, 0, 0)
        disarm = mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0,
                                                       0, 0, 0, 0, 0)
        attacker.sendall(_forged(to_manual) + _forged(disarm) + _forged(to_manual, key=bytes(32)))
        wait_for(lambda: emu.counters["rejected_signature"] >= 3, 5, "forged commands rejected")
    truth = emu.truth()
    assert truth.mode == "GUIDED" and truth.armed

    # the bridge, with --require-signed, ignores an unsigned frame claiming to be the vehicle
    far = DATUM.to_geodetic(1000.0, 1000.0)
    fake = mavlink2.MAVLink_global_position_int_message(0, int(far[0] * 1e7), int(far[1] * 1e7), 584000, 0, 0, 0,
                                                        0, 0)
    before = rb.bridge.link.counters["rejected_signature"]
    emu.inject(_forged(fake, src=(1, 1)))
    wait_for(lambda: rb.bridge.link.counters["rejected_signature"] > before, 5, "unsigned frame rejected")
    n = swarm.n_states(0)
    wait_for(lambda: swarm.n_states(0) > n + 3, 5, "more states")
    with swarm.lock:
        assert all(math.hypot(s["x"], s["y"]) < 50 for s in swarm.states[0]), "the forged fix never got through"


def test_malformed_mavlink_and_swarm_messages_are_counted_and_ignored(
        swarm: Swarm, emulators: Any, bridges: Any) -> None:
    emu = emulators()
    rb = bridges(emu, arm=True)
    start_driving(swarm, emu, rb)
    # MAVLink garbage towards the bridge: noise, a frame with a broken CRC, a bad header, a truncated frame
    good = _forged(mavlink2.MAVLink_heartbeat_message(10, 3, 0, 15, 4, 3), src=(1, 1))
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    bad_flags = bytes([0xFD, 9, 0x80]) + good[3:]
    emu.inject(os.urandom(300) + bad_crc + bad_flags + bad_crc + bytes([0xFD, 200, 0, 0]) + os.urandom(50))
    wait_for(lambda: rb.bridge.link.counters["bad_frames"] >= 3, 5, "bad frames counted")
    # swarm garbage on the command key
    # reliable and blocking: under a loaded machine a dropping publisher may shed one of the burst in its own
    # queue (zenoh's default congestion control), which is zenoh's choice, not the bridge's drop under test
    pub = swarm.session.declare_publisher(swarm.keys.cmd(0), congestion_control=zenoh.CongestionControl.BLOCK,
                                          reliability=zenoh.Reliability.RELIABLE)
    # a publisher just declared drops what it puts until its session knows of a subscriber (zenoh's write filter):
    # (the likely way one bad command of eight went missing in a fresh-clone run)
    wait_for(lambda: pub.matching_status.matching, 5, "the bridge's subscription to its command key")
    base = {"v": protocol.SCHEMA_VERSION, "t": time.time(), "seq": 1, "id": 0, "speed": 1.0, "steer_rate": 0.0,
            "stop": False}
    bad_payloads = [b"\xc1\xff garbage", msgpack.packb([1, 2, 3]), msgpack.packb({**base, "id": 7}),
                    msgpack.packb({**base, "speed": float("nan")}), msgpack.packb({**base, "speed": True}),
                    msgpack.packb({**base, "v": 99}), msgpack.packb({k: v for k, v in base.items() if k != "stop"}),
                    b"\x00" * 70_000]
    for payload in bad_payloads:
        pub.put(payload)
    wait_for(lambda: rb.bridge.drops.total_dropped == len(bad_payloads), 5,
             lambda: f"every bad command dropped (dropped: {dict(rb.bridge.drops.dropped)})")
    assert set(rb.bridge.drops.dropped) == {"cmd.undecodable", "cmd.not_a_map", "cmd.id_mismatch", "cmd.bad_field",
                                            "cmd.bad_version", "cmd.missing_field", "cmd.oversized"}
    # still working: state flowing, vehicle following the valid commands, the drops reported
    n = swarm.n_states(0)
    wait_for(lambda: swarm.n_states(0) > n + 5, 5, "states keep flowing")
    assert abs(emu.truth().speed - 1.0) < 0.05 and rb.running()
    wait_for(lambda: (v := swarm.last_vehicle(0)) and f"cmd_drops={len(bad_payloads)}" in v["detail"], 5,
             "drops in the vehicle status")


def test_sigterm_brakes_then_holds_and_exits_within_the_bound(router: str, swarm: Swarm, emulators: Any) -> None:
    emu = emulators()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmshape.cli", "bridge", "--id", "0", "--name", SWARM, "--connect", router,
         "--mavlink", f"tcp:127.0.0.1:{emu.ports[0]}", "--datum={},{},{}".format(*HOME), "--arm",
         "--cmd-timeout", "5", "--epoch", "0", "--brake-timeout", "3"], env=env, cwd=REPO, stderr=subprocess.PIPE,
        text=True)
    try:
        agent = swarm.agent(0)
        agent.set(1.0, 0.0)
        wait_for(lambda: emu.truth().speed > 0.95, 10, "driving from the bridge process")
        sampler = Sampler(emu)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=3 + 1.5 + 2.0) == 0, "exit within --brake-timeout + 1.5 s (+ zenoh close)"
        exited = time.monotonic() - t0
        agent.pause()
        wait_for(lambda: sampler.rows and sampler.rows[-1][1] == "HOLD", 2, "HOLD sampled")
        stop = check_braked_stop(sampler.close(), t0, bound_s=2.0)
        assert emu.truth().mode == "HOLD", "HOLD selected before the process exited"
        assert stop["distance_m"] < 0.6 and exited < 3.5, (stop, exited)
        assert "vehicle stopped in HOLD" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_rover_emulator_runs_as_a_process() -> None:
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "rover-emulator", "--listen",
                             f"tcp:127.0.0.1:{port}", "--lat", "48.1", "--lon", "11.5", "--heading", "45"],
                            env=env, cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        assert "SERIAL0=tcp:" in proc.stderr.readline()
        mav = mavlink2.MAVLink(None)
        with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
            hb = wait_for(lambda: next((m for m in mav.parse_buffer(sock.recv(1024)) or []
                                        if m.get_type() == "HEARTBEAT"), None), 5, "heartbeat")
        assert (hb.type, hb.autopilot) == (mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize(("flags", "message"), [
    ({"--datum": "north,east"}, "--datum: datum 'north,east' must be numbers"),
    ({"--datum": "95,10"}, "latitude 95.0 is outside"),
    ({"--require-signed": None}, "need --signing-key"),
    ({"--max-steer": "95"}, "max steering angle 95.0 deg must be in (0, 90)"),
    ({"--mavlink": "flight.tlog"}, "is not a live MAVLink link"),
    ({"--mavlink": "tcp:localhost"}, "must look like tcp:HOST:PORT"),
    ({"--connect": "localhost:7447"}, "must look like tcp/127.0.0.1:7447"),
    ({"--rate": "0"}, "rate 0.0 Hz must be in (0, 50]"),
    ({"--signing-key": "/nonexistent/key"}, "cannot read signing key"),
])
def test_bad_command_lines_get_clear_errors(flags: dict[str, str | None], message: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    given = {"--id": "0", "--name": SWARM, "--mavlink": "tcp:127.0.0.1:5760", **flags}
    argv = [x for flag, value in given.items() for x in ([flag] if value is None else [flag, value])]
    assert swarm_main(["bridge", *argv]) == 2
    assert message in capsys.readouterr().err


def test_unreachable_vehicle_times_out_with_the_reason(router: str) -> None:
    cfg = BridgeConfig(robot_id=0, swarm=SWARM, mavlink=f"tcp:127.0.0.1:{free_port()}",
                       zenoh=ZenohOptions(connect=[router]), connect_timeout_s=0.5)
    with pytest.raises(BridgeError, match="no heartbeat from an ArduPilot rover .*ConnectionRefusedError"):
        Bridge(cfg).run(threading.Event())
