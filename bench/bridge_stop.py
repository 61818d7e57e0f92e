"""Measure the bridge's stops against a vehicle: stopping time and distance per trigger and speed.

    python -m swarmshape.bench.bridge_stop --bridge tcp:127.0.0.1:5760 --observe tcp:127.0.0.1:5762

drives the vehicle straight at each ``--speeds`` through a real ``swarm bridge`` process (its own zenoh
router on loopback, a stand-in agent publishing commands with a liveliness token), then stops it by each
trigger: ``stale`` (commands end), ``agent_stop`` (cmd.stop), ``agent_lost`` (commands end and the agent's
token goes, as when its process is killed), ``sigterm`` (the bridge process is told to end) and ``hold``
(HOLD selected directly, what the bridge did before it braked: the baseline). A second MAVLink link to the
vehicle (SITL's SERIAL1, the emulator's second ``--listen``) watches GLOBAL_POSITION_INT and the mode.
Times are from the trigger (for ``stale``, from the last command); distances along the ground. Written for
docs/bridge.md: the numbers there come from this script, against the emulator and against SITL.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from pymavlink import mavutil

from swarmshape.bridge import ardurover as ar
from swarmshape.bridge.geodesy import Datum
from swarmshape.protocol import Keys, decode, encode
from swarmshape.transport import client_options, router_options

TRIGGERS = ("stale", "agent_stop", "agent_lost", "sigterm", "hold")
BENCH_SWARM = "stopbench"  # the swarm name (key prefix) the bench runs its one robot under; the turn bench too


@dataclass
class Sample:
    t: float
    mode: int | None
    e: float
    n: float
    speed: float


def wake(connection: str, timeout: float = 60.0) -> None:
    """Connect to the bridge's link once and wait for a heartbeat: SITL does not boot until a client is on
    its SERIAL0, so a watcher on SERIAL1 alone would hear nothing."""
    conn = mavutil.mavlink_connection(connection, source_system=251, source_component=191)
    try:
        if conn.wait_heartbeat(timeout=timeout) is None:
            raise SystemExit(f"bridge_stop: no heartbeat on {connection}")
    finally:
        conn.close()


class Observer:
    """The vehicle as a second ground station sees it: position, speed and mode at up to 40 Hz."""

    def __init__(self, connection: str):
        os.environ["MAVLINK20"] = "1"
        self.conn = mavutil.mavlink_connection(connection, source_system=251, source_component=190,
                                               dialect="ardupilotmega", autoreconnect=True)
        hb = self.conn.wait_heartbeat(timeout=30)
        if hb is None:
            raise SystemExit(f"bridge_stop: no heartbeat on {connection}")
        self.target = (hb.get_srcSystem(), hb.get_srcComponent())
        for msg_id, interval_us in ((mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 25_000),
                                    (mavutil.mavlink.MAVLINK_MSG_ID_HEARTBEAT, 100_000)):
            self.conn.mav.command_long_send(*self.target, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            msg_id, interval_us, 0, 0, 0, 0, 0)
        self.samples: list[Sample] = []
        self.mode: int | None = None
        self.datum: Datum | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(type=["GLOBAL_POSITION_INT", "HEARTBEAT"], blocking=True, timeout=0.1)
            if msg is None or msg.get_srcSystem() != self.target[0]:
                continue
            if msg.get_type() == "HEARTBEAT":
                if msg.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID:
                    self.mode = int(msg.custom_mode)
                continue
            lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
            if self.datum is None:
                self.datum = Datum(lat, lon, msg.alt * 1e-3)
            e, n, _ = self.datum.to_enu(lat, lon, self.datum.alt)
            self.samples.append(Sample(time.monotonic(), self.mode, e, n, math.hypot(msg.vx, msg.vy) * 0.01))

    def speed(self) -> float:
        return self.samples[-1].speed if self.samples else 0.0

    def set_mode(self, mode: int) -> None:
        self.conn.mav.command_long_send(*self.target, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                        mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, 0, 0, 0, 0, 0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()


class CommandStream:
    """One robot's command at 20 Hz on ``publisher`` from a thread, as an agent process sends it (the bridge tests
    drive the bridge with it too); ``pause`` stops the stream, as a stalled agent would."""

    def __init__(self, publisher: Any, rid: int):
        self.pub, self.rid = publisher, rid
        self.cmd: tuple[float, float, bool] | None = None
        self.seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def set(self, speed: float, steer_rate: float = 0.0, stop: bool = False) -> None:
        self.cmd = (speed, steer_rate, stop)

    def pause(self) -> None:
        self.cmd = None

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            cmd = self.cmd
            if cmd is not None:
                self.seq += 1
                self.pub.put(encode("cmd", {"t": time.time(), "seq": self.seq, "id": self.rid, "speed": cmd[0],
                                            "steer_rate": cmd[1], "stop": cmd[2]}))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


class Agent(CommandStream):
    """A command stream with the agent's liveliness token, as an agent process holds it."""

    def __init__(self, session: Any, rid: int):
        keys = Keys(BENCH_SWARM)
        self.token = session.liveliness().declare_token(keys.alive(rid))
        super().__init__(session.declare_publisher(keys.cmd(rid)), rid)

    def close(self) -> None:
        super().close()
        if self.token is not None:
            self.token.undeclare()
        self.pub.undeclare()


def run_one(args: argparse.Namespace, router: str, session: Any, obs: Observer, speed: float, trigger: str) -> dict:
    ready: list[str] = []
    sub = session.declare_subscriber(Keys(BENCH_SWARM).vehicle_status(args.id),
                                     lambda s: ready.append(decode("vehicle", s.payload.to_bytes())["ready"]))
    bridge = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "bridge", "--id", str(args.id),
                               "--name", BENCH_SWARM, "--connect", router, "--mavlink", args.bridge, "--arm",
                               "--epoch", "0", "--max-speed", str(max(args.speeds)), "--arm-timeout", "120"],
                              stderr=subprocess.PIPE, text=True)
    agent = Agent(session, args.id)
    try:
        end = time.monotonic() + 150
        while not (ready and ready[-1] in ("ready", "driving")):
            if time.monotonic() > end or bridge.poll() is not None:
                raise SystemExit(f"bridge_stop: bridge not ready:\n{bridge.stderr.read() if bridge.stderr else ''}")
            time.sleep(0.1)
        agent.set(speed)
        steady_since = None
        end = time.monotonic() + 30
        while steady_since is None or time.monotonic() - steady_since < 1.0:
            if time.monotonic() > end:
                raise SystemExit(f"bridge_stop: the vehicle did not reach {speed} m/s")
            # steady: within 3 % for a second (SITL overshoots by a quarter before its speed controller settles)
            near = abs(obs.speed() - speed) <= 0.03 * speed
            steady_since = None if not near else steady_since if steady_since is not None else time.monotonic()
            time.sleep(0.02)
        v0, t0 = obs.speed(), time.monotonic()
        exited = None
        if trigger == "stale":
            agent.pause()
        elif trigger == "agent_stop":
            agent.set(0.0, stop=True)
        elif trigger == "agent_lost":
            agent.pause()
            agent.token.undeclare()
            agent.token = None
        elif trigger == "sigterm":
            bridge.send_signal(signal.SIGTERM)
            bridge.wait(timeout=30)
            exited = time.monotonic() - t0
            agent.pause()
            said = [ln for ln in (bridge.stderr.read() if bridge.stderr else "").splitlines() if "HOLD" in ln]
            print(f"  bridge: {said[-1] if said else 'no HOLD line'}", file=sys.stderr, flush=True)
        else:
            obs.set_mode(ar.HOLD)
        end = time.monotonic() + 20
        while time.monotonic() < end and not (obs.mode == ar.HOLD and obs.speed() < 0.01):
            time.sleep(0.05)
    finally:
        agent.close()
        sub.undeclare()
        if bridge.poll() is None:
            bridge.send_signal(signal.SIGTERM)
            bridge.wait(timeout=30)
    rows = [s for s in obs.samples if s.t >= t0]
    start = rows[0]

    def at(pred: Any) -> Sample | None:
        return next((s for s in rows if pred(s)), None)

    hold, below5, below1 = at(lambda s: s.mode == ar.HOLD), at(lambda s: s.speed < 0.05), at(lambda s: s.speed < 0.01)

    def dist(s: Sample | None) -> float | None:
        return None if s is None else math.hypot(s.e - start.e, s.n - start.n)

    return {"trigger": trigger, "from_mps": v0, "hold_s": None if hold is None else hold.t - t0,
            "speed_at_hold": None if hold is None else hold.speed, "hold_m": dist(hold),
            "below_0.05_s": None if below5 is None else below5.t - t0, "below_0.05_m": dist(below5),
            "below_0.01_s": None if below1 is None else below1.t - t0, "below_0.01_m": dist(below1),
            "exit_s": exited}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m swarmshape.bench.bridge_stop", description=__doc__.split("\n\n")[0])
    p.add_argument("--bridge", required=True, help="the bridge's MAVLink connection (SITL SERIAL0: tcp:127.0.0.1:5760)")
    p.add_argument("--observe", required=True, help="a second link to the vehicle (SITL SERIAL1: tcp:127.0.0.1:5762)")
    p.add_argument("--speeds", type=float, nargs="+", default=[1.0, 2.0])
    p.add_argument("--triggers", nargs="+", choices=TRIGGERS, default=list(TRIGGERS))
    p.add_argument("--id", type=int, default=1)
    p.add_argument("--port", type=int, default=None, help="zenoh router port on 127.0.0.1 (default: a free one)")
    args = p.parse_args(argv)
    from swarmshape.deploy.launch.run import free_port

    router = f"tcp/127.0.0.1:{args.port or free_port()}"
    wake(args.bridge)
    obs = Observer(args.observe)
    cols = ("trigger", "from_mps", "hold_s", "speed_at_hold", "hold_m", "below_0.05_s", "below_0.05_m",
            "below_0.01_s", "below_0.01_m", "exit_s")
    print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols), flush=True)
    try:
        with router_options(router).open(), client_options(router).open() as session:
            for speed in args.speeds:
                for trigger in args.triggers:
                    r = run_one(args, router, session, obs, speed, trigger)
                    print("| " + " | ".join(r[c] if isinstance(r[c], str) else "-" if r[c] is None
                                            else f"{r[c]:.2f}" for c in cols) + " |", flush=True)
    finally:
        obs.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
