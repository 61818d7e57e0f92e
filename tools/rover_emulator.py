"""``swarm rover-emulator``: a MAVLink 2 endpoint that behaves as ArduPilot Rover 4.x in GUIDED mode, for tests
and dry runs.

Why: the bridge must be tested against real MAVLink bytes and ArduPilot's actual rules (dropped mode
changes at boot, arming refusals, the fixed 3 s target timeout, type-mask rules, signing per link),
and SITL takes a 7-minute build and ~40 s to boot. This emulator follows ArduPilot's source, cited
per behaviour below (ArduRover V4.7.0-dev, master of July 2025, paths relative to the ardupilot
repository), and simulates its own vehicle in real time.

What it is not: a flight stack. No EKF (position and heading are the simulated truth, no noise), no
RC input, no missions, only the few parameters the bridge reads (PARAM_REQUEST_READ of WP_SPEED,
ATC_*), and position targets in GUIDED are not driven (a STATUSTEXT says so).

Stopping, as ArduRover and SITL's vehicle do it: in GUIDED a zero-speed target (or none, or a timed
out one: Mode::stop_vehicle, Rover/mode.cpp) is braked by the speed controller, its desired speed
falling at ATC_DECEL_MAX (0: ATC_ACCEL_MAX, default 1 m/s^2), until the vehicle is slower than
ATC_STOP_SPEED (0.1 m/s), after which the throttle is zero (AR_AttitudeControl::get_throttle_out_stop,
libraries/APM_Control/AR_AttitudeControl.cpp). HOLD sets throttle and steering to zero
(ModeHold::update, Rover/mode_hold.cpp), as do the manual modes without RC input and a disarmed vehicle:
the vehicle coasts. SITL's rover coasts as dv/dt = max_accel (0 - v) / max_speed, max_accel 10 m/s^2 and
max_speed 20 m/s (SimRover::update, libraries/SITL/SIM_Rover.cpp): a 2 s time constant, 2 m of coasting
from 1 m/s. Messages it does not produce are
refused by SET_MESSAGE_INTERVAL where ArduPilot would accept them.

Links are numbered like ArduPilot's serial ports in the order given: the first ``--listen`` is
SERIAL0, which (as on a real autopilot) always accepts unsigned packets; on the others, once a
signing key is set, unsigned or wrongly signed packets are dropped
(libraries/GCS_MAVLink/GCS_Signing.cpp, ``accept_unsigned_callback``). TCP links serve one client at a
time and accept the next one when it leaves, like SITL's TCP ports; UDP links answer the last sender.
"""

from __future__ import annotations

import argparse
import math
import queue
import select
import socket
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmshape.bridge import ardurover as ar
from swarmshape.bridge.geodesy import (
    Datum,
    heading_enu_to_yaw_ned,
    wrap_pi,
    yaw_ned_to_heading_enu,
)
from swarmshape.cli import UsageError

MAV = mavlink2
_MAX_READ = 65536
_HEADING_GAIN = 2.0  # 1/s: turn rate asked per radian of heading error in HeadingAndSpeed
# Rover/mode.h: modes whose has_manual_input() / is_autopilot_mode() are true
_MANUAL_INPUT_MODES = (ar.MANUAL, 1, 3, ar.INITIALISING)  # MANUAL, ACRO, STEERING, INITIALISING
_AUTOPILOT_MODES = (5, 6, 8, 9, 10, 11, 12, ar.GUIDED)  # LOITER, FOLLOW, DOCK, CIRCLE, AUTO, RTL, SMART_RTL
_PRODUCED = (MAV.MAVLINK_MSG_ID_HEARTBEAT, MAV.MAVLINK_MSG_ID_ATTITUDE, MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
             MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)


@dataclass
class RoverConfig:
    """The emulated vehicle. Defaults: SITL's CMAC home and Tools/autotest/default_params/rover.parm."""

    lat: float = -35.363261
    lon: float = 149.165230
    alt: float = 584.0
    heading_deg: float = 0.0  # compass heading at start: from north, clockwise, like SITL's --home
    origin: tuple[float, float, float] | None = None  # EKF origin; None: where the vehicle is at EKF start
    sysid: int = 1
    compid: int = 1
    vehicle_type: int = MAV.MAV_TYPE_GROUND_ROVER
    autopilot: int = MAV.MAV_AUTOPILOT_ARDUPILOTMEGA
    init_s: float = 2.0  # time spent in INITIALISING
    ekf_ready_s: float = 5.0  # time from boot until the EKF has an origin and arming is allowed
    model: str = "car"  # "car": turn rate limited by steering geometry; "skid": turns on the spot
    wheelbase: float = 0.63  # m: SIM_Rover's 1.8 m turning circle at 35 degrees of wheel turn
    max_steer_deg: float = 35.0  # SIM_Rover max_wheel_turn
    speed_max: float = 5.0  # WP_SPEED in rover.parm: the cap of velocity targets and thrust scale
    accel_max: float = 1.0  # ATC_ACCEL_MAX default (libraries/APM_Control/AR_AttitudeControl.cpp)
    stop_speed: float = 0.1  # ATC_STOP_SPEED default: below it a braking speed controller lets go
    coast_tau_s: float = 2.0  # SIM_Rover max_speed / max_accel = 20 / 10: speed decay with zero throttle
    turn_rate_max_deg: float = 120.0  # ATC_STR_RAT_MAX default
    turn_accel_max_deg: float = 120.0  # ATC_STR_ACC_MAX default
    tau_s: float = 0.15  # first-order lag of the drive train after the rate limits
    loop_hz: float = 50.0  # Rover's main loop rate (SCHED_LOOP_RATE default 50)
    default_interval_s: float = 1.0  # MAVn_* stream rates default to 1 Hz (Rover/GCS_MAVLink_Rover.cpp)
    signing_key: bytes | None = None  # a key already stored on the vehicle, as after SETUP_SIGNING
    # the mode an RC transmitter's mode switch selects (SITL's virtual RC: MODE1 = MANUAL); None: no RC.
    # RC_Channel::read_mode_switch applies the first position it reads after boot, debounced by
    # SWITCH_DEBOUNCE_TIME_MS = 200 (libraries/RC_Channel/RC_Channel.cpp).
    rc_mode: int | None = None
    rc_delay_s: float = 0.2  # from the end of INITIALISING to that first reading

    def __post_init__(self) -> None:
        Datum(self.lat, self.lon, self.alt)  # validates the start location
        if self.origin is not None:
            Datum(*self.origin)
        if self.model not in ("car", "skid"):
            raise ValueError(f"model {self.model!r} must be 'car' or 'skid'")
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"sysid {self.sysid} must be 1..255")
        positive = ("wheelbase", "speed_max", "accel_max", "turn_rate_max_deg", "turn_accel_max_deg",
                    "loop_hz", "stop_speed", "coast_tau_s")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if not 0 < self.max_steer_deg < 90:
            raise ValueError("max_steer_deg must be in (0, 90)")
        if self.init_s < 0 or self.ekf_ready_s < self.init_s:
            raise ValueError("need 0 <= init_s <= ekf_ready_s")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError("a signing key is 32 bytes")


@dataclass
class Truth:
    """The simulated vehicle as it really is (for tests); heading is ENU relative to local east."""

    lat: float
    lon: float
    alt: float
    heading: float
    speed: float
    yaw_rate: float
    mode: str
    armed: bool


def parse_endpoint(text: str) -> tuple[str, str, int]:
    """``tcp:HOST:PORT`` or ``udp:HOST:PORT`` -> (kind, host, port); port 0 picks a free one."""
    parts = str(text).split(":")
    if len(parts) != 3 or parts[0] not in ("tcp", "udp"):
        raise ValueError(f"listen endpoint {text!r} must look like tcp:127.0.0.1:5760 or udp:127.0.0.1:14550")
    try:
        port = int(parts[2])
    except ValueError:
        raise ValueError(f"port in {text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"port {port} is out of range")
    return parts[0], parts[1], port


class _Link:
    """One serial-port-like MAVLink channel: a socket, its own parser, sequence, signing and intervals."""

    def __init__(self, index: int, endpoint: str, cfg: RoverConfig):
        self.index = index
        self.kind, host, port = parse_endpoint(endpoint)
        sock_type = socket.SOCK_STREAM if self.kind == "tcp" else socket.SOCK_DGRAM
        self.sock = socket.socket(socket.AF_INET, sock_type)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise OSError(f"cannot listen on {endpoint}: {exc.strerror or exc}") from None
        if self.kind == "tcp":
            self.sock.listen(1)
        self.sock.setblocking(False)
        self.port: int = self.sock.getsockname()[1]
        self.client: socket.socket | None = None
        self.peer: tuple[str, int] | None = None
        self.cfg = cfg
        self.mav = self._new_parser(None)
        self.intervals: dict[int, float | None] = {mid: cfg.default_interval_s for mid in _PRODUCED}
        self.intervals[MAV.MAVLINK_MSG_ID_HEARTBEAT] = 1.0
        self.intervals[MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN] = None
        self.next_due: dict[int, float] = {}

    def _new_parser(self, signing: Any) -> Any:
        mav = MAV.MAVLink(self, srcSystem=self.cfg.sysid, srcComponent=self.cfg.compid)
        mav.robust_parsing = True
        if signing is not None:
            mav.signing = signing
        return mav

    def write(self, buf: bytes) -> None:
        """pymavlink's file interface: put an encoded frame on the wire, or drop it if nobody listens."""
        try:
            if self.kind == "tcp" and self.client is not None:
                self.client.sendall(buf)
            elif self.kind == "udp" and self.peer is not None:
                self.sock.sendto(buf, self.peer)
        except OSError:
            self._drop_client()

    def _drop_client(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
            self.mav = self._new_parser(self.mav.signing)  # a half-read frame of the old client goes

    def fileno_list(self) -> list[socket.socket]:
        return [self.client] if self.client is not None else [self.sock]

    def read(self, ready: socket.socket) -> bytes:
        """Accept a waiting client or read what arrived; empty bytes when there is nothing."""
        try:
            if self.kind == "tcp":
                if ready is self.sock:
                    client, _ = self.sock.accept()
                    client.setblocking(False)
                    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    self.client = client
                    self.next_due.clear()  # greet a new client with a heartbeat now, not up to 1 s later
                    return b""
                data = ready.recv(_MAX_READ)
                if not data:
                    self._drop_client()
                return data
            data, self.peer = self.sock.recvfrom(_MAX_READ)
            return data
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            self._drop_client()
            return b""

    def connected(self) -> bool:
        return self.client is not None if self.kind == "tcp" else self.peer is not None

    def close(self) -> None:
        self._drop_client()
        self.sock.close()

    def set_signing(self, key: bytes | None, timestamp: int) -> None:
        """GCS_MAVLINK::load_signing_key: sign outgoing; SERIAL0 still takes unsigned packets."""
        s = self.mav.signing
        if key is None:
            s.secret_key, s.sign_outgoing, s.allow_unsigned_callback = None, False, None
            return
        s.secret_key = bytes(key)
        s.sign_outgoing = True
        s.link_id = self.index  # ArduPilot uses the channel number as link id
        # key timestamp + 60 s, then raised to GPS time (update_signing_timestamp); SITL has GPS time
        s.timestamp = max(timestamp + 60 * 100_000, ar.signing_timestamp(time.time()))
        if self.index == 0:
            s.allow_unsigned_callback = lambda _mav, _msgid: True
        else:
            accept = (MAV.MAVLINK_MSG_ID_RADIO_STATUS, MAV.MAVLINK_MSG_ID_RADIO)
            s.allow_unsigned_callback = lambda _mav, msgid: msgid in accept


class RoverEmulator:
    """The emulated autopilot: sockets, protocol handling and the vehicle, run by one thread.

    Use as a context manager (starts a thread, stops and closes on exit) or call :meth:`run` with a
    stop event. Everything the tests look at (``truth()``, ``counters``, ``texts``) is thread-safe.
    """

    def __init__(self, cfg: RoverConfig, listen: list[str]):
        if not listen:
            raise ValueError("the emulator needs at least one listen endpoint")
        self.cfg = cfg
        self.links: list[_Link] = []
        try:
            for i, ep in enumerate(listen):
                self.links.append(_Link(i, ep, cfg))
        except Exception:
            for link in self.links:
                link.close()
            raise
        self.counters: Counter[str] = Counter()
        self.texts: deque[str] = deque(maxlen=1000)  # the STATUSTEXTs sent, oldest first
        self._text_id = 0
        self._lock = threading.Lock()
        self._inject: queue.Queue[tuple[int, bytes]] = queue.Queue()
        self._silent = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._home = Datum(cfg.lat, cfg.lon, cfg.alt)
        self._origin: Datum | None = None
        self._boot = time.monotonic()
        self._mode = ar.INITIALISING
        self._armed = False
        self._key = cfg.signing_key
        self._key_timestamp = 0
        if self._key is not None:
            for link in self.links:
                link.set_signing(self._key, self._key_timestamp)
        # vehicle state in the home tangent plane: ENU position, heading (rad), speed, turn rate (CCW)
        self._e = self._n = 0.0
        self._psi = yaw_ned_to_heading_enu(math.radians(cfg.heading_deg))
        self._v = self._v_ref = 0.0
        self._r = self._r_ref = 0.0
        # Rover/mode_guided.cpp: submode and targets; yaw and rate in NED (clockwise) like ArduPilot
        self._submode = "stop"
        self._des_speed = 0.0
        self._des_yaw = 0.0
        self._des_rate = 0.0
        self._target_time = 0.0
        self._have_target = False
        self._stopped = False  # the speed controller let go after braking (get_throttle_out_stop)
        self._rc_mode = cfg.rc_mode

    # ------------------------------------------------------------------ lifecycle
    @property
    def ports(self) -> list[int]:
        """The bound port of each link, SERIAL0 first."""
        return [link.port for link in self.links]

    def start(self) -> RoverEmulator:
        self._thread = threading.Thread(target=self.run, args=(self._stop,), name="rover-emulator",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for link in self.links:
            link.close()

    def __enter__(self) -> RoverEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run(self, stop: threading.Event) -> None:
        """Serve the links and simulate the vehicle at ``loop_hz`` until ``stop`` is set."""
        dt = 1.0 / self.cfg.loop_hz
        self._boot = last = next_tick = time.monotonic()
        while not stop.is_set():
            self._serve(max(0.0, next_tick - time.monotonic()))
            now = time.monotonic()
            if now < next_tick:
                continue
            next_tick = max(next_tick + dt, now - dt)
            with self._lock:
                self._lifecycle(now)
                self._step(min(now - last, 5 * dt))
                self._send_due(now)
            last = now

    # ------------------------------------------------------------------ test hooks
    def silence(self, silent: bool) -> None:
        """Stop (or resume) transmitting anything, as if the radio downlink were cut."""
        if silent:
            self._silent.set()
        else:
            self._silent.clear()

    def inject(self, data: bytes, link: int = 0) -> None:
        """Send raw bytes to the client of a link (garbage, forged frames) from the emulator's thread."""
        self._inject.put((link, bytes(data)))

    def truth(self) -> Truth:
        with self._lock:
            lat, lon, alt = self._location()
            return Truth(lat, lon, alt, self._home.heading_to_local(lat, lon, self._psi), self._v,
                         self._r, ar.mode_name(self._mode), self._armed)

    @property
    def ekf_origin(self) -> Datum | None:
        with self._lock:
            return self._origin

    # ------------------------------------------------------------------ I/O
    def _serve(self, timeout: float) -> None:
        socks = {s: link for link in self.links for s in link.fileno_list()}
        try:
            ready, _, _ = select.select(list(socks), [], [], timeout)
        except (OSError, ValueError):
            ready = []
        for s in ready:
            link = socks[s]
            data = link.read(s)
            if data:
                self._receive(link, data)
        while True:
            try:
                idx, raw = self._inject.get_nowait()
            except queue.Empty:
                break
            if 0 <= idx < len(self.links):
                self.links[idx].write(raw)

    def _receive(self, link: _Link, data: bytes) -> None:
        try:
            msgs = link.mav.parse_buffer(data) or []
        except Exception:  # pymavlink's robust parser still raises on some garbage; never let it kill us
            self.counters["parse_errors"] += 1
            link.mav = link._new_parser(link.mav.signing)
            return
        for msg in msgs:
            with self._lock:
                self._handle(link, msg)

    def _send(self, link: _Link, msg: Any) -> None:
        if self._silent.is_set() or not link.connected():
            return
        try:
            link.mav.send(msg)
        except Exception:  # a field out of range must not stop the vehicle
            self.counters["send_errors"] += 1

    def _broadcast(self, msg: Any) -> None:
        for link in self.links:
            self._send(link, msg)

    def _text(self, severity: int, text: str) -> None:
        """GCS_SEND_TEXT to every link; GCS::send_textv splits a text over 50 bytes into chunks that
        share a non-zero id, the last one shorter than 50 bytes (possibly empty)."""
        self.texts.append(text)
        raw = text.encode()
        if len(raw) <= 50:
            self._broadcast(MAV.MAVLink_statustext_message(severity, raw, 0, 0))
            return
        self._text_id = self._text_id % 0xFFFF + 1
        for seq in range(len(raw) // 50 + 1):
            self._broadcast(MAV.MAVLink_statustext_message(severity, raw[seq * 50:(seq + 1) * 50], self._text_id, seq))

    def _ack(self, link: _Link, msg: Any, command: int, result: int) -> None:
        # GCS_MAVLINK::handle_command_long: ACK with the requester's sysid/compid as target
        self._send(link, MAV.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                         msg.get_srcComponent()))

    # ------------------------------------------------------------------ protocol
    def _handle(self, link: _Link, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            self.counters["rejected_signature" if "signature" in reason else "bad_packets"] += 1
            return
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.cfg.sysid):
            return  # MAVLink_routing::check_and_forward: not for us
        self.counters[f"rx_{mtype}"] += 1
        handler: Callable[[_Link, Any], None] | None = {
            "SET_MODE": self._on_set_mode,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "SET_ATTITUDE_TARGET": self._on_attitude_target,
            "SETUP_SIGNING": self._on_setup_signing,
            "PARAM_REQUEST_READ": self._on_param_request,
        }.get(mtype)
        if handler is None:
            return
        try:
            handler(link, msg)
        except (ValueError, OverflowError, TypeError):  # e.g. a NaN where an integer belongs
            self.counters["bad_fields"] += 1

    def _initialised(self) -> bool:
        return self._mode != ar.INITIALISING

    def _on_set_mode(self, link: _Link, msg: Any) -> None:
        # GCS_MAVLINK::handle_set_mode (4.7 sends no ACK for SET_MODE) -> _set_mode_common
        if msg.base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._set_mode(int(msg.custom_mode))

    def _set_mode(self, number: int) -> bool:
        """Rover::set_mode. During boot a change is accepted but init_ardupilot() then applies
        INITIAL_MODE (Rover/system.cpp), so a request sent while INITIALISING is lost."""
        if number not in ar.ROVER_MODES or number == ar.INITIALISING:
            self._text(MAV.MAV_SEVERITY_WARNING, f"No such mode {number}")  # AP_Vehicle::notify_no_such_mode
            return False
        if not self._initialised():
            self.counters["mode_lost_while_initialising"] += 1
            return True
        if number == self._mode:
            return True
        # Mode::enter (Rover/mode.cpp): when armed, modes that need a position need an EKF position
        needs_position = number not in (ar.MANUAL, 1, 3, ar.HOLD)  # ACRO, STEERING do not
        if self._armed and needs_position and self._origin is None:
            self._text(MAV.MAV_SEVERITY_WARNING, "Flight mode change failed")
            return False
        self._mode = number
        self._submode, self._have_target = "stop", False  # ModeGuided::_enter -> start_stop()
        return True

    def _on_command(self, link: _Link, msg: Any) -> None:
        cmd = int(msg.command)
        if cmd == MAV.MAV_CMD_DO_SET_MODE:  # GCS_MAVLINK::handle_command_do_set_mode
            ok = int(msg.param1) & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and self._set_mode(int(msg.param2))
            result = MAV.MAV_RESULT_ACCEPTED if ok else MAV.MAV_RESULT_FAILED
        elif cmd == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(msg.param1, msg.param2)
        elif cmd == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(link, msg)
        else:
            result = MAV.MAV_RESULT_UNSUPPORTED
        self._ack(link, msg, cmd, result)

    def _arm_disarm(self, param1: float, param2: float) -> int:
        """GCS_MAVLINK::handle_command_component_arm_disarm with AP_Arming_Rover's checks."""
        if param1 == 1.0:
            if self._armed:
                return MAV.MAV_RESULT_ACCEPTED
            if param2 not in (ar.FORCE_ARM_MAGIC, ar.FORCE_ARM_DISARM_MAGIC):
                reason = self._prearm_failure()
                if reason:
                    self._text(MAV.MAV_SEVERITY_CRITICAL, f"PreArm: {reason}")  # AP_Arming::check_failed
                    return MAV.MAV_RESULT_FAILED
            self._armed = True
            self._text(MAV.MAV_SEVERITY_INFO, "Throttle armed")  # AP_Arming_Rover::arm
            return MAV.MAV_RESULT_ACCEPTED
        if param1 == 0.0:
            if self._armed:
                self._armed = False
                self._text(MAV.MAV_SEVERITY_INFO, "Throttle disarmed")
            return MAV.MAV_RESULT_ACCEPTED
        return MAV.MAV_RESULT_UNSUPPORTED

    def _prearm_failure(self) -> str:
        # AP_Arming_Rover::pre_arm_checks, ::gps_checks and ::mode_checks, in that order
        if not self._initialised():
            return "System not initialised"
        if self._origin is None:
            return "AHRS: not using configured AHRS type"
        return ""

    def _set_interval(self, link: _Link, msg: Any) -> int:
        """GCS_MAVLINK::handle_command_set_message_interval / set_message_interval."""
        if msg.param3 != 0:
            return MAV.MAV_RESULT_DENIED
        msg_id, interval_us = int(msg.param1), int(msg.param2)
        if msg_id not in _PRODUCED:
            self._text(MAV.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({msg_id})")
            return MAV.MAV_RESULT_DENIED
        if interval_us == 0:
            interval_s: float | None = None if msg_id == MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN \
                else (1.0 if msg_id == MAV.MAVLINK_MSG_ID_HEARTBEAT else self.cfg.default_interval_s)
        elif interval_us == -1:
            interval_s = None
        elif interval_us < 0:
            return MAV.MAV_RESULT_DENIED
        else:
            interval_ms = min(max(interval_us // 1000, 1), 60000)
            # cap_message_interval: no faster than 0.8 x the scheduler loop rate
            if interval_ms * 800 < 1e6 / self.cfg.loop_hz:
                self._text(MAV.MAV_SEVERITY_INFO,
                           f"Requested rate for message ID {msg_id} too fast. Increase SCHED_LOOP_RATE")
                return MAV.MAV_RESULT_DENIED
            interval_s = interval_ms / 1000.0
        link.intervals[msg_id] = interval_s
        link.next_due.pop(msg_id, None)
        return MAV.MAV_RESULT_ACCEPTED

    def _guided_ready(self) -> bool:
        # handle_set_position_target_local_ned: only in GUIDED and with an EKF origin
        return self._mode == ar.GUIDED and self._origin is not None

    def _on_position_target(self, link: _Link, msg: Any) -> None:
        """GCS_MAVLINK_Rover::handle_set_position_target_local_ned (Rover/GCS_MAVLink_Rover.cpp)."""
        if not self._guided_ready() or msg.coordinate_frame not in ar.LOCAL_FRAMES:
            return
        values = (msg.vx, msg.vy, msg.yaw, msg.yaw_rate)
        if not all(math.isfinite(v) for v in values):
            self.counters["non_finite_targets"] += 1
            return
        mask = int(msg.type_mask)
        pos_ignore, vel_ignore = bool(mask & ar.POS_IGNORE), bool(mask & ar.VEL_IGNORE)
        acc_ignore = bool(mask & ar.ACC_IGNORE)
        yaw_ignore, rate_ignore = bool(mask & ar.YAW_IGNORE), bool(mask & ar.YAW_RATE_IGNORE)
        body = msg.coordinate_frame in ar.BODY_FRAMES
        yaw_now = heading_enu_to_yaw_ned(self._local_heading())
        speed = yaw = 0.0
        if not vel_ignore:
            speed = min(math.hypot(msg.vx, msg.vy), self.cfg.speed_max)
            yaw = math.atan2(msg.vy, msg.vx) + (yaw_now if body else 0.0)
        if not yaw_ignore:
            yaw = msg.yaw + (yaw_now if body else 0.0)
        direction = -1.0 if (not vel_ignore and (not yaw_ignore or not rate_ignore) and msg.vx < 0) else 1.0
        if not acc_ignore:
            # send_acc_ignore_must_be_set_message
            self._text(MAV.MAV_SEVERITY_INFO,
                       "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask")
            return
        self.counters["setpoints"] += 1
        if not pos_ignore:
            self._text(MAV.MAV_SEVERITY_INFO, "emulator: position targets are not emulated")
        elif not vel_ignore and rate_ignore:  # velocity, or velocity + heading
            self._set_heading_and_speed(yaw, direction * speed)
        elif not vel_ignore:  # velocity + turn rate
            self._set_turn_rate_and_speed(msg.yaw_rate, direction * speed)
        elif not yaw_ignore and rate_ignore:  # heading only
            self._set_heading_and_speed(yaw, 0.0)
        elif yaw_ignore and not rate_ignore:  # turn rate only
            self._set_turn_rate_and_speed(msg.yaw_rate, 0.0)

    def _on_attitude_target(self, link: _Link, msg: Any) -> None:
        """GCS_MAVLINK_Rover::handle_set_attitude_target: thrust scales WP_SPEED."""
        if self._mode != ar.GUIDED or int(msg.type_mask) & ar.ATT_THROTTLE_IGNORE:
            return
        if not all(math.isfinite(v) for v in (*msg.q, msg.body_yaw_rate, msg.thrust)):
            self.counters["non_finite_targets"] += 1
            return
        speed = self.cfg.speed_max * max(-1.0, min(1.0, msg.thrust))
        if int(msg.type_mask) & ar.ATT_YAW_RATE_IGNORE:
            q0, q1, q2, q3 = msg.q
            # Quaternion::get_euler_yaw
            yaw = math.atan2(2 * (q0 * q3 + q1 * q2), 1 - 2 * (q2 * q2 + q3 * q3))
            self._set_heading_and_speed(yaw, speed)
        else:
            self._set_turn_rate_and_speed(msg.body_yaw_rate, speed)

    def _set_heading_and_speed(self, yaw_ned: float, speed: float) -> None:
        """ModeGuided::set_desired_heading_and_speed."""
        self._submode, self._des_yaw, self._des_speed = "heading", wrap_pi(yaw_ned), speed
        self._target_time, self._have_target = time.monotonic(), True

    def _set_turn_rate_and_speed(self, rate_ned: float, speed: float) -> None:
        """ModeGuided::set_desired_turn_rate_and_speed."""
        self._submode, self._des_rate, self._des_speed = "rate", rate_ned, speed
        self._target_time, self._have_target = time.monotonic(), True

    def _params(self) -> dict[str, float]:
        c = self.cfg
        return {"WP_SPEED": c.speed_max, "ATC_ACCEL_MAX": c.accel_max, "ATC_STOP_SPEED": c.stop_speed,
                "ATC_STR_RAT_MAX": c.turn_rate_max_deg, "ATC_STR_ACC_MAX": c.turn_accel_max_deg}

    def _on_param_request(self, link: _Link, msg: Any) -> None:
        """GCS_MAVLINK::handle_param_request_read: PARAM_VALUE by name (index -1) or by index."""
        params = self._params()
        names = list(params)
        name = msg.param_id.decode("ascii", "replace") if isinstance(msg.param_id, bytes) else str(msg.param_id)
        name = name.rstrip("\x00")
        if msg.param_index >= 0:
            name = names[msg.param_index] if msg.param_index < len(names) else ""
        if name not in params:
            return  # ArduPilot does not answer an unknown parameter
        self._send(link, MAV.MAVLink_param_value_message(name.encode(), params[name], MAV.MAV_PARAM_TYPE_REAL32,
                                                         len(names), names.index(name)))

    def _on_setup_signing(self, link: _Link, msg: Any) -> None:
        """GCS_MAVLINK::handle_setup_signing (libraries/GCS_MAVLink/GCS_Signing.cpp)."""
        if self._armed:
            self._text(MAV.MAV_SEVERITY_WARNING, "ERROR: Won't setup signing when armed")
            return
        key = bytes(msg.secret_key)
        timestamp = int(msg.initial_timestamp)
        disable = timestamp == 0 and not any(key)  # all-zero key and timestamp turn signing off
        self._key, self._key_timestamp = (None, 0) if disable else (key, timestamp)
        for lk in self.links:  # "activate it immediately on all links"
            lk.set_signing(self._key, self._key_timestamp)
        self.counters["setup_signing"] += 1

    # ------------------------------------------------------------------ vehicle
    def _lifecycle(self, now: float) -> None:
        age = now - self._boot
        if self._mode == ar.INITIALISING and age >= self.cfg.init_s:
            self._mode = ar.MANUAL  # INITIAL_MODE default (Rover/Parameters.cpp)
            self._text(MAV.MAV_SEVERITY_INFO, "ArduRover V4.7.0-dev (emulated)")
        if self._rc_mode is not None and age >= self.cfg.init_s + self.cfg.rc_delay_s:
            # RC_Channel::debounce_completed -> RC_Channel_Rover::mode_switch_changed
            mode, self._rc_mode = self._rc_mode, None
            self._set_mode(mode)
        if self._origin is None and age >= self.cfg.ekf_ready_s:
            where = self.cfg.origin if self.cfg.origin is not None else self._location()
            self._origin = Datum(*where)
            self._text(MAV.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")  # AP_NavEKF3_Control.cpp
            self._text(MAV.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")
        if self._have_target and now - self._target_time > ar.GUIDED_TARGET_TIMEOUT_S:
            # ModeGuided::update: velocity / turn-rate / heading targets time out after 3 s
            self._text(MAV.MAV_SEVERITY_WARNING, ar.GUIDED_TIMEOUT_TEXT)
            self._have_target = False
            self.counters["guided_timeouts"] += 1

    def _demand(self) -> tuple[float | None, float]:
        """Speed and ENU turn rate the controllers ask for now; speed None: zero throttle, the vehicle coasts."""
        if not self._armed or self._mode not in _AUTOPILOT_MODES:
            return None, 0.0  # disarmed, HOLD (ModeHold::update), manual modes without RC: throttle 0
        if not (self._mode == ar.GUIDED and self._have_target):
            return self._stop_demand(), 0.0  # Mode::stop_vehicle
        if self._submode == "rate":
            speed, rate = self._des_speed, -self._des_rate
        else:
            speed = self._des_speed
            rate = -_HEADING_GAIN * wrap_pi(self._des_yaw - heading_enu_to_yaw_ned(self._local_heading()))
        if speed == 0.0:
            return self._stop_demand(), rate
        self._stopped = False
        return speed, rate

    def _stop_demand(self) -> float | None:
        """AR_AttitudeControl::get_throttle_out_stop: brake to zero, then let go below ATC_STOP_SPEED."""
        if self._v_ref == 0.0 and abs(self._v) <= self.cfg.stop_speed:
            self._stopped = True
        return None if self._stopped else 0.0

    def _step(self, dt: float) -> None:
        c = self.cfg
        v_cmd, r_cmd = self._demand()
        if v_cmd is None:  # SimRover::update with zero throttle
            self._v -= self._v * dt / c.coast_tau_s
            self._v_ref = self._v
        else:
            a = c.accel_max * dt
            self._v_ref += max(-a, min(a, v_cmd - self._v_ref))
            self._v += (self._v_ref - self._v) * dt / (c.tau_s + dt)
        if v_cmd is None and self._mode != ar.GUIDED:
            self._stopped = False  # a later GUIDED stop brakes again
        r_max = math.radians(c.turn_rate_max_deg)
        if c.model == "car":
            r_max = min(r_max, abs(self._v) * math.tan(math.radians(c.max_steer_deg)) / c.wheelbase)
        target = max(-r_max, min(r_max, r_cmd))
        b = math.radians(c.turn_accel_max_deg) * dt
        self._r_ref += max(-b, min(b, target - self._r_ref))
        self._r += (self._r_ref - self._r) * dt / (c.tau_s + dt)
        self._r = max(-r_max, min(r_max, self._r))
        self._e += self._v * math.cos(self._psi) * dt
        self._n += self._v * math.sin(self._psi) * dt
        self._psi = wrap_pi(self._psi + self._r * dt)

    def _location(self) -> tuple[float, float, float]:
        lat, lon, _ = self._home.to_geodetic(self._e, self._n, 0.0)
        return lat, lon, self.cfg.alt

    def _local_heading(self) -> float:
        lat, lon, _ = self._location()
        return self._home.heading_to_local(lat, lon, self._psi)

    # ------------------------------------------------------------------ telemetry
    def _send_due(self, now: float) -> None:
        for link in self.links:
            for msg_id, interval in link.intervals.items():
                if interval is None:
                    continue
                if not self._initialised() and msg_id != MAV.MAVLINK_MSG_ID_HEARTBEAT:
                    continue  # in the boot delay callback only HEARTBEAT goes out
                due = link.next_due.get(msg_id, now)
                if now + 1e-4 < due:
                    continue
                link.next_due[msg_id] = max(due + interval, now)
                msg = self._telemetry(msg_id, now)
                if msg is not None:
                    self._send(link, msg)

    def _telemetry(self, msg_id: int, now: float) -> Any:
        boot_ms = int((now - self._boot) * 1000) & 0xFFFFFFFF
        if msg_id == MAV.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        lat, lon, alt = self._location()
        heading = self._home.heading_to_local(lat, lon, self._psi)
        yaw = heading_enu_to_yaw_ned(heading)
        ve, vn = self._v * math.cos(heading), self._v * math.sin(heading)
        if msg_id == MAV.MAVLINK_MSG_ID_ATTITUDE:
            return MAV.MAVLink_attitude_message(boot_ms, 0.0, 0.0, yaw, 0.0, 0.0, -self._r)
        if msg_id == MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            hdg = int(round(math.degrees(yaw) * 100)) % 36000  # ahrs.yaw_sensor
            return MAV.MAVLink_global_position_int_message(
                boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                int(round((alt - self.cfg.alt) * 1000)), int(round(vn * 100)), int(round(ve * 100)), 0, hdg)
        if self._origin is None:
            return None  # LOCAL_POSITION_NED and GPS_GLOBAL_ORIGIN need an EKF origin
        if msg_id == MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            e, n, u = self._origin.to_enu(lat, lon, alt)
            ve0, vn0, _ = self._origin.vector_from_local(lat, lon, ve, vn)
            return MAV.MAVLink_local_position_ned_message(boot_ms, n, e, -u, vn0, ve0, 0.0)
        o = self._origin
        return MAV.MAVLink_gps_global_origin_message(int(round(o.lat * 1e7)), int(round(o.lon * 1e7)),
                                                     int(round(o.alt * 1000)), int(now * 1e6))

    def _heartbeat(self) -> Any:
        # GCS_MAVLINK_Rover::base_mode and ::vehicle_system_status (Rover/GCS_MAVLink_Rover.cpp)
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self._mode in _MANUAL_INPUT_MODES:
            base |= MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self._mode in _AUTOPILOT_MODES:
            base |= MAV.MAV_MODE_FLAG_GUIDED_ENABLED
        if self._initialised() and self._armed:
            base |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
        status = (MAV.MAV_STATE_CALIBRATING if not self._initialised()
                  else MAV.MAV_STATE_STANDBY if self._mode == ar.HOLD else MAV.MAV_STATE_ACTIVE)
        return MAV.MAVLink_heartbeat_message(self.cfg.vehicle_type, self.cfg.autopilot, base, self._mode,
                                             status, 3)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    e = subparsers.add_parser(
        "rover-emulator", help="a MAVLink endpoint that behaves as ArduPilot Rover in GUIDED (for tests)",
        description="Emulate an ArduPilot Rover 4.x autopilot and its vehicle on MAVLink 2, following "
                    "ArduPilot's source: boot, modes, arming checks, SET_MESSAGE_INTERVAL, GUIDED setpoints "
                    "and their 3 s timeout, signing. Each --listen is one serial port, SERIAL0 first.")
    e.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="tcp:HOST:PORT or udp:HOST:PORT, repeatable (default tcp:127.0.0.1:5760)")
    e.add_argument("--lat", type=float, default=RoverConfig.lat, help="start latitude, degrees")
    e.add_argument("--lon", type=float, default=RoverConfig.lon, help="start longitude, degrees")
    e.add_argument("--alt", type=float, default=RoverConfig.alt, help="altitude, m AMSL")
    e.add_argument("--heading", type=float, default=0.0, metavar="DEG",
                   help="start heading, compass degrees (from north, clockwise), like SITL's --home")
    e.add_argument("--origin", metavar="LAT,LON[,ALT]",
                   help="EKF origin, as --origin=LAT,LON when LAT is negative (default: where the vehicle is "
                        "when its EKF starts)")
    e.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    e.add_argument("--init-s", type=float, default=2.0, metavar="S", help="time in INITIALISING (default 2)")
    e.add_argument("--ekf-s", type=float, default=5.0, metavar="S",
                   help="time from boot until the EKF has an origin and arming passes (default 5; ArduRover SITL "
                        "takes about 43 s: use that to rehearse a swarm waiting for its rover)")
    e.add_argument("--model", choices=("car", "skid"), default="car", help="steering model (default car)")
    e.add_argument("--wheelbase", type=float, default=RoverConfig.wheelbase, metavar="M")
    e.add_argument("--max-steer", type=float, default=RoverConfig.max_steer_deg, metavar="DEG")
    e.add_argument("--speed-max", type=float, default=RoverConfig.speed_max, metavar="M_S",
                   help="WP_SPEED: cap of velocity targets (default 5)")
    e.add_argument("--signing-key", metavar="FILE", help="a signing key already stored on the vehicle")
    e.set_defaults(func=_emulate)


def _signing_key(path: str | None) -> bytes | None:
    if path is None:
        return None
    try:
        return ar.read_key_file(path)
    except OSError as exc:
        raise UsageError(f"cannot read signing key {path}: {exc.strerror or exc}") from None


def _emulate(args: argparse.Namespace) -> int:
    from swarmshape.transport import install_stop_handlers  # only here: the emulator itself needs no zenoh

    try:
        origin = Datum.parse(args.origin) if args.origin else None
        cfg = RoverConfig(lat=args.lat, lon=args.lon, alt=args.alt, heading_deg=args.heading,
                          origin=(origin.lat, origin.lon, origin.alt) if origin else None, sysid=args.sysid,
                          init_s=args.init_s, ekf_ready_s=args.ekf_s, model=args.model, wheelbase=args.wheelbase,
                          max_steer_deg=args.max_steer, speed_max=args.speed_max,
                          signing_key=_signing_key(args.signing_key))
        emulator = RoverEmulator(cfg, args.listen or ["tcp:127.0.0.1:5760"])
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        print(f"swarm rover-emulator: error: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    install_stop_handlers(stop)
    ports = ", ".join(f"SERIAL{link.index}={link.kind}:{link.port}" for link in emulator.links)
    print(f"swarm rover-emulator: system {cfg.sysid} at {cfg.lat:.7f},{cfg.lon:.7f} on {ports}",
          file=sys.stderr, flush=True)
    try:
        emulator.run(stop)
    finally:
        emulator.stop()
    return 0
