"""The MAVLink bridge: one ArduPilot Rover, in SITL or in the field, driven from the swarm.

The bridge takes the simulated world's place for one robot. It turns the agent's command (kind
"cmd": forward speed v and steering rate omega of the car-like model x' = v cos th, y' = v sin th,
th' = v tan(phi) / L, phi' = omega) into GUIDED-mode setpoints, and publishes the measured vehicle
(kind "state", source "bridge") and the health of the link (kind "vehicle") under the robot's keys.

Why it works the way it does (ArduPilot facts from Rover/GCS_MAVLink_Rover.cpp and
Rover/mode_guided.cpp, ArduRover 4.7.0-dev; see docs/bridge.md):

- Setpoints are SET_POSITION_TARGET_LOCAL_NED with type_mask 0x05C7 (velocity + yaw rate) in
  MAV_FRAME_BODY_NED, vx = v, vy = 0, yaw_rate = -v tan(phi) / L. In this mode Rover takes the speed
  as sign(vx) |(vx, vy)| and the turn rate from yaw_rate; the frame only rotates position and yaw
  targets, which this mask ignores, so the body frame just makes "vx is forward speed" literal.
- The steering angle phi is the bridge's own state, integrated from omega and limited in angle
  (|phi| <= max_steer < pi/2) and rate: Rover has no steering-angle telemetry, and the agent's model
  needs phi to be exactly what its commands made it. The state message reports this phi.
- Position comes from GLOBAL_POSITION_INT (WGS84) through the swarm's shared datum, never from
  LOCAL_POSITION_NED, which is relative to each vehicle's own EKF origin. Heading comes from
  ATTITUDE.yaw (local north, clockwise), turned into the datum frame's ENU heading.
- ArduPilot reports the position of the vehicle's body origin. The state's x, y are those of the rear
  axle: origin + axle_offset * (cos th, sin th), axle_offset being the rear axle's body-x coordinate
  (negative when it is behind the origin). SITL's rover moves its origin without side slip, i.e. like a
  rear axle, so 0 is right there; on a real car measure it.

Safety (the rules are bridge/core.py's, this module only does the I/O): commands are checked
(mission time against the bridge's clock, order by (t, seq), vehicle limits) and dropped, not clipped;
the vehicle status carries the drops by reason, and the first of each reason is logged with its fix.
A stale command, the agent's stop, the operator's stop (latched until a resume), a lost agent (its
liveliness token gone) and SIGTERM/Ctrl-C all brake
with zero-velocity GUIDED setpoints until the vehicle is slower than ``stop_speed`` (or
``brake_timeout_s`` passed), then select HOLD; on SIGTERM the bridge returns after that, within
``brake_timeout_s + 1.5`` s and at most ``ZENOH_CLOSE_S`` more for its zenoh session. A mode
someone else selects (an RC pilot, a ground station) is respected: the bridge stops commanding until
GUIDED is selected again. The vehicle status says what the vehicle
can do (``ready``: connecting, arming, ready, driving, refusing, handed_off, lost) and the last refusal; an
agent counts as tracking only when it is ready or driving. Nothing received on either side raises:
swarm messages go through protocol.decode with drops counted, MAVLink through pymavlink's robust
parser with bad frames, bad CRCs and rejected signatures counted.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmshape.bridge import ardurover as ar
from swarmshape.bridge.core import (
    DROP_FIXES,
    MODE_RESEND_S,
    BootClock,
    BridgeCore,
    CoreConfig,
    Decision,
    Fix,
    Limits,
    Observation,
    forward_speed,
    limit_warnings,
    swarm_state,
)
from swarmshape.bridge.geodesy import Datum, wrap_pi
from swarmshape.bridge.link import BridgeError, MavlinkLink, check_connection
from swarmshape.clock import Clock, SimClock, WallClock, freeze_startup_objects
from swarmshape.protocol import COUNTS_ITEMS, DropCounter, Keys, ProtocolError, decode, encode, printable
from swarmshape.transport import ZenohOptions, close_within

MAV = mavlink2
_TELEMETRY_MIN_INTERVAL_US = 25_000  # Rover caps rates at 0.8 x its 50 Hz loop (cap_message_interval)
_HEARTBEAT_INTERVAL_US = 250_000  # 4 Hz instead of 1: mode changes confirmed and losses seen sooner
_MIN_HEARTBEAT_TIMEOUT_S = 1.2  # must outlast the default 1 Hz heartbeat if the 4 Hz request is refused
_STATUS_PERIOD_S = 0.5
_GCS_HEARTBEAT_PERIOD_S = 1.0
_PARAM_WAIT_S = 2.0  # how long start-up waits for the autopilot's limit parameters
_LIMIT_PARAMS = ("WP_SPEED", "ATC_STR_RAT_MAX")
_ARM_RESEND_S = 1.0
_GUIDED_SETTLE_S = 1.0  # GUIDED must hold this long (4 heartbeats) before start-up counts it as reached
_FIX_STALE_S = 1.0
ZENOH_CLOSE_S = 1.0  # after the vehicle is stopped, how long the bridge waits for its zenoh session to close
STOPPING = "stopping: braking, then HOLD"


class _StopRequestedError(Exception):
    """Stop was requested while the bridge was still starting."""


@dataclass
class BridgeConfig:
    """Everything one bridge needs; the CLI builds it from flags. Angles in radians, SI units."""

    robot_id: int
    swarm: str
    mavlink: str  # any pymavlink connection string: tcp:, udp:, udpin:, udpout:, /dev/ttyUSB0[,BAUD]
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    datum: Datum | None = None  # None: this vehicle's first fix (fine alone, wrong for a swarm)
    sysid: int | None = None  # None: the first ArduPilot rover heard
    arm: bool = False
    signing_key: bytes | None = None
    require_signed: bool = False
    setup_signing: bool = False  # send SETUP_SIGNING with the key first (only over a trusted link)
    rate_hz: float = 20.0
    cmd_timeout_s: float = 0.5
    heartbeat_timeout_s: float = 3.0
    connect_timeout_s: float = 30.0
    mode_timeout_s: float = 30.0
    arm_timeout_s: float = 90.0  # SITL needs ~40 s after boot before the EKF lets it arm
    wheelbase: float = 0.63
    max_steer: float = math.radians(35.0)
    max_steer_rate: float = math.radians(90.0)
    max_speed: float = 2.0
    stop_speed: float = 0.1  # m/s: a braking vehicle slower than this is stopped (then HOLD); ATC_STOP_SPEED
    brake_timeout_s: float = 4.0  # HOLD after this much braking even if still moving
    epoch: float | None = None  # Unix time of mission t = 0 (wall-clock agents); None: the world's clock
    axle_offset: float = 0.0
    baud: int = 57600
    gcs_sysid: int = 255
    gcs_compid: int = MAV.MAV_COMP_ID_MISSIONPLANNER

    def __post_init__(self) -> None:
        Keys(self.swarm)  # validates the name
        if self.robot_id < 0:
            raise ValueError(f"robot id {self.robot_id} must be >= 0")
        check_connection(self.mavlink)
        if self.sysid is not None and not 1 <= self.sysid <= 255:
            raise ValueError(f"sysid {self.sysid} must be 1..255")
        if not 0 < self.rate_hz <= 50:
            raise ValueError(f"rate {self.rate_hz} Hz must be in (0, 50]")
        for name in ("cmd_timeout_s", "heartbeat_timeout_s", "connect_timeout_s", "mode_timeout_s",
                     "arm_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if self.heartbeat_timeout_s < _MIN_HEARTBEAT_TIMEOUT_S:
            raise ValueError(f"heartbeat timeout {self.heartbeat_timeout_s:g} s is shorter than "
                             f"{_MIN_HEARTBEAT_TIMEOUT_S:g} s; a vehicle may send HEARTBEAT at only 1 Hz")
        self.core_config()  # validates the limits and the stop parameters
        if self.epoch is not None and not math.isfinite(self.epoch):
            raise ValueError("epoch must be finite")
        if not math.isfinite(self.axle_offset):
            raise ValueError("axle_offset must be finite")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError("a MAVLink 2 signing key is 32 bytes")
        if (self.require_signed or self.setup_signing) and self.signing_key is None:
            raise ValueError("--require-signed and --setup-signing need --signing-key")

    @property
    def limits(self) -> Limits:
        return Limits(self.wheelbase, self.max_speed, self.max_steer, self.max_steer_rate)

    def core_config(self) -> CoreConfig:
        """The core's configuration: the command window is the command timeout (a command that old is stale
        anyway; one from further ahead is not the agent's)."""
        return CoreConfig(self.limits, cmd_timeout_s=self.cmd_timeout_s, cmd_window_s=self.cmd_timeout_s,
                          stop_speed=self.stop_speed, brake_timeout_s=self.brake_timeout_s)


def _text_of(msg: Any) -> str:
    text = msg.text
    return text.decode("utf-8", "replace") if isinstance(text, (bytes, bytearray)) else str(text)


@dataclass
class VehicleView:
    """What the bridge has heard from its autopilot."""

    sysid: int | None = None
    compid: int | None = None
    heartbeat_at: float | None = None
    mode: int | None = None
    armed: bool = False
    signed: bool = False
    fix: Fix | None = None
    fixes: int = 0
    yaw: float | None = None
    yaw_at: float = -math.inf
    texts: deque[str] = field(default_factory=lambda: deque(maxlen=20))
    acks: dict[int, int] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)  # the autopilot limits read at start-up
    seen: dict[int, tuple[int, int]] = field(default_factory=dict)


# ----------------------------------------------------------------------------- the bridge
class Bridge:
    """One robot's bridge between its agent (zenoh) and its autopilot (MAVLink).

    ``run(stop)`` does everything and returns when ``stop`` is set, after stopping the vehicle; it
    raises BridgeError when there is no usable vehicle. ``log`` receives one line per notable event.
    Every decision is the core's (bridge/core.py); this class only talks.
    """

    def __init__(self, cfg: BridgeConfig, log: Callable[[str], None] | None = None):
        self.cfg = cfg
        self.keys = Keys(cfg.swarm)
        self.drops = DropCounter()
        self.counters: Counter[str] = Counter()
        self.vehicle = VehicleView()
        self.core = BridgeCore(cfg.core_config())
        self.clock: Clock = SimClock() if cfg.epoch is None else WallClock(cfg.epoch)
        self.phase = "starting"
        self.note = ""
        self.ready = "connecting"
        self.limit_notes: list[str] = []
        self._log = log or (lambda _line: None)
        self._lock = threading.Lock()
        self._datum = cfg.datum
        self._hb_ok = False
        self._agent_seen = False
        self._agent_alive = True
        self._published_fix = 0
        self._boot_clock = BootClock()  # fixes stamped when the autopilot made them, not when the tick read them
        self._last_state_t = -math.inf
        self._seq = Counter()
        self._next_gcs_heartbeat = 0.0
        self._next_status = 0.0
        self._last_status: tuple[Any, ...] = ()
        self._chunks: dict[int, list[str]] = {}
        self._guided_since: float | None = None
        self._next_mode_request = 0.0
        self._t0 = time.monotonic()
        self._cmd_sub: Any = None
        self._state_pub: Any = None
        self._status_pub: Any = None
        self.closed_cleanly = True  # False: the zenoh session was still closing after ZENOH_CLOSE_S
        self.link = MavlinkLink(cfg.mavlink, baud=cfg.baud, source_system=cfg.gcs_sysid,
                                source_component=cfg.gcs_compid, signing_key=cfg.signing_key,
                                accept_unsigned=not cfg.require_signed or cfg.setup_signing)

    @property
    def steering(self) -> float:
        return self.core.phi

    # ------------------------------------------------------------------ entry point
    def run(self, stop: threading.Event) -> None:
        rid = self.cfg.robot_id
        session = self.cfg.zenoh.open()
        try:
            subs = [session.declare_subscriber(self.keys.cmd(rid), self._on_cmd),
                    session.declare_subscriber(self.keys.stop, self._on_stop),
                    session.liveliness().declare_subscriber(self.keys.alive(rid), self._on_alive, history=True)]
            if isinstance(self.clock, SimClock):
                subs.append(session.declare_subscriber(self.keys.clock, self._on_clock))
            self._state_pub = session.declare_publisher(self.keys.state(rid))
            self._status_pub = session.declare_publisher(self.keys.vehicle_status(rid))
            try:
                self._startup(stop)
                self._drive(stop)
                self.note = ""
            except _StopRequestedError:
                self.note = ""
            except BridgeError as exc:
                self.note = f"error: {exc}"
                raise
            finally:
                try:
                    self._stop_vehicle()
                finally:
                    self.phase = "stopped"
                    self._publish_status(time.monotonic(), force=True)
                    self.link.close()
                    for sub in subs:
                        sub.undeclare()
        finally:
            self.closed_cleanly = close_within(session, ZENOH_CLOSE_S)

    # ------------------------------------------------------------------ zenoh side
    def _on_cmd(self, sample: Any) -> None:
        try:
            msg = decode("cmd", sample.payload.to_bytes(), sender=self.cfg.robot_id)
        except ProtocolError as err:
            self._dropped("cmd", err)
            return
        with self._lock:
            mission_t = self.clock.now()
            reason = self.core.offer(msg, time.monotonic(), mission_t)
        if reason is None:
            self.drops.ok("cmd")
        else:
            clock = "none" if mission_t is None else f"{mission_t:.3f}"
            self._dropped("cmd", ProtocolError(reason, f"seq {msg['seq']} t {msg['t']:.3f}, bridge's clock {clock}"))

    def _on_stop(self, sample: Any) -> None:
        """The operator's stop (latched: brake, HOLD, take no command) or resume."""
        try:
            msg = decode("stop", sample.payload.to_bytes())
        except ProtocolError as err:
            self._dropped("stop", err)
            return
        with self._lock:
            was = self.core.operator_stopped
            reason = self.core.operator(msg, time.time())
            now = self.core.operator_stopped
        if reason is not None:
            self._dropped("stop", ProtocolError(reason, f"stop={msg['stop']} t {msg['t']:.3f} seq {msg['seq']}"))
            return
        self.drops.ok("stop")
        if now != was:
            why = printable(msg.get("reason", ""))[:200]
            self._log(f"operator {'stop: braking, then HOLD until resumed' if now else 'resume: commands drive again'}"
                      + (f" ({why})" if why else ""))

    def _dropped(self, kind: str, err: ProtocolError) -> None:
        """Count a dropped message by reason; the first of each reason is logged with what would fix it."""
        label = f"{kind}.{err.reason}"
        first = not self.drops.dropped[label]
        self.drops.drop(kind, err)
        if first:
            fix = DROP_FIXES.get(err.reason, "a malformed or foreign message: check its sender")
            self._log(f"dropped a {kind} message ({printable(err)[:160]}): {fix}; counting the rest as {label} "
                      "in the vehicle status")

    def _on_clock(self, sample: Any) -> None:
        try:
            m = decode("clock", sample.payload.to_bytes())
        except ProtocolError as err:
            self._dropped("clock", err)
            return
        assert isinstance(self.clock, SimClock)
        self.clock.update(m["t"], m["speed"])

    def _on_alive(self, sample: Any) -> None:
        """The agent's liveliness token: gone (after having been there) is a lost agent."""
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            if alive:
                self.core.new_agent()
            self._agent_alive, self._agent_seen = alive, self._agent_seen or alive

    def _put(self, pub: Any, kind: str, body: dict[str, Any], t: float | None = None) -> None:
        self._seq[kind] += 1
        pub.put(encode(kind, {"t": time.time() if t is None else t, "seq": self._seq[kind],
                              "id": self.cfg.robot_id, **body}))
        self.counters[f"published_{kind}"] += 1

    def _publish_status(self, now: float, force: bool = False) -> None:
        v = self.vehicle
        mode = ar.mode_name(v.mode) if v.mode is not None else "UNKNOWN"
        key = (self._hb_ok, mode, v.armed, self.phase, self.note, self.ready, self.core.refusal)
        if not force and key == self._last_status and now < self._next_status:
            return
        self._last_status, self._next_status = key, now + _STATUS_PERIOD_S
        parts = [self.phase] + ([self.note] if self.note else []) + self.limit_notes
        lc = self.link.counters
        parts.append(f"cmd_drops={self.drops.total_dropped} bad_mavlink={lc['bad_frames'] + lc['parse_errors']} "
                     f"rejected_signature={lc['rejected_signature']}")
        if v.texts:
            parts.append(f"last: {v.texts[-1]}")
        ready = self.ready if self.phase != "stopped" else "lost"
        drops = dict(sorted(self.drops.dropped.items())[:COUNTS_ITEMS])
        self._put(self._status_pub, "vehicle", {"heartbeat_ok": self._hb_ok, "mode": mode, "armed": v.armed,
                                                "detail": "; ".join(parts)[:256], "ready": ready,
                                                "refusal": self.core.refusal[:200], "drops": drops})

    def _publish_state(self, now: float) -> None:
        v, fix = self.vehicle, self.vehicle.fix
        if not self._hb_ok or fix is None or v.fixes == self._published_fix or now - fix.t > _FIX_STALE_S:
            return
        yaw = v.yaw if now - v.yaw_at <= _FIX_STALE_S else fix.hdg
        if yaw is None:
            return
        if self._datum is None:
            self._datum = Datum(fix.lat, fix.lon, fix.alt)
            self._log(f"no datum given: using this vehicle's first fix {self._datum.lat:.7f},"
                      f"{self._datum.lon:.7f},{self._datum.alt:.1f}; other bridges will not share this frame")
        x, y, heading, speed = swarm_state(self._datum, fix, yaw, self.cfg.axle_offset)
        self._published_fix = v.fixes
        self._last_state_t = max(fix.wall, self._last_state_t + 1e-6)  # a better offset must not step t back
        self._put(self._state_pub, "state", {"x": x, "y": y, "heading": wrap_pi(heading), "steering": self.core.phi,
                                             "speed": speed, "source": "bridge"}, t=self._last_state_t)

    # ------------------------------------------------------------------ MAVLink side
    def _on_mavlink(self, msg: Any, now: float) -> None:
        v, mtype = self.vehicle, msg.get_type()
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "HEARTBEAT":
            if msg.autopilot == MAV.MAV_AUTOPILOT_INVALID:
                return  # ground stations, gimbals, companions
            v.seen[src] = (msg.type, msg.autopilot)
            if v.sysid is None and (self.cfg.sysid is None or src == self.cfg.sysid):
                self._identify(msg)
                v.sysid, v.compid = src, comp
            if (src, comp) != (v.sysid, v.compid):
                return
            v.heartbeat_at, v.mode = now, int(msg.custom_mode)
            v.armed = bool(msg.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
            v.signed = bool(msg.get_signed())
            return
        if src != v.sysid:
            return
        if mtype == "GLOBAL_POSITION_INT":
            if msg.lat == 0 and msg.lon == 0:
                return  # no fix yet
            hdg = None if msg.hdg == 65535 else math.radians(msg.hdg / 100.0)
            made = self._boot_clock.stamp(msg.time_boot_ms, now)
            v.fix = Fix(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, msg.vx * 0.01, msg.vy * 0.01, hdg,
                        now, time.time() - (now - made))
            v.fixes += 1
        elif mtype == "ATTITUDE":
            self._boot_clock.stamp(msg.time_boot_ms, now)
            if math.isfinite(msg.yaw):
                v.yaw, v.yaw_at = float(msg.yaw), now
        elif mtype == "STATUSTEXT":
            text = self._statustext(msg)
            if text is None:
                return
            v.texts.append(text)
            if self.core.vehicle_text(text, now):
                self._log(f"vehicle: {text}")
        elif mtype == "PARAM_VALUE":
            name = msg.param_id.decode("ascii", "replace") if isinstance(msg.param_id, bytes) else str(msg.param_id)
            name = name.rstrip("\x00")
            if name in _LIMIT_PARAMS and math.isfinite(msg.param_value):
                v.params[name] = float(msg.param_value)
        elif mtype == "COMMAND_ACK":
            v.acks[int(msg.command)] = int(msg.result)

    def _statustext(self, msg: Any) -> str | None:
        """The whole text once complete: texts over 50 bytes come in chunks sharing a non-zero id, the
        last one shorter than 50 bytes (GCS::send_textv in libraries/GCS_MAVLink/GCS_Common.cpp)."""
        text = _text_of(msg)
        if not msg.id:
            return text
        parts = self._chunks.setdefault(int(msg.id), [])
        parts.append(text)
        if len(text.encode()) >= 50 and len(parts) < 8:
            return None
        while len(self._chunks) > 4:  # ids whose last chunk was lost
            self._chunks.pop(next(iter(self._chunks)))
        return "".join(self._chunks.pop(int(msg.id)))

    def _identify(self, hb: Any) -> None:
        """Refuse anything but an ArduPilot ground rover before sending it a single command."""
        src = hb.get_srcSystem()
        if hb.autopilot != MAV.MAV_AUTOPILOT_ARDUPILOTMEGA:
            name = MAV.enums["MAV_AUTOPILOT"].get(hb.autopilot)
            raise BridgeError(f"system {src} runs autopilot {name.name if name else hb.autopilot} "
                              f"({hb.autopilot}), not ArduPilot: refusing to drive it")
        if hb.type != MAV.MAV_TYPE_GROUND_ROVER:
            name = MAV.enums["MAV_TYPE"].get(hb.type)
            raise BridgeError(f"system {src} is a {name.name if name else 'type'} ({hb.type}), not a ground "
                              f"rover (MAV_TYPE_GROUND_ROVER, 10): refusing to drive it")

    def _target(self) -> tuple[int, int]:
        return self.vehicle.sysid or 0, self.vehicle.compid or 0

    def _command(self, command: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.vehicle.acks.pop(command, None)
        self.link.send(MAV.MAVLink_command_long_message(*self._target(), command, 0, *p))

    def _request_mode(self, mode: int) -> None:
        self.core.touched = True
        self._command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
        self.counters["mode_requests"] += 1

    def _setpoint(self, speed: float, rate_enu: float) -> None:
        """Velocity + yaw-rate target (0x05C7) in the body frame: vx forward, yaw_rate clockwise."""
        boot_ms = int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF
        self.link.send(MAV.MAVLink_set_position_target_local_ned_message(
            boot_ms, *self._target(), MAV.MAV_FRAME_BODY_NED, ar.MASK_VELOCITY_YAW_RATE,
            0.0, 0.0, 0.0, speed, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -rate_enu))
        self.counters["setpoints"] += 1

    def _streams(self) -> list[tuple[int, str, int]]:
        """(message id, name, interval in us) of what the bridge asks the vehicle to stream."""
        interval = max(int(1e6 / self.cfg.rate_hz), _TELEMETRY_MIN_INTERVAL_US)
        return [(MAV.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT", _HEARTBEAT_INTERVAL_US),
                (MAV.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE", interval),
                (MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, "GLOBAL_POSITION_INT", interval)]

    def _request_streams(self) -> None:
        for msg_id, _, interval in self._streams():
            self._command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval)

    def _heartbeat_ok(self, now: float) -> bool:
        at = self.vehicle.heartbeat_at
        return at is not None and now - at <= self.cfg.heartbeat_timeout_s

    def _tick_io(self, now: float) -> None:
        for msg in self.link.poll(now):
            self._on_mavlink(msg, now)
            self._hb_ok = self._heartbeat_ok(now)
            if msg.get_type() == "GLOBAL_POSITION_INT":
                self._publish_state(now)  # every fix, not once per tick: fixes and ticks are not in step
        self._hb_ok = self._heartbeat_ok(now)
        if now >= self._next_gcs_heartbeat:
            self._next_gcs_heartbeat = now + _GCS_HEARTBEAT_PERIOD_S
            self.link.send(MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0,
                                                     MAV.MAV_STATE_ACTIVE, 3))
        if self.phase not in ("running", STOPPING):  # start-up: the core has nothing to drive yet
            with self._lock:
                self.ready = self.core.step(self._observe(now, started=False)).ready
        self._publish_status(now)

    def _pump(self, stop: threading.Event, done: Callable[[], bool], timeout: float,
              each: Callable[[float], None] | None = None) -> bool:
        """Service both sides until ``done()`` (True) or ``timeout`` (False); raises on a stop request."""
        end = time.monotonic() + timeout
        period = 1.0 / self.cfg.rate_hz
        while True:
            now = time.monotonic()
            self._tick_io(now)
            if each is not None:
                each(now)
            if done():
                return True
            if now >= end:
                return False
            if stop.wait(period):
                raise _StopRequestedError

    def _last_reason(self) -> str:
        return self.core.refusal or (self.vehicle.texts[-1] if self.vehicle.texts else "none reported")

    # ------------------------------------------------------------------ start-up
    def _startup(self, stop: threading.Event) -> None:
        cfg, v = self.cfg, self.vehicle
        self.phase = "waiting for heartbeat"
        if not self._pump(stop, lambda: v.sysid is not None, cfg.connect_timeout_s):
            raise BridgeError(self._no_heartbeat_error())
        self._log(f"vehicle: system {v.sysid} component {v.compid}, ArduPilot rover, mode {ar.mode_name(v.mode)}")
        if cfg.setup_signing:
            self._setup_signing(stop)
        self.phase = "requesting telemetry"
        self._configure_streams(stop)  # first: 4 Hz heartbeats show the end of INITIALISING sooner
        self.phase = "waiting for the vehicle to initialise"
        if not self._pump(stop, lambda: v.mode is not None and v.mode != ar.INITIALISING, cfg.connect_timeout_s):
            raise BridgeError(f"the vehicle is still INITIALISING after {cfg.connect_timeout_s:g} s")
        self._check_limits(stop)
        self.phase = "selecting GUIDED"
        if not self._pump(stop, self._guided_settled, cfg.mode_timeout_s, each=self._insist_on_guided):
            raise BridgeError(f"the vehicle did not stay in GUIDED within {cfg.mode_timeout_s:g} s (mode "
                              f"{ar.mode_name(v.mode or 0)}); last vehicle message: {self._last_reason()}")
        self._log("vehicle in GUIDED")
        if cfg.arm and not v.armed:
            self.phase = "arming"
            next_try = [0.0]

            def arm_tick(now: float) -> None:
                self._insist_on_guided(now)
                if not v.armed and now >= next_try[0]:
                    next_try[0] = now + _ARM_RESEND_S
                    self._command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
                    self.counters["arm_requests"] += 1
                self.note = f"last refusal: {self.core.refusal}" if self.core.refusal else ""

            if not self._pump(stop, lambda: v.armed and self._guided_settled(), cfg.arm_timeout_s, each=arm_tick):
                raise BridgeError(f"the vehicle did not arm and stay in GUIDED within {cfg.arm_timeout_s:g} s "
                                  f"(mode {ar.mode_name(v.mode or 0)}, {'' if v.armed else 'not '}armed); "
                                  f"last reason: {self._last_reason()}")
            self.note = ""
            self._log("vehicle armed")
        self.core.supervisor.take_control()

    def _check_limits(self, stop: threading.Event) -> None:
        """Read the autopilot's own speed and turn-rate limits; say where they are below the scenario's."""
        self.phase = "reading the vehicle's limits"
        for name in _LIMIT_PARAMS:
            self.link.send(MAV.MAVLink_param_request_read_message(*self._target(), name.encode(), -1))
        params = self.vehicle.params
        if not self._pump(stop, lambda: all(n in params for n in _LIMIT_PARAMS), _PARAM_WAIT_S):
            missing = [n for n in _LIMIT_PARAMS if n not in params]
            self._log(f"warning: the vehicle did not report {', '.join(missing)}; its limits are not checked")
        lim = self.cfg.limits
        self._log(f"limits: max speed {lim.max_speed:g} m/s, steering {math.degrees(lim.max_steer):.1f} deg at "
                  f"{math.degrees(lim.max_steer_rate):.0f} deg/s, wheelbase {lim.wheelbase:g} m; vehicle "
                  + (", ".join(f"{k} {v:g}" for k, v in sorted(params.items())) or "parameters unknown"))
        self.limit_notes = limit_warnings(lim, params)
        for note in self.limit_notes:
            self._log(f"warning: {note}")

    def _insist_on_guided(self, now: float) -> None:
        """Start-up only: select GUIDED until it holds. Right after boot the RC mode switch is read once
        (RC_Channel::read_mode_switch, debounced 200 ms) and an armed vehicle whose EKF is not yet using
        GPS falls back to HOLD (Rover::failsafe_ekf_event): neither is an operator's decision yet."""
        v = self.vehicle
        if v.mode == ar.GUIDED:
            self._guided_since = now if self._guided_since is None else self._guided_since
            return
        if self._guided_since is not None:
            self._log(f"vehicle left GUIDED for {ar.mode_name(v.mode or 0)} during start-up "
                      f"(last: {self._last_reason()}); selecting GUIDED again")
        self._guided_since = None
        if now >= self._next_mode_request:
            self._next_mode_request = now + MODE_RESEND_S
            self._request_mode(ar.GUIDED)

    def _guided_settled(self) -> bool:
        return self._guided_since is not None and time.monotonic() - self._guided_since >= _GUIDED_SETTLE_S

    def _no_heartbeat_error(self) -> str:
        cfg, v, lc = self.cfg, self.vehicle, self.link.counters
        who = f"system {cfg.sysid}" if cfg.sysid is not None else "an ArduPilot rover"
        parts = [f"no heartbeat from {who} on {cfg.mavlink} within {cfg.connect_timeout_s:g} s"]
        others = sorted(s for s in v.seen if s != cfg.sysid)
        if others:
            parts.append(f"heard vehicle(s) with system id {', '.join(map(str, others))} (check --sysid)")
        if lc["rejected_signature"]:
            parts.append(f"{lc['rejected_signature']} frames rejected for missing or wrong signatures "
                         "(is the vehicle's signing key set up?)")
        if lc["bad_frames"] or lc["parse_errors"]:
            parts.append(f"{lc['bad_frames'] + lc['parse_errors']} unreadable frames (wrong baud rate?)")
        if not self.link.connected and self.link.last_error:
            parts.append(f"link: {self.link.last_error}")
        return "; ".join(parts)

    def _setup_signing(self, stop: threading.Event) -> None:
        cfg, v = self.cfg, self.vehicle
        assert cfg.signing_key is not None  # checked by BridgeConfig
        self.phase = "setting up signing"
        v.signed = False
        stamp = ar.signing_timestamp(time.time())
        self.link.send(MAV.MAVLink_setup_signing_message(*self._target(), list(cfg.signing_key), stamp))
        if not self._pump(stop, lambda: v.signed, 5.0):
            raise BridgeError(f"the vehicle did not sign its heartbeats within 5 s of SETUP_SIGNING; last "
                              f"vehicle message: {self._last_reason()}")
        self.link.set_accept_unsigned(not cfg.require_signed)
        self._log("signing set up: the vehicle signs its messages")

    def _configure_streams(self, stop: threading.Event) -> None:
        for msg_id, name, interval in self._streams():
            result = None
            for _ in range(3):
                self._command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval)
                cmd = MAV.MAV_CMD_SET_MESSAGE_INTERVAL
                if self._pump(stop, lambda c=cmd: c in self.vehicle.acks, 1.0):
                    result = self.vehicle.acks[cmd]
                    break
            if result != MAV.MAV_RESULT_ACCEPTED:
                self._log(f"warning: {name} at {1e6 / interval:.0f} Hz not granted "
                          f"({'no answer' if result is None else f'result {result}'}); using the default rate")

    # ------------------------------------------------------------------ driving
    def _observe(self, now: float, started: bool = True, shutdown: bool = False) -> Observation:
        v, fix = self.vehicle, self.vehicle.fix
        fresh = fix is not None and now - fix.t <= _FIX_STALE_S
        speed = math.hypot(fix.vn, fix.ve) if fresh else None
        yaw = v.yaw if now - v.yaw_at <= _FIX_STALE_S else (fix.hdg if fresh else None)
        forward = forward_speed(fix, yaw) if fresh and yaw is not None else None
        alive = self._agent_alive or not self._agent_seen
        return Observation(now, self._hb_ok, v.mode, v.armed, speed, started=started, agent_alive=alive,
                           shutdown=shutdown, forward_speed=forward)

    def _act(self, d: Decision) -> None:
        for event in d.events:
            self._log(event)
        if d.request is not None:
            self._request_mode(d.request)
        if d.setpoint is not None:
            self._setpoint(*d.setpoint)
        self.ready, self.note = d.ready, d.note

    def _drive(self, stop: threading.Event) -> None:
        self.phase = "running"
        period = 1.0 / self.cfg.rate_hz
        freeze_startup_objects()
        next_tick = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            was_ok = self._hb_ok
            self._tick_io(now)
            if self._hb_ok != was_ok:
                self._heartbeat_changed()
            with self._lock:
                decision = self.core.step(self._observe(now))
            self._act(decision)
            next_tick = max(next_tick + period, now)
            stop.wait(max(0.0, next_tick - time.monotonic()))

    def _heartbeat_changed(self) -> None:
        if self._hb_ok:
            self._log("autopilot heartbeat back")
            self._request_streams()  # a rebooted autopilot forgot them (not saved across reboots)
        else:
            self._log(f"autopilot heartbeat lost (none for {self.cfg.heartbeat_timeout_s:g} s)")

    def _stop_vehicle(self) -> None:
        """The core's stop sequence until it says done: brake in GUIDED, then HOLD (bounded in time)."""
        if not self.core.touched or self.vehicle.mode is None:
            return
        self.phase = STOPPING
        period = 1.0 / self.cfg.rate_hz
        end = time.monotonic() + self.cfg.core_config().exit_bound_s + 1.0  # the core ends first; a guard
        t_stop = time.monotonic()
        while True:
            now = time.monotonic()
            self._tick_io(now)
            with self._lock:
                decision = self.core.step(self._observe(now, shutdown=True))
            self._act(decision)
            if decision.finished or now >= end:
                break
            time.sleep(period)
        v = self.vehicle
        took = time.monotonic() - t_stop
        if v.mode == ar.HOLD:
            self._log(f"vehicle stopped in HOLD after {took:.1f} s")
        elif self._hb_ok and self.core.supervisor.want is not None:
            self._log(f"warning: the vehicle did not confirm HOLD within {took:.1f} s "
                      f"(mode {ar.mode_name(v.mode or 0)})")
