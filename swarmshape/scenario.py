"""The scenario format (TOML): robots, graph, trajectory, gains, rates, limits, faults, network.

:func:`load` reads a file, :func:`paper` is the built-in default (docs/scenario.md),
:func:`from_dict` validates a table. Every mistake raises
:class:`ScenarioError` naming the key and the problem. Times are mission time
(s): the mission starts at 0, after ``rates.warmup_s`` of estimator warm-up
during which the robots hold still.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .core.consensus import EstimatorParams
from .core.safety import Circle, Obstacle, Polygon, SafetyParams, convex_polygon, polygon_distance
from .core.shape import S1, S2, abstract_shape
from .core.vehicle import VehicleParams, output
from .hosts import NET_FAULT_KINDS, HostsError, HostSpec, NetFault, parse_hosts, parse_net_fault
from .trajectory import Trajectory, TrajectoryError
from .trajectory import from_dict as trajectory_from_dict


class ScenarioError(ValueError):
    pass


@dataclass(frozen=True)
class Robot:
    id: int
    state: tuple[float, float, float, float]  # X, Y, theta, phi
    join_at: float | None = None  # mission time it joins; None: from the start
    mavlink: str | None = None  # pymavlink connection string: a bridged vehicle instead of a simulated one
    vehicle: VehicleParams | None = None  # a bridged vehicle's own wheelbase and limits; None: the swarm's [vehicle]


@dataclass(frozen=True)
class Fault:
    kind: str  # disable | cut | restore | loss
    at: float
    robot: int | None = None
    link: tuple[int, int] | None = None
    loss: float | None = None


@dataclass(frozen=True)
class Radio:
    loss: float = 0.0  # probability that one directed message is lost
    delay_s: float = 0.0  # added one-way delay
    jitter_s: float = 0.0  # each message's delay is drawn from delay_s +- jitter_s (uniform, >= 0)
    burst_length: float = 1.0  # mean run of lost messages (Gilbert-Elliott); 1: independent losses
    link_loss: tuple[tuple[int, int, float], ...] = ()  # per-link overrides (i, j, loss)
    seed: int = 1


@dataclass(frozen=True)
class Network:
    router: str = "tcp/127.0.0.1:7447"  # the local router's listen endpoint
    lease_ms: int = 1000  # how long a router waits on a silent link from a process (an agent, the world) of its host
    # how long the routers' peers wait on a silent link from them before they close it (docs/operations.md, *The
    # routers' lease*: longer rides out a radio's silences, shorter re-opens QUIC's links fresh after an outage)
    router_lease_ms: int = 1000
    neighbour_timeout_s: float = 0.5  # an edge whose neighbour is silent this long is dropped
    state_timeout_s: float = 0.25  # no vehicle state this long: stop
    hosts: tuple[dict, ...] = ()  # other hosts (name, router endpoint, robots) for multi-host deploys
    link: str = "tcp"  # how the routers of [hosts] link: tcp or tcp+udp (swarmshape/transport.py)
    # each consensus message sent this many times, spread over its tick, to neighbours on other hosts (lossy links)
    consensus_copies: int = 1
    # the longest a host's TCP waits between retransmissions (Linux net.ipv4.tcp_rto_max_ms, 1000..120000; the
    # kernel's default is 120000): the hosts of swarm deploy and swarm netlab are set to it (docs/operations.md)
    tcp_rto_max_ms: int = 1000


@dataclass(frozen=True)
class Security:
    keys: Path | None = None  # the swarm's keys folder (swarm keys); None: an open swarm (docs/security.md)


MAX_CONSENSUS_COPIES = 4  # more copies of a tick's message, sent closer together, share more of the link's losses
SITL_HOME = (-35.363261, 149.165230, 584.0)  # ArduPilot SITL's default home (CMAC), a sane default datum


@dataclass(frozen=True)
class Scenario:
    name: str
    robots: tuple[Robot, ...]
    edges: tuple[tuple[int, int], ...]
    trajectory: Trajectory
    kbar: tuple[float, ...]
    kchk: float
    vehicle: VehicleParams
    estimator: EstimatorParams
    rate_hz: float = 50.0  # communication / control rate of agents (and of `swarm sim --mode rate`)
    reference_hz: float = 1000.0  # internal step of the continuous-time reference
    warmup_s: float = 2.0
    duration_s: float = 60.0
    metric_start_s: float = 30.0
    faults: tuple[Fault, ...] = ()
    radio: Radio = field(default_factory=Radio)
    network: Network = field(default_factory=Network)
    security: Security = field(default_factory=Security)
    datum: tuple[float, float, float] = SITL_HOME  # lat, lon (deg), alt (m): origin of the swarm's east-north frame
    source: str = "built-in"
    hosts: tuple[HostSpec, ...] = ()  # [hosts.NAME]: which machine runs what (swarmshape/hosts.py); (): all here
    net_faults: tuple[NetFault, ...] = ()  # [[faults]] on hosts and links, executed by swarm netlab
    vehicles_simulated_by: str = "world"  # [vehicle] simulated_by: who integrates the simulated vehicles
    safety: SafetyParams = field(default_factory=SafetyParams)  # [safety], [[obstacles]]: core.safety

    @property
    def simulated(self) -> list[int]:
        """The robots whose vehicle is simulated (not bridged to a real or SITL one): they tick on the world's clock."""
        return [r.id for r in self.robots if r.mavlink is None]

    @property
    def world_vehicles(self) -> list[int]:
        """The simulated vehicles the world integrates; with ``simulated_by = "agent"`` each agent has its own."""
        return self.simulated if self.vehicles_simulated_by == "world" else []

    def simulates_onboard(self, rid: int) -> bool:
        """Whether robot ``rid``'s agent integrates its own vehicle (swarmshape/vehicle_sim.py)."""
        return self.vehicles_simulated_by == "agent" and self.robot(rid).mavlink is None

    @property
    def ids(self) -> list[int]:
        return [r.id for r in self.robots]

    def neighbours(self, rid: int) -> list[int]:
        return sorted({j for i, j in self.edges if i == rid} | {i for i, j in self.edges if j == rid})

    def robot(self, rid: int) -> Robot:
        for r in self.robots:
            if r.id == rid:
                return r
        raise ScenarioError(f"no robot with id {rid}")

    def vehicle_of(self, rid: int) -> VehicleParams:
        """The vehicle robot ``rid`` drives: its own table where it has one, else the swarm's."""
        return self.robot(rid).vehicle or self.vehicle

    @property
    def radii(self) -> np.ndarray:
        """Each robot's radius (its vehicle's ``radius_m``), in id order (the order of a run's Series)."""
        return np.array([self.vehicle_of(i).radius for i in sorted(self.ids)])

    def require_swarm(self) -> None:
        """Refuse to drive a one-robot swarm: a shape (centre, orientation, spread) needs at least two robots, and a
        lone robot asked for a spread drives back and forth."""
        if len(self.robots) < 2:
            raise ScenarioError(f"scenario {self.name!r} has one robot ({self.ids[0]}): a shape needs at least two "
                                "robots; add simulated robots to a bridged one (see scenarios/rover-one.toml)")

    def initial_shape(self) -> np.ndarray:
        """The abstract shape of the robots that start the mission (in id order): every agent and the simulator
        compute the same one, the formation frame's starting point (core.frame)."""
        x = np.array([self.robot(i).state for i in sorted(self.ids) if self.robot(i).join_at is None],
                     dtype=float)
        return abstract_shape(output(x, self.vehicle))

    def with_overrides(self, **kw) -> Scenario:
        return replace(self, **kw)


PAPER_TOML = """
name = "paper"
duration_s = 60.0

[metrics]
window_start_s = 30.0

[rates]
control_hz = 50.0
reference_hz = 1000.0
warmup_s = 2.0

[vehicle]
wheelbase_m = 0.2
lookahead_m = 0.05
max_speed_mps = 5.0
max_steering_rad = 1.2
max_steering_rate_radps = 5.0

[gains]
kbar = [2.5, 2.5, 3.0, 0.06, 0.08]   # mu_x, mu_y, theta, s2, s1
kchk = 0.0008

[estimator]
rho = 79.0
c = 2.0
beta = 0.4
settle_tol = 0.05
spread_floor = 0.05
frame = "formation"   # the networked estimator's inputs in the desired formation's frame (docs/network.md)
anchor_interval_s = 2.0   # re-anchor the frame at most this often (0: never) ...
anchor_tol = 0.02         # ... when an estimate's spreads differ from the frame's nominal by this fraction

[trajectory]
kind = "winding_road"
start = 0.0

[graph]
edges = [[1,4],[1,2],[2,3],[3,6],[4,5],[7,8],[5,6],[6,9],[9,8],[2,5],[4,7],[8,5]]

[[robots]]
id = 1
state = [0.0, 0.0, 0.0, 0.0]
[[robots]]
id = 2
state = [0.0, 2.0, 0.0, 0.0]
[[robots]]
id = 3
state = [0.0, 4.0, 0.0, 0.0]
[[robots]]
id = 4
state = [2.0, 0.0, 0.0, 0.0]
[[robots]]
id = 5
state = [2.0, 2.0, 0.0, 0.0]
[[robots]]
id = 6
state = [2.0, 4.0, 0.0, 0.0]
[[robots]]
id = 7
state = [4.0, 0.0, 0.0, 0.0]
[[robots]]
id = 8
state = [4.0, 2.0, 0.0, 0.0]
[[robots]]
id = 9
state = [4.0, 4.0, 0.0, 0.0]

[[faults]]
kind = "disable"
at = 20.0
robot = 2
"""


# ----------------------------------------------------------------------------- helpers
def _num(d: dict, key: str, where: str, default=None, *, lo=None, hi=None, positive=False) -> float:
    if key not in d:
        if default is None:
            raise ScenarioError(f"{where}.{key}: missing")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioError(f"{where}.{key}: expected a finite number, got {v!r}")
    v = float(v)
    if positive and not v > 0:
        raise ScenarioError(f"{where}.{key}: must be > 0, got {v}")
    if lo is not None and v < lo:
        raise ScenarioError(f"{where}.{key}: must be >= {lo}, got {v}")
    if hi is not None and v > hi:
        raise ScenarioError(f"{where}.{key}: must be <= {hi}, got {v}")
    return v


def _int(d: dict, key: str, where: str, default=None, lo=None, hi=None) -> int:
    if key not in d:
        if default is None:
            raise ScenarioError(f"{where}.{key}: missing")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise ScenarioError(f"{where}.{key}: expected an integer, got {v!r}")
    if lo is not None and v < lo:
        raise ScenarioError(f"{where}.{key}: must be >= {lo}, got {v}")
    if hi is not None and v > hi:
        raise ScenarioError(f"{where}.{key}: must be <= {hi}, got {v}")
    return v


def _table(d: dict, key: str, where: str = "") -> dict:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise ScenarioError(f"{where}{key}: expected a table")
    return v


def _check_keys(d: dict, known: set[str], where: str) -> None:
    unknown = sorted(set(d) - known)
    if unknown:
        raise ScenarioError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")


def _floats(v: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        raise ScenarioError(f"{where}: expected a list of {n} finite numbers, got {v!r}")
    return tuple(float(x) for x in v)


# ----------------------------------------------------------------------------- robots and graph
def _robots(d: dict, min_separation: float) -> list[Robot]:
    if "robots" in d and "layout" in d:
        raise ScenarioError("give either [[robots]] or [layout], not both")
    if "layout" in d:
        return _layout(_table(d, "layout"), min_separation)
    raw = d.get("robots")
    if not isinstance(raw, list) or not raw:
        raise ScenarioError("robots: expected at least one [[robots]] entry (or a [layout] table)")
    out = []
    for n, r in enumerate(raw):
        where = f"robots[{n}]"
        if not isinstance(r, dict):
            raise ScenarioError(f"{where}: expected a table")
        _check_keys(r, {"id", "state", "join_at", "mavlink", "vehicle"}, where)
        rid = _int(r, "id", where, lo=0)
        state = _floats(r.get("state"), 4, f"{where}.state")
        if abs(state[3]) >= math.pi / 2:
            raise ScenarioError(f"{where}.state: steering angle {state[3]} must be inside (-pi/2, pi/2)")
        join = _num(r, "join_at", where, default=-1.0)
        mav = r.get("mavlink")
        if mav is not None and (not isinstance(mav, str) or not mav):
            raise ScenarioError(f"{where}.mavlink: expected a pymavlink connection string")
        if "vehicle" in r and mav is None:
            raise ScenarioError(f"{where}.vehicle: only a bridged robot (mavlink = ...) has its own vehicle; "
                                "simulated robots share [vehicle]")
        out.append(Robot(rid, state, join if join >= 0 else None, mav))
    ids = [r.id for r in out]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ScenarioError(f"robots: duplicate id(s) {dup}")
    return out


LAYOUT_DRAWS = 1000  # draws per robot before a random layout gives up on keeping the separation


def _separated_draws(rng: np.random.Generator, count: int, side: float, min_separation: float) -> list[tuple]:
    """``count`` points uniform in the square of ``side``, drawn one at a time, each drawn again while it is closer
    than ``min_separation`` to one drawn before (a layout that had no such pair is the same as without the rule)."""
    pts: list[tuple[float, float]] = []
    for n in range(count):
        for _ in range(LAYOUT_DRAWS):
            p = tuple(float(v) for v in rng.uniform(0, side, size=2))
            if all(math.hypot(p[0] - a, p[1] - b) >= min_separation for a, b in pts):
                break
        else:
            raise ScenarioError(f"layout: no place for robot {n + 1} of {count} at least {min_separation:g} m "
                                f"from the others in a square of {side:g} m after {LAYOUT_DRAWS} draws; "
                                "make layout.area larger")
        pts.append(p)
    return pts


def _layout(t: dict, min_separation: float) -> list[Robot]:
    _check_keys(t, {"kind", "count", "spacing", "seed", "heading", "area"}, "layout")
    kind = t.get("kind", "grid")
    count = _int(t, "count", "layout", lo=1)
    heading = _num(t, "heading", "layout", 0.0)
    if kind == "grid":
        spacing = _num(t, "spacing", "layout", 2.0, positive=True)
        cols = int(math.ceil(math.sqrt(count)))
        pts = [((k // cols) * spacing, (k % cols) * spacing) for k in range(count)]
    elif kind == "random":
        rng = np.random.default_rng(_int(t, "seed", "layout", 1))
        side = _num(t, "area", "layout", 2.0 * math.sqrt(count), positive=True)
        pts = _separated_draws(rng, count, side, min_separation)
    else:
        raise ScenarioError(f"layout.kind = {kind!r}: expected 'grid' or 'random'")
    return [Robot(k + 1, (float(x), float(y), heading, 0.0)) for k, (x, y) in enumerate(pts)]


def _graph(t: dict, robots: list[Robot]) -> list[tuple[int, int]]:
    kind = t.get("kind", "explicit" if "edges" in t else None)
    ids = [r.id for r in robots]
    idset = set(ids)
    if kind == "explicit":
        _check_keys(t, {"kind", "edges"}, "graph")
        raw = t.get("edges")
        if not isinstance(raw, list):
            raise ScenarioError("graph.edges: expected a list of [i, j] pairs")
        edges = []
        for n, e in enumerate(raw):
            if not (isinstance(e, list) and len(e) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                                for x in e)):
                raise ScenarioError(f"graph.edges[{n}]: expected [i, j] robot ids, got {e!r}")
            i, j = e
            if i == j:
                raise ScenarioError(f"graph.edges[{n}]: self-loop {i}-{j}")
            for x in (i, j):
                if x not in idset:
                    raise ScenarioError(f"graph.edges[{n}]: robot {x} is not in [[robots]]")
            edges.append((min(i, j), max(i, j)))
    elif kind == "ring":
        _check_keys(t, {"kind"}, "graph")
        edges = [(min(a, b), max(a, b)) for a, b in zip(ids, ids[1:] + ids[:1], strict=True) if a != b]
    elif kind in ("grid", "random_geometric"):
        _check_keys(t, {"kind", "radius"}, "graph")
        default = 2.0 * 1.01 if kind == "grid" else None
        radius = _num(t, "radius", "graph", default, positive=True)
        P = np.array([r.state[:2] for r in robots])
        from scipy.spatial import cKDTree

        pairs = cKDTree(P).query_pairs(radius, output_type="ndarray")
        edges = [(min(ids[a], ids[b]), max(ids[a], ids[b])) for a, b in pairs]
    else:
        raise ScenarioError(f"graph.kind = {kind!r}: expected explicit (with edges), ring, grid or "
                            "random_geometric")
    edges = sorted(set(edges))
    _require_connected(ids, edges)
    return edges


def _require_connected(ids: list[int], edges: list[tuple[int, int]]) -> None:
    if len(ids) == 1:
        return
    adj: dict[int, set[int]] = {i: set() for i in ids}
    for i, j in edges:
        adj[i].add(j)
        adj[j].add(i)
    seen, todo = {ids[0]}, [ids[0]]
    while todo:
        for j in adj[todo.pop()] - seen:
            seen.add(j)
            todo.append(j)
    if len(seen) != len(ids):
        missing = sorted(set(ids) - seen)[:10]
        raise ScenarioError(f"graph: not connected; robots {missing} cannot reach robot {ids[0]} "
                            "(the estimator needs a connected graph)")


def _faults(raw: Any, ids: set[int], edges: set[tuple[int, int]],
            hosts: tuple[HostSpec, ...] = ()) -> tuple[list[Fault], list[NetFault]]:
    """The robot faults (executed by the world) and the network faults (by swarm netlab), each in time order."""
    if raw is None:
        return [], []
    if not isinstance(raw, list):
        raise ScenarioError("faults: expected a list of [[faults]] tables")
    out, net = [], []
    for n, f in enumerate(raw):
        where = f"faults[{n}]"
        if not isinstance(f, dict):
            raise ScenarioError(f"{where}: expected a table")
        kind = f.get("kind")
        at = _num(f, "at", where, lo=0.0)
        if kind in NET_FAULT_KINDS:
            try:
                net.append(parse_net_fault(f, where, at, hosts))
            except HostsError as exc:
                raise ScenarioError(str(exc)) from None
            continue
        _check_keys(f, {"kind", "at", "robot", "link", "loss"}, where)
        if kind == "disable":
            rid = _int(f, "robot", where)
            if rid not in ids:
                raise ScenarioError(f"{where}.robot: robot {rid} is not in [[robots]]")
            out.append(Fault(kind, at, robot=rid))
        elif kind in ("cut", "restore"):
            link = f.get("link")
            if not (isinstance(link, list) and len(link) == 2 and all(isinstance(x, int) for x in link)):
                raise ScenarioError(f"{where}.link: expected [i, j]")
            key = (min(link), max(link))
            if key not in edges:
                raise ScenarioError(f"{where}.link: {link} is not an edge of the graph")
            out.append(Fault(kind, at, link=key))
        elif kind == "loss":
            out.append(Fault(kind, at, loss=_num(f, "loss", where, lo=0.0, hi=1.0)))
        else:
            raise ScenarioError(f"{where}.kind = {kind!r}: expected disable, cut, restore or loss, or a network "
                                f"fault ({', '.join(NET_FAULT_KINDS)})")
    return sorted(out, key=lambda x: x.at), sorted(net, key=lambda x: x.at)


# ----------------------------------------------------------------------------- safety
SEPARATION_MARGIN_M = 0.1  # the default separation: the two largest radii and this margin


def _point_list(v: Any, where: str) -> list[tuple[float, float]]:
    if not isinstance(v, list):
        raise ScenarioError(f"{where}: expected a list of [x, y] points")
    return [_floats(p, 2, f"{where}[{n}]") for n, p in enumerate(v)]


def _polygon(v: Any, where: str) -> Polygon:
    try:
        return convex_polygon(_point_list(v, where), where)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


def _obstacles(raw: Any) -> tuple[Obstacle, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ScenarioError("obstacles: expected a list of [[obstacles]] tables")
    out: list[Obstacle] = []
    for n, o in enumerate(raw):
        where = f"obstacles[{n}]"
        if not isinstance(o, dict):
            raise ScenarioError(f"{where}: expected a table")
        kind = o.get("kind")
        if kind == "circle":
            _check_keys(o, {"kind", "centre", "radius_m"}, where)
            x, y = _floats(o.get("centre"), 2, f"{where}.centre")
            out.append(Circle(x, y, _num(o, "radius_m", where, positive=True)))
        elif kind == "polygon":
            _check_keys(o, {"kind", "vertices"}, where)
            out.append(_polygon(o.get("vertices"), f"{where}.vertices"))
        else:
            raise ScenarioError(f"{where}.kind = {kind!r}: expected 'circle' or 'polygon'")
    return tuple(out)


def _safety(t: dict, radii: list[float], obstacles: Any) -> SafetyParams:
    where = "safety"
    _check_keys(t, {"enabled", "min_separation_m", "rate_per_s", "range_m", "stop_distance_m", "silent_after_s",
                    "blocked_after_s", "speed_margin_mps", "speed_up_mps2", "fence"}, where)
    enabled = t.get("enabled", SafetyParams.enabled)
    if not isinstance(enabled, bool):
        raise ScenarioError(f"safety.enabled: expected true or false, got {enabled!r}")
    two = sorted(radii)[-2:] if len(radii) > 1 else radii * 2
    least = sum(two)
    sep = _num(t, "min_separation_m", where, least + SEPARATION_MARGIN_M, positive=True)
    if sep < least:
        raise ScenarioError(f"safety.min_separation_m = {sep:g} m is below the sum of the two largest robot radii "
                            f"({two[0]:g} + {two[1]:g} m): two robots that far apart would touch")
    return SafetyParams(
        enabled=enabled, min_separation=sep,
        rate=_num(t, "rate_per_s", where, SafetyParams.rate, positive=True),
        range_m=_num(t, "range_m", where, SafetyParams.range_m, positive=True),
        stop_distance=_num(t, "stop_distance_m", where, SafetyParams.stop_distance, lo=0.0),
        silent_after_s=_num(t, "silent_after_s", where, SafetyParams.silent_after_s, positive=True),
        blocked_after_s=_num(t, "blocked_after_s", where, SafetyParams.blocked_after_s, positive=True),
        # above zero: a robot whose words said it stands could otherwise never move again
        speed_margin=_num(t, "speed_margin_mps", where, SafetyParams.speed_margin, positive=True),
        speed_up=_num(t, "speed_up_mps2", where, SafetyParams.speed_up, lo=0.0),
        fence=None if "fence" not in t else _polygon(t["fence"], "safety.fence"),
        obstacles=_obstacles(obstacles))


def _check_start(sc: Scenario) -> None:
    """Refuse a start the safety filter cannot hold: two robots closer than the separation, a robot touching an
    obstacle or outside the fence (the robots that start the mission; late ones are judged as they join)."""
    p = sc.safety
    if not p.enabled:
        return
    start = [r for r in sc.robots if r.join_at is None]
    q = {r.id: output(np.array(r.state), sc.vehicle_of(r.id)) for r in start}
    radius = {r.id: sc.vehicle_of(r.id).radius for r in start}
    for a, i in enumerate(start):
        for j in start[a + 1:]:
            d = float(np.hypot(*(q[i.id] - q[j.id])))
            if d < max(p.min_separation, radius[i.id] + radius[j.id]) - 1e-9:
                raise ScenarioError(f"robots {i.id} and {j.id} start {d:.3f} m apart (their look-ahead points), "
                                    f"closer than safety.min_separation_m = {p.min_separation:g} m")
    for rid, (x, y) in q.items():
        for n, ob in enumerate(p.obstacles):
            gap = (math.hypot(x - ob.x, y - ob.y) - ob.radius if isinstance(ob, Circle)
                   else polygon_distance(ob, x, y)[0]) - radius[rid]
            if gap < 0:
                raise ScenarioError(f"robot {rid} starts {-gap:.3f} m inside obstacles[{n}] (with its radius)")
        if p.fence is not None and (gap := -polygon_distance(p.fence, x, y)[0] - radius[rid]) < 0:
            raise ScenarioError(f"robot {rid} starts {-gap:.3f} m outside safety.fence (with its radius)")


def safety_warnings(sc: Scenario, traj: Trajectory | None = None, samples: int = 601) -> list[str]:
    """What the desired trajectory asks that the robots cannot do while they keep the separation and the fence,
    by conditions every formation must meet (docs/safety.md): the filter then holds them back.

    - ``N`` discs of radius ``rho = D / 2`` that do not overlap have ``s1 + s2 >= (N - 1) rho^2 / 2`` (the polar
      moment of their union is at least that of one disc of the same area), so a shape with less spread cannot be
      taken at separation ``D``.
    - The centroid of points inside a convex fence is inside it, ``radius`` in from every edge."""
    p, traj = sc.safety, traj or sc.trajectory
    if not p.enabled:
        return []
    t = np.linspace(max(traj.start, 0.0), sc.duration_s, samples)
    zeta, _ = traj.evaluate(t)
    out = []
    n = len(sc.robots)
    least = (n - 1) * (p.min_separation / 2) ** 2 / 2
    spread = zeta[:, S1] + zeta[:, S2]
    if n > 1 and (k := int(np.argmin(spread))) >= 0 and spread[k] < least:
        out.append(f"the desired spread s1 + s2 = {spread[k]:.3g} m^2 at t = {t[k]:.1f} s is below the "
                   f"{least:.3g} m^2 that {n} robots need at {p.min_separation:g} m apart: the filter will hold "
                   "them apart and the shape will not be reached")
    if p.fence is not None:
        r = max(sc.vehicle_of(i).radius for i in sc.ids)
        gaps = np.array([-polygon_distance(p.fence, float(x), float(y))[0] - r for x, y in zeta[:, :2]])
        if (k := int(np.argmin(gaps))) >= 0 and gaps[k] < 0:
            out.append(f"the desired centre ({zeta[k, 0]:.2f}, {zeta[k, 1]:.2f}) at t = {t[k]:.1f} s is "
                       f"{-gaps[k]:.2f} m outside safety.fence (less {r:g} m of robot radius): the robots will "
                       "stop at the fence")
    return out


# ----------------------------------------------------------------------------- top level
TOP_KEYS = {"name", "duration_s", "metrics", "rates", "vehicle", "gains", "estimator", "trajectory", "graph",
            "robots", "layout", "faults", "radio", "network", "frame", "hosts", "security", "safety", "obstacles"}


SIMULATED_BY = ("world", "agent")  # [vehicle] simulated_by


def _vehicle(v: dict, where: str, base: VehicleParams, own: bool = False) -> VehicleParams:
    """A vehicle table over ``base``. A robot's own table may not move the lookahead point: it is where the swarm's
    model puts each robot's controlled point, shared by all."""
    keys = {"wheelbase_m", "max_speed_mps", "max_steering_rad", "max_steering_rate_radps", "radius_m"}
    _check_keys(v, keys if own else keys | {"lookahead_m", "simulated_by"}, where)
    try:
        return VehicleParams(
            wheelbase=_num(v, "wheelbase_m", where, base.wheelbase, positive=True),
            lookahead=_num(v, "lookahead_m", where, base.lookahead),
            max_speed=_num(v, "max_speed_mps", where, base.max_speed, positive=True),
            max_steering=_num(v, "max_steering_rad", where, base.max_steering, positive=True),
            max_steering_rate=_num(v, "max_steering_rate_radps", where, base.max_steering_rate, positive=True),
            radius=_num(v, "radius_m", where, base.radius, positive=True),
        )
    except ValueError as exc:
        raise ScenarioError(f"{where}: {exc}" if own else str(exc)) from None


def from_dict(d: dict, source: str = "<dict>", base_dir: Path | None = None) -> Scenario:
    """The scenario of table ``d``; a relative path in it (``security.keys``) is relative to ``base_dir``."""
    if not isinstance(d, dict):
        raise ScenarioError("scenario must be a TOML table")
    _check_keys(d, TOP_KEYS, "scenario")
    name = d.get("name", "swarm")
    if not isinstance(name, str) or not name.replace("-", "").replace("_", "").isalnum() or len(name) > 64:
        raise ScenarioError(f"name: {name!r} must be 1-64 characters of letters, digits, '-' and '_'")
    # the separation a random layout keeps: [safety]'s, or its default from the swarm's radius (own radii are
    # for bridged robots, which a layout does not place)
    layout_sep = _num(_table(d, "safety"), "min_separation_m", "safety",
                      2 * _num(_table(d, "vehicle"), "radius_m", "vehicle", VehicleParams.radius, positive=True)
                      + SEPARATION_MARGIN_M, positive=True)
    robots = _robots(d, layout_sep if _table(d, "safety").get("enabled", SafetyParams.enabled) is True else 0.0)
    ids = [r.id for r in robots]
    edges = _graph(_table(d, "graph"), robots)

    rates = _table(d, "rates")
    _check_keys(rates, {"control_hz", "reference_hz", "warmup_s"}, "rates")
    metrics = _table(d, "metrics")
    _check_keys(metrics, {"window_start_s"}, "metrics")

    simulated_by = _table(d, "vehicle").get("simulated_by", "world")
    if simulated_by not in SIMULATED_BY:
        raise ScenarioError(f"vehicle.simulated_by: {simulated_by!r} must be one of {list(SIMULATED_BY)} (who "
                            "integrates a simulated vehicle: the world, or the robot's own agent)")
    vehicle = _vehicle(_table(d, "vehicle"), "vehicle", VehicleParams())
    for n, r in enumerate(d.get("robots") or []):
        if "vehicle" in r:
            own = _vehicle(_table(r, "vehicle", f"robots[{n}]."), f"robots[{n}].vehicle", vehicle, own=True)
            robots[n] = replace(robots[n], vehicle=own)

    g = _table(d, "gains")
    _check_keys(g, {"kbar", "kchk"}, "gains")
    kbar = _floats(g.get("kbar", [2.5, 2.5, 3.0, 0.06, 0.08]), 5, "gains.kbar")
    if any(k < 0 for k in kbar):
        raise ScenarioError("gains.kbar: gains must be >= 0")
    kchk = _num(g, "kchk", "gains", 0.0008, lo=0.0)

    e = _table(d, "estimator")
    _check_keys(e, {"rho", "c", "beta", "settle_tol", "spread_floor", "frame", "anchor_interval_s", "anchor_tol"},
                "estimator")
    try:
        est = EstimatorParams(
            rho=_num(e, "rho", "estimator", 79.0, positive=True),
            c=_num(e, "c", "estimator", 2.0, positive=True),
            beta=_num(e, "beta", "estimator", EstimatorParams.beta, positive=True, hi=1.0),
            settle_tol=_num(e, "settle_tol", "estimator", 0.05, positive=True),
            spread_floor=_num(e, "spread_floor", "estimator", 0.05, positive=True),
            frame=str(e.get("frame", "formation")),
            anchor_interval_s=_num(e, "anchor_interval_s", "estimator", 2.0, lo=0.0),
            anchor_tol=_num(e, "anchor_tol", "estimator", 0.02, positive=True),
        )
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None

    try:
        traj = trajectory_from_dict(d.get("trajectory", {"kind": "winding_road"}))
    except TrajectoryError as exc:
        raise ScenarioError(str(exc)) from None

    r = _table(d, "radio")
    _check_keys(r, {"loss", "delay_s", "jitter_s", "burst", "links", "seed"}, "radio")
    burst = _table(r, "burst", "radio.")
    _check_keys(burst, {"mean_length"}, "radio.burst")
    link_loss = []
    for n, ll in enumerate(r.get("links", [])):
        where = f"radio.links[{n}]"
        if not isinstance(ll, dict):
            raise ScenarioError(f"{where}: expected a table with link = [i, j] and loss")
        _check_keys(ll, {"link", "loss"}, where)
        link = ll.get("link")
        if not (isinstance(link, list) and len(link) == 2 and (min(link), max(link)) in set(edges)):
            raise ScenarioError(f"{where}.link: expected [i, j], an edge of the graph")
        link_loss.append((min(link), max(link), _num(ll, "loss", where, lo=0.0, hi=1.0)))
    radio = Radio(loss=_num(r, "loss", "radio", 0.0, lo=0.0, hi=1.0),
                  delay_s=_num(r, "delay_s", "radio", 0.0, lo=0.0, hi=5.0),
                  jitter_s=_num(r, "jitter_s", "radio", 0.0, lo=0.0, hi=5.0),
                  burst_length=_num(burst, "mean_length", "radio.burst", 1.0, lo=1.0, hi=1e6),
                  link_loss=tuple(link_loss), seed=_int(r, "seed", "radio", 1))

    nw = _table(d, "network")
    _check_keys(nw, {"router", "lease_ms", "router_lease_ms", "neighbour_timeout_s", "state_timeout_s", "hosts",
                     "link", "consensus_copies", "tcp_rto_max_ms"}, "network")
    link = nw.get("link", "tcp")
    if link not in ("tcp", "tcp+udp"):
        raise ScenarioError(f"network.link = {link!r}: expected 'tcp' or 'tcp+udp'")
    router = nw.get("router", "tcp/127.0.0.1:7447")
    if not isinstance(router, str) or "/" not in router:
        raise ScenarioError(f"network.router: {router!r} must be a zenoh endpoint like tcp/127.0.0.1:7447")
    hosts = nw.get("hosts", [])
    if not isinstance(hosts, list) or not all(isinstance(h, dict) for h in hosts):
        raise ScenarioError("network.hosts: expected a list of tables")
    network = Network(router=router, lease_ms=_int(nw, "lease_ms", "network", 1000, lo=100),
                      router_lease_ms=_int(nw, "router_lease_ms", "network", 1000, lo=100, hi=600000),
                      neighbour_timeout_s=_num(nw, "neighbour_timeout_s", "network", 0.5, positive=True),
                      state_timeout_s=_num(nw, "state_timeout_s", "network", 0.25, positive=True),
                      hosts=tuple(hosts), link=link,
                      consensus_copies=_int(nw, "consensus_copies", "network", 1, lo=1, hi=MAX_CONSENSUS_COPIES),
                      tcp_rto_max_ms=_int(nw, "tcp_rto_max_ms", "network", 1000, lo=1000, hi=120000))

    sec = _table(d, "security")
    _check_keys(sec, {"keys"}, "security")
    keys = sec.get("keys")
    if keys is not None and (not isinstance(keys, str) or not keys.strip()):
        raise ScenarioError(f"security.keys: {keys!r} must be the path of a keys folder (swarm keys init DIR)")
    security = Security(keys=None if keys is None else (base_dir or Path()) / keys)

    fr = _table(d, "frame")
    _check_keys(fr, {"datum"}, "frame")
    datum = _floats(fr.get("datum", list(SITL_HOME)), 3, "frame.datum")
    if not (-90 <= datum[0] <= 90 and -180 <= datum[1] <= 180):
        raise ScenarioError(f"frame.datum: latitude/longitude {datum[:2]} out of range")

    try:
        hosts = parse_hosts(d.get("hosts"), ids)
    except HostsError as exc:
        raise ScenarioError(str(exc)) from None
    faults, net_faults = _faults(d.get("faults"), set(ids), set(edges), hosts)

    sc = Scenario(
        name=name, datum=datum, robots=tuple(robots), edges=tuple(edges), trajectory=traj, kbar=kbar, kchk=kchk,
        vehicle=vehicle, estimator=est,
        rate_hz=_num(rates, "control_hz", "rates", 50.0, positive=True, hi=2000.0),
        reference_hz=_num(rates, "reference_hz", "rates", 1000.0, positive=True, hi=100000.0),
        warmup_s=_num(rates, "warmup_s", "rates", 2.0, lo=0.0),
        duration_s=_num(d, "duration_s", "scenario", 60.0, positive=True),
        metric_start_s=_num(metrics, "window_start_s", "metrics", 30.0, lo=0.0),
        faults=tuple(faults), radio=radio, network=network, security=security, source=source, hosts=hosts,
        net_faults=tuple(net_faults), vehicles_simulated_by=simulated_by,
        safety=_safety(_table(d, "safety"), [(r.vehicle or vehicle).radius for r in robots], d.get("obstacles")),
    )
    _check_start(sc)
    if sc.metric_start_s >= sc.duration_s:
        raise ScenarioError(f"metrics.window_start_s = {sc.metric_start_s} must be below duration_s = "
                            f"{sc.duration_s}")
    return sc


def paper() -> Scenario:
    """The paper's scenario, built in (docs/scenario.md)."""
    return from_dict(tomllib.loads(PAPER_TOML), source="built-in paper scenario")


def load_table(path: str | Path | None) -> dict:
    """The raw TOML table of a scenario file; ``None`` or ``"paper"`` gives the built-in paper scenario."""
    if path is None or str(path) == "paper":
        return tomllib.loads(PAPER_TOML)
    p = Path(path)
    if not p.is_file():
        raise ScenarioError(f"scenario file {p} does not exist")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from None


def override_table(d: dict, duration: float | None = None, loss: float | None = None) -> dict:
    """The command lines' ``--duration`` and ``--loss``, applied to the table (validated with the rest)."""
    d = dict(d)
    if duration is not None:
        d["duration_s"] = duration
    if loss is not None:
        d["radio"] = {**d.get("radio", {}), "loss": loss}
    return d


def load(path: str | Path | None, duration: float | None = None, loss: float | None = None) -> Scenario:
    """Load a scenario file (``None``/``"paper"``: the built-in one), with optional overrides."""
    source = "built-in paper scenario" if path is None or str(path) == "paper" else str(path)
    try:
        base = None if source.startswith("built-in") else Path(path).parent
        return from_dict(override_table(load_table(path), duration, loss), source=source, base_dir=base)
    except ScenarioError as exc:
        if source.startswith("built-in"):
            raise
        raise ScenarioError(f"{path}: {exc}") from None


def dump_toml(d: dict, prefix: str = "") -> str:
    """A small TOML writer for scenario tables (scalars, lists, tables, arrays of tables)."""
    def val(v):
        if isinstance(v, np.generic):  # a number computed with numpy: its Python value
            v = v.item()
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, (int, float)):
            return repr(v)
        raise TypeError(f"cannot write {type(v).__name__} {v!r} as a TOML value")

    lines, tables, arrays = [], [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {val(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in tables:
        out += f"\n[{prefix}{k}]\n" + dump_toml(v, f"{prefix}{k}.")
    for k, v in arrays:
        for item in v:
            out += f"\n[[{prefix}{k}]]\n" + dump_toml(item, f"{prefix}{k}.")
    return out
