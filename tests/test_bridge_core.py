"""The bridge's pure parts: geodesy and frame conventions, the steering model, the mode supervisor,
connection strings and key files. No sockets, no clocks."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from swarmshape.bridge import ardurover as ar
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
from swarmshape.bridge.mavlink_bridge import (
    Fix,
    ModeSupervisor,
    check_connection,
    integrate_steering,
    swarm_state,
    turn_rate,
)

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


def test_mode_supervisor_stale_stop_hold_and_resume() -> None:
    s = ModeSupervisor(hold_after_s=1.0)
    assert s.update(0.0, ar.MANUAL, fresh=True) == ("none", ar.GUIDED)
    assert s.update(0.5, ar.MANUAL, fresh=True) == ("none", None), "resend only after 1 s"
    assert s.update(1.0, ar.MANUAL, fresh=True) == ("none", ar.GUIDED)
    assert s.update(1.2, ar.GUIDED, fresh=True) == ("cmd", None)
    assert s.update(2.0, ar.GUIDED, fresh=False) == ("zero", None), "stale: stop first"
    assert s.update(2.9, ar.GUIDED, fresh=False) == ("zero", None)
    assert s.update(3.0, ar.GUIDED, fresh=False) == ("zero", ar.HOLD), "then HOLD"
    assert s.update(3.2, ar.HOLD, fresh=False) == ("none", None)
    assert s.update(4.0, ar.HOLD, fresh=True) == ("none", ar.GUIDED), "fresh again: GUIDED"
    assert s.update(4.3, ar.GUIDED, fresh=True) == ("cmd", None)
    assert not s.events


def test_mode_supervisor_hands_off_to_a_pilot_and_back() -> None:
    s = ModeSupervisor(hold_after_s=1.0)
    s.update(0.0, ar.MANUAL, fresh=True)
    assert s.update(0.3, ar.GUIDED, fresh=True) == ("cmd", None)
    assert s.update(1.0, ar.MANUAL, fresh=True) == ("none", None), "an RC pilot took over"
    assert s.want is None and "outside the bridge" in s.events[-1]
    assert s.update(5.0, ar.MANUAL, fresh=True) == ("none", None), "and is not fought"
    assert s.update(6.0, ar.GUIDED, fresh=True) == ("cmd", None), "GUIDED selected again: drive"
    # a change while our own request is pending also counts as someone else's
    s = ModeSupervisor(hold_after_s=1.0)
    s.update(0.0, ar.MANUAL, fresh=True)
    assert s.update(0.5, ar.HOLD, fresh=True) == ("none", None) and s.want is None


def test_mode_supervisor_own_late_hold_is_not_a_pilot() -> None:
    """The bridge asks for HOLD after stale commands; fresh ones come back before the vehicle has switched,
    and the HOLD lands after the bridge wants GUIDED again. That HOLD is the bridge's own (seen in a mixed run
    on a loaded machine, where it made the bridge hand off and the rover never moved)."""
    s = ModeSupervisor(hold_after_s=1.0)
    assert s.update(0.0, ar.GUIDED, fresh=True) == ("cmd", None)
    assert s.update(1.0, ar.GUIDED, fresh=False) == ("zero", None)
    assert s.update(2.0, ar.GUIDED, fresh=False) == ("zero", ar.HOLD)
    assert s.update(2.1, ar.GUIDED, fresh=True) == ("cmd", None), "fresh again before HOLD landed"
    assert s.update(2.2, ar.HOLD, fresh=True) == ("none", ar.GUIDED), "our HOLD lands late: GUIDED again"
    assert s.want == ar.GUIDED and not s.events, "not taken for a pilot"
    assert s.update(2.4, ar.GUIDED, fresh=True) == ("cmd", None)
    assert s.update(5.0, ar.HOLD, fresh=True) == ("none", None) and s.want is None, "a later HOLD is a pilot's"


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
