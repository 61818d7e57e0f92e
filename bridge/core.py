"""The bridge's decisions as one step over explicit state: no sockets, no clocks, no threads.

The shell (bridge/mavlink_bridge.py) feeds it what it heard, the time, and each command as it
arrives; the core says which setpoint to send, which mode to ask for, and what the vehicle can do.
Like the agent's controller, every rule lives here once and is tested without a vehicle
(tests/test_bridge_core.py).

- Command checks (:meth:`BridgeCore.offer`), as the agents check their neighbours' messages: a
  command whose mission time ``t`` is off the bridge's clock by more than the command window, that is
  not newer by ``(t, seq)`` than the last one taken, or whose values exceed the vehicle's limits is
  dropped and counted, never clipped into motion. ``t`` orders first and is bounded by the window, so
  a forged command with a huge seq is newer only until the honest agent's ``t`` passes its ``t``: at
  most one window (a seq alone ordered them once, and one forged seq of 1e9 refused every later honest
  command for the rest of the run). The first drop of each reason is logged with what fixes it
  (:data:`DROP_FIXES`); commands that arrive while none is taken make the vehicle ``refusing``.
- The operator's stop (:meth:`BridgeCore.operator`) latches: the vehicle brakes, holds and takes no
  command until a resume newer than the stop arrives.
- Stops brake (:meth:`BridgeCore.step`): on a stale command, the agent's stop, a lost agent or
  shutdown, the bridge sends zero-velocity GUIDED setpoints until the measured speed is below
  ``stop_speed`` or ``brake_timeout_s`` has passed, and only then selects HOLD. ArduRover's HOLD
  releases the throttle and lets the vehicle coast (Rover/mode_hold.cpp); a zero-speed target in
  GUIDED is braked by the speed controller (AR_AttitudeControl::get_throttle_out_stop).
- Mode supervision: a mode someone else selects is respected ("handed_off") until GUIDED is
  selected again; a mode the bridge asked for itself in the last ``OWN_REQUEST_S`` is its own.
- Ready state: ``connecting``, ``arming``, ``ready``, ``driving``, ``refusing``, ``handed_off``, ``lost``, with the
  last refusal the vehicle gave (protocol.VEHICLE_READY). Only ``ready`` and ``driving`` let an agent
  count as tracking (protocol.VEHICLE_CAN_MOVE).
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

from swarmshape import plausible
from swarmshape.bridge import ardurover as ar
from swarmshape.bridge.geodesy import Datum, yaw_ned_to_heading_enu

MODE_RESEND_S = 1.0
OWN_REQUEST_S = 2.0  # a mode change this soon after the bridge asked for that mode is the bridge's own
HOLD_CONFIRM_S = 1.5  # after braking, how long shutdown waits for the vehicle to confirm HOLD
TEXT_REPEAT_S = 60.0  # a vehicle text is logged again only after it has been absent this long
_REFUSAL_PREFIXES = ("PreArm", "Arm", "Flight mode", "No such mode", "ERROR", "Mode change")
_TOL = 1e-6  # relative slack of the limit checks: the agent's own saturation rounds to the limit
OPERATOR_STOP = "operator stop"
# each reason a command or an operator message is dropped for, and what would fix it (logged at its first drop)
DROP_FIXES = {
    "no_clock": "no clock: start the bridge with --epoch 0 (agents on the wall clock) or a world (swarm run starts "
                "one); in a secured swarm the bridge's grant must let it hear world/clock",
    "time_off_clock": "the command's mission time is off the bridge's clock by more than --cmd-timeout: the agent and "
                      "the bridge follow different clocks (--epoch against the world's), or a sender replays or "
                      "forges commands",
    "not_newer": "the command is not newer (t, then seq) than the last one taken: a duplicate, a replay, or a second "
                 "sender on this robot's key (in an open swarm anyone can publish there: secure it, docs/security.md)",
    "speed_beyond_limit": "the command's speed is beyond --max-speed: give the agent and the bridge the same vehicle "
                          "limits (swarm run does, from the scenario's vehicle table)",
    "steer_rate_beyond_limit": "the command's steering rate is beyond --max-steer-rate: give the agent and the bridge "
                               "the same vehicle limits",
    "steering_beyond_limit": "the command's steering angle is beyond --max-steer: give the agent and the bridge the "
                             "same vehicle limits",
    "operator_stop": "the operator stopped the swarm: the vehicle holds until the operator resumes (swarm resume)",
    "resume_off_clock": f"a resume whose time is more than {plausible.TIME_WINDOW_S:g} s off this host's clock: "
                        "synchronise the operator's and this host's clocks (NTP), then resume again",
    "stop_not_newer": "a stop older than the resume taken last, and on time: a duplicate delivered late, or a replay",
    "resume_not_newer": "a resume not newer than the stop it would release (a replay, or the operator's clock is "
                        "behind): resume again",
}


@dataclass(frozen=True)
class Limits:
    """The vehicle limits the agent's model uses and the bridge enforces (SI units, radians)."""

    wheelbase: float = 0.63
    max_speed: float = 2.0
    max_steer: float = math.radians(35.0)
    max_steer_rate: float = math.radians(90.0)

    def __post_init__(self) -> None:
        for name in ("wheelbase", "max_speed", "max_steer_rate"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if not 0 < self.max_steer < math.pi / 2:
            raise ValueError(f"max steering angle {math.degrees(self.max_steer):.1f} deg must be in (0, 90)")

    @property
    def max_turn_rate(self) -> float:
        """The fastest turn the model can ask for (rad/s): at top speed and full steering."""
        return turn_rate(self.max_speed, self.max_steer, self.wheelbase)


@dataclass(frozen=True)
class CoreConfig:
    limits: Limits = field(default_factory=Limits)
    cmd_timeout_s: float = 0.5  # a command older than this (arrival time) is stale
    cmd_window_s: float = 0.5  # a command's mission time must be within this of the bridge's clock
    # m/s: below this a braking vehicle counts as stopped. ArduRover's own ATC_STOP_SPEED (default 0.1): below it
    # the GUIDED speed controller lets go and the vehicle coasts anyway, so braking on buys nothing
    stop_speed: float = 0.1
    brake_timeout_s: float = 4.0  # braking gives way to HOLD after this long even if still moving

    def __post_init__(self) -> None:
        for name in ("cmd_timeout_s", "cmd_window_s", "stop_speed", "brake_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")

    @property
    def exit_bound_s(self) -> float:
        """How long a stop takes at most once requested: braking, then HOLD confirmed."""
        return self.brake_timeout_s + HOLD_CONFIRM_S


@dataclass(frozen=True)
class Command:
    """One accepted agent command and when it arrived (monotonic)."""

    speed: float
    steer_rate: float
    stop: bool
    t: float
    seq: int
    arrival: float


@dataclass(frozen=True)
class Observation:
    """What the shell knows at one step."""

    now: float  # monotonic
    heartbeat_ok: bool
    mode: int | None
    armed: bool
    speed: float | None  # measured ground speed (m/s, magnitude); None: no fresh fix
    started: bool = True  # the shell's start-up (GUIDED, arming) is done
    agent_alive: bool = True  # the agent's liveliness token is there
    shutdown: bool = False  # SIGTERM, Ctrl-C: stop the vehicle, then finish
    forward_speed: float | None = None  # measured speed along the heading (signed); None: not known


@dataclass
class Decision:
    """What to do now: a setpoint (speed, ENU turn rate) or None, a mode to ask for or None."""

    setpoint: tuple[float, float] | None
    request: int | None
    ready: str
    note: str
    finished: bool = False  # shutdown is complete: the shell may exit
    events: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------- small pure functions
def integrate_steering(phi: float, omega: float, dt: float, max_steer: float, max_steer_rate: float) -> float:
    """The steering angle after ``dt`` at rate ``omega``, both limited; always |phi| < pi/2."""
    omega = max(-max_steer_rate, min(max_steer_rate, omega))
    return max(-max_steer, min(max_steer, phi + omega * dt))


def turn_rate(speed: float, phi: float, wheelbase: float) -> float:
    """Yaw rate of the car-like model (ENU, counter-clockwise positive)."""
    return speed * math.tan(phi) / wheelbase


@dataclass(frozen=True)
class Fix:
    """One GLOBAL_POSITION_INT: degrees, metres AMSL, local north/east velocity (m/s), when it was read
    (monotonic: how fresh it is) and when the autopilot made it (wall clock, :class:`BootClock`: the state's
    stamp). Freshness goes by the read time: a stalled SITL's clock lags, its fixes are still new."""

    lat: float
    lon: float
    alt: float
    vn: float
    ve: float
    hdg: float | None  # yaw from north, clockwise (rad), None when the autopilot says unknown
    t: float  # monotonic, read
    wall: float  # time.time(), made


class BootClock:
    """When the autopilot stamped a message, on the host's monotonic clock, from its ``time_boot_ms``.

    The shell reads the link once per tick, so a message's read time is up to a tick (50 ms at 20 Hz) after it
    arrived: a state stamped with it is late, and while turning its heading looks that much behind the
    vehicle's (1.3 rad/s x 25 ms = 2 degrees). The offset host - autopilot is the smallest one seen over the
    last ``window_s`` of the autopilot's time, that of the least delayed message (read right after it arrived).
    A window, not the smallest ever: SITL on a loaded machine stalls and runs slower than the wall clock, and an
    offset that could not rise would date every later fix back by the stall (1.1 s seen with three SITL
    instances at a load average of 20); 5 s, not 1 s: on a loaded machine a second may hold no quick read
    (against SITL at a load average of 11, 1 s left the heading 1.4 degrees behind at 1.3 rad/s, 5 s 0.2).
    A boot clock going backwards is a reboot: start over.
    """

    def __init__(self, window_s: float = 5.0) -> None:
        self.window_s = window_s
        self._window: deque[tuple[float, float]] = deque()  # (boot, offset), offsets increasing: the front is min

    def stamp(self, boot_ms: int, read: float) -> float:
        """The host time (the ``read`` clock's) at which the autopilot's ``boot_ms`` was; never after ``read``."""
        boot, w = boot_ms / 1000.0, self._window
        offset = read - boot
        if w and boot < w[-1][0]:
            w.clear()
        while w and w[-1][1] >= offset:
            w.pop()
        w.append((boot, offset))
        while w[0][0] < boot - self.window_s:
            w.popleft()
        return boot + w[0][1]


def forward_speed(fix: Fix, yaw_ned: float) -> float:
    """The fix's ground velocity along the vehicle's heading (m/s, negative when reversing)."""
    local = yaw_ned_to_heading_enu(yaw_ned)
    return fix.ve * math.cos(local) + fix.vn * math.sin(local)


def swarm_state(datum: Datum, fix: Fix, yaw_ned: float, axle_offset: float) -> tuple[float, float, float, float]:
    """(x, y, heading, speed) of the rear axle in the swarm frame from one fix and a yaw."""
    heading = datum.heading_from_local(fix.lat, fix.lon, yaw_ned_to_heading_enu(yaw_ned))
    e, n, _ = datum.to_enu(fix.lat, fix.lon, fix.alt)
    speed = forward_speed(fix, yaw_ned)
    return e + axle_offset * math.cos(heading), n + axle_offset * math.sin(heading), heading, speed


def is_refusal(text: str) -> bool:
    """Whether a vehicle text says why it will not arm or change mode."""
    return text.startswith(_REFUSAL_PREFIXES)


def limit_warnings(limits: Limits, params: dict[str, float]) -> list[str]:
    """Where the autopilot's own parameters are below the scenario's limits (the vehicle will not do what
    the agent's model asks): WP_SPEED caps GUIDED speed, ATC_STR_RAT_MAX (deg/s) caps the turn rate."""
    out = []
    wp = params.get("WP_SPEED")
    if wp is not None and 0 < wp < limits.max_speed:
        out.append(f"the vehicle's WP_SPEED {wp:g} m/s is below the scenario's max speed {limits.max_speed:g} m/s: "
                   "it will not go faster than WP_SPEED")
    rat = params.get("ATC_STR_RAT_MAX")
    if rat is not None and 0 < math.radians(rat) < limits.max_turn_rate:
        out.append(f"the vehicle's ATC_STR_RAT_MAX {rat:g} deg/s is below the model's fastest turn "
                   f"{math.degrees(limits.max_turn_rate):.0f} deg/s (max speed, max steering): sharp turns at speed "
                   "will be wider than asked")
    return out


class ModeSupervisor:
    """Which mode the bridge wants, and whether it is in control; time is passed in.

    ``want`` is the target the core asks for (GUIDED or HOLD), or None ("hands off") once someone
    else selected a mode; selecting GUIDED hands control back. A mode the bridge itself asked for in
    the last ``OWN_REQUEST_S`` is not taken for someone else's: a HOLD requested just before fresh
    commands came back may land after the bridge wants GUIDED again.
    """

    def __init__(self) -> None:
        self.want: int | None = ar.GUIDED
        self.confirmed = False
        self.mode_at_request: int | None = None
        self.last_request = -math.inf
        self.requested: dict[int, float] = {}  # mode -> when the bridge last asked for it
        self.events: list[str] = []

    def take_control(self) -> None:
        """Start-up selected GUIDED itself: the bridge is in control."""
        self.want, self.confirmed, self.mode_at_request = ar.GUIDED, True, None

    def update(self, now: float, mode: int, target: int) -> int | None:
        """The mode to ask for now (or None); afterwards ``want`` is None when the bridge is hands off."""
        ours = now - self.requested.get(mode, -math.inf) <= OWN_REQUEST_S
        if ours and self.want is not None and mode != self.want and self.confirmed:
            # an earlier request of ours landed after we changed our mind: ask for what we want now
            self.confirmed, self.last_request = False, -math.inf
        external = self.want is not None and mode != self.want and not ours and (
            self.confirmed or (self.mode_at_request is not None and mode != self.mode_at_request))
        if external:
            self.events.append(f"mode {ar.mode_name(mode)} was selected outside the bridge: hands off "
                               "until GUIDED is selected again")
            self.want = None
        if self.want is None:
            if mode != ar.GUIDED:
                return None
            self.events.append("GUIDED selected: the bridge drives again")
            self.take_control()
        if target != self.want:
            self.want, self.confirmed, self.last_request = target, False, -math.inf
        if mode == self.want:
            self.confirmed, self.mode_at_request = True, None
            return None
        if self.confirmed or now - self.last_request < MODE_RESEND_S:
            return None
        if self.mode_at_request is None:
            self.mode_at_request = mode
        self.last_request = now
        self.requested[target] = now
        return target


# ----------------------------------------------------------------------------- the core
class BridgeCore:
    """Every decision of one bridge: :meth:`offer` each command, :meth:`step` once per tick."""

    def __init__(self, cfg: CoreConfig):
        self.cfg = cfg
        self.supervisor = ModeSupervisor()
        self.cmd: Command | None = None
        self.phi = 0.0
        self.drops: Counter[str] = Counter()
        self.refusal = ""
        self.ever_connected = False
        self.touched = False  # the bridge has commanded the vehicle: stop it on shutdown
        self.stop_reason: str | None = None  # why the vehicle is being stopped; None: driving allowed
        self.brake_since: float | None = None
        self.braked = False  # the current stop has finished braking: HOLD
        self.shutdown_since: float | None = None
        self.operator_stopped = False  # latched by the operator's stop until a newer resume
        self._operator_order: tuple[float, int] | None = None  # (t, seq) of the newest plausible stop or resume
        self._last_drop: float | None = None  # when the last command was dropped (monotonic)
        self._last_step: float | None = None
        self._texts: dict[str, float] = {}

    # -- commands
    def offer(self, msg: dict[str, Any], arrival: float, mission_t: float | None) -> str | None:
        """Check one decoded command; returns the drop reason (counted) or None when accepted."""
        reason = self._check(msg, arrival, mission_t)
        if reason is not None:
            self.drops[reason] += 1
            self._last_drop = arrival
            return reason
        self.cmd = Command(float(msg["speed"]), float(msg["steer_rate"]), bool(msg["stop"]), float(msg["t"]),
                           int(msg["seq"]), arrival)
        return None

    def _check(self, msg: dict[str, Any], arrival: float, mission_t: float | None) -> str | None:
        lim, last, window = self.cfg.limits, self.cmd, self.cfg.cmd_window_s
        if self.operator_stopped:
            return "operator_stop"
        if mission_t is None:
            return "no_clock"
        if abs(msg["t"] - mission_t) > window:
            return "time_off_clock"
        # the order binds only within two windows of the last command taken: anything it could refuse after that
        # is off the clock anyway, and a clock that started over (a new world) is not refused for good
        if last is not None and arrival - last.arrival <= 2 * window and (msg["t"], msg["seq"]) <= (last.t, last.seq):
            return "not_newer"
        if abs(msg["speed"]) > lim.max_speed * (1 + _TOL):
            return "speed_beyond_limit"
        if abs(msg["steer_rate"]) > lim.max_steer_rate * (1 + _TOL):
            return "steer_rate_beyond_limit"
        steering = msg.get("steering")
        if steering is not None and abs(steering) > lim.max_steer * (1 + _TOL):
            return "steering_beyond_limit"
        return None

    def new_agent(self) -> None:
        """A new agent process (its liveliness token appeared): its seq starts over, its old command is void."""
        self.cmd = None

    def fresh(self, now: float) -> bool:
        return self.cmd is not None and now - self.cmd.arrival <= self.cfg.cmd_timeout_s

    def refusing(self, now: float) -> bool:
        """Commands arrive and none is taken: the vehicle does not do what its agent asks (not "tracking")."""
        recent = self._last_drop is not None and now - self._last_drop <= self.cfg.cmd_timeout_s
        return recent and not self.fresh(now)

    # -- the operator's stop
    def operator(self, msg: dict[str, Any], wall_now: float) -> str | None:
        """One decoded operator message (kind "stop", ``t`` the operator's wall clock); returns the drop reason
        (counted) or None when taken.

        A stop latches whatever its time (an operator whose clock is off must still stop the swarm); only one within
        the window and not newer than the resume taken last is refused, as a duplicate delivered late. A resume
        releases it only when it is newer by ``(t, seq)`` than the stop and within plausible.TIME_WINDOW_S of this
        host's clock, so a forged resume from the far future neither releases a stop nor outranks the operator's
        next one. Only times within that window enter the order, for the same reason."""
        order = (msg["t"], msg["seq"])
        on_time = abs(msg["t"] - wall_now) <= plausible.TIME_WINDOW_S
        newer = self._operator_order is None or order > self._operator_order
        reason = None
        if msg["stop"]:
            if on_time and not newer and not self.operator_stopped:
                reason = "stop_not_newer"
            else:
                self.operator_stopped = True
        elif not on_time:
            reason = "resume_off_clock"
        elif not newer:
            reason = "resume_not_newer"
        elif self.operator_stopped:
            self.operator_stopped, self.cmd = False, None  # a command from before the stop drives nothing
        if reason is not None:
            self.drops[reason] += 1
        elif on_time and newer:
            self._operator_order = order
        return reason

    # -- vehicle texts
    def vehicle_text(self, text: str, now: float) -> bool:
        """Note one STATUSTEXT; returns whether to log it (new, or absent for ``TEXT_REPEAT_S``)."""
        if is_refusal(text):
            self.refusal = text
        seen = self._texts.get(text)
        self._texts[text] = now
        if len(self._texts) > 64:
            self._texts = {t: at for t, at in self._texts.items() if now - at <= TEXT_REPEAT_S}
        return seen is None or now - seen > TEXT_REPEAT_S

    # -- the step
    def step(self, obs: Observation) -> Decision:
        """One tick: what to send, what to ask for, and the ready state."""
        now, cfg = obs.now, self.cfg
        dt = 0.0 if self._last_step is None else min(max(now - self._last_step, 0.0), 0.1)
        self._last_step = now
        if obs.shutdown and self.shutdown_since is None:
            self.shutdown_since = now
        self.ever_connected |= obs.heartbeat_ok
        if not obs.heartbeat_ok:
            ready = "lost" if self.ever_connected else "connecting"
            finished = obs.shutdown  # nobody answers: nothing to wait for
            return Decision((0.0, 0.0) if self.touched else None, None, ready, "autopilot heartbeat lost"
                            if self.ever_connected else "waiting for the vehicle", finished)
        if not obs.started or obs.mode is None:
            note = f"starting (last refusal: {self.refusal})" if self.refusal else "starting"
            return Decision(None, None, "arming", note, obs.shutdown)

        if not obs.armed:  # cannot move: nothing to brake, no mode to change; zero setpoints keep it harmless
            self.stop_reason, self.brake_since, self.braked = None, None, False
            request = self.supervisor.update(now, obs.mode, self.supervisor.want or ar.GUIDED)
            events, self.supervisor.events = self.supervisor.events, []
            if self.supervisor.want is None:
                return Decision(None, request, "handed_off", self._hands_off(obs.mode), obs.shutdown, events)
            return Decision((0.0, 0.0) if obs.mode == ar.GUIDED else None, request, "arming",
                            f"vehicle disarmed (last refusal: {self.refusal or 'none'})", obs.shutdown, events)
        cmd = self.cmd
        moving = (cmd is not None and self.fresh(now) and not cmd.stop and obs.agent_alive and not obs.shutdown
                  and not self.operator_stopped)
        reason = self._stop_reason(obs, moving)
        if reason is None:
            self.stop_reason, self.brake_since, self.braked = None, None, False
        elif reason != self.stop_reason:
            self.stop_reason, self.brake_since = reason, None
        stop_events = []
        if reason is not None and not self.braked:
            if obs.mode != ar.GUIDED:
                self.braked = True  # HOLD, MANUAL, ...: no GUIDED brake to apply
            else:
                if self.brake_since is None:
                    self.brake_since = now
                    if obs.speed is not None and obs.speed >= cfg.stop_speed:
                        stop_events.append(f"{reason}: braking from {obs.speed:.2f} m/s")
                slow = obs.speed is not None and obs.speed < cfg.stop_speed
                self.braked = slow or now - self.brake_since >= cfg.brake_timeout_s
                if self.braked and now > self.brake_since:
                    speed = "unknown" if obs.speed is None else f"{obs.speed:.2f} m/s"
                    stop_events.append(f"{reason}: HOLD after {now - self.brake_since:.1f} s of braking "
                                       f"(speed {speed})")
        target = ar.HOLD if self.braked else ar.GUIDED
        request = self.supervisor.update(now, obs.mode, target)
        events, self.supervisor.events = stop_events + self.supervisor.events, []
        if request is not None:
            self.touched = True
        want = self.supervisor.want
        setpoint: tuple[float, float] | None = None
        if want is None:
            ready, note = "handed_off", self._hands_off(obs.mode)
        elif obs.mode == ar.GUIDED and moving and cmd is not None:
            self.phi = integrate_steering(self.phi, cmd.steer_rate, dt, cfg.limits.max_steer,
                                          cfg.limits.max_steer_rate)
            # the turn rate of a car whose wheels are at phi is v tan(phi) / L at the speed it really goes: asked
            # at the commanded speed, a vehicle still short of it turns more sharply than the agent's model
            v = cmd.speed if obs.forward_speed is None else obs.forward_speed
            setpoint = (cmd.speed, turn_rate(v, self.phi, cfg.limits.wheelbase))
            ready, note = "driving", "driving"
        elif obs.mode == ar.GUIDED:
            setpoint = (0.0, 0.0)
            ready = "ready"
            note = f"{reason}: braking" if not self.braked else f"{reason}: selecting HOLD"
        else:
            ready = "ready"
            holding = reason is not None and obs.mode == ar.HOLD
            note = f"{reason}: HOLD" if holding else f"selecting {ar.mode_name(target)}"
        if setpoint is not None:
            self.touched = True
        if ready == "ready" and self.refusing(now):
            ready = "refusing"
        finished = False
        if self.shutdown_since is not None:
            finished = (not self.touched or want is None or obs.mode == ar.HOLD
                        or now - self.shutdown_since >= cfg.exit_bound_s)
        return Decision(setpoint, request, ready, note, finished, events)

    @staticmethod
    def _hands_off(mode: int) -> str:
        return f"hands off: {ar.mode_name(mode)} selected outside the bridge"

    def _stop_reason(self, obs: Observation, moving: bool) -> str | None:
        if moving:
            return None
        if obs.shutdown:
            return "shutting down"
        if self.operator_stopped:
            return OPERATOR_STOP
        if not obs.agent_alive:
            return "agent lost"
        if self.cmd is None:
            return "no command yet"
        if not self.fresh(obs.now):
            return "stale command"
        return "stopped by the agent"
