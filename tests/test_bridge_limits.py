"""A bridged robot in the swarm: one set of vehicle limits (the scenario's vehicle table, a bridged robot's own
where it has one, is what the agent's model saturates at and what `swarm run` tells the robot's bridge), the
agent holding still while its vehicle cannot move, and the refusal of a one-robot swarm."""

from __future__ import annotations

import tomllib
from dataclasses import astuple

import numpy as np
import pytest
from zenoh_fakes import Sample

from swarmshape.agent.process import Agent
from swarmshape.agent.robot import RobotController
from swarmshape.bridge.cli import config_from_args
from swarmshape.cli import build_parser
from swarmshape.cli import main as swarm_main
from swarmshape.clock import SimClock
from swarmshape.deploy.launch.run import run_deployment
from swarmshape.deploy.launch.vehicles import bridge_args
from swarmshape.protocol import encode
from swarmshape.scenario import ScenarioError, dump_toml, from_dict
from swarmshape.transport import ZenohOptions

VEHICLE = {"wheelbase_m": 0.3, "lookahead_m": 0.2, "max_speed_mps": 3.0, "max_steering_rad": 0.8,
           "max_steering_rate_radps": 2.0}


def scenario(rover: dict | None = None, robots: int = 3) -> dict:
    d = {"name": "lim", "duration_s": 10.0, "metrics": {"window_start_s": 5.0}, "vehicle": dict(VEHICLE),
         "trajectory": {"kind": "hold", "shape": [1.0, 0.5, 0.0, 0.7, 2.0]},
         "graph": {"edges": [[i, i + 1] for i in range(1, robots)]},
         "robots": [{"id": i, "state": [2.0 * i, 0.0, 0.0, 0.0]} for i in range(1, robots + 1)]}
    if rover is not None:
        d["robots"][-1].update(rover)
    return d


def test_a_bridged_robot_has_its_own_vehicle_over_the_swarms() -> None:
    sc = from_dict(scenario({"mavlink": "tcp:127.0.0.1:5760", "vehicle": {"wheelbase_m": 0.63,
                                                                           "max_speed_mps": 1.5}}))
    own, shared = sc.vehicle_of(3), sc.vehicle_of(1)
    assert (own.wheelbase, own.max_speed, own.max_steering, own.lookahead) == (0.63, 1.5, 0.8, 0.2)
    assert shared is sc.vehicle and shared.wheelbase == 0.3
    # and it survives a round trip through the TOML writer (robots[n].vehicle as a sub-table)
    again = from_dict(tomllib.loads(dump_toml(scenario(
        {"mavlink": "tcp:127.0.0.1:5760", "vehicle": {"wheelbase_m": 0.63}}))))
    assert again.vehicle_of(3).wheelbase == 0.63


@pytest.mark.parametrize(("rover", "message"), [
    ({"vehicle": {"wheelbase_m": 0.63}}, r"robots\[2\].vehicle: only a bridged robot"),
    ({"mavlink": "tcp:127.0.0.1:5760", "vehicle": {"lookahead_m": 0.5}}, "unknown key.*lookahead_m"),
    ({"mavlink": "tcp:127.0.0.1:5760", "vehicle": {"max_steering_rad": 1.6}}, r"robots\[2\].vehicle: .*pi/2"),
    ({"mavlink": "tcp:127.0.0.1:5760", "vehicle": {"max_speed_mps": -1}}, "must be > 0"),
    ({"mavlink": "tcp:127.0.0.1:5760", "vehicle": 3}, r"robots\[2\].vehicle: expected a table"),
])
def test_bad_robot_vehicles_are_refused(rover: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        from_dict(scenario(rover))


def test_the_limits_reach_the_bridge_through_its_command_line() -> None:
    sc = from_dict(scenario({"mavlink": "tcp:127.0.0.1:5761", "vehicle": {"wheelbase_m": 0.63,
                                                                           "max_steering_rate_radps": 1.25}}))
    argv = bridge_args(sc, sc.robot(3), "tcp/127.0.0.1:7447")
    cfg = config_from_args(build_parser("bridge").parse_args(argv))
    v = sc.vehicle_of(3)
    assert astuple(cfg.limits) == pytest.approx((v.wheelbase, v.max_speed, v.max_steering, v.max_steering_rate),
                                                abs=1e-12)
    assert astuple(cfg.limits) == pytest.approx((0.63, 3.0, 0.8, 1.25)) and cfg.arm and cfg.robot_id == 3
    assert cfg.datum is not None and (cfg.datum.lat, cfg.datum.lon) == pytest.approx(sc.datum[:2], abs=1e-9)


def test_the_agent_of_a_bridged_robot_saturates_at_its_own_limits() -> None:
    """Far from its place in the shape, the agent asks for all the speed its model allows: the rover's own
    1.0 m/s, not the swarm's 3.0 (a command above it would be dropped by the bridge)."""
    sc = from_dict({**scenario({"mavlink": "tcp:127.0.0.1:5760", "vehicle": {"max_speed_mps": 1.0}}, robots=2),
                    "rates": {"warmup_s": 0.0}, "trajectory": {"kind": "hold", "shape": [40.0, 0.0, 0.0, 0.7, 2.0]}})
    rover, other = RobotController(sc, 2), RobotController(sc, 1)
    x = {1: np.array([2.0, 0.0, 0.0, 0.0]), 2: np.array([4.0, 0.0, 0.0, 0.0])}
    speeds = {1: 0.0, 2: 0.0}
    msgs: dict[int, dict] = {}
    for k in range(200):
        for rid, c in ((1, other), (2, rover)):
            if 3 - rid in msgs:
                c.receive({"id": 3 - rid, **msgs[3 - rid]}, k)
        out = {1: other.step(k, x[1]), 2: rover.step(k, x[2])}
        msgs = {rid: o.consensus for rid, o in out.items()}
        speeds = {rid: max(speeds[rid], abs(o.cmd["speed"])) for rid, o in out.items()}
    assert out[2].mode == "tracking"
    assert speeds[2] == pytest.approx(1.0) and speeds[1] > 1.5
    assert abs(out[2].cmd["steering"]) <= 0.8


def test_a_one_robot_swarm_is_refused(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    d = scenario({"mavlink": "tcp:127.0.0.1:5760"}, robots=1)
    d["graph"] = {"edges": []}
    sc = from_dict(d)
    with pytest.raises(ScenarioError, match="a shape needs at least two robots"):
        run_deployment(sc, None, tmp_path / "out", figures=False, quiet=True)
    path = tmp_path / "one.toml"
    path.write_text(dump_toml(d))
    assert swarm_main(["agent", str(path), "--id", "1"]) == 1
    assert "a shape needs at least two robots" in capsys.readouterr().err


@pytest.mark.parametrize(("ready", "moves"), [("arming", False), ("handed_off", False), ("lost", False),
                                              ("ready", True), ("driving", True), (None, True)])
def test_an_agent_whose_vehicle_cannot_move_holds_still(ready: str | None, moves: bool) -> None:
    """Issue 10: while SITL armed, the bridge said heartbeat_ok and the agent counted as tracking, commanding
    2 m/s to a rover standing still. Now only `ready` and `driving` let it track (a status without `ready`, from
    an older bridge, goes by heartbeat_ok as before); otherwise it commands a stop and says vehicle_fault."""
    sc = from_dict({**scenario({"mavlink": "tcp:127.0.0.1:5760"}, robots=2), "rates": {"warmup_s": 0.0}})
    agent = Agent(sc, 2, ZenohOptions(), SimClock())
    body = {"t": 0.0, "seq": 1, "id": 2, "heartbeat_ok": True, "mode": "GUIDED", "armed": ready != "arming",
            **({} if ready is None else {"ready": ready, "refusal": "PreArm: AHRS: waiting"})}
    agent._on_vehicle(Sample(encode("vehicle", body)), 0.0)
    other = RobotController(sc, 1)
    x = {1: np.array([2.0, 0.0, 0.0, 0.0]), 2: np.array([4.0, 0.0, 0.0, 0.0])}
    for k in range(30):
        a, b = other.step(k, x[1]), agent.controller.step(k, x[2], agent._vehicle_ok(k / sc.rate_hz))
        other.receive({"id": 2, **b.consensus}, k + 1)
        agent.controller.receive({"id": 1, **a.consensus}, k + 1)
    assert (b.mode == "tracking") == moves
    if not moves:
        assert b.mode == "vehicle_fault" and b.cmd["stop"] and b.cmd["speed"] == 0.0
