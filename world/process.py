"""``swarm world``: the simulated vehicles, the radio model and the simulation clock, as one process.

It integrates each simulated vehicle from its agent's latest command (limits
applied; a vehicle whose command is stale stops, as a real one would),
publishes every vehicle's state and the clock, and executes the scenario's
faults: a disabled robot stops and the radio cuts all its links; links are cut
and restored; loss changes. The radio model goes out on its own key and every
agent applies it on receive. Robots with a ``mavlink`` connection are not
simulated here: their bridge publishes their state; nor, with ``[vehicle]
simulated_by = "agent"``, is any: each agent integrates its own by the same
rule (swarmshape/vehicle_sim.py), and the world keeps the clock, the radio and
the faults. It hears the operator's stop and resume (``swarm stop``) only to log
when it saw them: the agents stop the vehicles, by stop commands.

With ``--lockstep`` the clock does not run free: the world advances one control tick at a time, once every
live agent has answered, and decides what the radio delivers as ``swarm sim --mode rate`` does
(``_run_lockstep``; docs/operations.md, *Lock-step runs*).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
import zenoh

from swarmshape import protocol
from swarmshape.clock import freeze_startup_objects
from swarmshape.core.safety import ANNOUNCE_EVERY, Decoupling, contacts_at
from swarmshape.core.vehicle import output
from swarmshape.operator_stop import DUPLICATE, TAKEN, StopLatch, StopOrder
from swarmshape.pace import Pace, SkipMeter
from swarmshape.protocol import DropCounter, Keys, Order, ProtocolError
from swarmshape.radio import LOCKSTEP_TIMEOUT_S, NearBoard, RadioModel, SwarmRadio
from swarmshape.ring import CountingRing
from swarmshape.scenario import Scenario, load
from swarmshape.security import add_keys_argument, secured
from swarmshape.transport import ZenohOptions, install_stop_handlers, latest_value_qos
from swarmshape.vehicle_sim import (
    LOCKSTEP_NEEDS_WORLD,
    PHYSICS_PER_TICK,
    command_hold_s,
    drive,
    held_inputs,
    state_body,
)

from .sim import edge_index

NO_TICK = -(2**62)  # the command tick of an agent that sent none yet
PACE_WINDOW_TICKS = 100  # control ticks of mission time between two looks at the agents' skipped ticks
PACE_RING = 4  # each robot's newest telemetry samples a pace window reads


@dataclass
class WorldStats:
    steps: int = 0
    late_steps: int = 0
    stale_commands: int = 0
    step_errors: int = 0  # physics steps whose own work raised (reported, skipped)


def check_lockstep(sc: Scenario, physics_hz: float | None = None) -> None:
    """Raise ValueError, saying why, for what a lock-step run cannot be."""
    if any(r.mavlink is not None for r in sc.robots):
        raise ValueError("--lockstep: a bridged vehicle moves in real time; a lock-step run simulates every vehicle")
    if sc.vehicles_simulated_by != "world":
        raise ValueError(LOCKSTEP_NEEDS_WORLD)
    if physics_hz not in (None, sc.rate_hz):
        raise ValueError("--lockstep integrates once per control tick, as swarm sim --mode rate; "
                         "leave --physics-hz out")


class World:
    def __init__(self, sc: Scenario, zopts: ZenohOptions, speed: float = 1.0, physics_hz: float | None = None,
                 cmd_timeout_s: float | None = None, pace: bool = True, lockstep: bool = False,
                 lockstep_timeout_s: float = LOCKSTEP_TIMEOUT_S):
        if not speed > 0:
            raise ValueError("--speed must be > 0")
        if lockstep:
            check_lockstep(sc, physics_hz)
        self.lockstep, self.lockstep_timeout_s = lockstep, lockstep_timeout_s
        self.silent: set[int] = set()  # robots a lock-step world no longer waits for (_await_commands)
        self._cmd_tick: dict[int, int] = {}  # per robot: the tick of its newest command
        self.sc, self.zopts, self.speed = sc, zopts, speed
        # a bridged vehicle moves in real time: its swarm's clock keeps the speed asked (1)
        self.pace = Pace(speed) if pace and not lockstep and all(r.mavlink is None for r in sc.robots) else None
        self.skips = SkipMeter(sc.rate_hz)
        self.keys = Keys(sc.name)
        self.physics_hz = physics_hz or (sc.rate_hz if lockstep else PHYSICS_PER_TICK * sc.rate_hz)
        self.cmd_timeout_s = command_hold_s(sc) if cmd_timeout_s is None else cmd_timeout_s
        self._contacts: set[tuple[str, tuple[int, ...]]] = set()  # the contacts of the last tick (_judge_contacts)
        self.sim_ids = sc.world_vehicles  # the vehicles it integrates (not the bridged ones, nor the agents' own)
        self.clock_ids = sc.simulated  # the agents on its clock, whose skipped ticks pace it
        self.x = {rid: np.array(sc.robot(rid).state, dtype=float) for rid in self.sim_ids}
        self.speed_now = {rid: 0.0 for rid in self.sim_ids}
        self._cmd: dict[int, tuple[dict, float]] = {}
        self._lock = threading.Lock()
        self.counter = DropCounter()
        self._order = Order()  # per robot: a replayed or overtaken command never displaces a newer one
        self._tel_order = Order()  # and telemetry: the pace reads each robot's in time order
        self.alive_tokens: set[int] = set()
        self._tokens_seen: set[int] = set()
        self._alive_cv = threading.Condition()
        self.stats = WorldStats()
        self.radio = RadioModel(loss=sc.radio.loss, delay_s=sc.radio.delay_s, jitter_s=sc.radio.jitter_s,
                                burst_length=sc.radio.burst_length,
                                link_loss={(i, j): p for i, j, p in sc.radio.link_loss})
        self.t = -sc.warmup_s
        self.last_step_error = ""
        # the operator's stop as the world hears it, for the log (the agents stop the vehicles: a stop command)
        self.operator = StopLatch()
        # orders taken, for the loop to announce as events: the newest few (a flood before the clock starts, when
        # nothing announces them, costs no memory)
        self._orders: deque[StopOrder] = deque(maxlen=8)

    def _on_cmd(self, rid: int):
        def cb(sample: zenoh.Sample) -> None:
            try:
                m = protocol.decode("cmd", sample.payload.to_bytes(), sender=rid)
            except ProtocolError as exc:
                self.counter.drop("cmd", exc)
                return
            except Exception as exc:  # noqa: BLE001 - nothing a peer sends may kill the world
                self.counter.drop("cmd", ProtocolError("handler_error", str(exc)))
                return
            with self._lock:
                try:
                    self._order.check(rid, m)
                except ProtocolError as exc:
                    self.counter.drop("cmd", exc)
                    return
                # held from the tick it was judged for, not from when it came: a late loop's command is good for
                # what remains of its hold (vehicle_sim.command_hold_s), and one older leaves the car standing
                self._cmd[rid] = (m, min(self.t, m["t"]))
            self.counter.ok("cmd")
            if self.lockstep:
                with self._alive_cv:
                    tick = round(m["t"] * self.sc.rate_hz) if abs(m["t"]) < 1e9 else NO_TICK  # no overflow
                    self._cmd_tick[rid] = max(self._cmd_tick.get(rid, NO_TICK), tick)
                    self._alive_cv.notify_all()
        return cb

    def _on_stop(self, sample: zenoh.Sample) -> None:
        try:
            order = StopOrder.from_message(protocol.decode("stop", sample.payload.to_bytes()))
            with self._lock:
                verdict = self.operator.offer(order, time.time())
                if verdict == TAKEN:
                    self._orders.append(order)
            if verdict not in (TAKEN, DUPLICATE):
                raise ProtocolError(verdict, f"stop order t = {order.t:.3f}, seq {order.seq}")
            self.counter.ok("stop")
        except ProtocolError as exc:
            self.counter.drop("stop", exc)
        except Exception as exc:  # noqa: BLE001 - nothing a peer sends may kill the world
            self.counter.drop("stop", ProtocolError("handler_error", str(exc)))

    def _announce_orders(self, pub_events, seq: list[int]) -> None:
        """An event for each operator's order the world took since the last tick: when the swarm heard it."""
        with self._lock:
            orders, self._orders = self._orders, deque(maxlen=self._orders.maxlen)
        for order in orders:
            what = "operator_stop" if order.stop else "operator_resume"
            detail = {"order_t": order.t, "seq": order.seq, "reason": order.reason}
            seq[0] += 1
            pub_events.put(protocol.encode("event", {"t": self.t, "seq": seq[0], "kind": what, "detail": detail}))
            print(f"world: t = {self.t:6.2f} s: {what} of {order.t:.3f} "
                  f"({protocol.printable(order.reason)[:80] or 'no reason given'})", file=sys.stderr, flush=True)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            rid = self.keys.robot_id(str(sample.key_expr))
        except ProtocolError as exc:
            self.counter.drop("alive", exc)
            return
        with self._alive_cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive_tokens.add(rid)
                self._tokens_seen.add(rid)
            else:
                self.alive_tokens.discard(rid)
            self._alive_cv.notify_all()

    def wait_for_agents(self, ids: list[int], timeout: float, stop: threading.Event) -> list[int]:
        """Wait until the agents of ``ids`` hold their liveliness tokens; returns those still missing."""
        deadline = time.monotonic() + timeout
        with self._alive_cv:
            while not stop.is_set():
                missing = sorted(set(ids) - self.alive_tokens)
                left = deadline - time.monotonic()
                if not missing or left <= 0:
                    return missing
                self._alive_cv.wait(min(left, 0.5))
        return sorted(set(ids) - self.alive_tokens)

    def _apply_faults(self, faults: list, pub_events, seq: list[int]) -> bool:
        changed = False
        while faults and faults[0].at <= self.t + 1e-9:
            f = faults.pop(0)
            r = self.radio
            if f.kind == "disable":
                self.radio = replace(r, disabled=r.disabled | {f.robot})
                detail = {"robot": f.robot}
            elif f.kind == "cut":
                self.radio = replace(r, cut=r.cut | {f.link})
                detail = {"link": list(f.link)}
            elif f.kind == "restore":
                self.radio = replace(r, cut=r.cut - {f.link})
                detail = {"link": list(f.link)}
            else:
                self.radio = replace(r, loss=f.loss)
                detail = {"loss": f.loss}
            seq[0] += 1
            pub_events.put(protocol.encode("event", {"t": self.t, "seq": seq[0], "kind": f.kind, "detail": detail}))
            print(f"world: t = {self.t:6.2f} s: {f.kind} {detail}", file=sys.stderr, flush=True)
            changed = True
        return changed

    def run(self, stop: threading.Event, wait_agents_s: float = 30.0) -> WorldStats:
        sc = self.sc
        faults = list(sc.faults)
        with self.zopts.open() as session:
            subs = [session.declare_subscriber(self.keys.cmd(rid), self._on_cmd(rid)) for rid in self.sim_ids]
            subs.append(session.liveliness().declare_subscriber(f"{self.keys.prefix}/alive/*", self._on_alive,
                                                                history=True))
            subs.append(session.declare_subscriber(self.keys.stop, self._on_stop))
            # a vehicle state and the clock are only worth their latest value: best-effort, so a router link of
            # TCP and UDP (swarmshape/transport.py) carries them on UDP, where a lost sample does not hold up the
            # next (an agent whose clock sample is lost runs the next tick when the next one comes; over TCP the
            # agents across a lossy link stalled for up to 0.66 s and their neighbours saw them 20 ticks old)
            # (in a lock-step run nothing may be lost on the way: the radio model decides what is)
            qos = latest_value_qos(self.lockstep)
            pubs = {rid: session.declare_publisher(self.keys.state(rid), **qos) for rid in self.sim_ids}
            pub_step = ({rid: session.declare_publisher(self.keys.step(rid), **qos) for rid in self.sim_ids}
                        if self.lockstep else {})
            pub_clock = session.declare_publisher(self.keys.clock, **qos)
            pub_radio = session.declare_publisher(self.keys.radio)
            pub_events = session.declare_publisher(self.keys.events)
            # the agents' telemetry, for their skipped ticks (swarmshape/pace.py): per robot (a secured swarm grants
            # the world its robots' keys, not a wildcard) a ring of the newest few, drained once a window; what it
            # pushed out unread is counted (telemetry.unread: only each window's newest count for the pace)
            tel = {rid: CountingRing(PACE_RING) for rid in self.clock_ids}
            subs += [session.declare_subscriber(self.keys.telemetry(rid), ring) for rid, ring in tel.items()]
            seq = [0]
            try:
                starters = [r.id for r in sc.robots if r.join_at is None]
                missing = self.wait_for_agents(starters, wait_agents_s, stop)
                if missing:
                    print(f"world: agents {missing} not up after {wait_agents_s:g} s; starting without them",
                          file=sys.stderr, flush=True)
                pace = "lock-step" if self.lockstep else f"speed x{self.speed:g}"
                what = (f"{len(self.sim_ids)} simulated vehicles" if self.sim_ids or not self.clock_ids
                        else f"{len(self.clock_ids)} vehicles simulated by their agents")
                print(f"world: {what}, physics {self.physics_hz:g} Hz, "
                      f"{pace}, t = {self.t:g} .. {sc.duration_s:g} s", file=sys.stderr, flush=True)
                freeze_startup_objects()
                if self.lockstep:
                    self._run_lockstep(stop, faults, pubs, pub_clock, pub_radio, pub_events, pub_step, seq)
                else:
                    self._run_free(stop, faults, pubs, pub_clock, pub_radio, pub_events, tel, seq)
                seq[0] += 1
                pub_events.put(protocol.encode("event", {"t": self.t, "seq": seq[0], "kind": "end", "detail": {}}))
            finally:
                for s in subs:
                    s.undeclare()
                for ring in tel.values():  # what came after the last pace window: counted, not lost
                    samples, unread = ring.take()
                    self._unread(unread + len(samples))
        return self.stats

    def _tick_start(self, faults: list, last_radio: float, pub_radio, pub_events, seq: list[int]) -> float:
        """Contact, the operator's orders taken, the faults due now, and the radio model when it changed or once a
        second; returns when it last went."""
        self._judge_contacts(pub_events, seq)
        self._announce_orders(pub_events, seq)
        changed = self._apply_faults(faults, pub_events, seq)
        if changed or self.t - last_radio >= 1.0:
            seq[0] += 1
            pub_radio.put(protocol.encode("radio", {"t": self.t, "seq": seq[0], **self.radio.to_message()}))
            return self.t
        return last_radio

    def _publish_tick(self, pubs, pub_clock, seq: list[int]) -> None:
        """The vehicles' states, then the clock that releases the agents' tick."""
        self._publish_states(pubs, seq)
        seq[0] += 1
        pub_clock.put(protocol.encode("clock", {"t": self.t, "seq": seq[0], "speed": self.speed}))

    def _run_free(self, stop: threading.Event, faults: list, pubs, pub_clock, pub_radio, pub_events, tel,
                  seq: list[int]) -> None:
        """The free-running clock: physics at ``physics_hz``, paced by the wall clock times the speed."""
        sc = self.sc
        dt = 1.0 / self.physics_hz
        wall0, t0 = time.monotonic(), self.t
        anchor = (0, wall0)  # (step, wall time) the clock's pace is reckoned from: moved when it changes
        pace_window = PACE_WINDOW_TICKS / sc.rate_hz  # mission seconds
        next_pace = wall0 + pace_window / self.speed
        last_radio = -1e9
        steps_total = int(round((sc.duration_s - t0) / dt))
        publish_every = max(1, int(round(self.physics_hz / sc.rate_hz)))
        for step in range(steps_total + 1):
            if stop.is_set():
                break
            self.t = t0 + step * dt
            try:
                last_radio = self._tick_start(faults, last_radio, pub_radio, pub_events, seq)
                if step % publish_every == 0:  # state and clock at the control rate, physics finer
                    self._publish_tick(pubs, pub_clock, seq)
                self._integrate(dt)
                self.stats.steps += 1
            except Exception as exc:  # noqa: BLE001 - the step's own error: report it, keep the clock going
                self._step_failed(exc)
            now = time.monotonic()
            if self.pace is not None and now >= next_pace:
                if self._repace(tel, pub_events, seq):
                    anchor = (step + 1, now)
                next_pace = now + pace_window / self.speed
            wait = anchor[1] + (step + 1 - anchor[0]) * dt / self.speed - time.monotonic()
            if wait > 0:
                stop.wait(wait)
            elif wait < -dt / self.speed:
                self.stats.late_steps += 1

    def _run_lockstep(self, stop: threading.Event, faults: list, pubs, pub_clock, pub_radio, pub_events, pub_step,
                      seq: list[int]) -> None:
        """Tick by tick, as ``swarm sim --mode rate`` steps: tell each agent what its radio lets through, publish
        the states and the clock of tick k, wait for every live agent's command of tick k, integrate one tick,
        then draw the radio for the messages of tick k from the simulator's random stream (radio.SwarmRadio)."""
        sc = self.sc
        dt = 1.0 / sc.rate_hz
        ids, edges = edge_index(sc)
        pairs = [(ids[a], ids[b]) for a, b in edges]  # the simulator's edges, as robot ids
        radio = SwarmRadio(len(edges), sc.rate_hz, sc.radio.burst_length, sc.radio.delay_s, sc.radio.jitter_s,
                           sc.radio.seed)
        arrivals: dict[int, dict[int, int]] = {rid: {} for rid in self.sim_ids}
        # the robots' announcements to each other (the safety filter's), drawn as the simulator draws them
        near = NearBoard(len(ids), sc.rate_hz, sc.radio.burst_length, sc.radio.delay_s, sc.radio.jitter_s,
                         sc.radio.seed, sc.safety.cell_m, sc.safety.silent_after_s * sc.rate_hz, edges) \
            if sc.safety.enabled else None
        last_radio = -1e9
        for k in range(-int(round(sc.warmup_s * sc.rate_hz)), int(round(sc.duration_s * sc.rate_hz)) + 1):
            if stop.is_set():
                break
            self.t = k * dt
            try:
                last_radio = self._tick_start(faults, last_radio, pub_radio, pub_events, seq)
                held = self._near_held(near, ids, k)
                for rid in filter(self._present, self.sim_ids):
                    seq[0] += 1
                    pub_step[rid].put(protocol.encode("step", {"id": rid, "t": self.t, "seq": seq[0], "k": k,
                                                               "arrivals": arrivals[rid], "near": held.get(rid)}))
                self._publish_tick(pubs, pub_clock, seq)
            except Exception as exc:  # noqa: BLE001 - the step's own error: report it, keep the clock going
                self._step_failed(exc)
            answered = self._await_commands(k, stop, pub_events, seq)
            try:
                if near is not None and k % ANNOUNCE_EVERY == 0:
                    self._near_send(near, ids, k)
                self._integrate(dt)
                self.stats.steps += 1
                arrivals = self._arrivals(radio, pairs, k, answered)
            except Exception as exc:  # noqa: BLE001
                self._step_failed(exc)

    def _near_held(self, near: NearBoard | None, ids: list[int], k: int) -> dict[int, list]:
        """Per robot, the announcements it holds at tick ``k`` ([id, tick, x, y, vx, vy]), as the simulator's."""
        if near is None:
            return {}
        near.receive(k)
        kept = near.kept(k)
        return {rid: [[ids[j], int(near.held[a, j]), *map(float, near.value[a, j])]
                      for j in np.flatnonzero(kept[a])] for a, rid in enumerate(ids)}

    def _near_send(self, near: NearBoard, ids: list[int], k: int) -> None:
        """Every robot's announcement of tick ``k``: its point and the velocity its command gives it, computed as
        its agent computes them (agent.robot), from the state and the command of the tick."""
        with self._lock:
            cmds = dict(self._cmd)
        u, _ = held_inputs([cmds.get(rid) for rid in ids], self.t, self.cmd_timeout_s, [False] * len(ids))
        x = np.array([self.x[rid] for rid in ids])
        dt = 1.0 / self.sc.rate_hz
        v = np.array([Decoupling.at(x[a], self.sc.vehicle_of(rid), dt).velocity((u[a, 0], u[a, 1]))
                      for a, rid in enumerate(ids)])
        r = self.radio
        sending = np.array([self._present(rid) and rid not in r.disabled for rid in ids])
        near.send(k, output(x, self.sc.vehicle), v, sending, r.loss)

    def _await_commands(self, k: int, stop: threading.Event, pub_events, seq: list[int]) -> set[int]:
        """Wait until every present robot's agent has sent its command of tick ``k``, but for those gone silent:
        an agent that sends none for ``lockstep_timeout_s`` (or whose token vanished) is no longer waited for,
        and its vehicle goes on as in a free-running run (its last command, then a stop). It is waited for again
        once it answers in time. Returns the robots whose command of tick ``k`` came."""
        deadline = time.monotonic() + self.lockstep_timeout_s
        with self._alive_cv:
            for rid in sorted(self.silent):  # back once it answers in time (a dead one's last command is no answer)
                if self._cmd_tick.get(rid, NO_TICK) >= k - 1 and (rid in self.alive_tokens
                                                                   or rid not in self._tokens_seen):
                    self.silent.discard(rid)
                    print(f"world: t = {self.t:6.2f} s: robot {rid}'s agent answers again", file=sys.stderr,
                          flush=True)
            while not stop.is_set():
                waiting = [rid for rid in self.sim_ids if self._present(rid) and rid not in self.silent
                           and self._cmd_tick.get(rid, NO_TICK) < k]
                gone = [rid for rid in waiting if rid in self._tokens_seen and rid not in self.alive_tokens]
                if gone:
                    self._go_silent(gone, "their agents' liveliness tokens are gone", pub_events, seq)
                    continue
                if not waiting:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    self._go_silent(waiting, f"no command of tick {k} in {self.lockstep_timeout_s:g} s",
                                    pub_events, seq)
                    break
                self._alive_cv.wait(min(left, 0.5))
            return {rid for rid in self.sim_ids if self._cmd_tick.get(rid, NO_TICK) >= k}

    def _go_silent(self, robots: list[int], why: str, pub_events, seq: list[int]) -> None:
        """No longer wait for ``robots``; said on the events key (the summary lists them) and to the operator."""
        self.silent.update(robots)
        seq[0] += 1
        pub_events.put(protocol.encode("event", {"t": self.t, "seq": seq[0], "kind": "lockstep_silent",
                                                 "detail": {"robots": robots, "why": why}}))
        print(f"world: t = {self.t:6.2f} s: robots {robots}: {why}; going on without waiting for them",
              file=sys.stderr, flush=True)

    def _arrivals(self, radio: SwarmRadio, pairs: list[tuple[int, int]], k: int,
                  answered: set[int]) -> dict[int, dict[int, int]]:
        """Per receiver, the messages of tick ``k`` the radio lets through (sender -> the tick they are first
        used in), of senders that answered: the simulator's draw, on the world's radio model of now."""
        r = self.radio
        alive = {rid: self._present(rid) and rid not in r.disabled for rid in self.sim_ids}
        live = np.array([alive[i] and alive[j] and (i, j) not in r.cut for i, j in pairs], dtype=bool)
        loss = np.array([r.link_loss.get((i, j), r.loss) for i, j in pairs], dtype=float)
        heard = radio.arrivals(pairs, *radio.draw(loss, live), k, answered)
        return {rid: heard.get(rid, {}) for rid in self.sim_ids}

    def _unread(self, n: int) -> None:
        """Count telemetry samples the pace did not read (it reads only each window's newest)."""
        if n:
            self.counter.drop("telemetry", ProtocolError("unread", "not a pace window's newest"), n)

    def _repace(self, tel: dict[int, CountingRing], pub_events, seq: list[int]) -> bool:
        """One pace window: the agents' share of skipped ticks (each robot's newest telemetry; SkipMeter.share) sets
        the clock's speed; a change is announced as an event. Returns whether the speed changed."""
        counts: dict[int, tuple[float, int]] = {}
        for rid, ring in tel.items():
            samples, unread = ring.take()
            self._unread(unread)
            for sample in samples:
                if (m := self._skips_of(rid, sample)) is not None:
                    counts[rid] = m
        share = self.skips.share(counts)
        if share is None or self.pace is None:
            return False
        old = self.speed
        self.speed = self.pace.update(share)
        if self.speed == old:
            return False
        seq[0] += 1
        detail = {"speed": round(self.speed, 4), "asked": self.pace.asked, "skipped_share": round(share, 4)}
        pub_events.put(protocol.encode("event", {"t": self.t, "seq": seq[0], "kind": "pace", "detail": detail}))
        how = "slowed" if self.speed < old else "sped up"
        print(f"world: t = {self.t:6.2f} s: the agents skipped {share:.1%} of their ticks: clock {how} to "
              f"x{self.speed:.3g} (asked x{self.pace.asked:g})", file=sys.stderr, flush=True)
        return True

    def _skips_of(self, rid: int, sample: zenoh.Sample) -> tuple[float, int] | None:
        """(mission time, skipped ticks) of robot ``rid``'s telemetry on its own key, in time order (a replayed or
        overtaken one is dropped: not_newer), or None, counted, if it is not usable."""
        try:
            m = protocol.decode("telemetry", sample.payload.to_bytes(), sender=rid)
            t, skipped = float(m["mission_t"]), m["stats"]["skipped"]
            # from the run's start: an agent far behind the clock is the one the clock must wait for (refused
            # once more than 5 s behind, an agent skipping 86 % of its ticks at x6 went unseen and the clock
            # never slowed); not from beyond the next tick
            if not -self.sc.warmup_s - 1.0 <= t <= self.t + 1.0 or not isinstance(skipped, int):
                raise ProtocolError("implausible_telemetry", f"robot {rid} at t = {t:.6g}")
            self._tel_order.check(rid, m)
        except (ProtocolError, KeyError, TypeError, ValueError) as exc:
            err = exc if isinstance(exc, ProtocolError) else ProtocolError("bad_field", str(exc))
            self.counter.drop("telemetry", err)
            return None
        self.counter.ok("telemetry")
        return t, skipped

    def _step_failed(self, exc: Exception) -> None:
        self.stats.step_errors += 1
        why = protocol.printable(f"{type(exc).__name__}: {exc}")[:200]
        if why != self.last_step_error:
            print(f"world: t = {self.t:6.2f} s: step failed: {why}; going on", file=sys.stderr, flush=True)
            self.last_step_error = why

    def _present(self, rid: int) -> bool:
        j = self.sc.robot(rid).join_at
        return j is None or self.t >= j - 1e-9

    def _publish_states(self, pubs, seq: list[int]) -> None:
        for rid in self.sim_ids:
            if not self._present(rid):
                continue
            seq[0] += 1
            pubs[rid].put(protocol.encode("state", {"id": rid, "t": self.t, "seq": seq[0],
                                                    **state_body(self.x[rid], self.speed_now[rid], "world")}))

    def _judge_contacts(self, pub_events, seq: list[int]) -> None:
        """Contact among the vehicles it integrates (core.safety.contacts_at): each one that begins is an event
        (the log, the live view and the summary's counts) and told to the operator."""
        ids = [rid for rid in self.sim_ids if self._present(rid)]
        if not ids:
            return
        q = output(np.array([self.x[rid] for rid in ids]), self.sc.vehicle)
        now = contacts_at(q, np.ones(len(ids), dtype=bool), np.array([self.sc.vehicle_of(r).radius for r in ids]),
                          self.sc.safety)
        found = ({("collision", (ids[a], ids[b])) for a, b in now.touching}
                 | {("fence_violation", (ids[a],)) for a in now.outside}
                 | {("obstacle_hit", (ids[a], n)) for a, n in now.hitting})
        for kind, what in sorted(found - self._contacts):
            detail = {"robots": list(what)} if kind == "collision" else {"robot": what[0]}
            if kind == "obstacle_hit":
                detail["obstacle"] = what[1]
            seq[0] += 1
            pub_events.put(protocol.encode("event", {"t": self.t, "seq": seq[0], "kind": kind, "detail": detail}))
            print(f"world: t = {self.t:6.2f} s: {kind} {detail}", file=sys.stderr, flush=True)
        self._contacts = found

    def _integrate(self, dt: float) -> None:
        """One physics step of every present vehicle at once (the core is vectorised over robots)."""
        with self._lock:
            cmds = dict(self._cmd)
        ids = [rid for rid in self.sim_ids if self._present(rid)]
        if not ids:
            return
        u, stale = held_inputs([cmds.get(rid) for rid in ids], self.t, self.cmd_timeout_s,
                               [rid in self.radio.disabled for rid in ids])
        self.stats.stale_commands += stale
        x, speeds = drive(np.array([self.x[rid] for rid in ids]), u, dt, self.sc.vehicle)
        for n, rid in enumerate(ids):
            self.speed_now[rid] = float(speeds[n])
            self.x[rid] = x[n]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("world", help="run the simulated vehicles, radio model and clock",
                       description="Simulated vehicles and radio for a scenario; publishes the simulation clock "
                                   "the agents tick on.")
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML (default: the paper's)")
    p.add_argument("--connect", default=None, help="zenoh router endpoint (default: the scenario's network.router)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--physics-hz", type=float, default=None, help="integration rate (default: 2 x control rate)")
    p.add_argument("--wait-agents", type=float, default=30.0, help="seconds to wait for the agents' tokens")
    p.add_argument("--hold-speed", action="store_true",
                   help="keep --speed even when the agents skip ticks (by default the clock slows to what they "
                        "sustain: swarmshape/pace.py)")
    p.add_argument("--lockstep", action="store_true",
                   help="advance tick by tick as each agent answers, the radio drawn as swarm sim --mode rate draws "
                        "it (the agents run with --lockstep too): deterministic, as fast as the machine allows")
    add_keys_argument(p, "identity world; default: the scenario's security.keys")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    sc = load(args.scenario)
    zopts = secured(ZenohOptions(mode="client", connect=[args.connect or sc.network.router],
                                 lease_ms=sc.network.lease_ms), args.keys or sc.security.keys, "world")
    stop = threading.Event()
    install_stop_handlers(stop)
    world = World(sc, zopts, speed=args.speed, physics_hz=args.physics_hz, pace=not args.hold_speed,
                  lockstep=args.lockstep)
    stats = world.run(stop, wait_agents_s=args.wait_agents)
    silent = f", robots gone silent {sorted(world.silent)}" if world.silent else ""
    print(f"world: done at t = {world.t:.2f} s; {stats.steps} steps, {stats.late_steps} late{silent}, "
          f"{stats.step_errors} failed, "
          f"received {dict(world.counter.accepted)}, dropped {dict(world.counter.dropped)}", file=sys.stderr)
    return 0
