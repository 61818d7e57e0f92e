"""The bridge's pure parts: geodesy and frame conventions, the steering model, the mode supervisor, the
core's step (stops that brake, the ready state, command checks), connection strings and key files. No
sockets, no clocks: time is an argument."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from swarmshape.bridge import ardurover as ar
from swarmshape.bridge.core import (
    DROP_FIXES,
    BootClock,
    BridgeCore,
    CoreConfig,
    Fix,
    Limits,
    ModeSupervisor,
    Observation,
    integrate_steering,
    limit_warnings,
    swarm_state,
    turn_rate,
)
from swarmshape.bridge.geodesy import (
    Datum,
    ecef_to_geodetic,
    enu_to_ned,
    geodetic_to_ecef,
    heading_enu_to_yaw_ned,
    ned_to_enu,
    wrap_pi,
    yaw_ned_to_heading_enu,
    yaw_rate_ned_to_enu,
)
from swarmshape.bridge.link import check_connection

CMAC = Datum(-35.363261, 149.165230, 584.0)


def test_ecef_known_values_and_round_trip() -> None:
    x, y, z = geodetic_to_ecef(0.0, 0.0, 0.0)
    assert (x, y, z) == pytest.approx((6378137.0, 0.0, 0.0), abs=1e-9)
    assert geodetic_to_ecef(90.0, 0.0, 0.0)[2] == pytest.approx(6356752.314245, abs=1e-6)  # WGS84 b
    for lat, lon, alt in [(-35.36, 149.17, 584.0), (89.9999, -120.0, 10.0), (0.0, 180.0, -50.0), (52.5, 13.4, 1e4)]:
        back = ecef_to_geodetic(*geodetic_to_ecef(lat, lon, alt))
        assert back[0] == pytest.approx(lat, abs=1e-11) and back[2] == pytest.approx(alt, abs=1e-6)
        assert wrap_pi(math.radians(back[1] - lon)) == pytest.approx(0.0, abs=1e-12)


def test_datum_enu_round_trip_and_scale() -> None:
    for e, n in [(0.0, 0.0), (3.0, -4.0), (1000.0, 2000.0), (50_000.0, -30_000.0)]:
        lat, lon, alt = CMAC.to_geodetic(e, n, 0.0)
        e2, n2, u2 = CMAC.to_enu(lat, lon, alt)
        assert math.hypot(e2 - e, n2 - n) < 1e-3 and abs(u2) < 1e-3, "sub-millimetre round trip at 50 km"
    equator = Datum(0.0, 0.0, 0.0)
    assert equator.to_enu(0.0, 0.001, 0.0)[0] == pytest.approx(111.319491, abs=1e-5)  # a * pi / 180 / 1000
    assert equator.to_enu(0.001, 0.0, 0.0)[1] == pytest.approx(110.574, abs=1e-3)  # meridian arc at 0 deg
    lat, lon, _ = CMAC.to_geodetic(1000.0, 0.0, 0.0)  # 1 km east: the tangent plane is below the ground
    assert CMAC.to_enu(lat, lon, CMAC.alt)[2] == pytest.approx(-1000.0**2 / (2 * 6.36e6), rel=0.01)


def test_datum_parse_and_validation() -> None:
    assert Datum.parse("-35.5, 149.25") == Datum(-35.5, 149.25, 0.0)
    assert Datum.parse("1,2,3").alt == 3.0
    for bad, msg in [("1", "LAT,LON"), ("a,b", "must be numbers"), ("91,0", "latitude"), ("0,181", "longitude"),
                     ("nan,0", "finite")]:
        with pytest.raises(ValueError, match=msg):
            Datum.parse(bad)


def test_heading_conventions() -> None:
    # MAVLink yaw: from north, clockwise; swarm heading: from east, counter-clockwise
    assert yaw_ned_to_heading_enu(0.0) == pytest.approx(math.pi / 2)  # facing north
    assert yaw_ned_to_heading_enu(math.pi / 2) == pytest.approx(0.0)  # facing east
    assert yaw_ned_to_heading_enu(math.pi) == pytest.approx(-math.pi / 2)  # facing south
    for h in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert heading_enu_to_yaw_ned(yaw_ned_to_heading_enu(h)) == pytest.approx(h)
    assert yaw_rate_ned_to_enu(0.2) == -0.2  # turning right is clockwise
    assert ned_to_enu(1.0, 2.0, 3.0) == (2.0, 1.0, -3.0) and enu_to_ned(2.0, 1.0, -3.0) == (1.0, 2.0, 3.0)


def test_meridian_convergence() -> None:
    lat, lon, _ = CMAC.to_geodetic(1000.0, 0.0, 0.0)
    local_north = CMAC.heading_from_local(lat, lon, math.pi / 2)
    expected = math.radians((lon - CMAC.lon) * math.sin(math.radians(lat)))  # about 0.0064 deg here
    assert local_north - math.pi / 2 == pytest.approx(expected, rel=1e-3)
    for h in (-2.0, 0.3, 3.0):  # the two tangent planes are tilted by d/R: inverse up to (d/R)^2
        assert CMAC.heading_to_local(lat, lon, CMAC.heading_from_local(lat, lon, h)) == pytest.approx(h, abs=1e-7)


def test_steering_integration_is_limited() -> None:
    max_steer, max_rate = math.radians(35), math.radians(90)
    assert integrate_steering(0.0, 0.5, 0.1, max_steer, max_rate) == pytest.approx(0.05)
    assert integrate_steering(0.0, 100.0, 0.1, max_steer, max_rate) == pytest.approx(max_rate * 0.1)
    assert integrate_steering(0.6, 1.0, 1.0, max_steer, max_rate) == pytest.approx(max_steer)
    assert integrate_steering(-0.6, -1.0, 1.0, max_steer, max_rate) == pytest.approx(-max_steer)
    phi = 0.0
    for _ in range(1000):
        phi = integrate_steering(phi, 10.0, 0.05, math.radians(89.9), 10.0)
    assert abs(phi) < math.pi / 2 and math.isfinite(turn_rate(1.0, phi, 0.5))
    assert turn_rate(2.0, math.atan(0.25), 0.5) == pytest.approx(1.0)
    assert turn_rate(-1.0, 0.3, 0.63) < 0, "reversing with left steer turns clockwise"


def test_swarm_state_axle_offset_and_speed() -> None:
    lat, lon, alt = CMAC.to_geodetic(10.0, 20.0, 0.0)
    fix = Fix(lat, lon, alt, vn=0.0, ve=-1.5, hdg=None, t=0.0, wall=0.0)
    x, y, heading, speed = swarm_state(CMAC, fix, yaw_ned=-math.pi / 2, axle_offset=-0.3)  # facing west
    assert heading == pytest.approx(math.pi, abs=1e-5) or heading == pytest.approx(-math.pi, abs=1e-5)
    assert x == pytest.approx(10.3, abs=1e-3) and y == pytest.approx(20.0, abs=1e-3), "axle 0.3 m behind, east"
    assert speed == pytest.approx(1.5, abs=1e-6)


def test_boot_clock_stamps_fixes_when_made_not_when_read() -> None:
    # messages made every 50 ms, read at 20 Hz ticks that lag them by 0..45 ms (as the shell polls the link):
    # the stamp is the make time on the host clock (offset 100 s), as good as the least delayed message
    clock, host_offset = BootClock(window_s=1.0), 100.0
    lags = [0.030, 0.010, 0.045, 0.0, 0.020, 0.035, 0.005, 0.040]
    late = [clock.stamp(k * 50, host_offset + k * 0.05 + lags[k % 8]) - (host_offset + k * 0.05) for k in range(80)]
    assert all(abs(x) < 1e-9 for x in late[3:]), "once an undelayed message is in the window, every stamp is exact"
    assert all(-1e-9 <= x <= lags[k % 8] + 1e-9 for k, x in enumerate(late)), "never after the read"
    # SITL on a loaded machine: its clock runs 10 % slow; fresh fixes must not be dated back until they look stale
    slow = BootClock(window_s=1.0)
    for k in range(400):
        t = 5.0 + k * 0.05
        made = slow.stamp(int(round(k * 50 * 0.9)), t + 0.02 * (k % 3))
        assert t - 0.12 <= made <= t + 1e-3, "a slow clock: at most its drift over the window (1.1 s x 10 %)"
    assert slow.stamp(100, 500.0) == pytest.approx(500.0), "boot clock went backwards: a reboot"


def test_mode_supervisor_selects_the_target_and_resends() -> None:
    s = ModeSupervisor()
    assert s.update(0.0, ar.MANUAL, ar.GUIDED) == ar.GUIDED
    assert s.update(0.5, ar.MANUAL, ar.GUIDED) is None, "resend only after 1 s"
    assert s.update(1.0, ar.MANUAL, ar.GUIDED) == ar.GUIDED
    assert s.update(1.2, ar.GUIDED, ar.GUIDED) is None and s.confirmed
    assert s.update(2.0, ar.GUIDED, ar.HOLD) == ar.HOLD, "a new target is asked for at once"
    assert s.update(2.2, ar.HOLD, ar.HOLD) is None and s.want == ar.HOLD
    assert s.update(4.0, ar.HOLD, ar.GUIDED) == ar.GUIDED
    assert s.update(4.3, ar.GUIDED, ar.GUIDED) is None and not s.events


def test_mode_supervisor_hands_off_to_a_pilot_and_back() -> None:
    s = ModeSupervisor()
    s.update(0.0, ar.MANUAL, ar.GUIDED)
    assert s.update(0.3, ar.GUIDED, ar.GUIDED) is None
    assert s.update(1.0, ar.MANUAL, ar.GUIDED) is None and s.want is None, "an RC pilot took over"
    assert "outside the bridge" in s.events[-1]
    assert s.update(5.0, ar.MANUAL, ar.GUIDED) is None and s.want is None, "and is not fought"
    assert s.update(6.0, ar.GUIDED, ar.GUIDED) is None and s.want == ar.GUIDED, "GUIDED selected again"
    s = ModeSupervisor()  # a change while our own request is pending also counts as someone else's
    s.update(0.0, ar.MANUAL, ar.GUIDED)
    assert s.update(0.5, ar.HOLD, ar.GUIDED) is None and s.want is None


def test_mode_supervisor_own_late_hold_is_not_a_pilot() -> None:
    """The bridge asks for HOLD after a stop; fresh commands come back before the vehicle has switched,
    and the HOLD lands after the bridge wants GUIDED again. That HOLD is the bridge's own (seen in a mixed run
    on a loaded machine, where it made the bridge hand off and the rover never moved)."""
    s = ModeSupervisor()
    s.take_control()
    assert s.update(2.0, ar.GUIDED, ar.HOLD) == ar.HOLD
    assert s.update(2.1, ar.GUIDED, ar.GUIDED) is None, "fresh again before HOLD landed"
    assert s.update(2.2, ar.HOLD, ar.GUIDED) == ar.GUIDED, "our HOLD lands late: GUIDED again"
    assert s.want == ar.GUIDED and not s.events, "not taken for a pilot"
    assert s.update(2.4, ar.GUIDED, ar.GUIDED) is None
    assert s.update(5.0, ar.HOLD, ar.GUIDED) is None and s.want is None, "a later HOLD is a pilot's"


# ----------------------------------------------------------------------------- the core's step
LIM = Limits(wheelbase=0.5, max_speed=2.0, max_steer=0.6, max_steer_rate=1.5)
CFG = CoreConfig(LIM, cmd_timeout_s=0.5, cmd_window_s=0.5, stop_speed=0.05, brake_timeout_s=3.0)


def cmd(seq: int, t: float, speed: float = 1.0, steer_rate: float = 0.0, stop: bool = False, **kw: float) -> dict:
    return {"seq": seq, "t": t, "speed": speed, "steer_rate": steer_rate, "stop": stop, **kw}


class Vehicle:
    """A stand-in that follows the core's requests at once and brakes at 1 m/s^2 in GUIDED (coasts otherwise)."""

    def __init__(self, core: BridgeCore, speed: float = 0.0, mode: int = ar.GUIDED):
        self.core, self.speed, self.mode = core, speed, mode
        self.log: list[tuple[float, int, float, tuple[float, float] | None]] = []

    def step(self, now: float, dt: float = 0.05, **obs: bool) -> object:
        d = self.core.step(Observation(now, True, self.mode, True, self.speed, **obs))
        if d.request is not None:
            self.mode = d.request
        if self.mode == ar.GUIDED and d.setpoint is not None:
            target = d.setpoint[0]
            self.speed += max(-dt, min(dt, target - self.speed))
        elif self.mode != ar.GUIDED:
            self.speed *= 1 - dt / 2.0  # HOLD: coast
        self.log.append((now, self.mode, self.speed, d.setpoint))
        return d


def driving_core(speed: float = 1.0) -> tuple[BridgeCore, Vehicle, float]:
    """A core driving at ``speed`` with commands up to t = 1 s (arrival = mission time here)."""
    core = BridgeCore(CFG)
    core.supervisor.take_control()
    v = Vehicle(core, speed)
    t = 0.0
    for i in range(21):
        t = i * 0.05
        assert core.offer(cmd(i + 1, t, speed), t, t) is None
        d = v.step(t)
    assert d.ready == "driving" and d.setpoint == (speed, 0.0)
    return core, v, t


def brake_then_hold(v: Vehicle, t0: float, **obs: bool) -> tuple[float, float]:
    """Step until HOLD; returns (time of the HOLD request, speed then); zero setpoints until then."""
    t = t0
    while v.mode != ar.HOLD:
        t += 0.05
        assert t - t0 < 10, "never reached HOLD"
        d = v.step(t, **obs)
        if v.mode != ar.HOLD:
            assert d.setpoint == (0.0, 0.0), "braking: zero-velocity setpoints in GUIDED"
    return t, v.log[-2][2]


@pytest.mark.parametrize("trigger", ["stale", "agent_stop", "agent_lost", "shutdown"])
def test_every_stop_brakes_in_guided_until_slow_then_holds(trigger: str) -> None:
    core, v, t = driving_core(2.0)
    obs: dict[str, bool] = {}
    if trigger == "agent_stop":
        core.offer(cmd(100, t + 0.05, 0.0, stop=True), t + 0.05, t + 0.05)
    elif trigger == "agent_lost":
        obs = {"agent_alive": False}
    elif trigger == "shutdown":
        obs = {"shutdown": True}
    if trigger == "stale":  # commands stop coming: fresh for cmd_timeout_s more, then braking
        t_hold, speed = brake_then_hold(v, t + CFG.cmd_timeout_s)
    else:
        t_hold, speed = brake_then_hold(v, t, **obs)
    assert speed < CFG.stop_speed, f"HOLD selected at {speed:.2f} m/s: it would coast"
    assert t_hold - t < 2.0 / 1.0 + CFG.cmd_timeout_s + 0.3, "braked at 1 m/s^2 from 2 m/s"
    d = v.step(t_hold + 0.05, **obs)
    assert d.ready == "ready" and d.setpoint is None
    assert d.finished == (trigger == "shutdown")


def test_a_vehicle_that_does_not_slow_down_gets_hold_after_the_brake_timeout() -> None:
    core, v, t = driving_core(1.0)
    events = []
    for i in range(200):
        now = t + 0.05 * (i + 1)
        d = core.step(Observation(now, True, ar.GUIDED, True, 1.0, shutdown=True))
        events += d.events
        if d.request == ar.HOLD:
            break
    assert now - t == pytest.approx(CFG.brake_timeout_s, abs=0.06)
    assert events == ["shutting down: braking from 1.00 m/s",
                      "shutting down: HOLD after 3.0 s of braking (speed 1.00 m/s)"], "logged once each"
    assert not d.finished, "HOLD not confirmed yet"
    later = core.step(Observation(t + 0.05 + CFG.exit_bound_s, True, ar.GUIDED, True, 1.0, shutdown=True))
    assert later.finished, "shutdown ends within the stated bound even without HOLD"


def test_fresh_commands_after_a_stop_drive_again() -> None:
    core, v, t = driving_core(1.0)
    t_hold, _ = brake_then_hold(v, t + CFG.cmd_timeout_s)
    t = t_hold + 1.0
    core.offer(cmd(500, t, 1.0), t, t)
    assert v.step(t).request == ar.GUIDED
    d = v.step(t + 0.05)
    assert d.ready == "driving" and d.setpoint == (1.0, 0.0)


def test_ready_state() -> None:
    core = BridgeCore(CFG)
    assert core.step(Observation(0.0, False, None, False, None, started=False)).ready == "connecting"
    core.vehicle_text("PreArm: AHRS: waiting for home", 0.5)
    d = core.step(Observation(1.0, True, ar.MANUAL, False, None, started=False))
    assert d.ready == "arming" and "waiting for home" in d.note
    core.supervisor.take_control()
    d = core.step(Observation(2.0, True, ar.GUIDED, True, 0.0))
    assert d.ready == "ready", "armed, in control, no command yet: ready to move, standing still"
    assert core.step(Observation(2.1, True, ar.GUIDED, False, 0.0)).ready == "arming", "disarmed: cannot move"
    assert core.refusal == "PreArm: AHRS: waiting for home"
    d = core.step(Observation(9.0, True, ar.MANUAL, True, 0.0))
    assert d.ready == "handed_off" and d.setpoint is None
    assert core.step(Observation(10.0, False, ar.MANUAL, True, None)).ready == "lost"


def test_command_checks_drop_and_count() -> None:
    core = BridgeCore(CFG)
    assert core.offer(cmd(5, 10.0), 100.0, 10.0) is None
    cases = [
        (cmd(5, 10.0), "not_newer"),  # a duplicate or replay
        (cmd(4, 10.0), "not_newer"),
        (cmd(6, 9.9), "not_newer"),  # overtaken: t orders first
        (cmd(6, 0.0), "time_off_clock"),
        (cmd(6, 10.6), "time_off_clock"),
        (cmd(6, 10.05, speed=1e9), "speed_beyond_limit"),
        (cmd(6, 10.05, speed=-2.1), "speed_beyond_limit"),
        (cmd(6, 10.05, steer_rate=1.6), "steer_rate_beyond_limit"),
        (cmd(6, 10.05, steering=0.7), "steering_beyond_limit"),
    ]
    for msg, reason in cases:
        assert core.offer(msg, 100.05, 10.05) == reason, msg
    assert core.cmd is not None and core.cmd.seq == 5 and core.cmd.speed == 1.0, "nothing was clipped in"
    assert sum(core.drops.values()) == len(cases) and core.drops["time_off_clock"] == 2
    assert core.offer(cmd(6, 10.05, speed=2.0, steer_rate=-1.5, steering=0.6), 100.05, 10.05) is None, "at the limit"
    assert core.offer(cmd(1, 10.05), 100.1, 10.1) == "not_newer", "a seq that starts over at the same t"
    core.new_agent()
    assert core.offer(cmd(1, 10.05), 100.1, 10.1) is None, "a new agent process's seq starts over"
    assert core.offer(cmd(2, 13.0), 103.0, None) == "no_clock"
    assert set(core.drops) <= set(DROP_FIXES), "every reason says what fixes it"


def test_a_forged_seq_far_ahead_refuses_the_honest_agent_for_at_most_one_window() -> None:
    """Issue 34: one command with seq 1e9 was taken, then every honest command was refused as not newer for the
    rest of the run. Now t orders first and is bounded by the command window, so the forged command outranks the
    honest ones only until their t passes its t: at most the window (0.5 s here) of an agent at 20 Hz."""
    for lead in (0.0, CFG.cmd_window_s):  # plausible values and t now, as in the issue; t at the window's edge
        core, refused = BridgeCore(CFG), []
        for i in range(60):  # 3 s of the honest agent at 20 Hz, arrival = mission time
            t = 10.0 + i * 0.05
            if i == 20:
                assert core.offer(cmd(10**9, t + lead), t, t) is None, "plausible: taken (an open swarm)"
            if core.offer(cmd(i + 1, t), t, t) is not None:
                refused.append(t)
        assert not refused or refused[-1] - refused[0] <= CFG.cmd_window_s + 1e-9, refused
        assert core.cmd is not None and core.cmd.seq == 60, "the honest agent drives again"
    assert core.offer(cmd(10**12, 10.0 + 3.0 + 60.0), 13.0, 13.0) == "time_off_clock", "far-future t: refused"


def test_commands_that_arrive_and_are_all_dropped_make_the_vehicle_refusing() -> None:
    """A bridge that drops every command of its agent (issue 34: no clock) must not pass for a ready vehicle, or
    the agent counts its robot as tracking while the rover stands."""
    core = BridgeCore(CFG)
    core.supervisor.take_control()
    for i in range(10):
        assert core.offer(cmd(i + 1, i * 0.05), i * 0.05, None) == "no_clock"
    assert core.step(Observation(0.5, True, ar.GUIDED, True, 0.0)).ready == "refusing"
    assert core.step(Observation(0.45 + CFG.cmd_timeout_s + 0.01, True, ar.GUIDED, True, 0.0)).ready == "ready", \
        "no command for a timeout: merely waiting"
    assert core.offer(cmd(11, 1.0), 1.0, 1.0) is None
    assert core.offer(cmd(10**6, 0.0), 1.0, 1.0) == "time_off_clock", "a stray command among taken ones"
    assert core.step(Observation(1.0, True, ar.GUIDED, True, 0.0)).ready == "driving"


def test_the_operators_stop_latches_until_a_newer_resume() -> None:
    core, v, t = driving_core(1.0)
    wall = 1_800_000_000.0
    assert core.operator({"t": wall, "seq": 3, "stop": True}, wall) is None
    t_hold, speed = brake_then_hold(v, t)
    assert speed < CFG.stop_speed and t_hold - t < 1.0 + 0.3, "braked, then HOLD"
    t = t_hold
    for i in range(20):  # the agent goes on commanding: nothing moves, and the status says why
        t += 0.05
        assert core.offer(cmd(100 + i, t), t, t) == "operator_stop"
        d = v.step(t)
        assert v.mode == ar.HOLD and d.setpoint is None and d.ready == "refusing" and d.note == "operator stop: HOLD"
    resume = {"t": wall + 2.0, "seq": 4, "stop": False}
    assert core.operator({**resume, "t": wall - 1.0}, wall + 2.0) == "resume_not_newer"
    assert core.operator({**resume, "t": wall + 60.0}, wall + 2.0) == "resume_off_clock", "forged far ahead"
    assert core.operator({"t": wall + 1.0, "seq": 1, "stop": True}, wall + 2.0) is None, "a stop is always taken"
    assert core.operator(resume, wall + 2.0) is None and not core.operator_stopped
    assert core.operator({"t": wall + 1.0, "seq": 1, "stop": True}, wall + 2.5) == "stop_not_newer", \
        "a stop older than the resume, on time: a duplicate delivered late"
    assert core.operator({"t": wall - 3600.0, "seq": 1, "stop": True}, wall + 2.5) is None and core.operator_stopped, \
        "a stop from a clock an hour behind still stops"
    assert core.operator({"t": wall + 3.0, "seq": 1, "stop": False}, wall + 3.0) is None
    assert set(core.drops) <= set(DROP_FIXES), "every reason says what fixes it"
    t += 0.05
    assert core.offer(cmd(200, t), t, t) is None
    assert v.step(t).request == ar.GUIDED
    assert v.step(t + 0.05).ready == "driving"


def test_steering_state_follows_accepted_commands_within_limits() -> None:
    core = BridgeCore(CFG)
    core.supervisor.take_control()
    for i in range(40):  # 2 s at the full steering rate: phi reaches the limit, not beyond
        now = i * 0.05
        core.offer(cmd(i + 1, now, 1.0, steer_rate=1.5), now, now)
        d = core.step(Observation(now, True, ar.GUIDED, True, 1.0))
    assert core.phi == pytest.approx(LIM.max_steer)
    assert d.setpoint == pytest.approx((1.0, turn_rate(1.0, LIM.max_steer, LIM.wheelbase)))


def test_the_turn_rate_follows_the_measured_speed() -> None:
    """A car with its wheels at phi turns at v tan(phi) / L at the speed it really goes: a vehicle still at
    0.5 m/s of a commanded 1 m/s is asked half the turn rate (asked at 1 m/s it would turn twice as sharply per
    metre as the agent's model), and a reversing one turns the other way."""
    core = BridgeCore(CFG)
    core.supervisor.take_control()
    core.phi = 0.3
    core.offer(cmd(1, 0.0, 1.0), 0.0, 0.0)
    rate = turn_rate(1.0, 0.3, LIM.wheelbase)
    d = core.step(Observation(0.0, True, ar.GUIDED, True, 0.5, forward_speed=0.5))
    assert d.setpoint == pytest.approx((1.0, rate / 2))
    d = core.step(Observation(0.01, True, ar.GUIDED, True, 0.2, forward_speed=-0.2))
    assert d.setpoint == pytest.approx((1.0, -rate / 5))
    d = core.step(Observation(0.02, True, ar.GUIDED, True, None))
    assert d.setpoint == pytest.approx((1.0, rate)), "no measured speed: the commanded one"


def test_vehicle_texts_are_logged_once_per_change() -> None:
    core = BridgeCore(CFG)
    logged = [core.vehicle_text(text, float(i)) for i, text in
              enumerate(["PreArm: GPS", "PreArm: GPS", "Arm: checks", "PreArm: GPS", "Arm: checks"])]
    assert logged == [True, False, True, False, False]
    assert core.vehicle_text("PreArm: GPS", 100.0), "again after a minute of silence"


def test_limit_warnings_where_the_autopilot_is_lower() -> None:
    assert limit_warnings(LIM, {"WP_SPEED": 5.0, "ATC_STR_RAT_MAX": 360.0}) == []
    warnings = limit_warnings(LIM, {"WP_SPEED": 1.5, "ATC_STR_RAT_MAX": 60.0})
    assert len(warnings) == 2 and "WP_SPEED 1.5" in warnings[0] and "ATC_STR_RAT_MAX 60" in warnings[1]
    with pytest.raises(ValueError, match="steering"):
        Limits(max_steer=1.6)


@pytest.mark.parametrize(("text", "expected"), [
    ("tcp:127.0.0.1:5760", ("tcp:127.0.0.1:5760", None)),
    ("udpin:0.0.0.0:14550", ("udpin:0.0.0.0:14550", None)),
    ("udpout:10.0.0.2:14550", ("udpout:10.0.0.2:14550", None)),
    ("/dev/ttyUSB0,57600", ("/dev/ttyUSB0", 57600)),
    ("/dev/serial/by-id/usb-CubeOrange-if00", ("/dev/serial/by-id/usb-CubeOrange-if00", None)),
])
def test_connection_strings(text: str, expected: tuple[str, int | None]) -> None:
    assert check_connection(text) == expected


@pytest.mark.parametrize("text", ["", "flight.tlog", "00000001.BIN", "tcp:host", "udp:1.2.3.4:99999", "csv:x.csv"])
def test_bad_connection_strings(text: str) -> None:
    with pytest.raises(ValueError):
        check_connection(text)


def test_key_files(tmp_path: Path) -> None:
    key = bytes(range(32))
    (tmp_path / "raw").write_bytes(key)
    (tmp_path / "hex").write_text(key.hex()[:32] + "\n" + key.hex()[32:] + "\n")
    (tmp_path / "short").write_text("abcd")
    assert ar.read_key_file(tmp_path / "raw") == key == ar.read_key_file(tmp_path / "hex")
    with pytest.raises(ValueError, match="32 raw bytes or 64 hex digits"):
        ar.read_key_file(tmp_path / "short")
    assert ar.signing_timestamp(ar.SIGNING_EPOCH_UNIX_S + 1.5) == 150_000
