"""A mixed swarm: five robots simulated by the world, one an emulated ArduPilot Rover behind `swarm bridge`.

The emulated rover is the same stand-in the bridge tests use (bridge/rover_emulator.py, written from
ArduPilot's source): real MAVLink bytes over TCP, GUIDED mode, arming, setpoint timeout. `swarm run`
starts the bridge for the robot the scenario marks `mavlink = ...`; the swarm converges as one.
The vehicle parameters are the emulated rover's (SIM_Rover: 0.63 m wheelbase, 35 degrees of wheel
turn), so the car-like model the agents control is the vehicle they drive.
"""

import math

import numpy as np
import pytest

from swarmshape.bridge.geodesy import Datum
from swarmshape.bridge.rover_emulator import RoverConfig, RoverEmulator
from swarmshape.deploy.log_series import series_from_log
from swarmshape.deploy.mcap_log import load_log
from swarmshape.deploy.run import free_port, run_deployment
from swarmshape.protocol import Keys
from swarmshape.scenario import SITL_HOME, dump_toml, load

pytestmark = pytest.mark.slow


def test_simulated_and_bridged_robots_converge_as_one_swarm(tmp_path):
    port = free_port()
    bridged = 6
    start = (6.0, 3.0)  # rear axle of robot 6 in the swarm frame
    d = {
        "name": "mixed", "duration_s": 30.0, "metrics": {"window_start_s": 20.0},
        "rates": {"control_hz": 50.0, "warmup_s": 2.0},
        "vehicle": {"wheelbase_m": 0.63, "lookahead_m": 0.3, "max_speed_mps": 2.0, "max_steering_rad": 0.6,
                    "max_steering_rate_radps": 1.5},
        "gains": {"kbar": [1.0, 1.0, 1.0, 0.3, 0.3], "kchk": 0.0008},
        "trajectory": {"kind": "line", "origin": [3.0, 1.5], "heading": 0.0, "speed": 0.3, "s2": 2.0, "s1": 6.0},
        "graph": {"edges": [[1, 2], [2, 3], [3, 6], [6, 5], [5, 4], [4, 1], [2, 5]]},
        "robots": [{"id": i + 1, "state": [3.0 * (i % 3), 3.0 * (i // 3), 0.0, 0.0]} for i in range(6)],
        "frame": {"datum": list(SITL_HOME)},
        "network": {"state_timeout_s": 0.5},
    }
    d["robots"][bridged - 1]["mavlink"] = f"tcp:127.0.0.1:{port}"
    path = tmp_path / "mixed.toml"
    path.write_text(dump_toml(d))
    sc = load(path)
    assert sc.robot(bridged).state[:2] == start
    lat, lon, _ = Datum(*SITL_HOME).to_geodetic(*start)
    cfg = RoverConfig(lat=lat, lon=lon, alt=SITL_HOME[2], heading_deg=90.0, init_s=0.5, ekf_ready_s=1.0,
                      wheelbase=0.63, max_steer_deg=math.degrees(0.6))
    with RoverEmulator(cfg, [f"tcp:127.0.0.1:{port}"]):
        summary = run_deployment(sc, str(path), tmp_path / "out", figures=False, quiet=True)
    assert summary["failures"] == [], summary["failures"]
    log = load_log(tmp_path / "out" / "swarm.mcap")
    keys = Keys(sc.name)
    states = log.messages[keys.state(bridged)]
    assert states and all(m["source"] == "bridge" for m in states)
    assert any(m["armed"] and m["mode"] == "GUIDED" for m in log.messages[keys.vehicle_status(bridged)])
    tel = log.messages[keys.telemetry(bridged)]
    assert sum(m["mode"] == "tracking" for m in tel) > 0.5 * len(tel)
    # the bridged robot moved with the swarm: it travelled along the line as the simulated ones did
    first, last = states[0], states[-1]
    assert last["x"] - first["x"] > 3.0
    s, _ = series_from_log(tmp_path / "out" / "swarm.mcap", sc)
    a = s.true_shape()
    w = s.t >= 20.0
    err = np.abs(s.zeta[w, :2] - a[w, :2])
    assert err.max() < 0.5, f"centre error {err.max():.3f} m with the bridged robot in the swarm"
    est = s.estimate[w][:, s.ids.index(bridged), :2]
    assert np.abs(est - a[w, :2]).max() < 0.5
