"""The safety filter: the least change to a robot's commanded point velocity that keeps it clear of every body
near it, inside its fence and within what its actuators can do (docs/safety.md has the derivation).

Model and assumptions (each function below relies on them):

- A robot is a disc of radius ``r`` around its look-ahead point ``q``, the point input-output linearisation
  controls: ``qdot = Delta(x) u`` exactly (core.vehicle), so a velocity ``v`` for ``q`` is realised by
  ``u = Delta^-1 v`` as long as ``u`` is within the actuator limits. The disc must contain the vehicle's body.
- The controller holds ``v`` for one tick ``dt`` (zero-order hold). The car turns during the tick, so ``q`` moves
  on an arc, not a line; the difference is second order in ``dt`` (millimetres at 50 Hz), which is what the
  tolerance of the tests is for.
- Another robot's point is known as it announced it ``age`` seconds ago with its commanded velocity. Wherever it is
  now, it is within ``SafetyParams.reach(speed, age)`` of that: its disc is inflated by that much. That is a
  promise its sender keeps (:class:`SpeedPromise`): its point's speed exceeds what a word said by at most
  ``speed_margin`` at once and ``speed_up`` per second since, for as long as anybody takes the word as live.
  A robot that keeps announcing runs this same filter and takes its half of each pairwise constraint; one that fell
  silent is a standing body at its last point whose disc grows with the age of what was heard, up to
  ``stop_distance`` (how far it can have gone before it stopped).
- Obstacles and the fence are fixed and known to every robot (the scenario); obstacle polygons and the fence are
  convex.

The barrier, per body: let ``n`` be the unit normal from the body's nearest point towards ``q``, ``d`` the distance
and ``h = d - D`` the gap to keep (``D``: the separation, or the robot's radius plus the obstacle's). The body lies
behind the line through its nearest point normal to ``n``, so after one tick the distance is at least
``n . (q + v dt - p) = d + n . v dt``. Asking ``n . v dt >= -gamma h`` (``gamma = rate * dt`` in (0, 1]) keeps
``h' >= (1 - gamma) h``: a gap that is not negative never becomes negative, and a negative one (a robot placed too
close) grows back. Two robots that both filter each take ``gamma / 2``. Every constraint is a half-plane in ``v``;
with the actuator box (also half-planes, through ``Delta^-1``) the filter is the projection of the nominal velocity
onto a convex polygon: a quadratic programme in two variables, solved exactly by :func:`project`.

Everything here is scalar Python on floats and tuples: it runs once per robot per tick, on a handful of numbers.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .vehicle import VehicleParams

HalfPlane = tuple[float, float, float]  # (ax, ay, b): the velocities v with ax vx + ay vy <= b
Point = tuple[float, float]

FEASIBLE_EPS = 1e-9  # m/s: how far outside a half-plane a velocity may be and still count as inside it (rounding)
BLOCKED_FRACTION = 0.5  # a robot is blocked while the filter takes more than this share of its nominal speed
BLOCKED_MIN_SPEED = 0.05  # m/s: below this nominal speed a robot is standing, not blocked
# A vehicle drives on one command for at most this many control ticks from the tick it was judged for, then stops
# (swarmshape/vehicle_sim.py): a loop that falls behind by a tick or two (a loaded machine) must not leave its robot
# on a command the filter judged for one tick only. Longer is not safe: the filter judges a straight line for one
# tick, and a car at 5 m/s steered 0.35 rad turns by 0.18 rad a tick (at 50 Hz, the default geometry).
HOLD_TICKS = 3
# A robot announces where it is every this many ticks (its own tick's number a multiple of it): half the traffic of
# every tick, for announcements at most a tick older
ANNOUNCE_EVERY = 2
TIE_BREAK_RAD = math.pi / 4  # a robot blocked for long turns its nominal velocity this far clockwise ("keep right"),
# and this much further for each blocked_after_s it stays blocked


@dataclass(frozen=True)
class Circle:
    x: float
    y: float
    radius: float


@dataclass(frozen=True)
class Polygon:
    """A convex polygon, its vertices counter-clockwise (:func:`convex_polygon` checks and orders them)."""

    vertices: tuple[Point, ...]


Obstacle = Circle | Polygon


@dataclass(frozen=True)
class SafetyParams:
    """What the filter keeps, per swarm (the scenario's ``[safety]`` and ``[[obstacles]]``; each robot's radius is
    its vehicle's, ``[vehicle] radius_m``)."""

    enabled: bool = True  # [safety] enabled = false turns it off
    min_separation: float = 0.7  # m: between two robots' look-ahead points (at least the sum of their radii)
    rate: float = 10.0  # 1/s: a gap may close by at most rate * dt of itself per tick (the barrier's class-K gain)
    range_m: float = 3.0  # m: bodies whose gap is beyond this are not constraints this tick
    stop_distance: float = 0.5  # m: how far a robot that fell silent may have gone on before it stopped
    clearance: float = 0.05  # m: kept beyond a robot's radius from obstacles and the fence
    silent_after_s: float = 0.5  # s: a robot unheard this long no longer filters for itself (a standing body)
    blocked_after_s: float = 1.0  # s: blocked this long, a robot breaks the tie (:func:`nominal_with_tie_break`)
    speed_margin: float = 0.5  # m/s: a robot's point goes at most this much faster than its word said, at once
    speed_up: float = 8.0  # m/s^2: and speeds up beyond that by at most this much per second of the word's age
    fence: Polygon | None = None
    obstacles: tuple[Obstacle, ...] = ()

    @property
    def cell_m(self) -> float:
        """The side of the cells robots announce themselves in (agent.near): the farthest a body can be and still
        constrain a robot (its range beyond the largest separation and a silent robot's growth), so the cells
        around a robot's own hold every such body."""
        return self.range_m + 2 * self.min_separation + self.stop_distance

    def reach(self, speed, age):
        """How far from the point it announced ``age`` seconds ago, at ``speed``, a robot can be now: what its
        :class:`SpeedPromise` lets it drive, and for a word older than ``silent_after_s`` (a robot that fell silent
        and stopped) at most ``stop_distance``. Scalars (the agents' filter) or arrays (the simulator's screen)."""
        driven = (speed + self.speed_margin) * age + 0.5 * self.speed_up * age * age
        if isinstance(driven, np.ndarray):
            return np.where(age > self.silent_after_s, np.minimum(driven, self.stop_distance), driven)
        return min(driven, self.stop_distance) if age > self.silent_after_s else driven

    def gamma(self, dt: float) -> float:
        """The share of a gap one tick may close: at most 1 / HOLD_TICKS, so a command a vehicle holds for that many
        ticks (a late loop) still closes no gap."""
        return min(1.0 / HOLD_TICKS, self.rate * dt)


@dataclass(frozen=True)
class Seen:
    """Another robot as this one last heard it: its point, its commanded velocity, its radius, and how old that is."""

    rid: int
    x: float
    y: float
    vx: float
    vy: float
    radius: float
    age: float  # s


class SpeedPromise:
    """The speeds a robot's own announcements promised, so that it keeps them: a word of speed ``s`` said at ``t_w``
    lets the robot's point go at most ``s + speed_margin + speed_up (t - t_w)`` while anybody takes the word as live
    (``silent_after_s``), so it is within ``SafetyParams.reach`` of the announced point however old the word a
    listener holds (a word or two lost). A robot braked to a stop cannot then dash off at full speed behind a word
    that says it stands.

    The least of those bounds is ``speed_margin + speed_up t`` plus the least ``s - speed_up t_w`` of the live words:
    a sliding window's minimum, kept as the words that can still be it (each one lower than every word before it),
    so a tick costs O(1) and the deque stays short even at the reference simulator's kilohertz."""

    def __init__(self, p: SafetyParams):
        self.margin, self.speed_up, self.window = p.speed_margin, p.speed_up, p.silent_after_s
        self.words: deque[tuple[float, float]] = deque()  # (t_w, s - speed_up t_w), increasing in both

    def said(self, t: float, speed: float) -> None:
        """The robot announced its point at ``t`` with a velocity of ``speed``."""
        key = speed - self.speed_up * t
        words = self.words
        while words and words[-1][1] >= key:  # an older word that promised more never binds again
            words.pop()
        words.append((t, key))

    def cap(self, t: float) -> float:
        """The fastest its point may go from ``t`` (inf while no word is live)."""
        words = self.words
        while words and t - words[0][0] > self.window:
            words.popleft()
        return self.margin + self.speed_up * t + words[0][1] if words else math.inf


def stays_a_body(distance, relative_speed, silent_after_s: float, cell_m: float):
    """Whether another robot, heard at ``distance`` from this one and moving away at no more than
    ``relative_speed``, is a body that fell silent once it goes unheard: at that speed it cannot have left this
    robot's hearing (at least a cell around it, agent.near) within ``silent_after_s``, so its silence means it
    stopped there. Otherwise it may just have gone out of earshot, and it is forgotten. Robots of a formation move
    alike: one that fails within a cell of another is kept by it. ``distance`` is at the time of the hearer's own
    last word (:func:`distance_at`): a word that took a tenth of a second to arrive is that far behind. Scalars or
    arrays."""
    return distance + relative_speed * silent_after_s < cell_m


def distance_at(word: Sequence[float], here: Sequence[float], ahead_s: float) -> float:
    """How far a word of another robot (x, y, vx, vy), carried ``ahead_s`` on along its velocity, is from ``here``
    (this robot's own last word: x, y)."""
    return math.hypot(word[0] + word[2] * ahead_s - here[0], word[1] + word[3] * ahead_s - here[1])


def convex_polygon(points: Sequence[Sequence[float]], what: str) -> Polygon:
    """The convex polygon through ``points`` (counter-clockwise); ValueError naming ``what`` if it is not one."""
    pts = [(float(p[0]), float(p[1])) for p in points]
    if len(pts) < 3:
        raise ValueError(f"{what}: a polygon needs at least 3 vertices, got {len(pts)}")
    area2 = sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1], strict=True))
    if abs(area2) < 1e-12:
        raise ValueError(f"{what}: the polygon has no area")
    if area2 < 0:
        pts.reverse()
    n = len(pts)
    for k in range(n):
        (ax, ay), (bx, by), (cx, cy) = pts[k], pts[(k + 1) % n], pts[(k + 2) % n]
        if (bx - ax) * (cy - by) - (by - ay) * (cx - bx) < -1e-12:
            raise ValueError(f"{what}: the polygon is not convex at vertex {list(pts[(k + 1) % n])} "
                             "(split a concave fence or obstacle into convex ones)")
    return Polygon(tuple(pts))


def polygon_edges(poly: Polygon) -> Iterable[tuple[Point, Point, float, float, float]]:
    """Each edge ``(a, b)`` with its outward unit normal ``(nx, ny)`` and offset ``c``: inside is ``n . p <= c``."""
    v = poly.vertices
    for k in range(len(v)):
        (ax, ay), (bx, by) = v[k], v[(k + 1) % len(v)]
        ex, ey = bx - ax, by - ay
        norm = math.hypot(ex, ey)
        nx, ny = ey / norm, -ex / norm
        yield (ax, ay), (bx, by), nx, ny, nx * ax + ny * ay


def polygon_distance(poly: Polygon, px: float, py: float) -> tuple[float, float, float]:
    """``(d, nx, ny)``: the signed distance from ``p`` to the polygon (negative inside) and the unit normal from the
    polygon towards ``p`` (inside: towards the nearest edge's outside)."""
    inside = max((nx * px + ny * py - c, nx, ny) for _, _, nx, ny, c in polygon_edges(poly))
    if inside[0] <= 0:
        return inside
    best = (math.inf, 0.0, 0.0)
    for (ax, ay), (bx, by), *_ in polygon_edges(poly):
        ex, ey = bx - ax, by - ay
        s = min(1.0, max(0.0, ((px - ax) * ex + (py - ay) * ey) / (ex * ex + ey * ey)))
        dx, dy = px - (ax + s * ex), py - (ay + s * ey)
        d = math.hypot(dx, dy)
        if d < best[0]:
            best = (d, dx / d, dy / d)
    return best


def _away(nx: float, ny: float, gap: float, share: float) -> HalfPlane:
    """``n . v >= -share * gap`` (per second) as a half-plane ``(-n) . v <= share * gap``."""
    return (-nx, -ny, share * gap)


def constraints(rid: int, qx: float, qy: float, radius: float, seen: Iterable[Seen], p: SafetyParams,
                dt: float, own_reach: float = 0.0) -> list[HalfPlane]:
    """The half-planes of every body within ``range_m`` of robot ``rid``'s point ``q`` (its disc of ``radius``):
    other robots, obstacles, the fence. ``own_reach``: how far the robot may be from ``q`` itself (its state is
    that old and it was moving): every gap is that much shorter."""
    g = p.gamma(dt) / dt  # per second
    radius = radius + own_reach
    out: list[HalfPlane] = []
    for o in seen:
        silent = o.age > p.silent_after_s
        reach = p.reach(math.hypot(o.vx, o.vy), o.age)
        dx, dy = qx - o.x, qy - o.y
        d = math.hypot(dx, dy)
        gap = d - reach - own_reach - max(p.min_separation, radius - own_reach + o.radius)
        if gap > p.range_m:
            continue
        if d < 1e-9:  # on top of each other: any direction is away; opposite ones by id keep the two apart
            dx, dy, d = (1.0 if rid > o.rid else -1.0), 0.0, 1.0
        out.append(_away(dx / d, dy / d, gap, g if silent else g / 2))
    for ob in p.obstacles:
        if isinstance(ob, Circle):
            dx, dy = qx - ob.x, qy - ob.y
            d = math.hypot(dx, dy)
            d, nx, ny = (d, dx / d, dy / d) if d > 1e-9 else (0.0, 1.0, 0.0)
            gap = d - ob.radius - radius - p.clearance
        else:
            d, nx, ny = polygon_distance(ob, qx, qy)
            gap = d - radius - p.clearance
        if gap <= p.range_m:
            out.append(_away(nx, ny, gap, g))
    if p.fence is not None:
        for _, _, nx, ny, c in polygon_edges(p.fence):
            gap = c - radius - p.clearance - (nx * qx + ny * qy)
            if gap <= p.range_m:
                out.append((nx, ny, g * gap))  # n . v <= gamma gap: towards the edge no faster than the gap allows
    return out


@dataclass(frozen=True)
class Decoupling:
    """``Delta(x)`` and its inverse by rows, and the steering rates the next tick allows (core.vehicle in scalars)."""

    m: tuple[float, float, float, float]  # Delta, row-major: qdot = Delta u
    inv: tuple[float, float, float, float]  # Delta^-1, row-major: u = Delta^-1 qdot
    om_lo: float
    om_hi: float

    @classmethod
    def at(cls, x: Sequence[float], vp: VehicleParams, dt: float) -> Decoupling:
        th, ph = float(x[2]), float(x[3])
        L, D = vp.wheelbase, vp.lookahead
        t = math.tan(ph) / L
        s, c, s2, c2 = math.sin(th), math.cos(th), math.sin(th + ph), math.cos(th + ph)
        m00, m01, m10, m11 = c - (L * s + D * s2) * t, -D * s2, s + (L * c + D * c2) * t, D * c2
        k = math.cos(ph) / D  # 1 / det Delta
        return cls((m00, m01, m10, m11), (m11 * k, -m01 * k, -m10 * k, m00 * k),
                   max(-vp.max_steering_rate, (-vp.max_steering - ph) / dt),
                   min(vp.max_steering_rate, (vp.max_steering - ph) / dt))

    def velocity(self, u: Point) -> Point:
        m = self.m
        return m[0] * u[0] + m[1] * u[1], m[2] * u[0] + m[3] * u[1]

    def command(self, v: Point, max_speed: float) -> Point:
        """``Delta^-1 v``, clipped to the limits (a no-op but for rounding where ``v`` is in :meth:`box`)."""
        i = self.inv
        return (min(max_speed, max(-max_speed, i[0] * v[0] + i[1] * v[1])),
                min(self.om_hi, max(self.om_lo, i[2] * v[0] + i[3] * v[1])))

    def box(self, max_speed: float) -> list[HalfPlane]:
        """The point velocities whose command is within the limits core.vehicle.saturate applies: ``|v| <=
        max_speed`` forward, the steering rate within its limit and the steering stop one tick ahead."""
        i = self.inv
        return [(i[0], i[1], max_speed), (-i[0], -i[1], max_speed), (i[2], i[3], self.om_hi),
                (-i[2], -i[3], -self.om_lo)]


def satisfies(vx: float, vy: float, planes: Iterable[HalfPlane], eps: float = FEASIBLE_EPS) -> bool:
    return all(ax * vx + ay * vy <= b + eps * max(1.0, math.hypot(ax, ay)) for ax, ay, b in planes)


def project(vx: float, vy: float, planes: Sequence[HalfPlane]) -> Point | None:
    """The point of ``{v : a . v <= b for each plane}`` nearest to ``(vx, vy)``, or None where that set is empty.

    Exact: the incremental algorithm for a two-variable quadratic programme (as RVO2's linear programme). The
    optimum over the first ``i`` half-planes either satisfies half-plane ``i + 1`` or lies on its line, where it is
    the one-dimensional projection onto an interval that the first ``i`` half-planes cut out of that line. No
    iteration to a tolerance: at most ``m (m - 1) / 2`` products for ``m`` half-planes."""
    ox, oy = vx, vy  # the nominal velocity: every line's problem projects it
    for i, (ax, ay, b) in enumerate(planes):
        na = math.hypot(ax, ay)
        if ax * vx + ay * vy <= b + FEASIBLE_EPS * na:
            continue
        px, py = ax * b / (na * na), ay * b / (na * na)  # the line's point nearest the origin
        dx, dy = -ay / na, ax / na  # its direction
        lo, hi = -math.inf, math.inf
        for cx, cy, c in planes[:i]:
            den = cx * dx + cy * dy
            num = c - (cx * px + cy * py)
            nc = math.hypot(cx, cy)
            if abs(den) <= 1e-12 * nc:  # parallel: the whole line is inside or outside
                if num < -FEASIBLE_EPS * nc:
                    return None
            elif den > 0:
                hi = min(hi, num / den)
            else:
                lo = max(lo, num / den)
        if lo > hi:
            if lo - hi > FEASIBLE_EPS:
                return None
            lo = hi = 0.5 * (lo + hi)
        s = min(hi, max(lo, dx * (ox - px) + dy * (oy - py)))
        vx, vy = px + s * dx, py + s * dy
    return vx, vy


def filter_velocity(v_nom: Point, v_real: Point, safety: Sequence[HalfPlane],
                    box: Sequence[HalfPlane], pinched: bool = False,
                    cap: float = math.inf) -> tuple[Point | None, str]:
    """Robot point velocity after the filter, and what the filter did: ``"free"`` (None: keep the nominal command
    unchanged), ``"filtered"`` (the velocity to command instead), ``"braked"`` ((0, 0): no admissible velocity).

    ``v_nom`` is what the tracking law asks of the point, ``v_real`` what its saturated command gives; a command
    whose real velocity meets every safety half-plane and the speed ``cap`` (:class:`SpeedPromise`) is kept as it
    is, so where nothing is near the filter changes no bit of the controller's output. Otherwise the least change
    to ``v_nom`` that meets the safety half-planes, the actuator box and the cap (:func:`least_change`), so the
    command needs no saturation afterwards. Where none exists, the robot brakes; a robot ``pinched`` (braked or
    held back for ``blocked_after_s``) is asked instead only not to come closer (:func:`not_closer`)."""
    if satisfies(*v_real, safety) and math.hypot(*v_real) <= cap:
        return None, "free"
    v = least_change(v_nom, [*box, *safety], cap)
    if v is None and pinched:  # a gap is negative and its half-plane asks the car away faster than it can go
        v = least_change(v_nom, [*box, *not_closer(safety)], cap)
    if v is None:
        return (0.0, 0.0), "braked"
    return v, "filtered"


def least_change(v_nom: Point, planes: Sequence[HalfPlane], cap: float) -> Point | None:
    """The velocity nearest ``v_nom`` within the half-planes and no faster than ``cap``, or None where the
    half-planes leave none. Where the nearest one within the half-planes alone is within the cap, it is the answer
    (the problem is convex, so a constraint it meets changes nothing); otherwise the cap's disc is held by the
    regular octagon inscribed in it with a vertex on ``v_nom``'s direction (:func:`speed_cap`): exact along that
    direction, within ``cos(pi/8)`` (92 %) of the cap elsewhere, and never faster than it."""
    v = project(*v_nom, planes)
    if v is None or math.hypot(*v) <= cap:
        return v
    return project(*v_nom, [*planes, *speed_cap(cap, v_nom)])


def within(v: Point, cap: float) -> Point:
    """``v`` slowed down to ``cap`` if it is faster."""
    speed = math.hypot(*v)
    return v if speed <= cap else (v[0] * cap / speed, v[1] * cap / speed)


def speed_cap(cap: float, toward: Point) -> list[HalfPlane]:
    """The eight half-planes of the regular octagon inscribed in the disc ``|v| <= cap``, a vertex on ``toward``."""
    a0 = math.atan2(toward[1], toward[0]) + math.pi / 8
    inner = cap * math.cos(math.pi / 8)
    return [(math.cos(a0 + k * math.pi / 4), math.sin(a0 + k * math.pi / 4), inner) for k in range(8)]


def not_closer(planes: Iterable[HalfPlane]) -> list[HalfPlane]:
    """The half-planes with every negative gap read as zero: asked not to come closer to what it is too close to,
    instead of to leave it at a rate. Standing still meets them all, so a car pinched between a neighbour and the
    grown disc of a robot that fell silent slides along or away, where the strict set would brake it for good."""
    return [(a, b, max(c, 0.0)) for a, b, c in planes]


def blocked(v_nom: Point, v_safe: Point | None) -> bool:
    """Whether the filter holds a robot back: it takes more than BLOCKED_FRACTION of a nominal speed worth moving."""
    if v_safe is None:
        return False
    speed = math.hypot(*v_nom)
    return speed > BLOCKED_MIN_SPEED and math.hypot(v_nom[0] - v_safe[0], v_nom[1] - v_safe[1]) > \
        BLOCKED_FRACTION * speed


def nominal_with_tie_break(v_nom: Point, blocked_s: float, p: SafetyParams) -> Point:
    """The nominal velocity, turned TIE_BREAK_RAD clockwise once the robot has been blocked ``blocked_after_s``,
    twice that after twice as long, and so on: a robot wedged between two bodies slides along them, and one blocked
    for eight such periods has tried every direction.

    Two robots that meet head on, or a robot and a body straight ahead, are a symmetric configuration the projection
    cannot leave: the nominal velocity points into the constraint and the least change is to stop. Every robot
    turning the same way (to its right) breaks the symmetry consistently without any exchange between them, and it
    changes only the target of the projection, never a constraint: safety holds as before."""
    if blocked_s < p.blocked_after_s:
        return v_nom
    turn = TIE_BREAK_RAD * math.floor(blocked_s / p.blocked_after_s)
    c, s = math.cos(-turn), math.sin(-turn)
    return c * v_nom[0] - s * v_nom[1], s * v_nom[0] + c * v_nom[1]


@dataclass(frozen=True)
class Guarded:
    """One robot's command after the filter."""

    u: Point  # (speed, steering rate) to command
    v: Point  # the point velocity it gives, which the robot announces
    status: str  # free, filtered or braked (filter_velocity)
    held_back: bool  # the filter takes most of its nominal speed (blocked)
    blocked_s: float  # how long the filter has held it back (nominal_with_tie_break)


def guard(x: Sequence[float], q: Point, q_ref: Point, v_ref: Point, u: Point, planes: Sequence[HalfPlane],
          vp: VehicleParams, kchk: float, dt: float, blocked_s: float, p: SafetyParams,
          cap: float = math.inf) -> Guarded:
    """The filter around one robot's tracking command ``u`` (core.control.robot_command's, saturated): the nominal
    point velocity is the tracking law's ``v_ref + kchk (q_ref - q)``, what ``u`` realises is ``Delta u``; ``cap``
    the speed its own words let its point go (:meth:`SpeedPromise.cap`). Where the filter changes the command the
    caller moves the reference to where the robot goes (``q + v dt``), so it does not run ahead of a robot held
    back."""
    dec = Decoupling.at(x, vp, dt)
    v_nom = (v_ref[0] + kchk * (q_ref[0] - q[0]), v_ref[1] + kchk * (q_ref[1] - q[1]))
    v_real = dec.velocity(u)
    v_safe, status = filter_velocity(nominal_with_tie_break(v_nom, blocked_s, p), v_real, planes,
                                     dec.box(vp.max_speed), pinched=blocked_s >= p.blocked_after_s, cap=cap)
    if v_safe is None:
        return Guarded(u, v_real, status, False, 0.0)
    u_safe = dec.command(v_safe, vp.max_speed)
    held = blocked(within(v_nom, cap), v_safe)  # the cap slows a robot down, it does not block it
    return Guarded(u_safe, dec.velocity(u_safe), status, held, blocked_s + dt if held else blocked_s)


@dataclass(frozen=True)
class Contacts:
    """What the world judges at one instant (robots are discs of their radius around their points)."""

    closest: float  # m: the least distance between two robots' points (inf: fewer than two)
    touching: set[tuple[int, int]] = field(default_factory=set)  # index pairs whose discs overlap
    outside: set[int] = field(default_factory=set)  # robots whose disc reaches outside the fence
    hitting: set[tuple[int, int]] = field(default_factory=set)  # (robot, obstacle) whose disc touches it


def contacts_at(q: np.ndarray, on: np.ndarray, radius: np.ndarray, p: SafetyParams) -> Contacts:
    """Contact among the robots ``on`` the field, at points ``q`` (N, 2): the world's judgement (not the filter's:
    it knows where everyone truly is)."""
    idx = np.flatnonzero(on)
    closest, touching = math.inf, set()
    if len(idx) > 1:
        d = np.hypot(*(q[idx, None, :] - q[None, idx, :]).transpose(2, 0, 1))
        iu = np.triu_indices(len(idx), 1)
        closest = float(d[iu].min())
        overlap = d[iu] < (radius[idx][:, None] + radius[idx][None, :])[iu]
        touching = {(int(idx[a]), int(idx[b])) for a, b in zip(iu[0][overlap], iu[1][overlap], strict=True)}
    outside, hitting = set(), set()
    for i in idx:
        x, y, r = float(q[i, 0]), float(q[i, 1]), float(radius[i])
        if p.fence is not None and -polygon_distance(p.fence, x, y)[0] < r:
            outside.add(int(i))
        for n, ob in enumerate(p.obstacles):
            d = math.hypot(x - ob.x, y - ob.y) - ob.radius if isinstance(ob, Circle) else polygon_distance(ob, x, y)[0]
            if d < r:
                hitting.add((int(i), n))
    return Contacts(closest, touching, outside, hitting)
