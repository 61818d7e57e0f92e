"""What ArduPilot Rover 4.x says and expects on MAVLink: the constants the bridge and the emulator share.

Read from ArduPilot's source, ArduRover V4.7.0-dev (Rover/version.h), master of July 2025; paths are
relative to the ardupilot repository:

- Mode numbers: ``enum class Number`` in Rover/mode.h.
- HEARTBEAT: type from ``GCS_Rover::frame_type()`` (GROUND_ROVER, or SURFACE_BOAT for boats),
  base_mode from ``GCS_MAVLINK_Rover::base_mode()`` (SAFETY_ARMED only once not INITIALISING),
  custom_mode = the mode number, system_status from ``vehicle_system_status()`` (CALIBRATING while
  INITIALISING, STANDBY in HOLD, else ACTIVE), all in Rover/GCS_MAVLink_Rover.cpp.
- SET_POSITION_TARGET_* type-mask groups: Rover/defines.h. ``pos_ignore = mask & ((1<<0)|(1<<1))``
  is C's int-to-bool, so *either* bit counts; likewise for velocity and acceleration.
"""

from __future__ import annotations

from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

# Rover/mode.h, enum class Mode::Number
ROVER_MODES: dict[int, str] = {
    0: "MANUAL", 1: "ACRO", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW", 7: "SIMPLE",
    8: "DOCK", 9: "CIRCLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL", 15: "GUIDED", 16: "INITIALISING",
}
MODE_NUMBERS: dict[str, int] = {name: num for num, name in ROVER_MODES.items()}
MANUAL, HOLD, GUIDED, INITIALISING = 0, 4, 15, 16

# Rover/defines.h: the bit groups GCS_MAVLink_Rover.cpp tests with C's int-to-bool conversion
POS_IGNORE = (1 << 0) | (1 << 1)
VEL_IGNORE = (1 << 3) | (1 << 4)
ACC_IGNORE = (1 << 6) | (1 << 7)
YAW_IGNORE = 1 << 10
YAW_RATE_IGNORE = 1 << 11
ATT_YAW_RATE_IGNORE = 1 << 2
ATT_THROTTLE_IGNORE = 1 << 6

# SET_POSITION_TARGET_LOCAL_NED type masks (docs/bridge.md): all ignore x, y, z and the three accelerations
MASK_VELOCITY = 0x0DC7  # speed |(vx, vy)|, heading atan2(vy, vx)
MASK_VELOCITY_YAW_RATE = 0x05C7  # speed sign(vx) |(vx, vy)|, turn rate yaw_rate
MASK_VELOCITY_YAW = 0x09C7  # speed sign(vx) |(vx, vy)|, heading yaw

# frames GCS_MAVLINK_Rover::handle_set_position_target_local_ned accepts
LOCAL_FRAMES = (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_OFFSET_NED,
                mavlink2.MAV_FRAME_BODY_NED, mavlink2.MAV_FRAME_BODY_OFFSET_NED)
BODY_FRAMES = (mavlink2.MAV_FRAME_BODY_NED, mavlink2.MAV_FRAME_BODY_OFFSET_NED)

# Rover/mode_guided.cpp: velocity, turn-rate and attitude targets time out after a fixed 3 s
GUIDED_TARGET_TIMEOUT_S = 3.0
GUIDED_TIMEOUT_TEXT = "target not received last 3secs, stopping"

# libraries/GCS_MAVLink/GCS_Common.cpp: magic param2 of MAV_CMD_COMPONENT_ARM_DISARM that skips checks
FORCE_ARM_MAGIC = 2989.0
FORCE_ARM_DISARM_MAGIC = 21196.0

# SETUP_SIGNING: libraries/GCS_MAVLink/GCS_Signing.cpp; timestamps count 10 us since 2015-01-01
SIGNING_EPOCH_UNIX_S = 1420070400


def mode_name(number: int) -> str:
    """A Rover mode number as ArduPilot names it, or MODE<n> for one Rover does not have."""
    return ROVER_MODES.get(number, f"MODE{number}")


def signing_timestamp(unix_time_s: float) -> int:
    """A MAVLink 2 signing timestamp (10 us units since 2015-01-01) for a Unix time."""
    return max(0, int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 100_000))


def read_key_file(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file of 32 raw bytes or 64 hex digits (whitespace ignored)."""
    data = Path(path).read_bytes()
    if len(data) == 32:
        return data
    text = b"".join(data.split())
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"signing key file {path} must hold 32 raw bytes or 64 hex digits, it holds {len(data)} bytes")
