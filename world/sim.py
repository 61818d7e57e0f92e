"""The in-process simulator: every robot of a scenario, vectorised with numpy.

Two modes share one loop and the core's step functions:

- ``reference``: the continuous-time reference. Control and vehicles step at
  ``reference_hz`` (1 kHz by default) on a perfect network; the estimator runs
  the paper's law with enough sub-steps to be stable (docs/method.md section 6).
- ``rate``: what the agent processes do. Everything steps at the communication
  rate (``control_hz``); the estimator is the networked edge protocol
  (:class:`~swarmshape.core.edges.SwarmEstimator`), messages take one tick and
  the radio model loses them at random and delays them by whole ticks.

Faults (robot disabled, links cut and restored, loss changes) and robots that
join late are applied at their mission times.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from swarmshape.core.consensus import laplacian_lambda_max, paper_substeps, shape_estimate
from swarmshape.core.control import NOT_STARTED, may_start, motion_mode, robot_command, swarm_start
from swarmshape.core.edges import NEVER, IdealSwarmEstimator, SwarmEstimator
from swarmshape.core.frame import (
    Anchor,
    FrameBook,
    anchor_age_limit,
    anchor_due,
    anchor_problem,
    shape_from_frame,
    to_frame,
)
from swarmshape.core.safety import (
    ANNOUNCE_EVERY,
    Circle,
    Decoupling,
    Seen,
    SpeedPromise,
    constraints,
    guard,
    polygon_distance,
    polygon_edges,
)
from swarmshape.core.vehicle import decoupling_matrix, integrate, output
from swarmshape.metrics import Series
from swarmshape.radio import NearBoard, PerfectBoard, SwarmRadio, held_ticks
from swarmshape.scenario import Scenario

MODES = ("reference", "rate")


@dataclass
class SimOptions:
    mode: str = "reference"
    rate_hz: float | None = None  # default: scenario's reference_hz or control_hz by mode
    record_hz: float = 50.0
    record: bool = True
    seed: int | None = None
    compiled: bool = True  # reference mode: the compiled ticks of world/reference_kernel.py (False: this loop)


@dataclass
class SimResult:
    series: Series | None
    wall_s: float
    ticks: int
    rate_hz: float
    substeps: int
    saturated_ticks: int
    estimator_note: str


class SimGuard:
    """The safety filter (core.safety) of every robot of the simulator, on what each robot heard of the others
    (radio.NearBoard: announcements sent every tick, lost and delayed as the radio's model says)."""

    def __init__(self, sc: Scenario, ids: list[int], edges: np.ndarray, rate: float, seed: int, perfect: bool):
        self.sc, self.ids, self.dt = sc, ids, 1.0 / rate
        self.p = sc.safety
        n = len(ids)
        r = sc.radio
        reach = self.p.cell_m  # an agent hears the cells around its own: at least the robots within one cell
        self.board = PerfectBoard(n, reach) if perfect else \
            NearBoard(n, rate, r.burst_length, r.delay_s, r.jitter_s, seed, reach, self.p.silent_after_s * rate, edges)
        self.vehicles = [sc.vehicle_of(i) for i in ids]
        self.radius = np.array([v.radius for v in self.vehicles])
        self.sep = np.maximum(self.p.min_separation, self.radius[:, None] + self.radius[None, :])
        self.blocked_s = np.zeros(n)
        self.held_back = np.zeros(n, dtype=bool)
        self.promises = [SpeedPromise(self.p) for _ in ids]  # what each robot's words said of its speed
        self.exact = not perfect  # rate mode: every number as the agents compute it, to the bit
        fence = self.p.fence
        # the fence's edges as (outward normal, offset) rows, and the circles: judged for all robots at once
        self.fence = np.array([(nx, ny, c) for *_, nx, ny, c in polygon_edges(fence)]) if fence is not None \
            else np.zeros((0, 3))
        self.circles = np.array([(o.x, o.y, o.radius) for o in self.p.obstacles
                                 if isinstance(o, Circle)]).reshape(-1, 3)
        self.polygons = [o for o in self.p.obstacles if not isinstance(o, Circle)]
        self.scan_all = fence is not None or bool(self.p.obstacles)

    def _static_near(self, q: np.ndarray) -> np.ndarray:
        """The robots within range of the fence or an obstacle (a superset of those it constrains)."""
        p, r = self.p, self.radius + self.p.clearance
        near = np.zeros(len(q), dtype=bool)
        if len(self.fence):
            near |= (self.fence[:, 2] - (q @ self.fence[:, :2].T) - r[:, None] <= p.range_m).any(axis=1)
        if len(self.circles):
            d = np.hypot(q[:, None, 0] - self.circles[:, 0], q[:, None, 1] - self.circles[:, 1])
            near |= (d - self.circles[:, 2] - r[:, None] <= p.range_m).any(axis=1)
        for poly in self.polygons:
            near |= np.array([polygon_distance(poly, x, y)[0] for x, y in q]) - r <= p.range_m
        return near

    def apply(self, tick: int, x: np.ndarray, q: np.ndarray, q_ref_before: np.ndarray, q_ref: np.ndarray,
              v_ref: np.ndarray | None, u: np.ndarray, moving: np.ndarray, sending: np.ndarray, loss: float) -> bool:
        """Filter the commands ``u`` of the ``moving`` robots in place (and move their reference where the filter
        acts), then send every ``sending`` robot's announcement; returns whether any command changed. ``v_ref``:
        the references' velocities (None: from the references' step)."""
        b, p, dt = self.board, self.p, self.dt
        b.receive(tick)
        kept = b.kept(tick)
        self.held_back[:] = False
        changed = False
        near = np.zeros(len(self.ids), dtype=bool)
        velocity = np.zeros((len(self.ids), 2))
        cap = np.array([pr.cap(tick * dt) for pr in self.promises])
        if moving.any():  # who holds an announcement of a robot within its range (robots far apart: none)
            # of the robots within two cells now: a robot whose announcement is within range of another is within
            # one cell of it, and has moved less than another since
            i, j = b.pairs(q, 2 * b.reach_m)
            heard = kept[i, j]
            i, j = i[heard], j[heard]
            age = (tick - b.held[i, j]) * dt
            value = b.value[i, j]
            silent = age > p.silent_after_s
            reach = p.reach(np.hypot(value[:, 2], value[:, 3]), age)
            dx, dy = q[i, 0] - value[:, 0], q[i, 1] - value[:, 1]
            d = np.hypot(dx, dy)
            gap = d - reach - self.sep[i, j]
            close = gap <= p.range_m
            # and of those, the ones whose command may not meet the barrier: a command that meets every robot's
            # by a margin far above rounding is free (core.safety.filter_velocity says so too), no need to ask
            v = velocity = np.einsum("...ij,...j->...i", decoupling_matrix(x, self.sc.vehicle), u)
            share = np.where(silent, 1.0, 0.5) * p.gamma(dt) / dt
            slack = (dx * v[i, 0] + dy * v[i, 1]) / np.maximum(d, 1e-9) + share * gap
            near[i[close & (slack < 1e-6)]] = True
            if self.scan_all:
                near |= self._static_near(q)
            near |= np.hypot(v[:, 0], v[:, 1]) > cap - 1e-6  # faster than its own words let it go
        examine = moving & near
        self.blocked_s[~examine] = 0.0  # nothing near: the filter is free (as constraints() is empty)
        for i in np.flatnonzero(examine):
            seen = [Seen(self.ids[j], *b.value[i, j], self.radius[j], (tick - b.held[i, j]) * dt)
                    for j in np.flatnonzero(kept[i])]
            vp = self.vehicles[i]
            qi = (q[i, 0], q[i, 1])
            planes = constraints(self.ids[i], *qi, vp.radius, seen, p, dt)
            if not planes and cap[i] == np.inf:
                self.blocked_s[i] = 0.0
                continue
            vr = ((q_ref[i, 0] - q_ref_before[i, 0]) / dt, (q_ref[i, 1] - q_ref_before[i, 1]) / dt) \
                if v_ref is None else (v_ref[i, 0], v_ref[i, 1])
            g = guard(x[i], qi, (q_ref_before[i, 0], q_ref_before[i, 1]), vr, (u[i, 0], u[i, 1]), planes, vp,
                      self.sc.kchk, dt, self.blocked_s[i], p, float(cap[i]))
            self.blocked_s[i], self.held_back[i] = (0.0 if g.status == "free" else g.blocked_s), g.held_back
            if g.status != "free":
                u[i] = g.u
                q_ref[i] = (qi[0] + g.v[0] * dt, qi[1] + g.v[1] * dt)
                velocity[i] = g.v
                changed = True
        if self.exact:  # what each robot announces, computed as its agent does (agent.robot), to the bit
            velocity = np.array([Decoupling.at(x[i], vp, dt).velocity((u[i, 0], u[i, 1]))
                                 for i, vp in enumerate(self.vehicles)]).reshape(-1, 2)
        if tick % ANNOUNCE_EVERY == 0:
            b.send(tick, q, velocity, sending, loss)
            for pr, (vx, vy) in zip(self.promises, velocity.tolist(), strict=True):
                pr.said(tick * dt, math.hypot(vx, vy))
        return changed


def edge_index(sc: Scenario) -> tuple[list[int], np.ndarray]:
    ids = sorted(sc.ids)
    index = {rid: k for k, rid in enumerate(ids)}
    edges = np.array([(index[i], index[j]) for i, j in sc.edges], dtype=int).reshape(-1, 2)
    return ids, edges


def _first_tick(at: float, dt: float, after: int) -> int:
    """The first tick after ``after`` at which an event of mission time ``at`` applies (``at <= tick dt + 1e-9``,
    the loop's own test)."""
    k = max(after + 1, int(np.floor((at - 1e-9) / dt)) - 1)
    while at > k * dt + 1e-9:
        k += 1
    return k


def neighbours_said(est: SwarmEstimator, said_at: np.ndarray, edges: np.ndarray, n: int, reduce: np.ufunc,
                    none: int) -> np.ndarray:
    """Per robot: ``reduce`` over what its neighbours' messages held on live edges said, from ``said_at`` (a ring
    of ticks by robots); ``none`` where it holds none. The earliest start tick, the newest anchor."""
    held = est.held_ticks()  # (E, 2): [:, 0] the tick of i's message held by j, [:, 1] of j's held by i
    out = np.full(n, none)
    for end, (me, other) in enumerate(((edges[:, 0], edges[:, 1]), (edges[:, 1], edges[:, 0]))):
        k = held[:, 1 - end]
        ok = (k != NEVER) & est.active_ends()[:, end]
        reduce.at(out, me[ok], said_at[k[ok] % len(said_at), other[ok]])
    return out


def simulate(sc: Scenario, opts: SimOptions | None = None,
             progress: Callable[[float, float], None] | None = None) -> SimResult:
    """Run a scenario in-process; ``progress(t, duration)`` is called about once per simulated second."""
    opts = opts or SimOptions()
    if opts.mode not in MODES:
        raise ValueError(f"mode {opts.mode!r}: expected one of {MODES}")
    rate = opts.rate_hz or (sc.reference_hz if opts.mode == "reference" else sc.rate_hz)
    dt = 1.0 / rate
    ids, edges = edge_index(sc)
    n, E = len(ids), len(edges)
    index = {rid: k for k, rid in enumerate(ids)}
    vp, ep = sc.vehicle, sc.estimator
    timeout_ticks = max(1, int(round(sc.network.neighbour_timeout_s * rate)))

    if opts.mode == "reference":
        substeps = paper_substeps(ep, dt, laplacian_lambda_max(n, edges))
        est = IdealSwarmEstimator(n, edges, ep, dt, substeps)
        note = f"paper law (rho={ep.rho}, c={ep.c}) with {substeps} sub-steps per {dt * 1e3:.3g} ms tick"
    else:
        substeps = 1
        est = SwarmEstimator(n, edges, ep, dt, timeout_ticks)
        note = (f"networked edge protocol at {rate:g} Hz in the {ep.frame} frame, slope min(2 rho c dt, "
                f"beta_d/(1+max deg)) with beta_d <= {ep.beta} from each link's loop delay; radio loss "
                f"{sc.radio.loss:g} (bursts of {sc.radio.burst_length:g}), delay {sc.radio.delay_s:g} "
                f"+- {sc.radio.jitter_s:g} s")
    radio = SwarmRadio(E, rate, sc.radio.burst_length, sc.radio.delay_s, sc.radio.jitter_s,
                       sc.radio.seed if opts.seed is None else opts.seed)

    x = np.array([sc.robot(i).state for i in ids], dtype=float)
    present = np.array([sc.robot(i).join_at is None for i in ids])
    join_at = np.array([np.inf if sc.robot(i).join_at is None else sc.robot(i).join_at for i in ids])
    disabled = np.zeros(n, dtype=bool)
    link_up = np.ones(E, dtype=bool)
    edge_pos = {(ids[a], ids[b]): e for e, (a, b) in enumerate(edges)}
    loss_global = sc.radio.loss
    link_loss = np.full(E, np.nan)
    for i, j, p in sc.radio.link_loss:
        link_loss[edge_pos[(i, j)]] = p
    start_k = np.full(n, NOT_STARTED)  # per robot: the tick the swarm started, as far as it knows
    # what each robot's message of a recent tick said: as many ticks as a held message can be old on a live edge
    ring = held_ticks(timeout_ticks, sc.radio.delay_s, sc.radio.jitter_s, rate)
    start_at = np.full((ring, n), NOT_STARTED)
    edge_ticks = np.zeros(n, dtype=int)  # ticks each robot has had a live edge without a break
    q_ref = output(x, vp)
    faults = list(sc.faults)
    kbar = np.array(sc.kbar)

    start_tick = -int(round(sc.warmup_s * rate))
    end_tick = int(round(sc.duration_s * rate))
    # the desired trajectory of every tick at once (one vectorised call instead of one per tick)
    zeta_all, zeta_dot_all = sc.trajectory.evaluate(np.maximum(np.arange(start_tick, end_tick + 1) * dt, 0.0))
    # the networked estimator's frame: the identity until the swarm starts, then integrated from its start tick
    in_frame = opts.mode == "rate" and ep.frame == "formation"
    book = FrameBook(dt, sc.initial_shape(), kbar, sc.vehicle.max_speed)
    anchors: list[Anchor] = []  # every anchor proposed, in (k, by) order: robots hold an index into it
    anchor_k = np.zeros(0, dtype=int)  # their ticks
    anchor_of = np.full(n, -1)  # per robot: the anchor it is in (-1: none, the start's frame)
    anchor_at = np.full((ring, n), -1)  # the anchor each robot's message of a recent tick carried
    frame_since = np.full(n, NOT_STARTED)  # per robot: the tick its frame was last anchored (or it started)
    interval_ticks = int(round(ep.anchor_interval_s * rate)) if ep.anchor_interval_s > 0 else 0
    max_anchor_age = anchor_age_limit(rate, interval_ticks)

    def frames_of(robots: np.ndarray) -> tuple[list, np.ndarray]:
        """The frames the given robots are in (None: not started, ``T = I``), and each robot's index into them."""
        pairs, inverse = np.unique(np.stack([start_k[robots], anchor_of[robots]], axis=1), axis=0,
                                   return_inverse=True)
        frames = [None if a < 0 and k0 == NOT_STARTED else book.frame(int(k0), anchors[a] if a >= 0 else None)
                  for k0, a in pairs]
        return frames, inverse.ravel()

    def frame_matrices(tick: int) -> np.ndarray:
        """``T`` for all robots: (2, 2) when the live ones share a frame (the dead keep the identity)."""
        frames, inverse = frames_of(np.flatnonzero(alive))
        mats = [np.eye(2) if f is None else f.matrix(tick, lambda _t: sc.trajectory) for f in frames]
        if len(mats) == 1:
            return mats[0]
        T = np.tile(np.eye(2), (n, 1, 1))
        T[alive] = np.stack(mats)[inverse]
        return T
    safety = SimGuard(sc, ids, edges, rate, sc.radio.seed if opts.seed is None else opts.seed,
                      perfect=opts.mode == "reference") if sc.safety.enabled else None
    record_every = max(1, int(round(rate / opts.record_hz))) if opts.record else 0
    rows = end_tick // record_every + 1 if record_every and end_tick >= 0 else 0
    rec = {"t": np.zeros(rows), "x": np.zeros((rows, n, 4)), "u": np.zeros((rows, n, 2)), "q": np.zeros((rows, n, 2)),
           "est": np.zeros((rows, n, 5)), "gamma": np.zeros((rows, n, 6)), "z": np.zeros((rows, n, 6)),
           "alive": np.zeros((rows, n), dtype=bool), "running": np.zeros((rows, n), dtype=bool),
           "moving": np.zeros((rows, n), dtype=bool), "zeta": np.zeros((rows, 5)),
           "blocked": np.zeros((rows, n), dtype=bool)}
    no_one = np.zeros(n, dtype=bool)
    rec_n = [0]  # rows recorded (a list: the compiled path's record callback adds to it too)
    compiled = opts.mode == "reference" and opts.compiled
    if compiled:  # imported here: numba costs its import only where it is used
        from .reference_kernel import ReferenceTicks
        kernel = ReferenceTicks(sc, edges, dt, substeps, timeout_ticks)

        def record(tick: int, k: ReferenceTicks) -> None:
            if record_every and tick >= 0 and tick % record_every == 0:
                r = rec_n[0]
                for key, v in (("t", tick * dt), ("x", x), ("u", k.u), ("q", k.q), ("est", k.est), ("gamma", k.g),
                               ("z", k.z), ("alive", alive), ("running", present), ("moving", k.moving),
                               ("zeta", zeta_all[tick - start_tick]),
                               ("blocked", no_one if safety is None else safety.held_back)):
                    rec[key][r] = v
                rec_n[0] = r + 1

        def kernel_guard(tick: int, k: ReferenceTicks, q_ref_before: np.ndarray) -> bool:
            return safety.apply(tick, x, k.q, q_ref_before, q_ref, None, k.u, k.moving, alive, 0.0)
    saturated_ticks = 0
    wall0 = time.perf_counter()
    next_progress = 1.0
    tick = start_tick
    while tick <= end_tick:
        t = tick * dt
        while faults and faults[0].at <= t + 1e-9:
            f = faults.pop(0)
            if f.kind == "disable":
                disabled[index[f.robot]] = True
            elif f.kind in ("cut", "restore"):
                link_up[edge_pos[f.link]] = f.kind == "restore"
            elif f.kind == "loss":
                loss_global = f.loss
        joining = ~present & (join_at <= t + 1e-9)
        if joining.any():
            present |= joining
            q_ref[joining] = output(x[joining], vp)
        alive = present & ~disabled
        edge_ok = link_up & alive[edges[:, 0]] & alive[edges[:, 1]] if E else np.zeros(0, dtype=bool)
        if compiled:  # every tick up to the next fault, join or progress report at once
            stop = min([end_tick + 1, _first_tick(next_progress, dt, tick)]
                       + ([_first_tick(faults[0].at, dt, tick)] if faults else [])
                       + [_first_tick(j, dt, tick) for j in join_at[~present]])
            est.set_active(edge_ok)
            saturated_ticks += kernel.run(tick, stop, x, q_ref, est.xi, est.active, alive, start_k, edge_ticks,
                                          zeta_all, zeta_dot_all, start_tick, record,
                                          None if safety is None else kernel_guard)
            tick = stop
            t = (stop - 1) * dt
            if progress and t >= next_progress:
                progress(t, sc.duration_s)
                next_progress += 1.0
            continue

        q = output(x, vp)
        if opts.mode == "reference":
            est.set_active(edge_ok)
        zeta, zeta_dot = zeta_all[tick - start_tick], zeta_dot_all[tick - start_tick]
        if opts.mode == "reference":
            out = est.step(tick, q)
            estimate = shape_estimate(out.gamma)
        else:
            if in_frame:
                T = frame_matrices(tick)
                centre = zeta[:2]
            else:
                T, centre = np.eye(2), np.zeros(2)
            out = est.step(tick, to_frame(q, T, centre))
            estimate = shape_from_frame(out.gamma, T, centre)
        deg_ok = out.disagreement < np.inf if n > 1 else np.ones(n, dtype=bool)
        edge_ticks = np.where(alive & deg_ok, edge_ticks + 1, 0)
        settled = (out.disagreement <= ep.settle_tol) | (n == 1)
        heard = (neighbours_said(est, start_at, edges, n, np.minimum, NOT_STARTED) if opts.mode == "rate"
                 else start_k)
        start_k = swarm_start(start_k, alive & may_start(t, settled, heard < NOT_STARTED, edge_ticks, timeout_ticks),
                              heard, tick)
        start_at[tick % ring] = start_k
        started = start_k < NOT_STARTED
        moving = alive & (motion_mode(t, True, True, started, deg_ok) == "tracking")
        if in_frame:
            frame_since = np.where(started & (frame_since == NOT_STARTED), tick, frame_since)
            heard_anchor = neighbours_said(est, anchor_at, edges, n, np.maximum, -1)
            heard_k = np.where(heard_anchor >= 0, anchor_k[heard_anchor] if len(anchors) else 0, NOT_STARTED)
            newer = alive & (heard_anchor > anchor_of) & (tick - heard_k <= max_anchor_age)
            anchor_of = np.where(newer, heard_anchor, anchor_of)
            frame_since = np.where(newer, tick, frame_since)
            if interval_ticks:
                due = np.flatnonzero(moving & settled & (tick - frame_since >= interval_ticks))
                if len(due):
                    frames, inverse = frames_of(due)
                    nominal = np.stack([f.nominal(tick, lambda _t: sc.trajectory) for f in frames])[inverse]
                    for i in due[anchor_due(estimate[due], nominal, ep.anchor_tol)]:
                        anchor = Anchor.make(tick, ids[i], T if T.ndim == 2 else T[i], estimate[i])
                        if anchor_problem(anchor, tick) is None:
                            anchors.append(anchor)
                            anchor_k = np.append(anchor_k, tick)
                            anchor_of[i], frame_since[i] = len(anchors) - 1, tick
            anchor_at[tick % ring] = anchor_of
        q_ref_before = q_ref
        u, q_ref, v_ref, sat = robot_command(x, q_ref, estimate, zeta, zeta_dot, moving, kbar, sc.kchk,
                                             ep.spread_floor, vp, dt, q)
        saturated_ticks += int(sat.any())
        if safety is not None:
            safety.apply(tick, x, q, q_ref_before, q_ref, v_ref, u, moving, alive,
                         loss_global if opts.mode == "rate" else 0.0)

        if record_every and tick >= 0 and tick % record_every == 0:
            for k, v in (("t", t), ("x", x), ("u", u), ("q", q), ("est", estimate), ("gamma", out.gamma),
                         ("z", out.z), ("alive", alive), ("running", present), ("moving", moving),
                         ("zeta", zeta), ("blocked", no_one if safety is None else safety.held_back)):
                rec[k][rec_n[0]] = v
            rec_n[0] += 1

        x = np.where(alive[:, None], integrate(x, u, dt, vp), x)
        if opts.mode == "rate" and E:
            est.deliver(*radio.draw(np.where(np.isnan(link_loss), loss_global, link_loss), edge_ok))
        if progress and t >= next_progress:
            progress(t, sc.duration_s)
            next_progress += 1.0
        tick += 1
    wall = time.perf_counter() - wall0

    series = None
    if opts.record:
        series = Series(ids=ids, t=rec["t"], x=rec["x"], u=rec["u"], q=rec["q"], estimate=rec["est"],
                        gamma=rec["gamma"], z=rec["z"], alive=rec["alive"], running=rec["running"],
                        moving=rec["moving"], zeta=rec["zeta"], blocked=rec["blocked"],
                        meta={"mode": opts.mode, "estimator": note})
    return SimResult(series, wall, end_tick - start_tick + 1, rate, substeps, saturated_ticks, note)
