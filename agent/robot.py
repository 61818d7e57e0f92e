"""One robot's controller as a pure step: the agent process wraps it in a clock and zenoh I/O.

Per tick ``k`` (mission time ``t = k dt``): the edge-protocol estimator (fed in
the formation frame, :mod:`swarmshape.core.frame`), the swarm controller and
the tracking controller of the core, plus the rules that decide whether the
robot may move at all. A robot moves only when the mission has started, it has
started (its estimate settled, or a neighbour started: core.control.may_start),
it has at least one live edge, its vehicle state is fresh, its vehicle
reports healthy and the operator has not stopped it (``swarm stop``);
otherwise it commands a stop (docs/method.md).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from operator import attrgetter
from typing import Any

from swarmshape.core import scalar
from swarmshape.core.control import NOT_STARTED, OPERATOR_STOPPED
from swarmshape.core.edges import RobotEstimator
from swarmshape.core.frame import Anchor, FrameBook, anchor_age_limit, anchor_problem
from swarmshape.core.safety import ANNOUNCE_EVERY, Decoupling, Seen, SpeedPromise, constraints, guard
from swarmshape.plausible import MAX_PENDING_MISSIONS
from swarmshape.protocol import ProtocolError
from swarmshape.scenario import Scenario
from swarmshape.trajectory import TickTable, Trajectory


@dataclass
class TickOutput:
    cmd: dict[str, Any]  # protocol "cmd" body (without v, t, seq, id)
    consensus: dict[str, Any] | None  # protocol "consensus" body, None when the robot has no position yet
    telemetry: dict[str, Any] | None
    mode: str
    near: dict[str, Any] | None = None  # protocol "near" body: where its body is (None: no position yet)


@dataclass
class MissionPlan:
    """The trajectory in force and those waiting for their start time (``swarm mission``)."""

    current: Trajectory
    pending: list[tuple[float, int, Trajectory]] = field(default_factory=list)
    _n: int = 0

    def add(self, traj: Trajectory) -> None:
        """Plan ``traj`` from its start on: it replaces what was planned from then (so a resent mission, or a
        correction, does not pile up); raises ProtocolError beyond MAX_PENDING_MISSIONS waiting."""
        self.pending = [p for p in self.pending if p[0] < traj.start]
        if len(self.pending) >= MAX_PENDING_MISSIONS:
            raise ProtocolError("too_many_missions", f"{len(self.pending)} missions already wait for their start")
        self._n += 1
        bisect.insort(self.pending, (traj.start, self._n, traj))

    def at(self, t: float) -> Trajectory:
        while self.pending and self.pending[0][0] <= t:
            self.current = self.pending.pop(0)[2]
        return self.current

    def trajectory_at(self, t: float) -> Trajectory:
        """The trajectory that will be in force at ``t`` (>= now), without switching to it."""
        due = [traj for start, _, traj in self.pending if start <= t]
        return due[-1] if due else self.current


class RobotController:
    def __init__(self, sc: Scenario, rid: int):
        if rid not in sc.ids:
            raise ValueError(f"robot {rid} is not in scenario {sc.name!r} (robots: {sc.ids})")
        self.sc, self.rid = sc, rid
        self.vehicle = sc.vehicle_of(rid)  # a bridged robot's own wheelbase and limits
        self.dt = 1.0 / sc.rate_hz
        self.neighbours = sc.neighbours(rid)
        self.timeout_ticks = max(1, int(round(sc.network.neighbour_timeout_s * sc.rate_hz)))
        self.estimator = RobotEstimator(rid, self.neighbours, sc.estimator, self.dt, self.timeout_ticks)
        self.mission = MissionPlan(sc.trajectory)
        self._zeta_table = TickTable(sc.trajectory, self.dt)  # zeta of the trajectory in force, by tick
        self.in_frame = sc.estimator.frame == "formation"
        self.frames = FrameBook(self.dt, sc.initial_shape(), sc.kbar, sc.vehicle.max_speed)
        self.anchor: Anchor | None = None  # the newest frame anchor this robot knows (None: the start's frame)
        self._frame_since = NOT_STARTED  # the tick this robot's frame was last anchored (or it started)
        ei = sc.estimator
        self.anchor_ticks = int(round(ei.anchor_interval_s * sc.rate_hz)) if ei.anchor_interval_s > 0 else 0
        self.max_anchor_age = anchor_age_limit(sc.rate_hz, self.anchor_ticks)
        self.kbar = tuple(float(v) for v in sc.kbar)
        self.q_ref: scalar.Point | None = None
        self._v_ref = (0.0, 0.0)  # the reference's velocity at the last tick (zero while standing)
        self._last_k: int | None = None
        self.last_x: tuple[float, float, float, float] | None = None
        self.start_k = NOT_STARTED  # the tick the swarm started, as far as this robot knows
        self.edge_ticks = 0  # ticks with a live edge, without a break
        self._neighbour_start: dict[int, int] = {}  # what each neighbour's latest message said
        self._neighbour_anchor: dict[int, Anchor | None] = {}
        self.single = len(sc.ids) == 1
        self.safety = sc.safety
        self.blocked_s = 0.0  # how long the safety filter has held this robot back
        self.promise = SpeedPromise(sc.safety)  # what its announcements said of its speed (core.safety)
        self._held_back = False  # whether it did at the last tick (core.safety.blocked)
        self._vq = (0.0, 0.0)  # the velocity its last command gave its point (m/s)
        self._speed = 0.0  # and its speed
        self.operator_stopped = False  # the operator's stop holds (swarm stop): stand still, whatever else holds

    def receive(self, m: dict[str, Any], k_now: int) -> bool:
        """A validated consensus message of a neighbour, due at tick ``k_now``; False if it was not taken (old or
        not a neighbour's). Raises ProtocolError for ticks no honest neighbour can send: from further ahead than
        the neighbour timeout (one such message would make every later, real one look old: the edge is lost for
        good), or a swarm start before the mission's or after the message itself (it would move every robot's
        frame), or a frame anchor no honest robot proposes (core.frame.anchor_problem)."""
        k, start = m["k"], m.get("start_k")
        if k > k_now + self.timeout_ticks:
            raise ProtocolError("implausible_tick", f"consensus k = {k} at tick {k_now}")
        if start is not None and not 0 <= start <= k:
            raise ProtocolError("implausible_tick", f"consensus start_k = {start} in the message of tick {k}")
        anchor = self._anchor_of(m)
        taken = self.estimator.receive(m["id"], m["k"], m["gamma"], m["degree"], m["edges"], m["peers"])
        if taken:
            self._neighbour_start[m["id"]] = NOT_STARTED if start is None else start
            self._neighbour_anchor[m["id"]] = anchor
        return taken

    def _anchor_of(self, m: dict[str, Any]) -> Anchor | None:
        """The anchor a message carries, checked once: a neighbour repeats the same one in every message."""
        wire = m.get("anchor")
        if wire is None:
            return None
        held = self._neighbour_anchor.get(m["id"])
        if held is not None and held.to_wire() == wire:
            return held
        anchor = Anchor.from_wire(wire)
        if problem := anchor_problem(anchor, m["k"]):
            raise ProtocolError("implausible_anchor", problem)
        return anchor

    def add_mission(self, traj: Trajectory) -> None:
        self.mission.add(traj)
        if self._last_k is not None:
            # the frame integrated ahead under the old mission is void from the tick the new one takes over
            self.frames.forget_after(max(math.floor(traj.start / self.dt), self._last_k))

    def step(self, k: int, x: Sequence[float] | None, vehicle_ok: bool = True, seen: Sequence[Seen] = (),
             state_age: float = 0.0) -> TickOutput:
        """One tick; ``x`` is the fresh vehicle state (X, Y, heading, steering) or None if stale, ``state_age`` how
        old it is (s); ``seen``: the other robots as last heard (agent.near), for the safety filter. Plain floats
        throughout (core.scalar)."""
        t = k * self.dt
        fresh = x is not None
        if fresh:
            self.last_x = (float(x[0]), float(x[1]), float(x[2]), float(x[3]))
        traj = self.mission.at(max(t, 0.0))
        if self._zeta_table.traj is not traj:
            self._zeta_table = TickTable(traj, self.dt)
        zeta, zeta_dot = self._zeta_table.at(k)
        if self.last_x is None:  # never had a position: nothing to estimate with, nothing to say
            return TickOutput(self.stop_command("no vehicle state"), None, None, "waiting_state")
        xv = self.last_x
        q = scalar.output(xv, self.vehicle)
        if self.in_frame:
            frame = self._frame()
            T = (scalar.IDENTITY if frame is None
                 else tuple(frame.matrix(k, self.mission.trajectory_at).ravel().tolist()))
            centre = zeta[0], zeta[1]
        else:
            T, centre = scalar.IDENTITY, (0.0, 0.0)
        out = self.estimator.step(k, scalar.to_frame(q, T, centre))
        estimate = scalar.shape_from_frame(out.gamma, T, centre)
        has_edges = out.degree > 0 or self.single
        elapsed = 1 if self._last_k is None else k - self._last_k
        self.edge_ticks = self.edge_ticks + elapsed if has_edges else 0
        settled = self.single or out.disagreement <= self.sc.estimator.settle_tol
        live = out.live
        heard = min((self._neighbour_start.get(j, NOT_STARTED) for j in live), default=NOT_STARTED)
        starts = scalar.may_start(t, settled, heard < NOT_STARTED, self.edge_ticks, self.timeout_ticks)
        self.start_k = scalar.swarm_start(self.start_k, starts, heard, k)
        started = self.start_k < NOT_STARTED
        mode = scalar.motion_mode(t, fresh, vehicle_ok, started, has_edges)
        if self.operator_stopped:  # not moving: the command is a stop and the reference is reset to q
            mode = OPERATOR_STOPPED
        if self.in_frame:  # the frame of the next tick: the newest anchor heard, or this robot's own
            if started:
                self._frame_since = min(self._frame_since, k)
            heard = max((a for j in live if (a := self._neighbour_anchor.get(j))), key=_ANCHOR_ORDER, default=None)
            if _newer(heard, self.anchor) and 0 <= k - heard.k <= self.max_anchor_age:
                self.anchor, self._frame_since = heard, k
            if mode == "tracking":
                self._propose_anchor(k, T, estimate, settled)
        out.message["start_k"] = self.start_k if started else None
        out.message["anchor"] = None if self.anchor is None else self.anchor.to_wire()
        moving = mode == "tracking"
        if self.q_ref is None:
            self.q_ref = q
        if self._last_k is not None and k - self._last_k > 1:
            # a late loop skipped ticks: the vehicle went on with the last command meanwhile, so does the reference
            gap = k - self._last_k - 1
            self.q_ref = tuple(r + v * gap * self.dt for r, v in zip(self.q_ref, self._v_ref, strict=True))
        u, q_ref_next, v_ref, saturated = scalar.robot_command(xv, self.q_ref, estimate, zeta, zeta_dot, moving,
                                                               self.kbar, self.sc.kchk,
                                                               self.sc.estimator.spread_floor, self.vehicle, self.dt, q)
        safety, self._held_back = "off", False
        if self.safety.enabled and moving:
            u, q_ref_next, safety = self._guard(xv, q, v_ref, u, q_ref_next, seen, state_age, self.promise.cap(t))
        elif self.safety.enabled:
            self.blocked_s, safety = 0.0, "standing"
        q_ref_now, self.q_ref = self.q_ref, q_ref_next
        self._v_ref, self._last_k = v_ref, k
        speed, steer_rate = u
        vq = Decoupling.at(xv, self.vehicle, self.dt).velocity((speed, steer_rate))
        # where its point is at this tick: a state older than the tick is where it was, and it drove on meanwhile
        # at its last command's velocity (the robots near it count on the word being of this tick's time)
        here = (q[0] + self._vq[0] * state_age, q[1] + self._vq[1] * state_age) if state_age > 0 else q
        self._vq, self._speed = vq, math.hypot(*vq)
        if self.safety.enabled and k % ANNOUNCE_EVERY == 0:  # the tick its agent announces this word
            self.promise.said(t, self._speed)
        max_steering = self.vehicle.max_steering
        cmd = {"speed": speed, "steer_rate": steer_rate, "stop": not moving,
               "steering": min(max(xv[3] + steer_rate * self.dt, -max_steering), max_steering),
               "reason": mode}
        telemetry = {
            "k": k, "estimate": list(estimate), "gamma": list(out.gamma), "z": list(out.z),
            "q": list(q), "q_ref": list(q_ref_now), "speed": speed, "steer_rate": steer_rate,
            "heading": xv[2], "steering": xv[3], "mode": mode,
            "neighbours": sorted(live), "mission_t": t,
            "zeta": list(zeta),
            "disagreement": out.disagreement if math.isfinite(out.disagreement) else None,
            "stats": {"saturated": saturated, "degree": out.degree,
                      "frame_anchor": None if self.anchor is None else list(self.anchor.key),
                      "safety": safety, "held_back": self._held_back, "blocked_s": round(self.blocked_s, 3)},
        }
        near = {"x": here[0], "y": here[1], "vx": vq[0], "vy": vq[1], "radius": self.vehicle.radius}
        return TickOutput(cmd, out.message, telemetry, mode, near)

    def _guard(self, x: Sequence[float], q: scalar.Point, v_ref: scalar.Point, u: scalar.Point,
               q_ref_next: scalar.Point, seen: Sequence[Seen], state_age: float,
               cap: float) -> tuple[scalar.Point, scalar.Point, str]:
        """The safety filter around this tick's command (core.safety.guard); returns the command, the next
        reference and what the filter did (free, filtered, braked). A state older than this tick (a loaded loop, a
        late sample) is uncertain by how far the robot drove on since: its last command's speed for that long.
        ``cap``: the speed its own words let its point go (core.safety.SpeedPromise)."""
        planes = constraints(self.rid, *q, self.vehicle.radius, seen, self.safety, self.dt,
                             self._speed * max(0.0, state_age))
        if not planes and cap == math.inf:
            self.blocked_s = 0.0
            return u, q_ref_next, "free"
        g = guard(x, q, self.q_ref, v_ref, u, planes, self.vehicle, self.sc.kchk, self.dt, self.blocked_s,
                  self.safety, cap)
        if g.status == "free":
            self.blocked_s = 0.0
            return u, q_ref_next, "free"
        self.blocked_s, self._held_back = g.blocked_s, g.held_back
        return g.u, (q[0] + g.v[0] * self.dt, q[1] + g.v[1] * self.dt), g.status

    def _frame(self):
        """The frame this robot is in: its anchor's, else the swarm start's (None before the start: ``T = I``)."""
        if self.anchor is None and self.start_k == NOT_STARTED:
            return None
        return self.frames.frame(self.start_k, self.anchor)

    def _propose_anchor(self, k: int, T: scalar.Matrix, estimate: scalar.Vec, settled: bool) -> None:
        """Anchor the frame on this robot's estimate when it tracks and has settled away from the frame's nominal
        shape (core.frame.anchor_due), at most once per anchor interval of the frame's last anchor. A robot that
        stands still (stale state, a vehicle fault, no edges) never anchors: cut off from the swarm, its few
        neighbours agree on a shape that is not the swarm's (the first version re-anchored a partitioned host's
        stopped robots on theirs, and the frame ran away)."""
        if not (self.anchor_ticks and settled and k - self._frame_since >= self.anchor_ticks):
            return
        nominal = self._frame().nominal(k, self.mission.trajectory_at).tolist()
        if scalar.anchor_due(estimate, nominal, self.sc.estimator.anchor_tol):
            anchor = Anchor(k, self.rid, T, estimate)
            if anchor_problem(anchor, k) is None:  # what its neighbours would refuse, it does not propose
                self.anchor, self._frame_since = anchor, k

    def stop_command(self, reason: str) -> dict[str, Any]:
        steering = self.last_x[3] if self.last_x is not None else 0.0
        return {"speed": 0.0, "steer_rate": 0.0, "stop": True, "steering": steering, "reason": reason}


_ANCHOR_ORDER = attrgetter("k", "by")  # Anchor.key without the property's call


def _newer(anchor: Anchor | None, than: Anchor | None) -> bool:
    return anchor is not None and (than is None or anchor.key > than.key)
