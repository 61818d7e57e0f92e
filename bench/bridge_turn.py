"""Measure turn rate and heading through the bridge against Rover SITL: asked against measured, published against truth.

    python -m swarmshape.bench.bridge_turn --bridge tcp:127.0.0.1:5760 --observe tcp:127.0.0.1:5762 \\
        --datum=-35.363261,149.165230,584

drives circles at fixed steering angles phi and speeds through a real ``swarm bridge`` process (as
``bridge_stop`` does: its own zenoh router, a stand-in agent with a liveliness token), with the agent's
steering-rate commands bringing the bridge's steering state to phi and then holding it. A second MAVLink link
(SITL's SERIAL1) watches what the autopilot and the simulator say: ATTITUDE (the EKF's yaw and yaw rate),
PID_TUNING of the steering-rate controller (``GCS_PID_MASK`` 1: its desired and achieved rate), and SITL's
SIMSTATE (the simulated truth: yaw, body yaw rate, position). Per circle, over a steady window:

- ``asked``: the bridge's asked turn rate, v tan(phi) / L with v its published speed;
- ``ap_desired``, ``ap_achieved``: the rate controller's target (after its limits) and the AHRS rate it sees;
- ``truth``: SIMSTATE's yaw rate; ``heading_rate``: the slope of the bridge's published heading;
- ``truth_curv``: truth rate / truth speed against the model's tan(phi) / L (what the agent's model assumes);
- heading offsets (degrees): the bridge's published heading minus SITL's true heading, and the EKF's yaw
  (ATTITUDE) minus the truth on the same link, also while standing still.
SIMSTATE exists only in SITL; against the emulator the truth columns are empty.
"""

from __future__ import annotations

import argparse
import bisect
import math
import signal
import subprocess
import sys
import time
from typing import Any

from pymavlink import mavutil

from swarmshape.bench.bridge_stop import BENCH_SWARM, Agent, Observer, wake
from swarmshape.bridge.core import BootClock
from swarmshape.bridge.geodesy import Datum, wrap_pi, yaw_ned_to_heading_enu
from swarmshape.protocol import Keys, decode
from swarmshape.transport import client_options, router_options

MAV = mavutil.mavlink


class Watch(Observer):
    """The stop bench's observer, also collecting ATTITUDE, PID_TUNING and SIMSTATE with their arrival times."""

    def __init__(self, connection: str):
        self.series: dict[str, list[tuple[float, Any]]] = {"ATTITUDE": [], "PID_TUNING": [], "SIMSTATE": []}
        self.clock, self._made = BootClock(), (-math.inf, 0.0)
        super().__init__(connection)
        self.conn.mav.param_set_send(*self.target, b"GCS_PID_MASK", 1, MAV.MAV_PARAM_TYPE_REAL32)
        for msg_id in (MAV.MAVLINK_MSG_ID_ATTITUDE, MAV.MAVLINK_MSG_ID_SIMSTATE, MAV.MAVLINK_MSG_ID_PID_TUNING):
            self.conn.mav.command_long_send(*self.target, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 50_000,
                                            0, 0, 0, 0, 0)

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None or msg.get_srcSystem() != self.target[0]:
                continue
            kind, read = msg.get_type(), time.time()
            if kind == "ATTITUDE":  # stamped when made, as the bridge stamps its states (core.BootClock)
                self._made = (read, self.clock.stamp(msg.time_boot_ms, read))
            if kind in self.series and (kind != "PID_TUNING" or msg.axis == MAV.PID_TUNING_STEER):
                # SIMSTATE has no time of its own: it comes in the same burst as ATTITUDE (same interval)
                same_burst = kind != "ATTITUDE" and read - self._made[0] < 0.005
                self.series[kind].append((self._made[1] if kind == "ATTITUDE" or same_burst else read, msg))
            elif kind == "HEARTBEAT" and msg.autopilot != MAV.MAV_AUTOPILOT_INVALID:
                self.mode = int(msg.custom_mode)


def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def _slope(ts: list[float], ys: list[float]) -> float | None:
    """Least-squares slope of an unwrapped angle series."""
    if len(ts) < 10:
        return None
    un, prev = [], None
    for y in ys:
        un.append(y if prev is None else un[-1] + wrap_pi(y - prev))
        prev = y
    tm, ym = _mean(ts) or 0.0, _mean(un) or 0.0
    den = sum((t - tm) ** 2 for t in ts)
    return sum((t - tm) * (y - ym) for t, y in zip(ts, un, strict=True)) / den if den else None


def _yaw_at(series: list[tuple[float, Any]], t: float, within: float = 0.06) -> tuple[float, Any] | None:
    """A yaw series (SIMSTATE, ATTITUDE) interpolated to ``t`` between neighbours less than ``within`` apart,
    with the nearer message (for its position)."""
    i = bisect.bisect_left(series, t, key=lambda p: p[0])
    if not 0 < i < len(series):
        return None
    (ta, a), (tb, b) = series[i - 1], series[i]
    if tb - ta > within or tb <= ta:
        return None
    yaw = a.yaw + wrap_pi(b.yaw - a.yaw) * (t - ta) / (tb - ta)
    return yaw, (a if t - ta < tb - t else b)


def analyse(watch: Watch, states: list[dict], datum: Datum, t0: float, t1: float, wheelbase: float) -> dict:
    """The window's numbers (rates rad/s, ENU counter-clockwise positive; offsets degrees)."""
    st = [s for s in states if t0 <= s["t"] <= t1]
    win = {k: [(t, m) for t, m in v if t0 <= t <= t1] for k, v in watch.series.items()}
    sim = win["SIMSTATE"]
    truth_rate = _mean([-m.zgyro for _, m in sim])  # body z down, clockwise: ENU flips the sign
    truth_speed = None
    if len(sim) > 10:
        # the chord of the whole window understates the path on a circle, 20 Hz steps add the 1e-7 degree
        # (1 cm) quantisation as length: sum chords 0.5 s apart (0.5 % short at 0.67 rad/s)
        pts = [(t, datum.to_enu(m.lat * 1e-7, m.lng * 1e-7, datum.alt)) for t, m in sim[::10]]
        path = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for (_, a), (_, b) in zip(pts, pts[1:], strict=False))
        ta, tb = pts[0][0], pts[-1][0]
        truth_speed = path / (tb - ta) if tb > ta else None
    phi = _mean([s["steering"] for s in st])
    pub_vs_truth, ekf_vs_truth = [], []
    for s in st:
        got = _yaw_at(watch.series["SIMSTATE"], s["t"])
        if got is not None:
            yaw, m = got
            truth = datum.heading_from_local(m.lat * 1e-7, m.lng * 1e-7, yaw_ned_to_heading_enu(yaw))
            pub_vs_truth.append(math.degrees(wrap_pi(s["heading"] - truth)))
    for t, a in win["ATTITUDE"]:
        got = _yaw_at(watch.series["SIMSTATE"], t)
        if got is not None:
            ekf_vs_truth.append(math.degrees(wrap_pi(got[0] - a.yaw)))  # ENU sense: -(yaw_ekf - yaw_truth)
    pid = win["PID_TUNING"]

    def rng(xs: list[float]) -> str:
        return "-" if not xs else f"{_mean(xs):+.2f} ({min(xs):+.2f}..{max(xs):+.2f})"

    return {
        "phi": phi, "speed": _mean([s["speed"] for s in st]), "truth_speed": truth_speed,
        "asked": _mean([s["speed"] * math.tan(s["steering"]) / wheelbase for s in st]),
        "ap_desired": _mean([-math.radians(m.desired) for _, m in pid]),
        "ap_achieved": _mean([-math.radians(m.achieved) for _, m in pid]),
        "ekf_rate": _mean([-a.yawspeed for _, a in win["ATTITUDE"]]),
        "truth": truth_rate,
        "heading_rate": _slope([s["t"] for s in st], [s["heading"] for s in st]),
        "truth_curv": None if not truth_rate or not truth_speed else truth_rate / truth_speed,
        "model_curv": None if phi is None else math.tan(phi) / wheelbase,
        "pub_minus_truth_deg": rng(pub_vs_truth), "ekf_minus_truth_deg": rng(ekf_vs_truth),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m swarmshape.bench.bridge_turn", description=__doc__.split("\n\n")[0])
    p.add_argument("--bridge", required=True, help="the bridge's MAVLink connection (SITL SERIAL0: tcp:127.0.0.1:5760)")
    p.add_argument("--observe", required=True, help="a second link to the vehicle (SITL SERIAL1: tcp:127.0.0.1:5762)")
    p.add_argument("--datum", required=True, metavar="LAT,LON[,ALT]", help="the swarm frame's datum (SITL's home)")
    p.add_argument("--speeds", type=float, nargs="+", default=[1.0, 2.0])
    p.add_argument("--phis", type=float, nargs="+", default=[0.1, 0.21, 0.4], help="steering angles, rad")
    p.add_argument("--settle", type=float, default=8.0, help="seconds at each circle before the window")
    p.add_argument("--window", type=float, default=12.0, help="seconds measured at each circle")
    p.add_argument("--wheelbase", type=float, default=0.63)
    p.add_argument("--id", type=int, default=1)
    args = p.parse_args(argv)
    from swarmshape.deploy.launch.run import free_port

    datum = Datum.parse(args.datum)
    router = f"tcp/127.0.0.1:{free_port()}"
    wake(args.bridge)
    watch = Watch(args.observe)
    states: list[dict] = []
    ready: list[str] = []
    cols = ("speed_cmd", "phi", "speed", "truth_speed", "asked", "ap_desired", "ap_achieved", "ekf_rate", "truth",
            "heading_rate", "truth_curv", "model_curv", "pub_minus_truth_deg", "ekf_minus_truth_deg")
    with router_options(router).open(), client_options(router).open() as session:
        keys = Keys(BENCH_SWARM)
        subs = [session.declare_subscriber(keys.state(args.id),
                                           lambda s: states.append(decode("state", s.payload.to_bytes()))),
                session.declare_subscriber(keys.vehicle_status(args.id),
                                           lambda s: ready.append(decode("vehicle", s.payload.to_bytes())["ready"]))]
        bridge = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "bridge", "--id", str(args.id), "--name",
                                   BENCH_SWARM, "--connect", router, "--mavlink", args.bridge, "--arm", "--epoch", "0",
                                   f"--datum={args.datum}", "--wheelbase", str(args.wheelbase),
                                   "--max-speed", str(max(args.speeds)), "--arm-timeout", "120"])
        agent = Agent(session, args.id)
        try:
            end = time.monotonic() + 150
            while not (ready and ready[-1] in ("ready", "driving")):
                if time.monotonic() > end or bridge.poll() is not None:
                    raise SystemExit("bridge_turn: the bridge did not get ready")
                time.sleep(0.1)
            time.sleep(3.0)
            still = analyse(watch, states, datum, time.time() - 3.0, time.time(), args.wheelbase)
            print(f"standing: published - truth {still['pub_minus_truth_deg']} deg, "
                  f"EKF - truth {still['ekf_minus_truth_deg']} deg", flush=True)
            print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols), flush=True)
            for speed in args.speeds:
                for phi in args.phis:
                    t_end = time.monotonic() + args.settle
                    while time.monotonic() < t_end:  # the agent's steering rate brings the bridge's phi to phi
                        now_phi = states[-1]["steering"] if states else 0.0
                        agent.set(speed, max(-0.5, min(0.5, (phi - now_phi) / 0.1)))
                        time.sleep(0.05)
                    agent.set(speed)
                    t0 = time.time()
                    time.sleep(args.window)
                    r = {"speed_cmd": speed, **analyse(watch, states, datum, t0, time.time(), args.wheelbase)}
                    print("| " + " | ".join(r[c] if isinstance(r[c], str) else "-" if r[c] is None
                                            else f"{r[c]:.3f}" for c in cols) + " |", flush=True)
            agent.set(0.0, stop=True)
            time.sleep(4.0)
            still = analyse(watch, states, datum, time.time() - 2.0, time.time(), args.wheelbase)
            print(f"stopped after the circles: published - truth {still['pub_minus_truth_deg']} deg, "
                  f"EKF - truth {still['ekf_minus_truth_deg']} deg", flush=True)
        finally:
            agent.close()
            for s in subs:
                s.undeclare()
            if bridge.poll() is None:
                bridge.send_signal(signal.SIGTERM)
                bridge.wait(timeout=30)
            watch.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
