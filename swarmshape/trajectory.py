"""Desired shape trajectories ``zeta(t), zetadot(t)`` with analytic derivatives.

Every trajectory has a ``start`` (mission time, s): before it the shape holds
``zeta(start)`` with zero rate, from it the trajectory runs with local time
``tau = t - start``. All of them can be built from a plain dict (a TOML table
or a mission message) with :func:`from_dict`, and turned back with ``to_dict``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np

from .core.shape import wrap_axis


class TrajectoryError(ValueError):
    pass


MAX_WAYPOINTS = 512  # a waypoint path's spline tables grow with its points: a mission message must not size them


@dataclass
class Trajectory:
    kind: ClassVar[str] = ""
    start: float = 0.0

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray]:
        """``(zeta, zetadot)`` at mission time(s) ``t``; shapes (..., 5)."""
        t = np.asarray(t, dtype=float)
        # a peer's absurd parameters (a road at 5e-244 m/s, a start at inf) overflow on the way, and each receiver
        # printed numpy's warnings; what comes out not finite is refused where a mission is judged (from_dict,
        # plausible.check_trajectory)
        with np.errstate(all="ignore"):
            tau = np.maximum(t - self.start, 0.0)
            zeta, rate = self._local(tau)
            rate = np.where((t < self.start)[..., None], 0.0, rate)
            zeta = zeta.copy()
            zeta[..., 2] = wrap_axis(zeta[..., 2])
        return zeta, rate

    def _local(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}
        return {"kind": self.kind, **d}


class TickTable:
    """``traj.evaluate`` at the ticks ``k dt`` of one rate (mission time clamped at 0), a chunk of ticks at a time:
    one vectorised call in place of a dozen numpy calls a tick, giving the numbers of the simulator, which
    evaluates all its ticks at once the same way."""

    CHUNK = 256

    def __init__(self, traj: Trajectory, dt: float):
        self.traj, self.dt = traj, dt
        self._k0 = 0
        self._zeta: list[tuple[float, ...]] = []
        self._rate: list[tuple[float, ...]] = []

    def at(self, k: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``(zeta, zetadot)`` at tick ``k``, as tuples of floats (an agent's tick works on floats: core.scalar)."""
        i = k - self._k0
        if not 0 <= i < len(self._zeta):
            self._k0, i = k, 0
            zeta, rate = self.traj.evaluate(np.maximum(np.arange(k, k + self.CHUNK) * self.dt, 0.0))
            self._zeta, self._rate = list(map(tuple, zeta.tolist())), list(map(tuple, rate.tolist()))
        return self._zeta[i], self._rate[i]


def _stack(*cols) -> np.ndarray:
    cols = np.broadcast_arrays(*[np.asarray(c, dtype=float) for c in cols])
    return np.stack(cols, axis=-1)


@dataclass
class WindingRoad(Trajectory):
    """The paper's road: ``(tau + x0, A sin(w tau), atan(A w cos(w tau)), s2, s1)``, heading along it."""

    kind: ClassVar[str] = "winding_road"
    x0: float = 4.0
    amplitude: float = 10.0
    omega: float = 0.2
    s2: float = 10.513
    s1: float = 13.57
    speed: float = 1.0

    def _local(self, tau):
        A, w, v = self.amplitude, self.omega, self.speed
        slope = A * w / v  # dy/dx of the road
        cw, sw = np.cos(w * tau), np.sin(w * tau)
        zeta = _stack(v * tau + self.x0, A * sw, np.arctan(slope * cw), self.s2, self.s1)
        th_dot = -slope * w * sw / (1 + (slope * cw) ** 2)
        rate = _stack(v + 0 * tau, A * w * cw, th_dot, 0.0, 0.0)
        return zeta, rate


@dataclass
class Hold(Trajectory):
    """Hold one shape."""

    kind: ClassVar[str] = "hold"
    shape: tuple = (0.0, 0.0, 0.0, 4.0, 9.0)

    def _local(self, tau):
        zeta = np.broadcast_to(np.asarray(self.shape, dtype=float), tau.shape + (5,))
        return zeta, np.zeros_like(zeta)


@dataclass
class Line(Trajectory):
    """A straight line from ``origin`` at ``speed`` along ``heading``; the major axis along it."""

    kind: ClassVar[str] = "line"
    origin: tuple = (0.0, 0.0)
    heading: float = 0.0
    speed: float = 1.0
    s2: float = 4.0
    s1: float = 9.0

    def _local(self, tau):
        c, s = np.cos(self.heading), np.sin(self.heading)
        zeta = _stack(self.origin[0] + self.speed * c * tau, self.origin[1] + self.speed * s * tau,
                      self.heading, self.s2, self.s1)
        rate = _stack(self.speed * c + 0 * tau, self.speed * s, 0.0, 0.0, 0.0)
        return zeta, rate


@dataclass
class Circle(Trajectory):
    """A circle of ``radius`` about ``center`` at ``speed`` (m/s, sign = direction), major axis tangent."""

    kind: ClassVar[str] = "circle"
    center: tuple = (0.0, 0.0)
    radius: float = 20.0
    speed: float = 1.0
    phase: float = -np.pi / 2
    s2: float = 4.0
    s1: float = 9.0

    def _local(self, tau):
        w = self.speed / self.radius
        a = self.phase + w * tau
        zeta = _stack(self.center[0] + self.radius * np.cos(a), self.center[1] + self.radius * np.sin(a),
                      a + np.pi / 2, self.s2, self.s1)
        rate = _stack(-self.speed * np.sin(a), self.speed * np.cos(a), w + 0 * tau, 0.0, 0.0)
        return zeta, rate


@dataclass
class Waypoints(Trajectory):
    """A smooth path through waypoints at constant ``speed``, major axis along the tangent.

    The path is a cubic spline in chord length, re-parametrised by arc length
    (dense table, monotone interpolation), so the centre moves at ``speed``.
    ``s2``/``s1`` are either one number each or one per waypoint (interpolated
    monotonically along the path). The centre stops at the last waypoint.
    """

    kind: ClassVar[str] = "waypoints"
    points: list = field(default_factory=lambda: [[0.0, 0.0], [20.0, 0.0], [40.0, 20.0]])
    speed: float = 1.0
    s2: Any = 4.0
    s1: Any = 9.0

    def __post_init__(self) -> None:
        # imported here, not at the top: scipy.interpolate costs every process that imports this module (every
        # agent) ~50 MB and ~0.4 s of start-up, and only waypoint trajectories need it
        from scipy.interpolate import CubicSpline, PchipInterpolator

        P = np.asarray(self.points, dtype=float)
        if P.ndim != 2 or P.shape[1] != 2 or not 2 <= len(P) <= MAX_WAYPOINTS:
            raise TrajectoryError(f"waypoints.points must be a list of at least two (at most {MAX_WAYPOINTS}) "
                                  "[x, y] pairs")
        seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
        if np.any(seg <= 1e-9):
            raise TrajectoryError("waypoints.points has two consecutive equal points")
        if not self.speed > 0:
            raise TrajectoryError("waypoints.speed must be > 0")
        u = np.concatenate([[0.0], np.cumsum(seg)])
        self._spline = CubicSpline(u, P, bc_type="natural")
        dense = np.linspace(0.0, u[-1], max(200, 50 * len(P)))
        speed_u = np.linalg.norm(self._spline(dense, 1), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed_u[1:] + speed_u[:-1]) * np.diff(dense))])
        self._u_of_s = PchipInterpolator(arc, dense)
        self.length = float(arc[-1])
        arc_at_points = np.interp(u, dense, arc)
        self._spreads = []
        for name in ("s2", "s1"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.ndim == 0:
                v = np.full(len(P), float(v))
            if v.shape != (len(P),) or np.any(v <= 0):
                raise TrajectoryError(f"waypoints.{name} must be a positive number or one per waypoint")
            self._spreads.append(PchipInterpolator(arc_at_points, v))

    def _local(self, tau):
        s = np.clip(self.speed * tau, 0.0, self.length)
        moving = (self.speed * tau < self.length).astype(float)
        u = self._u_of_s(s)
        pos = self._spline(u)
        d1 = self._spline(u, 1)
        d2 = self._spline(u, 2)
        norm = np.linalg.norm(d1, axis=-1)
        tangent = d1 / norm[..., None]
        heading = np.arctan2(d1[..., 1], d1[..., 0])
        curvature = (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]) / norm**3
        s2, s1 = (f(s) for f in self._spreads)
        zeta = _stack(pos[..., 0], pos[..., 1], heading, s2, s1)
        v = self.speed * moving
        rate = _stack(v * tangent[..., 0], v * tangent[..., 1], v * curvature,
                      v * self._spreads[0](s, 1), v * self._spreads[1](s, 1))
        return zeta, rate

    def to_dict(self) -> dict[str, Any]:
        out = {"kind": self.kind, "start": self.start, "points": np.asarray(self.points).tolist(),
               "speed": self.speed}
        for name in ("s2", "s1"):
            v = getattr(self, name)
            out[name] = np.asarray(v).tolist()
        return out


TRAJECTORIES: dict[str, type[Trajectory]] = {c.kind: c for c in (WindingRoad, Hold, Line, Circle, Waypoints)}


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _parameter(f: Any, v: Any, where: str) -> Any:
    """A parameter of the type its field declares: a number, or a fixed-length list of numbers (a mission from the
    network must not reach numpy as something that broadcasts)."""
    if f.type == "float":
        if not _is_number(v):
            raise TrajectoryError(f"{where} must be a number, got {str(v)[:40]}")
        return float(v)
    if f.type == "tuple":
        n = len(f.default)
        if not (isinstance(v, (list, tuple)) and len(v) == n and all(_is_number(x) for x in v)):
            raise TrajectoryError(f"{where} must be a list of {n} numbers")
        return tuple(float(x) for x in v)
    return v  # waypoints' points and spreads: checked by Waypoints itself


def from_dict(d: dict[str, Any], where: str = "trajectory") -> Trajectory:
    """Build a trajectory from a table ``{kind = ..., start = ..., <parameters>}``."""
    if not isinstance(d, dict):
        raise TrajectoryError(f"{where} must be a table")
    kind = d.get("kind", "winding_road")
    cls = TRAJECTORIES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise TrajectoryError(f"{where}.kind = {kind!r}: expected one of {sorted(TRAJECTORIES)}")
    fields = {f for f in cls.__dataclass_fields__}
    params = {k: v for k, v in d.items() if k != "kind"}
    unknown = sorted(set(params) - fields)
    if unknown:
        raise TrajectoryError(f"{where}: unknown key(s) {unknown} for kind {kind!r}; known: {sorted(fields)}")
    for k, v in params.items():
        params[k] = _parameter(cls.__dataclass_fields__[k], v, f"{where}.{k}")
    try:
        traj = cls(**params)
        zeta, rate = traj.evaluate(np.array([traj.start, traj.start + 1.0]))
    except TrajectoryError:
        raise
    except (TypeError, ValueError, ArithmeticError) as exc:
        raise TrajectoryError(f"{where}: {exc}") from None
    if not (np.all(np.isfinite(zeta)) and np.all(np.isfinite(rate))):
        raise TrajectoryError(f"{where}: parameters give a non-finite trajectory")
    return traj
