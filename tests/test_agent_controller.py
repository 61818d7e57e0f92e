"""The agent's controller as a pure step (agent/robot.py), without processes."""

import numpy as np

from swarmshape.agent.robot import RobotController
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
