"""The agent's controller as a pure step (agent/robot.py), without processes."""

import numpy as np
import pytest

from swarmshape.agent.robot import RobotController
from swarmshape.protocol import ProtocolError
from swarmshape.scenario import dump_toml, load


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


def test_a_message_from_the_far_future_is_refused_and_costs_nothing(tmp_path):
    """One consensus message "of robot 2" with k = 2**62 used to make every real message of robot 2 look old:
    the edge was lost for good. It is refused now, and so is a forged swarm start; the edge carries on."""
    d = {"name": "two", "duration_s": 5.0, "metrics": {"window_start_s": 1.0}, "rates": {"warmup_s": 0.0},
         "trajectory": {"kind": "hold", "shape": [1.0, 0.5, 0.0, 0.7, 2.0]}, "graph": {"edges": [[1, 2]]},
         "robots": [{"id": 1, "state": [0.0, 0.0, 0.0, 0.0]}, {"id": 2, "state": [2.0, 0.0, 0.0, 0.0]}]}
    path = tmp_path / "two.toml"
    path.write_text(dump_toml(d))
    sc = load(path)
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
