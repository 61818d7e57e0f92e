"""One geodetic datum shared by the swarm, and the frame conventions around it.

The swarm works in one Cartesian east-north-up frame: the plane tangent to the WGS84 ellipsoid at the
datum (lat0, lon0, alt0). Every bridge is given the same datum, so several vehicles, each with its own
EKF origin, report positions in one frame. Conversions go exactly through Earth-centred Earth-fixed
(ECEF) coordinates, no flat-earth approximation: in double precision the round trip
geodetic -> ENU -> geodetic is good to well under a millimetre anywhere within hundreds of kilometres
of the datum (the tests check < 1 mm at 50 km). ``e, n`` are coordinates in the tangent plane;
``u`` is the height above that plane, which falls below the ellipsoid by about d^2 / (2 R), i.e.
8 cm at 1 km from the datum: harmless for ground robots, which only use ``e, n``.

Headings: the swarm's heading is measured from the frame's east axis, counter-clockwise, in radians
(ENU). MAVLink's yaw (ATTITUDE.yaw, GLOBAL_POSITION_INT.hdg) is measured from *local* north,
clockwise (NED). Away from the datum, local north differs from the frame's north by the meridian
convergence, about (lon - lon0) sin(lat): 0.01 degree 1 km east of a datum at 45 degrees latitude.
:meth:`Datum.heading_from_local` and :meth:`Datum.heading_to_local` rotate exactly through ECEF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

# WGS84 defining constants (NIMA TR8350.2)
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


def wrap_pi(angle: float) -> float:
    """An angle in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def yaw_ned_to_heading_enu(yaw: float) -> float:
    """MAVLink yaw (from north, clockwise) -> swarm heading (from east, counter-clockwise), radians."""
    return wrap_pi(math.pi / 2.0 - yaw)


def heading_enu_to_yaw_ned(heading: float) -> float:
    """Swarm heading (from east, counter-clockwise) -> MAVLink yaw (from north, clockwise), radians."""
    return wrap_pi(math.pi / 2.0 - heading)


def yaw_rate_ned_to_enu(rate: float) -> float:
    """A turn rate about the down axis (positive clockwise) as one about up (positive counter-clockwise)."""
    return -rate


def ned_to_enu(n: float, e: float, d: float) -> Vec3:
    """(north, east, down) -> (east, north, up)."""
    return (e, n, -d)


def enu_to_ned(e: float, n: float, u: float) -> Vec3:
    """(east, north, up) -> (north, east, down)."""
    return (n, e, -u)


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> Vec3:
    """WGS84 latitude, longitude (degrees) and ellipsoidal height (m) -> ECEF (m)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    N = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)
    r = (N + alt_m) * c
    return (r * math.cos(lon), r * math.sin(lon), (N * (1.0 - WGS84_E2) + alt_m) * s)


def ecef_to_geodetic(x: float, y: float, z: float) -> Vec3:
    """ECEF (m) -> WGS84 latitude, longitude (degrees), ellipsoidal height (m).

    Fixed-point iteration on latitude, which converges to 1e-13 rad in a few steps near the surface;
    the height uses the form that stays well conditioned at the poles.
    """
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - WGS84_E2))
    for _ in range(10):
        s = math.sin(lat)
        N = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)
        h = p * math.cos(lat) + z * s - WGS84_A * math.sqrt(1.0 - WGS84_E2 * s * s)
        new = math.atan2(z, p * (1.0 - WGS84_E2 * N / (N + h)))
        if abs(new - lat) < 1e-14:
            lat = new
            break
        lat = new
    s = math.sin(lat)
    h = p * math.cos(lat) + z * s - WGS84_A * math.sqrt(1.0 - WGS84_E2 * s * s)
    return (math.degrees(lat), math.degrees(lon), h)


def _enu_rotation(lat_deg: float, lon_deg: float) -> Mat3:
    """Rows are the local east, north and up unit vectors in ECEF."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return ((-so, co, 0.0), (-sl * co, -sl * so, cl), (cl * co, cl * so, sl))


def _mul(R: Mat3, v: Vec3) -> Vec3:
    return (R[0][0] * v[0] + R[0][1] * v[1] + R[0][2] * v[2],
            R[1][0] * v[0] + R[1][1] * v[1] + R[1][2] * v[2],
            R[2][0] * v[0] + R[2][1] * v[1] + R[2][2] * v[2])


def _mul_t(R: Mat3, v: Vec3) -> Vec3:
    return (R[0][0] * v[0] + R[1][0] * v[1] + R[2][0] * v[2],
            R[0][1] * v[0] + R[1][1] * v[1] + R[2][1] * v[2],
            R[0][2] * v[0] + R[1][2] * v[1] + R[2][2] * v[2])


def _check_lat_lon(lat: float, lon: float, alt: float) -> None:
    if not all(math.isfinite(v) for v in (lat, lon, alt)):
        raise ValueError(f"datum ({lat}, {lon}, {alt}) must be finite numbers")
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"latitude {lat} is outside [-90, 90] degrees")
    if not -180.0 <= lon <= 180.0:
        raise ValueError(f"longitude {lon} is outside [-180, 180] degrees")


@dataclass(frozen=True)
class Datum:
    """The swarm's origin: WGS84 latitude, longitude (degrees) and ellipsoidal/AMSL altitude (m).

    Altitude only shifts ``u``; use the same kind of altitude (MAVLink's AMSL) everywhere.
    """

    lat: float
    lon: float
    alt: float = 0.0
    _origin: Vec3 = field(init=False, repr=False, compare=False)
    _R: Mat3 = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_lat_lon(self.lat, self.lon, self.alt)
        object.__setattr__(self, "_origin", geodetic_to_ecef(self.lat, self.lon, self.alt))
        object.__setattr__(self, "_R", _enu_rotation(self.lat, self.lon))

    @classmethod
    def parse(cls, text: str) -> Datum:
        """``"LAT,LON"`` or ``"LAT,LON,ALT"`` (degrees, degrees, metres), as given on a command line."""
        parts = [p.strip() for p in str(text).split(",")]
        if len(parts) not in (2, 3):
            raise ValueError(f"datum {text!r} must be LAT,LON or LAT,LON,ALT")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"datum {text!r} must be numbers: LAT,LON[,ALT]") from None
        return cls(*values)

    def to_enu(self, lat: float, lon: float, alt: float) -> Vec3:
        """Geodetic (degrees, degrees, m) -> (east, north, up) in metres in this datum's frame."""
        x, y, z = geodetic_to_ecef(lat, lon, alt)
        o = self._origin
        return _mul(self._R, (x - o[0], y - o[1], z - o[2]))

    def to_geodetic(self, e: float, n: float, u: float = 0.0) -> Vec3:
        """(east, north, up) in this datum's frame -> geodetic (degrees, degrees, m)."""
        dx, dy, dz = _mul_t(self._R, (e, n, u))
        o = self._origin
        return ecef_to_geodetic(o[0] + dx, o[1] + dy, o[2] + dz)

    def vector_from_local(self, lat: float, lon: float, e: float, n: float, u: float = 0.0) -> Vec3:
        """A vector given in the local ENU axes at (lat, lon), expressed in this datum's ENU axes."""
        return _mul(self._R, _mul_t(_enu_rotation(lat, lon), (e, n, u)))

    def vector_to_local(self, lat: float, lon: float, e: float, n: float, u: float = 0.0) -> Vec3:
        """A vector in this datum's ENU axes, expressed in the local ENU axes at (lat, lon)."""
        return _mul(_enu_rotation(lat, lon), _mul_t(self._R, (e, n, u)))

    def heading_from_local(self, lat: float, lon: float, heading: float) -> float:
        """An ENU heading referred to local east at (lat, lon) -> referred to this frame's east axis."""
        e, n, _ = self.vector_from_local(lat, lon, math.cos(heading), math.sin(heading))
        return math.atan2(n, e)

    def heading_to_local(self, lat: float, lon: float, heading: float) -> float:
        """An ENU heading in this frame -> referred to local east at (lat, lon)."""
        e, n, _ = self.vector_to_local(lat, lon, math.cos(heading), math.sin(heading))
        return math.atan2(n, e)
