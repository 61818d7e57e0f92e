"""A mixed swarm: five robots simulated by the world, one an emulated ArduPilot Rover behind `swarm bridge`.

The emulated rover is the same stand-in the bridge tests use (tools/rover_emulator.py, written from
ArduPilot's source): real MAVLink bytes over TCP, GUIDED mode, arming, setpoint timeout. `swarm run`
starts the bridge for the robot the scenario marks `mavlink = ...` with that robot's vehicle limits, and
starts the mission clock only once the bridge says its vehicle is ready; the swarm converges as one.
The vehicle parameters are the emulated rover's (SIM_Rover: 0.63 m wheelbase, 35 degrees of wheel
turn), so the car-like model the agents control is the vehicle they drive.

Two runs: a rover ready within a second, in a secured swarm (`[security] keys`: every process, the
bridge and the run's own wait for the rover included, joins over TLS with its identity), and one in an
open swarm that refuses to arm for as long as SITL does after boot (about 43 s: its EKF waits for GPS).
Before the bridge reported readiness, the second one's agent counted as tracking while its rover stood
still (RMS of the centre 0.80 m against 0.011 m); now its run must track as well as the first. Before the
bridge's grant let it hear the clock, the secured run could not start, and then its rover never moved.
"""

import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from swarmshape.bridge.geodesy import Datum
from swarmshape.cli import main as swarm
from swarmshape.deploy.launch.run import DeployError, before_window, run_deployment
from swarmshape.deploy.recording.log_series import series_from_log
from swarmshape.deploy.recording.mcap_log import load_log
from swarmshape.protocol import VEHICLE_CAN_MOVE, Keys
from swarmshape.report import vehicle_lines
from swarmshape.scenario import SITL_HOME, Scenario, dump_toml, load
from swarmshape.tools.rover_emulator import RoverConfig, RoverEmulator

pytestmark = pytest.mark.slow

BRIDGED = 6
SITL_ARM_S = 43.0  # ArduRover 4.7 SITL: boot to the first accepted arming (issue 10's measurement)
WINDOW_S = 20.0
START = (6.0, 3.0)  # rear axle of robot 6 in the swarm frame


def rover_config(arm_after_s: float) -> RoverConfig:
    """The emulated rover where the scenario's robot 6 starts (rear axle at (6, 3), facing east)."""
    lat, lon, _ = Datum(*SITL_HOME).to_geodetic(*START)
    return RoverConfig(lat=lat, lon=lon, alt=SITL_HOME[2], heading_deg=90.0, init_s=0.5, ekf_ready_s=arm_after_s,
                       wheelbase=0.63, max_steer_deg=math.degrees(0.6))


def mixed_scenario(tmp_path, port: int, secured: bool = False) -> tuple[Scenario, str]:
    """Five simulated robots and robot 6 behind a bridge to the emulator on ``port``; ``secured``: with the swarm's
    certificates, made as an operator makes them."""
    d = {
        "name": "mixed", "duration_s": 30.0, "metrics": {"window_start_s": WINDOW_S},
        "rates": {"control_hz": 20.0, "warmup_s": 2.0},
        "vehicle": {"wheelbase_m": 0.4, "lookahead_m": 0.3, "max_speed_mps": 2.0, "max_steering_rad": 0.6,
                    "max_steering_rate_radps": 1.5},
        "gains": {"kbar": [1.0, 1.0, 1.0, 0.3, 0.3], "kchk": 0.0008},
        "trajectory": {"kind": "line", "origin": [3.0, 1.5], "heading": 0.0, "speed": 0.3, "s2": 2.0, "s1": 6.0},
        "graph": {"edges": [[1, 2], [2, 3], [3, 6], [6, 5], [5, 4], [4, 1], [2, 5]]},
        "robots": [{"id": i + 1, "state": [3.0 * (i % 3), 3.0 * (i // 3), 0.0, 0.0]} for i in range(6)],
        "frame": {"datum": list(SITL_HOME)},
        "network": {"state_timeout_s": 0.5},
    }
    # the rover's own geometry (the simulated robots' is 0.4 m): it reaches the bridge and the agent's model
    d["robots"][BRIDGED - 1].update(mavlink=f"tcp:127.0.0.1:{port}", vehicle={"wheelbase_m": 0.63})
    path = tmp_path / "mixed.toml"
    if secured:
        keys = tmp_path / "keys"
        path.write_text(dump_toml(d))
        assert swarm(["keys", "init", str(keys)]) == 0
        assert swarm(["keys", "issue", str(keys), "--scenario", str(path)]) == 0
        d["security"] = {"keys": str(keys)}
    path.write_text(dump_toml(d))
    sc = load(path)
    assert sc.robot(BRIDGED).state[:2] == START and sc.vehicle_of(BRIDGED).wheelbase == 0.63
    return sc, str(path)


def mixed_run(tmp_path, arm_after_s: float, secured: bool = False) -> dict:
    # the emulator binds a port of its own choosing: a port picked free beforehand was taken before the emulator
    # bound it in a fresh-clone run ("Address already in use"; both runs start at once, and the other's processes
    # open connections from ports of the same range)
    emulator_from_ns = time.time_ns()  # the emulator's boot starts after this (the recorder's clock)
    with RoverEmulator(rover_config(arm_after_s), ["tcp:127.0.0.1:0"]) as emu:
        sc, path = mixed_scenario(tmp_path, emu.ports[0], secured)
        summary = run_deployment(sc, path, tmp_path / "out", figures=False, quiet=True)
    assert summary["failures"] == [], summary["failures"]
    assert summary["secured"] == secured
    log = load_log(tmp_path / "out" / "swarm.mcap")
    s, _ = series_from_log(tmp_path / "out" / "swarm.mcap", sc)
    w = s.t >= WINDOW_S
    err = s.zeta[w] - s.true_shape()[w]
    bridge_log = (tmp_path / "out" / "logs" / f"bridge{BRIDGED}.log").read_text()
    return {"sc": sc, "log": log, "series": s, "err": err, "rms": np.sqrt(np.mean(err**2, axis=0)),
            "bridge_log": bridge_log, "summary": summary, "emulator_from_ns": emulator_from_ns}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """Both runs at once: the late rover's first 43 s are spent refusing to arm while its mission clock waits,
    and the ready run's whole mission fits in that wait, so neither mission shares the machine with the other's."""
    with ThreadPoolExecutor(1) as pool:
        late = pool.submit(mixed_run, tmp_path_factory.mktemp("late"), SITL_ARM_S)
        ready = mixed_run(tmp_path_factory.mktemp("ready"), arm_after_s=1.0, secured=True)
        return {"ready": ready, "late": late.result()}


def check_converged(run: dict) -> None:
    sc, log, s = run["sc"], run["log"], run["series"]
    keys = Keys(sc.name)
    states = log.messages[keys.state(BRIDGED)]
    assert states and all(m["source"] == "bridge" for m in states)
    assert any(m["armed"] and m["mode"] == "GUIDED" for m in log.messages[keys.vehicle_status(BRIDGED)])
    tel = log.messages[keys.telemetry(BRIDGED)]
    assert sum(m["mode"] == "tracking" for m in tel) > 0.5 * len(tel)
    # the bridged robot moved with the swarm: it travelled along the line as the simulated ones did
    assert states[-1]["x"] - states[0]["x"] > 3.0
    assert np.abs(run["err"][:, :2]).max() < 0.5, "centre error with the bridged robot in the swarm"
    w = s.t >= WINDOW_S
    est = s.estimate[w][:, s.ids.index(BRIDGED), :2]
    assert np.abs(est - s.true_shape()[w][:, :2]).max() < 0.5
    # the scenario's limits, the rover's own wheelbase among them, reached the bridge
    assert "limits: max speed 2 m/s, steering 34.4 deg at 86 deg/s, wheelbase 0.63 m" in run["bridge_log"]
    # the bridge took its agent's commands: none dropped for want of a clock, never refusing them; its states are
    # the bridged robot's ground truth on the mission's ticks, none of them counted as left out
    vehicle = run["summary"]["vehicles"][str(BRIDGED)]
    assert vehicle["statuses"] > 0 and vehicle["refusing"] == 0 and "cmd.no_clock" not in vehicle["drops"]
    # (a state that came after a newer one is left out, rightly: the bridge's stream is ordered to the millisecond)
    left_out = {k: n for k, n in run["summary"]["ignored"].items() if k.startswith("state.") and k != "state.not_newer"}
    assert not left_out and run["summary"]["ignored"].get("state.not_newer", 0) <= 5, run["summary"]["ignored"]


def test_simulated_and_bridged_robots_converge_as_one_secured_swarm(runs) -> None:
    check_converged(runs["ready"])


def test_the_mission_waits_for_a_rover_that_arms_as_late_as_sitl(runs) -> None:
    run, ready_run = runs["late"], runs["ready"]
    check_converged(run)
    log, keys = run["log"], Keys(run["sc"].name)
    status, status_ns = log.messages[keys.vehicle_status(BRIDGED)], log.log_times[keys.vehicle_status(BRIDGED)]
    ready_ns = next(t for m, t in zip(status, status_ns, strict=True) if m["ready"] in VEHICLE_CAN_MOVE)
    arming = [m for m, t in zip(status, status_ns, strict=True) if t < ready_ns]
    assert arming and all(m["ready"] in ("connecting", "arming") for m in arming)
    assert any(m["refusal"].startswith("PreArm") for m in arming), "the refusals are shown while waiting"
    # from its boot, not from its bridge's first status: on a loaded machine the run's processes took more than
    # 5 s to start while the other run made its keys
    assert (ready_ns - run["emulator_from_ns"]) * 1e-9 > SITL_ARM_S, "the rover was really unable to arm"
    clock_ns = log.log_times[keys.clock][0]
    assert clock_ns >= ready_ns, "the mission clock started only once the rover was ready"
    # as well as with a rover ready from the start. The failure this guards against was RMS mu_x 0.80 m against
    # 0.011 m (issue 10, SITL); the two runs here differ by the machine's load only (in one full-suite run at a
    # load average of 20-30 on 2 cores: 0.026 m ready at once, 0.076 m arming late), hence twice it plus 5 cm.
    for ch, name in ((0, "mu_x"), (1, "mu_y"), (4, "s1")):
        worse, ref = run["rms"][ch], ready_run["rms"][ch]
        assert worse <= 2 * ref + 0.05, f"RMS {name} {worse:.3f} against {ref:.3f} with a rover ready at once"


def test_a_rover_not_ready_in_time_ends_the_run_naming_it(tmp_path) -> None:
    """The run's error names the vehicle and its state (it said "no agent telemetry after mission start; did the
    agents run?", the summary's complaint about the empty log)."""
    with RoverEmulator(rover_config(SITL_ARM_S), ["tcp:127.0.0.1:0"]) as emu:
        sc, path = mixed_scenario(tmp_path, emu.ports[0])
        with pytest.raises(DeployError, match=r"^vehicle\(s\) not ready after 8 s: robot 6: .*; nothing to summarise"):
            run_deployment(sc, path, tmp_path / "out", figures=False, quiet=True, ready_timeout_s=8.0)


def test_a_run_interrupted_before_the_metric_window_says_so_and_its_rover_stops(tmp_path) -> None:
    """No NaN figures for a run stopped at t = 2 s of a window from 20 s: it says what happened (swarm run exits 1
    on it); the bridged rover stops, and its status never says arming once it was ready."""
    stop = threading.Event()

    def interrupt_at_two_seconds(dep) -> None:
        while not stop.is_set() and (dep.progress.t is None or dep.progress.t < 2.0):
            stop.wait(0.05)
        stop.set()

    with RoverEmulator(rover_config(1.0), ["tcp:127.0.0.1:0"]) as emu:
        sc, path = mixed_scenario(tmp_path, emu.ports[0])
        summary = run_deployment(sc, path, tmp_path / "out", figures=False, quiet=True, stop=stop,
                                 during=interrupt_at_two_seconds)
        assert emu.truth().mode == "HOLD"
    short = before_window(summary)
    assert summary["interrupted"] and short is not None
    assert short.startswith("the run was interrupted at t = ") and "before the metric window (t >= 20 s)" in short
    status = load_log(tmp_path / "out" / "swarm.mcap").messages[Keys(sc.name).vehicle_status(BRIDGED)]
    ready = [m["ready"] for m in status]
    assert "arming" not in ready[ready.index("ready"):], "stopping is not arming"
    assert "vehicle stopped in HOLD" in (tmp_path / "out" / "logs" / f"bridge{BRIDGED}.log").read_text()


def test_the_summary_names_a_robot_whose_bridge_refused_its_commands() -> None:
    vehicles = {"6": {"statuses": 60, "refusing": 40, "drops": {"cmd.no_clock": 200, "clock.bad_field": 1}},
                "5": {"statuses": 60, "refusing": 0, "drops": {}}}
    assert vehicle_lines(vehicles) == ["  robot 6's bridge refused its commands in 40 of 60 vehicle statuses; "
                                       "commands dropped: cmd.no_clock 200"]
