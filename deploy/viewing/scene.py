"""The swarm as a Foxglove scene, built from what the swarm already publishes (no extra work for agents).

:class:`SwarmScene` folds decoded messages (agents' telemetry, the world's events and radio model,
liveliness) into a model of the swarm and, at most ``rate_hz`` times a second, turns it into messages
of Foxglove's well-known schemas, encoded by the Foxglove SDK:

=====================  =================  ==================================================================
topic                  schema             what
=====================  =================  ==================================================================
``/scene/robots``      SceneUpdate        ``robot/<id>``: body and heading at the output point q, a label;
                                          coloured by status (tracking, settling, isolated, failed, lost)
``/scene/trails``      SceneUpdate        ``trail/<id>``: q over the last ``trail_s`` seconds
``/scene/shapes``      SceneUpdate        ``shape/true`` (Phi of the alive robots' q), ``shape/desired``
                                          (zeta(t)), drawn as the superellipse of ``core.shape.shape_curve``
``/scene/estimates``   SceneUpdate        ``estimate/<id>``: each robot's estimated shape (its own topic, so
                                          it toggles on and off in the 3D panel)
``/scene/graph``       SceneUpdate        ``graph/links``: edges coloured by link health (two-way, one-way,
                                          down)
``/tf``                FrameTransforms    ``swarm`` -> ``robot_<id>``, ``shape``, ``desired``
``/scene/metrics``     JSON               tracking error, estimator error, invariant, loop jitter, drops
``/scene/log``         Log                world events and robot status changes, as they happen
=====================  =================  ==================================================================

Everything is in the swarm's east-north frame ``swarm`` (z up). Timestamps and log times are the wall
time the scene was built (ns), the time base Foxglove uses for live data and the recorder for ``log_time``;
the mission time is in the metrics message. The same :class:`Frame` records go into the recorder's MCAP
(``deploy/recording/record.py``) and over Foxglove's WebSocket protocol (``deploy/viewing/view.py``).
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from foxglove import Schema
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from swarmshape.core.control import OPERATOR_STOPPED
from swarmshape.core.safety import Circle, SafetyParams
from swarmshape.core.shape import MU_X, MU_Y, S1, S2, SHAPE_NAMES, THETA, abstract_shape, shape_curve, wrap_axis

SCENE_HZ = 10.0  # scene rate: the 3D view needs no more, and it keeps the recorder's cost small
TRAIL_S = 5.0
FRAME = "swarm"
STALE_S = 1.0  # a robot whose telemetry is older than this (wall time) is drawn as lost
CURVE_POINTS = 73  # points of a drawn shape (every 5 degrees)

TOPIC_ROBOTS, TOPIC_TRAILS, TOPIC_SHAPES = "/scene/robots", "/scene/trails", "/scene/shapes"
FENCE_COLOUR = (1.0, 0.35, 0.1)  # the fence and the obstacles
TOPIC_ESTIMATES, TOPIC_GRAPH, TOPIC_TF = "/scene/estimates", "/scene/graph", "/tf"
TOPIC_METRICS, TOPIC_LOG = "/scene/metrics", "/scene/log"

_NULLABLE = {"type": ["number", "null"]}
METRICS_SCHEMA: dict[str, Any] = {
    "title": "swarmshape.scene_metrics", "type": "object",
    "properties": {
        "t": {"type": "number", "description": "mission time of the latest telemetry (s)"},
        "alive": {"type": "integer"}, "robots": {"type": "integer"},
        "tracking_error": {"type": "object", "description": "zeta - Phi(q of the alive robots), theta mod pi",
                           "properties": {n: _NULLABLE for n in SHAPE_NAMES}},
        "tracking_error_centre_m": _NULLABLE,
        "estimator_error": {"type": "object", "description": "max over alive robots of |estimate - Phi|",
                            "properties": {n: _NULLABLE for n in ("centre_m", "theta", "s2", "s1")}},
        "invariant": {**_NULLABLE, "description": "max over channels of |mean gamma - mean z| at tick invariant_k"},
        "invariant_k": {"type": ["integer", "null"]},
        "jitter_p50_ms": _NULLABLE, "jitter_p99_ms": _NULLABLE,
        "skipped": {"type": "integer", "description": "ticks the agents skipped, summed"},
        "drops": {"type": "integer", "description": "messages the agents dropped as invalid, summed"},
        "radio_lost": {"type": "integer", "description": "messages the radio model dropped, summed"},
        "links": {"type": "object", "properties": {k: {"type": "integer"} for k in ("two_way", "one_way", "down")}},
    },
}


class Channel(NamedTuple):
    """One scene topic: its schema and message encoding (protobuf for Foxglove's schemas, or json)."""

    topic: str
    schema: Schema
    encoding: str


def _sdk_channel(topic: str, cls: Any) -> Channel:
    return Channel(topic, cls.get_schema(), "protobuf")


CHANNELS: dict[str, Channel] = {c.topic: c for c in (
    _sdk_channel(TOPIC_ROBOTS, SceneUpdate), _sdk_channel(TOPIC_TRAILS, SceneUpdate),
    _sdk_channel(TOPIC_SHAPES, SceneUpdate), _sdk_channel(TOPIC_ESTIMATES, SceneUpdate),
    _sdk_channel(TOPIC_GRAPH, SceneUpdate), _sdk_channel(TOPIC_TF, FrameTransforms),
    Channel(TOPIC_METRICS, Schema(name="swarmshape.scene_metrics", encoding="jsonschema",
                                  data=json.dumps(METRICS_SCHEMA).encode()), "json"),
    _sdk_channel(TOPIC_LOG, Log),
)}


class Frame(NamedTuple):
    """One encoded scene message."""

    topic: str
    log_time: int  # ns
    data: bytes


# ----------------------------------------------------------------------------- colours and statuses
def _rgba(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


STATUS_COLOURS = {
    "tracking": (0.20, 0.75, 0.35), "settling": (0.35, 0.55, 0.95), "warmup": (0.55, 0.55, 0.75),
    "stale_state": (0.95, 0.75, 0.10), "vehicle_fault": (0.95, 0.75, 0.10), "isolated": (1.0, 0.50, 0.0),
    "failed": (0.90, 0.10, 0.10), "lost": (0.45, 0.45, 0.45),
    OPERATOR_STOPPED: (0.65, 0.25, 0.85),
}
LINK_COLOURS = {"two_way": (0.20, 0.80, 0.40), "one_way": (1.0, 0.60, 0.0), "down": (0.90, 0.10, 0.10)}
TRUE_COLOUR, DESIRED_COLOUR, ESTIMATE_COLOUR = (1.0, 0.85, 0.1), (0.85, 0.30, 0.95), (0.30, 0.70, 1.0)
_MARKED = {"failed", "lost", "isolated", OPERATOR_STOPPED}  # statuses the label spells out


def _ts(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _yaw(angle: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(angle / 2), w=math.cos(angle / 2))


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_yaw(yaw))


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


# ----------------------------------------------------------------------------- the swarm model
@dataclass
class _Robot:
    q: np.ndarray
    heading: float
    mode: str
    k: int
    estimate: np.ndarray
    neighbours: list[int]
    stats: dict[str, Any]
    seen_ns: int
    trail: deque = field(default_factory=deque)  # (wall ns, x, y), one per scene frame
    history: dict[int, tuple[list[float], list[float]]] = field(default_factory=dict)  # k -> (gamma, z)
    status: str = ""


@dataclass(frozen=True)
class SafetyField:
    """What the safety filter keeps, drawn in the scene: each robot's disc, the fence and the obstacles."""

    radius: dict[int, float]  # robot id -> its disc's radius (m)
    safety: SafetyParams

    @classmethod
    def of(cls, sc: Any) -> SafetyField:
        """The field of a scenario (swarmshape.scenario.Scenario)."""
        return cls({i: sc.vehicle_of(i).radius for i in sc.ids}, sc.safety)

    def entities(self, ts: Timestamp) -> list[SceneEntity]:
        out = []
        if self.safety.fence is not None:
            pts = [*self.safety.fence.vertices, self.safety.fence.vertices[0]]
            out.append(SceneEntity(timestamp=ts, frame_id=FRAME, id="safety/fence", lines=[LinePrimitive(
                type=LinePrimitiveLineType.LineStrip, thickness=0.08, color=_rgba(*FENCE_COLOUR),
                points=[Point3(x=x, y=y, z=0.0) for x, y in pts])]))
        for n, ob in enumerate(self.safety.obstacles):
            if isinstance(ob, Circle):
                prim = {"cylinders": [CylinderPrimitive(pose=_pose(ob.x, ob.y, 0.1), size=Vector3(
                    x=2 * ob.radius, y=2 * ob.radius, z=0.2), bottom_scale=1.0, top_scale=1.0,
                    color=_rgba(*FENCE_COLOUR, 0.8))]}
            else:
                pts = [*ob.vertices, ob.vertices[0]]
                prim = {"lines": [LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.08,
                                                color=_rgba(*FENCE_COLOUR), points=[Point3(x=x, y=y, z=0.0)
                                                                                     for x, y in pts])]}
            out.append(SceneEntity(timestamp=ts, frame_id=FRAME, id=f"safety/obstacle/{n}", **prim))
        return out


class SwarmScene:
    """The swarm's scene; feed it with :meth:`telemetry`, :meth:`event`, :meth:`radio`, :meth:`alive`,
    take messages with :meth:`frame` when :meth:`due`. With a :class:`SafetyField` it also draws each robot's
    safety disc, the fence and the obstacles."""

    def __init__(self, rate_hz: float = SCENE_HZ, trail_s: float = TRAIL_S, field: SafetyField | None = None):
        self.field = field
        if not rate_hz > 0:
            raise ValueError(f"scene rate must be > 0, got {rate_hz}")
        self.period_ns = int(1e9 / rate_hz)
        self.trail_ns = int(trail_s * 1e9)
        self.robots: dict[int, _Robot] = {}
        self.failed: set[int] = set()  # disabled by the world
        self.gone: set[int] = set()  # liveliness token withdrawn
        self.cut: set[tuple[int, int]] = set()
        self.edges_seen: set[tuple[int, int]] = set()
        self.zeta: np.ndarray | None = None
        self.zeta_k = -(2**62)
        self.t = 0.0
        self._next_ns: int | None = None
        self._logs: list[tuple[int, LogLevel, str, str]] = []
        self.frames = 0
        self._input_ns = 0  # receive time of the newest telemetry taken: a frame is never older than its inputs

    # ------------------------------------------------------------------ input
    def telemetry(self, rid: int, m: dict[str, Any], wall_ns: int) -> None:
        """A decoded agent telemetry message."""
        self._input_ns = max(self._input_ns, wall_ns)
        r = self.robots.get(rid)
        q, est = np.asarray(m["q"], dtype=float), np.asarray(m["estimate"], dtype=float)
        if r is None:
            r = self.robots[rid] = _Robot(q, m["heading"], m["mode"], m["k"], est, m["neighbours"], m["stats"],
                                          wall_ns)
            self._log(wall_ns, LogLevel.Info, f"robot/{rid}", f"robot {rid} reports (mode {m['mode']})")
        elif m["k"] < r.k:
            return  # an older tick arriving late: the view keeps the latest
        r.q, r.heading, r.mode, r.k, r.estimate = q, m["heading"], m["mode"], m["k"], est
        r.neighbours, r.stats, r.seen_ns = m["neighbours"], m["stats"], wall_ns
        self.gone.discard(rid)
        r.history[m["k"]] = (m["gamma"], m["z"])
        if len(r.history) > 16:
            del r.history[min(r.history)]
        for j in m["neighbours"]:
            self.edges_seen.add((min(rid, j), max(rid, j)))
        if m["k"] >= self.zeta_k:
            self.zeta, self.zeta_k, self.t = np.asarray(m["zeta"], dtype=float), m["k"], m["mission_t"]

    def event(self, m: dict[str, Any], wall_ns: int) -> None:
        """A world event (a fault that took effect, the end)."""
        detail = m["detail"]
        if m["kind"] == "disable" and isinstance(detail.get("robot"), int):
            self.failed.add(detail["robot"])
        text = ", ".join(f"{k} {v}" for k, v in detail.items())
        level = LogLevel.Warning if m["kind"] in ("disable", "cut", "loss") else LogLevel.Info
        self._log(wall_ns, level, "world", f"t = {m['t']:.2f} s: {m['kind']}{' ' + text if text else ''}")

    def radio(self, m: dict[str, Any]) -> None:
        """The world's radio model: disabled robots and cut links."""
        self.failed |= set(m["disabled"])
        self.cut = {(min(i, j), max(i, j)) for i, j in m["cut"]}

    def alive(self, rid: int, alive: bool, wall_ns: int) -> None:
        """A liveliness token appeared or went."""
        if alive:
            self.gone.discard(rid)
        elif rid not in self.gone:
            self.gone.add(rid)
            self._log(wall_ns, LogLevel.Warning, f"robot/{rid}", f"robot {rid}: liveliness token gone")

    def _log(self, ns: int, level: LogLevel, name: str, text: str) -> None:
        self._logs.append((ns, level, name, text))

    # ------------------------------------------------------------------ derived state
    def _status(self, rid: int, r: _Robot, now_ns: int) -> str:
        if rid in self.failed:
            return "failed"
        if rid in self.gone or now_ns - r.seen_ns > STALE_S * 1e9:
            return "lost"
        return r.mode if r.mode in STATUS_COLOURS else "settling"

    def alive_ids(self) -> list[int]:
        """Robots that make up the swarm's shape now: reporting, not failed, not lost."""
        return sorted(rid for rid, r in self.robots.items() if r.status not in ("failed", "lost"))

    def _links(self) -> dict[tuple[int, int], str]:
        out = {}
        for i, j in sorted(self.edges_seen):
            ri, rj = self.robots.get(i), self.robots.get(j)
            if ri is None or rj is None or {ri.status, rj.status} & {"failed", "lost"} or (i, j) in self.cut:
                out[(i, j)] = "down"
                continue
            a, b = j in ri.neighbours, i in rj.neighbours
            out[(i, j)] = "two_way" if a and b else "one_way" if a or b else "down"
        return out

    def _invariant(self) -> tuple[float | None, int | None]:
        """Over the robots that report, at the latest tick all of them have in their history."""
        running = [r for r in self.robots.values() if r.status != "lost"]
        if not running:
            return None, None
        common = set(running[0].history).intersection(*(r.history for r in running[1:]))
        if not common:
            return None, None
        k = max(common)
        g = np.array([r.history[k][0] for r in running])
        z = np.array([r.history[k][1] for r in running])
        return float(np.max(np.abs(g.mean(axis=0) - z.mean(axis=0)))), k

    # ------------------------------------------------------------------ output
    def due(self, now_ns: int) -> bool:
        return self._next_ns is None or now_ns >= self._next_ns

    def seconds_to_next(self, now_ns: int) -> float:
        """How long until the next frame is due (0 if it is)."""
        return 0.0 if self._next_ns is None else max(0.0, (self._next_ns - now_ns) / 1e9)

    def frame(self, now_ns: int) -> list[Frame]:
        """Every scene message for now; call when :meth:`due` (the log messages are also flushed here)."""
        now_ns = max(now_ns, self._input_ns)
        # deadline-based: frames stay on a steady grid; after a stall longer than a period, restart it from now
        late = self._next_ns is None or now_ns - self._next_ns >= self.period_ns
        self._next_ns = now_ns + self.period_ns if late else self._next_ns + self.period_ns
        self.frames += 1
        for rid, r in self.robots.items():
            status = self._status(rid, r, now_ns)
            if status != r.status and r.status:
                level = LogLevel.Warning if status in _MARKED else LogLevel.Info
                self._log(now_ns, level, f"robot/{rid}", f"robot {rid}: {r.status} -> {status}")
            r.status = status
            r.trail.append((now_ns, float(r.q[0]), float(r.q[1])))
            while r.trail and r.trail[0][0] < now_ns - self.trail_ns:
                r.trail.popleft()
        out = [Frame(TOPIC_LOG, ns, Log(timestamp=_ts(ns), level=lv, name=name, message=text).encode())
               for ns, lv, name, text in self._logs]
        self._logs.clear()
        if not self.robots:
            return out
        ts = _ts(now_ns)
        alive = self.alive_ids()
        true_shape = abstract_shape(np.array([self.robots[i].q for i in alive])) if len(alive) >= 2 else None
        links = self._links()
        out += [
            Frame(TOPIC_ROBOTS, now_ns, SceneUpdate(entities=[self._robot(rid, r, ts) for rid, r in
                                                              sorted(self.robots.items())]).encode()),
            Frame(TOPIC_TRAILS, now_ns, SceneUpdate(entities=[self._trail(rid, r, ts) for rid, r in
                                                              sorted(self.robots.items())]).encode()),
            Frame(TOPIC_SHAPES, now_ns, SceneUpdate(entities=self._shapes(true_shape, ts)).encode()),
            Frame(TOPIC_ESTIMATES, now_ns, SceneUpdate(entities=[
                _shape_entity(f"estimate/{rid}", self.robots[rid].estimate, ESTIMATE_COLOUR, 0.02, 0.6, ts,
                              {"robot": str(rid)}) for rid in alive]).encode()),
            Frame(TOPIC_GRAPH, now_ns, SceneUpdate(entities=[self._graph(links, ts)]).encode()),
            Frame(TOPIC_TF, now_ns, self._transforms(true_shape, ts).encode()),
            Frame(TOPIC_METRICS, now_ns, json.dumps(self._metrics(alive, true_shape, links),
                                                    separators=(",", ":")).encode()),
        ]
        return out

    def _robot(self, rid: int, r: _Robot, ts: Timestamp) -> SceneEntity:
        rgb = STATUS_COLOURS[r.status]
        x, y, h = float(r.q[0]), float(r.q[1]), float(r.heading)
        label = f"{rid} {r.status.upper()}" if r.status in _MARKED else str(rid)
        ex, ey = math.cos(h), math.sin(h)
        return SceneEntity(
            timestamp=ts, frame_id=FRAME, id=f"robot/{rid}",
            metadata=[KeyValuePair(key="robot", value=str(rid)), KeyValuePair(key="status", value=r.status),
                      KeyValuePair(key="mode", value=r.mode), KeyValuePair(key="k", value=str(r.k))],
            cubes=[CubePrimitive(pose=_pose(x - 0.15 * ex, y - 0.15 * ey, 0.06, h),
                                 size=Vector3(x=0.3, y=0.16, z=0.12), color=_rgba(*rgb))],
            arrows=[ArrowPrimitive(pose=_pose(x, y, 0.06, h), shaft_length=0.25, shaft_diameter=0.04,
                                   head_length=0.12, head_diameter=0.1, color=_rgba(*rgb))],
            spheres=[SpherePrimitive(pose=_pose(x, y, 0.0), size=Vector3(x=0.08, y=0.08, z=0.08),
                                     color=_rgba(1, 1, 1))]
            + ([SpherePrimitive(pose=_pose(x, y, 0.1), size=Vector3(x=0.6, y=0.6, z=0.05), color=_rgba(*rgb, 0.35))]
               if r.status in _MARKED else []),
            cylinders=[CylinderPrimitive(pose=_pose(x, y, 0.005), size=Vector3(x=2 * radius, y=2 * radius, z=0.01),
                                         bottom_scale=1.0, top_scale=1.0, color=_rgba(*rgb, 0.15))
                       for radius in ([self.field.radius[rid]] if self.field and rid in self.field.radius else [])],
            texts=[TextPrimitive(pose=_pose(x, y, 0.45), billboard=True, font_size=14.0, scale_invariant=True,
                                 color=_rgba(1, 1, 1) if r.status not in _MARKED else _rgba(*rgb), text=label)])

    def _trail(self, rid: int, r: _Robot, ts: Timestamp) -> SceneEntity:
        rgb = STATUS_COLOURS[r.status]
        return SceneEntity(timestamp=ts, frame_id=FRAME, id=f"trail/{rid}",
                           metadata=[KeyValuePair(key="robot", value=str(rid))],
                           lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.03,
                                                points=[Point3(x=px, y=py, z=0.0) for _, px, py in r.trail],
                                                color=_rgba(*rgb, 0.6))])

    def _shapes(self, true_shape: np.ndarray | None, ts: Timestamp) -> list[SceneEntity]:
        out = []
        if true_shape is not None:
            out.append(_shape_entity("shape/true", true_shape, TRUE_COLOUR, 0.06, 1.0, ts, {}))
        if self.zeta is not None:
            out.append(_shape_entity("shape/desired", self.zeta, DESIRED_COLOUR, 0.06, 1.0, ts, {}))
        return out + (self.field.entities(ts) if self.field is not None else [])

    def _graph(self, links: dict[tuple[int, int], str], ts: Timestamp) -> SceneEntity:
        points, colours = [], []
        for (i, j), health in links.items():
            ri, rj = self.robots.get(i), self.robots.get(j)
            if ri is None or rj is None:
                continue
            c = _rgba(*LINK_COLOURS[health], 0.9 if health != "down" else 0.5)
            points += [Point3(x=float(ri.q[0]), y=float(ri.q[1]), z=0.02),
                       Point3(x=float(rj.q[0]), y=float(rj.q[1]), z=0.02)]
            colours += [c, c]
        counts = {h: sum(v == h for v in links.values()) for h in LINK_COLOURS}
        return SceneEntity(
            timestamp=ts, frame_id=FRAME, id="graph/links",
            metadata=[KeyValuePair(key=h, value=str(n)) for h, n in counts.items()]
            + [KeyValuePair(key="edges", value=";".join(f"{i}-{j}:{h}" for (i, j), h in links.items()))],
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=0.04, points=points,
                                 colors=colours)] if points else [])

    def _transforms(self, true_shape: np.ndarray | None, ts: Timestamp) -> FrameTransforms:
        tfs = [_tf(ts, f"robot_{rid}", float(r.q[0]), float(r.q[1]), float(r.heading))
               for rid, r in sorted(self.robots.items())]
        if true_shape is not None:
            tfs.append(_tf(ts, "shape", true_shape[MU_X], true_shape[MU_Y], true_shape[THETA]))
        if self.zeta is not None:
            tfs.append(_tf(ts, "desired", self.zeta[MU_X], self.zeta[MU_Y], self.zeta[THETA]))
        return FrameTransforms(transforms=tfs)

    def _metrics(self, alive: list[int], true_shape: np.ndarray | None,
                 links: dict[tuple[int, int], str]) -> dict[str, Any]:
        track: dict[str, float | None] = dict.fromkeys(SHAPE_NAMES)
        est: dict[str, float | None] = dict.fromkeys(("centre_m", "theta", "s2", "s1"))
        centre = None
        if true_shape is not None:
            if self.zeta is not None:
                e = self.zeta - true_shape
                e[THETA] = wrap_axis(e[THETA])
                track = {n: _finite(v) for n, v in zip(SHAPE_NAMES, e, strict=True)}
                centre = _finite(math.hypot(e[MU_X], e[MU_Y]))
            errs = np.array([self.robots[i].estimate - true_shape for i in alive])
            errs[:, THETA] = wrap_axis(errs[:, THETA])
            est = {"centre_m": _finite(np.max(np.hypot(errs[:, MU_X], errs[:, MU_Y]))),
                   "theta": _finite(np.max(np.abs(errs[:, THETA]))), "s2": _finite(np.max(np.abs(errs[:, S2]))),
                   "s1": _finite(np.max(np.abs(errs[:, S1])))}
        inv, inv_k = self._invariant()
        reporting = [r for r in self.robots.values() if r.status != "lost"]

        def stat(name: str, agg: Any) -> Any:
            vals = [r.stats[name] for r in reporting if isinstance(r.stats.get(name), (int, float))]
            return agg(vals) if vals else None

        return {"t": self.t, "alive": len(alive), "robots": len(self.robots), "tracking_error": track,
                "tracking_error_centre_m": centre, "estimator_error": est, "invariant": inv, "invariant_k": inv_k,
                "jitter_p50_ms": stat("jitter_p50_ms", max), "jitter_p99_ms": stat("jitter_p99_ms", max),
                "skipped": int(stat("skipped", sum) or 0), "drops": int(stat("dropped", sum) or 0),
                "radio_lost": int(stat("radio_lost", sum) or 0),
                "links": {h: sum(v == h for v in links.values()) for h in LINK_COLOURS}}


def _tf(ts: Timestamp, child: str, x: float, y: float, yaw: float) -> FrameTransform:
    return FrameTransform(timestamp=ts, parent_frame_id=FRAME, child_frame_id=child,
                          translation=Vector3(x=float(x), y=float(y), z=0.0), rotation=_yaw(float(yaw)))


def _shape_entity(eid: str, a: np.ndarray, rgb: tuple[float, float, float], thickness: float, alpha: float,
                  ts: Timestamp, meta: dict[str, str]) -> SceneEntity:
    """The superellipse of shape ``a`` (p = 0.9, m = n = 2: the figures' drawing) as a closed line."""
    pts = shape_curve(a, points=CURVE_POINTS)
    return SceneEntity(
        timestamp=ts, frame_id=FRAME, id=eid,
        metadata=[KeyValuePair(key=k, value=v) for k, v in meta.items()]
        + [KeyValuePair(key="shape", value=json.dumps([round(float(v), 6) for v in a]))],
        lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=thickness,
                             points=[Point3(x=px, y=py, z=0.01) for px, py in pts.tolist()],
                             color=_rgba(*rgb, alpha))])
