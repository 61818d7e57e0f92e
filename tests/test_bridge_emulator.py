"""The Rover emulator obeys the ArduPilot rules the bridge relies on (see tools/rover_emulator.py for
the source each rule comes from), checked with a raw pymavlink client over loopback TCP and UDP."""

from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarmshape.bridge import ardurover as ar
from swarmshape.tools.rover_emulator import RoverConfig, RoverEmulator, parse_endpoint

M = mavlink2
FAST = {"init_s": 0.3, "ekf_ready_s": 0.8}


class Client:
    """A ground station on one emulator link: sends with pymavlink, collects everything it receives."""

    def __init__(self, port: int, udp: bool = False, key: bytes | None = None, src: int = 255):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if udp else socket.SOCK_STREAM)
        self.sock.connect(("127.0.0.1", port))
        self.sock.settimeout(0.02)
        self.mav = M.MAVLink(self, srcSystem=src, srcComponent=190)
        self.mav.robust_parsing = True
        if key is not None:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.link_id = key, True, 3
            s.timestamp = ar.signing_timestamp(time.time())
        self.received: list[Any] = []
        self.mark = 0  # answers are looked for from the last message sent on

    def write(self, buf: bytes) -> None:
        self.sock.send(buf)

    def send(self, msg: Any) -> None:
        self.mark = len(self.received)
        self.mav.send(msg)

    def command(self, command: int, *params: float) -> None:
        p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
        self.send(M.MAVLink_command_long_message(1, 1, command, 0, *p))

    def _read(self) -> list[Any]:
        try:
            data = self.sock.recv(65536)
        except (TimeoutError, BlockingIOError):
            return []
        msgs = [m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        self.received.extend(msgs)
        return msgs

    def wait(self, mtype: str, cond: Callable[[Any], bool] = lambda m: True, timeout: float = 3.0) -> Any:
        """The first matching message received since the last send."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.received[self.mark:]:
                if m.get_type() == mtype and cond(m):
                    return m
            self._read()
        raise AssertionError(f"no {mtype} matching the condition within {timeout} s")

    def collect(self, duration: float) -> list[Any]:
        """Everything received over ``duration`` seconds (to measure rates)."""
        end, out = time.monotonic() + duration, []
        while time.monotonic() < end:
            out.extend(self._read())
        return out

    def ack(self, command: int) -> int:
        return int(self.wait("COMMAND_ACK", lambda m: m.command == command).result)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def emulator() -> Iterator[Callable[..., RoverEmulator]]:
    started: list[RoverEmulator] = []

    def make(listen: list[str] | None = None, **kw: Any) -> RoverEmulator:
        emu = RoverEmulator(RoverConfig(**{**FAST, **kw}), listen or ["tcp:127.0.0.1:0"]).start()
        started.append(emu)
        return emu

    yield make
    for emu in started:
        emu.stop()


def wait_until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def velocity_target(frame: int, mask: int, vx: float, vy: float = 0.0, yaw: float = 0.0, rate: float = 0.0) -> Any:
    return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, 0, 0, 0, vx, vy, 0, 0, 0, 0, yaw,
                                                           rate)


def guided_and_armed(emu: RoverEmulator, c: Client) -> None:
    wait_until(lambda: emu.ekf_origin is not None, 3, "EKF origin")
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ar.GUIDED)
    assert c.ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_ACCEPTED
    c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED


def test_boot_mode_changes_and_arming_checks(emulator: Any) -> None:
    # boot phases long enough that the requests below all land in INITIALISING, even on a loaded machine
    emu = emulator(init_s=3.0, ekf_ready_s=4.5)
    c = Client(emu.ports[0])
    hb = c.wait("HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.custom_mode, hb.system_status) == (
        M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA, ar.INITIALISING, M.MAV_STATE_CALIBRATING)
    # a mode change while INITIALISING is acknowledged but lost; arming is refused with the reason
    c.send(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ar.GUIDED))
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ar.GUIDED)
    assert c.ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_ACCEPTED
    c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_FAILED
    c.wait("STATUSTEXT", lambda m: m.text == "PreArm: System not initialised")
    hb = c.wait("HEARTBEAT", lambda m: m.custom_mode != ar.INITIALISING, timeout=6.0)
    assert hb.custom_mode == ar.MANUAL, "INITIAL_MODE wins over the request sent during boot"
    # before the EKF has an origin: no arming, no LOCAL_POSITION_NED
    c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_FAILED
    c.wait("STATUSTEXT", lambda m: m.text == "PreArm: AHRS: not using configured AHRS type")
    assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in c.received)
    c.send(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 2))  # Rover has no mode 2
    c.wait("STATUSTEXT", lambda m: m.text == "No such mode 2")
    c.send(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ar.GUIDED))
    c.wait("HEARTBEAT", lambda m: m.custom_mode == ar.GUIDED)
    c.wait("STATUSTEXT", lambda m: m.text == "EKF3 IMU0 origin set", timeout=6.0)
    c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    c.wait("HEARTBEAT", lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    c.wait("LOCAL_POSITION_NED")
    c.close()


def test_message_intervals_are_acknowledged_and_honoured(emulator: Any) -> None:
    emu = emulator()
    c = Client(emu.ports[0])
    c.wait("HEARTBEAT", lambda m: m.custom_mode != ar.INITIALISING)
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50_000)
    assert c.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL) == M.MAV_RESULT_ACCEPTED
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 200_000)
    assert c.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL) == M.MAV_RESULT_ACCEPTED
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert c.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL) == M.MAV_RESULT_ACCEPTED
    got = [m.get_type() for m in c.collect(1.0)]
    assert 17 <= got.count("GLOBAL_POSITION_INT") <= 22 and 4 <= got.count("HEARTBEAT") <= 6
    assert got.count("ATTITUDE") == 0
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5_000)  # 200 Hz > 0.8 x 50
    assert c.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL) == M.MAV_RESULT_DENIED
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIL_STATE, 100_000)
    assert c.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL) == M.MAV_RESULT_DENIED
    c.command(12345, 1)
    assert c.ack(12345) == M.MAV_RESULT_UNSUPPORTED
    c.close()


def test_guided_setpoint_rules(emulator: Any) -> None:
    emu = emulator(heading_deg=70.0, accel_max=4.0, speed_max=2.0)
    c = Client(emu.ports[0])
    # ignored outside GUIDED
    wait_until(lambda: emu.truth().mode == "MANUAL", 2, "boot")
    c.send(velocity_target(M.MAV_FRAME_BODY_NED, ar.MASK_VELOCITY_YAW_RATE, 1.0))
    guided_and_armed(emu, c)
    assert emu.counters["setpoints"] == 0
    # without the acceleration-ignore bits: refused with a STATUSTEXT
    c.send(velocity_target(M.MAV_FRAME_BODY_NED, ar.MASK_VELOCITY_YAW_RATE & ~ar.ACC_IGNORE, 1.0))
    first = c.wait("STATUSTEXT", lambda m: m.text == "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IG")
    c.wait("STATUSTEXT", lambda m: m.id == first.id and m.chunk_seq == 1 and m.text == "NORE in mask")
    # an unsupported frame is ignored silently
    c.send(velocity_target(M.MAV_FRAME_GLOBAL, ar.MASK_VELOCITY_YAW_RATE, 1.0))

    def drive(msg: Any, until: Callable[[], bool], what: str) -> None:
        end = time.monotonic() + 4
        while not until():
            assert time.monotonic() < end, what
            c.send(msg)
            c.collect(0.05)

    # velocity only, LOCAL_NED: heading atan2(vy, vx) = east
    drive(velocity_target(M.MAV_FRAME_LOCAL_NED, ar.MASK_VELOCITY, 0.0, 1.0),
          lambda: abs(emu.truth().heading) < 0.05 and emu.truth().speed > 0.9, "heading east at 1 m/s")
    # velocity + yaw: holds yaw = 180 degrees (south); the speed is |(vx, vy)| capped at WP_SPEED (2 here)
    drive(velocity_target(M.MAV_FRAME_LOCAL_NED, ar.MASK_VELOCITY_YAW, 9.0, 0.0, yaw=math.pi),
          lambda: abs(emu.truth().heading + math.pi / 2) < 0.05 and emu.truth().speed > 1.98, "south at 2 m/s")
    assert emu.truth().speed <= 2.0 + 1e-6
    # velocity + yaw rate with vx < 0: reverses and turns
    drive(velocity_target(M.MAV_FRAME_BODY_NED, ar.MASK_VELOCITY_YAW_RATE, -1.0, rate=0.3),
          lambda: emu.truth().speed < -0.9 and emu.truth().yaw_rate < -0.25, "reversing, turning clockwise")
    # the fixed 3 s target timeout stops the vehicle and says so
    t0 = time.monotonic()
    c.wait("STATUSTEXT", lambda m: m.text == ar.GUIDED_TIMEOUT_TEXT, timeout=4)
    assert time.monotonic() - t0 > 2.8
    wait_until(lambda: abs(emu.truth().speed) <= 0.1, 2, "braked to ATC_STOP_SPEED")
    assert emu.truth().mode == "GUIDED" and emu.truth().armed, "stays armed in GUIDED"
    # SET_ATTITUDE_TARGET: thrust x WP_SPEED, throttle-ignore bit refused
    q = [1.0, 0.0, 0.0, 0.0]
    before = abs(emu.truth().speed)
    c.send(M.MAVLink_set_attitude_target_message(0, 1, 1, 131 | ar.ATT_THROTTLE_IGNORE, q, 0, 0, 0.0, 0.5))
    c.collect(0.2)
    assert abs(emu.truth().speed) <= before
    drive(M.MAVLink_set_attitude_target_message(0, 1, 1, 131, q, 0, 0, 0.0, 0.2),
          lambda: abs(emu.truth().speed - 0.4) < 0.01, "thrust 0.2 of WP_SPEED 2")
    c.close()


def run_at(c: Client, emu: RoverEmulator, speed: float) -> None:
    end = time.monotonic() + 5
    while abs(emu.truth().speed - speed) > 0.01:
        assert time.monotonic() < end, f"not at {speed} m/s"
        c.send(velocity_target(M.MAV_FRAME_BODY_NED, ar.MASK_VELOCITY_YAW_RATE, speed))
        c.collect(0.05)


def test_hold_coasts_and_guided_brakes(emulator: Any) -> None:
    """ModeHold::update zeroes the throttle: SITL's rover coasts with a 2 s time constant (SIM_Rover: max_accel
    10 m/s^2, max_speed 20 m/s), 2 m from 1 m/s. A zero-speed GUIDED target brakes at ATC_ACCEL_MAX down to
    ATC_STOP_SPEED and lets go there (AR_AttitudeControl::get_throttle_out_stop)."""
    emu = emulator(accel_max=1.0)
    c = Client(emu.ports[0])
    guided_and_armed(emu, c)
    run_at(c, emu, 1.0)
    t0 = time.monotonic()
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ar.HOLD)
    assert c.ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_ACCEPTED
    wait_until(lambda: time.monotonic() - t0 >= 1.0, 2, "1 s in HOLD")
    v = emu.truth().speed
    assert v == pytest.approx(math.exp(-(time.monotonic() - t0) / 2.0), abs=0.06), "exponential coast"
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ar.GUIDED)
    assert c.ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_ACCEPTED
    run_at(c, emu, 1.0)
    t0 = time.monotonic()
    c.send(velocity_target(M.MAV_FRAME_BODY_NED, ar.MASK_VELOCITY_YAW_RATE, 0.0))
    wait_until(lambda: emu.truth().speed <= 0.1, 2, "braked")
    took = time.monotonic() - t0
    assert 0.8 < took < 1.3, f"braked from 1 m/s at 1 m/s^2 in {took:.2f} s"
    assert emu.truth().mode == "GUIDED"
    c.close()


def test_limit_parameters_are_answered(emulator: Any) -> None:
    emu = emulator(speed_max=1.5, turn_rate_max_deg=60.0)
    c = Client(emu.ports[0])
    c.wait("HEARTBEAT")
    for name, value in (("WP_SPEED", 1.5), ("ATC_STR_RAT_MAX", 60.0)):
        c.send(M.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        got = c.wait("PARAM_VALUE", lambda m, n=name: m.param_id == n)
        assert got.param_value == pytest.approx(value)
    c.close()


def test_signing_per_link(emulator: Any) -> None:
    key = os.urandom(32)
    emu = emulator(listen=["tcp:127.0.0.1:0", "tcp:127.0.0.1:0"])
    serial0, serial1 = Client(emu.ports[0]), Client(emu.ports[1])
    serial0.wait("HEARTBEAT", lambda m: m.custom_mode == ar.MANUAL)
    serial0.send(M.MAVLink_setup_signing_message(1, 1, list(key), ar.signing_timestamp(time.time())))
    serial0.mav.signing.secret_key = key  # to verify what the vehicle signs (pymavlink marks only verified frames)
    serial0.mav.signing.allow_unsigned_callback = lambda _mav, _msgid: True
    assert serial0.wait("HEARTBEAT", lambda m: m.get_signed()) is not None, "signs what it sends"
    # SERIAL0 still takes unsigned commands; SERIAL1 ignores them and takes correctly signed ones
    serial0.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 500_000)
    assert serial0.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL) == M.MAV_RESULT_ACCEPTED
    serial1.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ar.HOLD)
    wait_until(lambda: emu.counters["rejected_signature"] == 1, 2, "unsigned command rejected on SERIAL1")
    serial1.close()
    signed = Client(emu.ports[1], key=key)
    signed.mav.signing.allow_unsigned_callback = lambda _mav, _msgid: True  # to see it stop signing
    signed.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ar.HOLD)
    assert signed.ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_ACCEPTED
    # no new key while armed; an all-zero key and timestamp turn signing off
    wait_until(lambda: emu.ekf_origin is not None, 2, "EKF origin")
    signed.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert signed.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    signed.send(M.MAVLink_setup_signing_message(1, 1, [0] * 32, 0))
    signed.wait("STATUSTEXT", lambda m: m.text == "ERROR: Won't setup signing when armed")
    signed.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert signed.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
    signed.send(M.MAVLink_setup_signing_message(1, 1, [0] * 32, 0))
    signed.wait("HEARTBEAT", lambda m: not m.get_signed())
    serial0.close()
    signed.close()


def test_garbage_reconnects_and_udp(emulator: Any) -> None:
    emu = emulator(listen=["tcp:127.0.0.1:0", "udp:127.0.0.1:0"])
    c = Client(emu.ports[0])
    c.wait("HEARTBEAT")
    frame = bytearray(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, ar.HOLD, 0, 0, 0, 0, 0)
                      .pack(M.MAVLink(None, 255, 190)))
    frame[-1] ^= 0xFF  # bad CRC
    nan_interval = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float("nan"),
                                                  float("nan"), 0, 0, 0, 0, 0).pack(M.MAVLink(None, 255, 190))
    noise = bytes(i % 250 for i in range(2000))  # no frame markers (0xFD, 0xFE) in it
    c.write(noise + bytes(frame) + nan_interval + bytes([0xFD, 255, 0, 0, 0]) + noise[:300])
    wait_until(lambda: emu.counters["bad_packets"] >= 2 and emu.counters["bad_fields"] == 1, 2, "garbage counted")
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 100_000)
    assert c.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL) == M.MAV_RESULT_ACCEPTED, "still answering"
    c.close()
    again = Client(emu.ports[0])  # like SITL, the TCP port takes the next client
    again.wait("HEARTBEAT")
    again.close()
    udp = Client(emu.ports[1], udp=True)
    udp.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    udp.wait("HEARTBEAT", lambda m: m.type == M.MAV_TYPE_GROUND_ROVER)
    udp.close()


def test_configuration_errors() -> None:
    with pytest.raises(ValueError, match="must look like tcp:127.0.0.1:5760"):
        parse_endpoint("serial:/dev/ttyS0")
    with pytest.raises(ValueError, match="latitude 91"):
        RoverConfig(lat=91.0)
    with pytest.raises(ValueError, match="model"):
        RoverConfig(model="tank")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        with pytest.raises(OSError, match="cannot listen on"):
            RoverEmulator(RoverConfig(), [f"tcp:127.0.0.1:{s.getsockname()[1]}"])
