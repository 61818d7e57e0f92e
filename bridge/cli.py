"""``swarm bridge``: the command line of the MAVLink bridge (its test vehicle, ``swarm rover-emulator``, is
tools/rover_emulator.py)."""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
from collections.abc import Callable

import zenoh

from swarmshape.bridge.ardurover import read_key_file
from swarmshape.bridge.geodesy import Datum
from swarmshape.bridge.mavlink_bridge import Bridge, BridgeConfig, BridgeError
from swarmshape.cli import UsageError
from swarmshape.security import add_keys_argument, secured
from swarmshape.transport import ZenohOptions, options_from_env


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _say(prog: str) -> Callable[[str], None]:
    def log(line: str) -> None:
        print(f"{prog}: {line}", file=sys.stderr, flush=True)
    return log


def _key(path: str | None) -> bytes | None:
    if path is None:
        return None
    try:
        return read_key_file(path)
    except OSError as exc:
        raise UsageError(f"cannot read signing key {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _datum(text: str | None) -> Datum | None:
    if text is None:
        return None
    try:
        return Datum.parse(text)
    except ValueError as exc:
        raise UsageError(f"--datum: {exc}") from None


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    b = subparsers.add_parser(
        "bridge", help="drive one ArduPilot Rover (SITL or real) from the swarm over MAVLink",
        description="Connect one robot's agent (zenoh keys swarm/NAME/robot/ID/...) to an ArduPilot Rover: "
                    "turn its commands into GUIDED setpoints, publish the measured state in the swarm's "
                    "frame and the link's health. See docs/bridge.md.")
    b.add_argument("--id", type=int, required=True, help="robot id (the agent's id)")
    b.add_argument("--mavlink", required=True, metavar="CONNECTION",
                   help="pymavlink connection: tcp:127.0.0.1:5760, udpin:0.0.0.0:14550, udpout:HOST:PORT, "
                        "/dev/ttyUSB0,57600")
    b.add_argument("--name", required=True, help="swarm name (keys under swarm/NAME)")
    b.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh router, repeatable (default: $SWARM_ZENOH_CONNECT or tcp/127.0.0.1:7447)")
    b.add_argument("--datum", metavar="LAT,LON[,ALT]",
                   help="the swarm's shared geodetic origin (degrees, degrees, m AMSL); give every bridge the "
                        "same one, as --datum=-35.36,149.16,584 when it starts with a minus (default: this "
                        "vehicle's first fix, good for one vehicle only)")
    b.add_argument("--sysid", type=int, help="MAVLink system id of the vehicle (default: the first rover heard)")
    b.add_argument("--arm", action="store_true", help="arm the vehicle (retrying until its checks pass)")
    b.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key: 32 raw bytes or 64 hex digits")
    b.add_argument("--require-signed", action="store_true",
                   help="drop unsigned or wrongly signed MAVLink from the vehicle (needs --signing-key)")
    b.add_argument("--setup-signing", action="store_true",
                   help="first store the key on the vehicle with SETUP_SIGNING (only over a trusted link)")
    b.add_argument("--rate", type=float, default=20.0, metavar="HZ",
                   help="setpoint and state rate, also the telemetry rate asked for (default 20)")
    b.add_argument("--cmd-timeout", type=float, default=0.5, metavar="S",
                   help="a command older than this is stale: stop, then HOLD (default 0.5)")
    b.add_argument("--stop-speed", type=float, default=0.1, metavar="M_S",
                   help="a stop brakes with zero-velocity setpoints until the vehicle is slower than this, "
                        "then selects HOLD (default 0.1, ArduRover's ATC_STOP_SPEED)")
    b.add_argument("--brake-timeout", type=float, default=4.0, metavar="S",
                   help="HOLD after this much braking even if still moving; SIGTERM exits within this + 1.5 s "
                        "(default 4)")
    b.add_argument("--epoch", type=float, metavar="UNIX_S",
                   help="Unix time of mission t = 0 for agents on the wall clock (default: the world's clock)")
    b.add_argument("--heartbeat-timeout", type=float, default=3.0, metavar="S",
                   help="autopilot heartbeat silence that counts as a lost vehicle (default 3)")
    add_keys_argument(b, "identity bridge-ID")
    b.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                   help="how long to wait for the vehicle's first heartbeat and boot (default 30)")
    b.add_argument("--mode-timeout", type=float, default=30.0, metavar="S",
                   help="how long to wait for GUIDED (default 30)")
    b.add_argument("--arm-timeout", type=float, default=90.0, metavar="S",
                   help="how long to keep trying to arm (default 90; SITL needs ~40 s after boot)")
    b.add_argument("--wheelbase", type=float, default=0.63, metavar="L",
                   help="wheelbase L of the agent's car-like model in m (default 0.63, SITL's rover)")
    b.add_argument("--max-steer", type=float, default=35.0, metavar="DEG",
                   help="steering angle limit in degrees, < 90 (default 35)")
    b.add_argument("--max-steer-rate", type=float, default=90.0, metavar="DEG_S",
                   help="steering rate limit in degrees/s (default 90)")
    b.add_argument("--max-speed", type=float, default=2.0, metavar="M_S",
                   help="speed limit in m/s; commands beyond it are dropped (default 2)")
    b.add_argument("--axle-offset", type=float, default=0.0, metavar="M",
                   help="body-x coordinate of the rear axle relative to the position the autopilot reports, "
                        "in m, negative when behind (default 0, right for SITL)")
    b.add_argument("--baud", type=int, default=57600, help="serial baud rate if not given as DEVICE,BAUD")
    b.add_argument("--gcs-sysid", type=int, default=255,
                   help="the bridge's own MAVLink system id (default 255, Rover's MAV_GCS_SYSID default)")
    b.set_defaults(func=_bridge)


def config_from_args(args: argparse.Namespace) -> BridgeConfig:
    """The bridge's configuration from its command line; a bad value is a usage error."""
    try:
        cfg = BridgeConfig(
            robot_id=args.id, swarm=args.name, mavlink=args.mavlink,
            zenoh=secured(ZenohOptions(connect=args.connect) if args.connect else options_from_env(), args.keys,
                          f"bridge-{args.id}"),
            datum=_datum(args.datum), sysid=args.sysid, arm=args.arm, signing_key=_key(args.signing_key),
            require_signed=args.require_signed, setup_signing=args.setup_signing, rate_hz=args.rate,
            cmd_timeout_s=args.cmd_timeout, stop_speed=args.stop_speed, brake_timeout_s=args.brake_timeout,
            epoch=args.epoch,
            heartbeat_timeout_s=args.heartbeat_timeout, connect_timeout_s=args.connect_timeout,
            mode_timeout_s=args.mode_timeout, arm_timeout_s=args.arm_timeout, wheelbase=args.wheelbase,
            max_steer=math.radians(args.max_steer), max_steer_rate=math.radians(args.max_steer_rate),
            max_speed=args.max_speed, axle_offset=args.axle_offset, baud=args.baud, gcs_sysid=args.gcs_sysid)
        cfg.zenoh.config()  # a bad endpoint is a usage error, not a run-time one
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return cfg


def _bridge(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    stop = _stop_on_signals()
    log = _say(f"swarm bridge[{args.id}]")
    bridge = Bridge(cfg, log=log)
    try:
        bridge.run(stop)
        code = 0
    except BridgeError as exc:
        print(f"swarm bridge: error: {exc}", file=sys.stderr)
        code = 1
    except zenoh.ZError as exc:
        print(f"swarm bridge: error: zenoh: {exc}", file=sys.stderr)
        code = 1
    if not bridge.closed_cleanly:  # the vehicle is stopped; a zenoh close still waiting must not hold the exit
        log("zenoh session still closing; exiting anyway")
        sys.stderr.flush()
        os._exit(code)
    return code

