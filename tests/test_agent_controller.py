"""The agent's controller as a pure step (agent/robot.py), without processes."""

import numpy as np
import pytest

from swarmshape.agent.robot import RobotController
from swarmshape.core.frame import Anchor
from swarmshape.core.safety import ANNOUNCE_EVERY, Seen
from swarmshape.core.vehicle import integrate
from swarmshape.protocol import ProtocolError
from swarmshape.radio import LockstepReceiver, NearBoard, SwarmRadio
from swarmshape.scenario import dump_toml, from_dict, load, load_table
from swarmshape.world.sim import SimOptions, edge_index, simulate


def single_robot(tmp_path, kchk: float):
    d = {"name": "one", "duration_s": 5.0, "metrics": {"window_start_s": 1.0},
         "rates": {"control_hz": 50.0, "warmup_s": 0.0},
         "gains": {"kchk": kchk},
         "trajectory": {"kind": "hold", "shape": [1.0, 0.5, 0.0, 0.7, 2.0]},
         "robots": [{"id": 1, "state": [0.0, 0.0, 0.0, 0.0]}], "graph": {"edges": []}}
    path = tmp_path / "one.toml"
    path.write_text(dump_toml(d))
    return load(path)


def test_skipped_ticks_do_not_hold_the_reference_back(tmp_path):
    """A late loop skips ticks while the vehicle goes on with the last command; the reference must go on too,
    or a tracking gain pulls the vehicle back after every skip. Same inputs, one controller ticking through
    ticks 6-9 and one skipping them. With a held shape away from a robot that stands still v_ref stays the
    same, so the references both use at tick 10 agree exactly (without the correction the skipping one lags
    by the gap's four v_ref * dt, 0.18 m here)."""
    sc = single_robot(tmp_path, kchk=1.0)
    x = np.array([0.0, 0.0, 0.0, 0.0])
    every, skipping = RobotController(sc, 1), RobotController(sc, 1)
    q_ref = {}
    for k in range(11):
        a = every.step(k, x)
        q_ref[k] = np.array(a.telemetry["q_ref"])
        if k <= 5 or k == 10:
            b = skipping.step(k, x)
    assert a.mode == b.mode == "tracking"
    step = np.linalg.norm(q_ref[10] - q_ref[9])  # |v_ref| dt
    assert step > 1e-3  # the reference does move
    err = np.linalg.norm(q_ref[10] - np.array(b.telemetry["q_ref"]))
    assert err < 1e-9, (err, 4 * step)


def test_a_robot_announces_where_its_point_is_at_the_tick_not_where_its_late_state_had_it(tmp_path):
    """A state that reached the loop a tick late is where the point was then; the point drove on at its last
    command's velocity since. The robots near it inflate the word by its speed times its age from the tick's time,
    so a word left at the old place misses that drive: at 3 m/s and a state 20 ms late, 6 cm (as real processes,
    one tick in ten used the state of the tick before)."""
    sc = single_robot(tmp_path, kchk=1.0)
    robot = RobotController(sc, 1)
    x = np.array([0.0, 0.0, 0.0, 0.0])
    for k in range(30):
        out = robot.step(k, x)
    assert out.mode == "tracking"
    v = (out.near["vx"], out.near["vy"])
    assert np.hypot(*v) > 0.1  # it is moving
    fresh = robot.step(30, x)
    late = RobotController(sc, 1)
    for k in range(30):
        late.step(k, x)
    stale = late.step(30, x, state_age=0.02)
    assert (fresh.near["x"], fresh.near["y"]) == tuple(fresh.telemetry["q"])
    assert stale.near["x"] == pytest.approx(fresh.near["x"] + v[0] * 0.02, abs=1e-12)
    assert stale.near["y"] == pytest.approx(fresh.near["y"] + v[1] * 0.02, abs=1e-12)


def two_robots(tmp_path):
    d = {"name": "two", "duration_s": 5.0, "metrics": {"window_start_s": 1.0}, "rates": {"warmup_s": 0.0},
         "trajectory": {"kind": "hold", "shape": [1.0, 0.5, 0.0, 0.7, 2.0]}, "graph": {"edges": [[1, 2]]},
         "robots": [{"id": 1, "state": [0.0, 0.0, 0.0, 0.0]}, {"id": 2, "state": [2.0, 0.0, 0.0, 0.0]}]}
    path = tmp_path / "two.toml"
    path.write_text(dump_toml(d))
    return load(path)


def test_a_message_from_the_far_future_is_refused_and_costs_nothing(tmp_path):
    """One consensus message "of robot 2" with k = 2**62 used to make every real message of robot 2 look old:
    the edge was lost for good. It is refused now, and so is a forged swarm start; the edge carries on."""
    sc = two_robots(tmp_path)
    one, two = RobotController(sc, 1), RobotController(sc, 2)
    x = {1: np.array([0.0, 0.0, 0.0, 0.0]), 2: np.array([2.0, 0.0, 0.0, 0.0])}
    msgs = {}
    for k in range(40):
        for rid, c in ((1, one), (2, two)):
            other = 2 if rid == 1 else 1
            if other in msgs:
                c.receive({"id": other, **msgs[other]}, k)
        out1, out2 = one.step(k, x[1]), two.step(k, x[2])
        msgs = {1: out1.consensus, 2: out2.consensus}
        if k == 10:
            with pytest.raises(ProtocolError, match="implausible_tick"):
                one.receive({**out2.consensus, "id": 2, "k": 2**62}, k + 1)
            with pytest.raises(ProtocolError, match="implausible_tick"):
                one.receive({**out2.consensus, "id": 2, "start_k": -5}, k + 1)
    assert out1.telemetry["neighbours"] == [2] and out1.mode == "tracking"


def test_an_anchor_from_a_neighbour_ahead_is_adopted_once_the_receiver_reaches_it(tmp_path):
    """A late receiver hears a neighbour a few ticks ahead, anchor included: that is no forgery (the first
    version of the check dropped such messages as implausible, 35 of them in one loaded run). The receiver
    keeps its frame until it reaches the anchor's tick, then adopts it; an anchor later than its own message is
    refused."""
    sc = two_robots(tmp_path)
    one, two = RobotController(sc, 1), RobotController(sc, 2)
    x = {1: np.array([0.0, 0.0, 0.0, 0.0]), 2: np.array([2.0, 0.0, 0.0, 0.0])}
    for k in range(20):
        one.receive({"id": 2, **two.step(k, x[2]).consensus}, k + 1)
        two.receive({"id": 1, **one.step(k, x[1]).consensus}, k + 1)
    assert one.start_k < 20 and one.anchor is None
    ahead = two.step(20, x[2]).consensus
    anchor = Anchor.make(22, 2, np.eye(2), [1.0, 0.5, 0.0, 0.7, 2.0])
    with pytest.raises(ProtocolError, match="implausible_anchor"):
        one.receive({"id": 2, **ahead, "k": 21, "anchor": anchor.to_wire()}, 20)
    assert one.receive({"id": 2, **ahead, "k": 23, "anchor": anchor.to_wire()}, 20)
    for k in (20, 21):
        one.step(k, x[1])
        assert one.anchor is None
    one.step(22, x[1])
    assert one.anchor == anchor


@pytest.mark.parametrize("radio", [{}, {"loss": 0.2, "delay_s": 0.03, "jitter_s": 0.02, "burst": {"mean_length": 2}}],
                         ids=["clean", "lossy"])
def test_agents_stepped_in_process_are_the_simulator_exactly(radio):
    """The agent's controller and the simulator's vectorised loop are two shells around one core: nine
    RobotControllers exchanging their consensus messages tick by tick through the receive path of a lock-step run
    (radio.LockstepReceiver, told by radio.SwarmRadio what arrives and when, as `swarm world --lockstep` does),
    robot 2 failing, produce the simulator's estimates and vehicle states bit for bit, anchors of the formation
    frame included; with no loss and with 20 % loss in bursts and a jitter that reorders messages."""
    sc = from_dict({**load_table(None), "duration_s": 12.0, "metrics": {"window_start_s": 1.0}, "radio": radio,
                    "safety": {"enabled": True},
                    "faults": [{"kind": "disable", "at": 6.0, "robot": 2}]})
    s = simulate(sc, SimOptions(mode="rate")).series
    dt, (ids, edges) = 1.0 / sc.rate_hz, edge_index(sc)
    pairs = [(ids[a], ids[b]) for a, b in edges]
    air = SwarmRadio(len(edges), sc.rate_hz, sc.radio.burst_length, sc.radio.delay_s, sc.radio.jitter_s,
                     sc.radio.seed)
    robots = {i: RobotController(sc, i) for i in ids}
    receivers = {i: LockstepReceiver(dt, horizon=50) for i in ids}
    # the robots' announcements of where they are, for their safety filters: lost and delayed as the simulator does
    near = NearBoard(len(ids), sc.rate_hz, sc.radio.burst_length, sc.radio.delay_s, sc.radio.jitter_s, sc.radio.seed,
                     sc.safety.cell_m, sc.safety.silent_after_s * sc.rate_hz, edges)
    radius = sc.radii
    x = {i: np.array(sc.robot(i).state, dtype=float) for i in ids}
    sent: dict[int, dict] = {}
    heard: dict[int, dict[int, int]] = {i: {} for i in ids}
    anchors = set()
    for k in range(-int(round(sc.warmup_s * sc.rate_hz)), int(round(sc.duration_s * sc.rate_hz)) + 1):
        live = [i for i in ids if not (i == 2 and k * dt >= 6.0 - 1e-9)]
        out = {}
        near.receive(k)
        kept = near.kept(k)
        for i in ids:  # a failed robot's agent goes on; the radio carries nothing of it
            rx = receivers[i]
            rx.decide(k - 1, heard[i])
            for j in robots[i].neighbours:
                if j in sent:
                    rx.offer(j, k * dt, {"id": j, **sent[j]})
            assert rx.ready(k)
            for m in rx.due(k * dt):
                robots[i].receive(m, k)
            a = ids.index(i)
            seen = [Seen(ids[b], *near.value[a, b], radius[b], (k - near.held[a, b]) * dt)
                    for b in np.flatnonzero(kept[a])]
            out[i] = robots[i].step(k, x[i], seen=seen)
        if k >= 0:
            row = int(np.argmin(np.abs(s.t - k * dt)))
            for i in live:
                c = ids.index(i)
                assert np.array_equal(s.x[row, c], x[i]), (k, i)
                assert np.array_equal(s.estimate[row, c], np.array(out[i].telemetry["estimate"])), (k, i)
        for i in live:
            x[i] = integrate(x[i], np.array([out[i].cmd["speed"], out[i].cmd["steer_rate"]]), dt, sc.vehicle)
            anchors.add(None if robots[i].anchor is None else robots[i].anchor.key)
        sent = {i: out[i].consensus for i in ids}
        if k % ANNOUNCE_EVERY == 0:
            near.send(k, np.array([[out[i].near["x"], out[i].near["y"]] for i in ids]),
                      np.array([[out[i].near["vx"], out[i].near["vy"]] for i in ids]),
                      np.array([i in live for i in ids]), sc.radio.loss)
        arrived, delay = air.draw(np.full(len(edges), sc.radio.loss), np.array([a in live and b in live
                                                                                for a, b in pairs]))
        heard = air.arrivals(pairs, arrived, delay, k, set(ids))
    final = {robots[i].anchor.key for i in live}
    # the live robots in frames anchored after the failure: one, or the newest on its way (proposed a tick or two
    # before the end)
    assert min(key[0] for key in final) * dt > 6.0 and len(final) <= 2
    assert len(anchors) >= 3  # the start's frame, an anchor at the start, one after the failure
    if radio:
        assert sum(rx.lost for rx in receivers.values()) > 0.15 * len(edges) * 2 * len(s.t)
