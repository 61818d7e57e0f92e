"""``swarm run --lockstep``: the real processes, tick by tick, are ``swarm sim --mode rate`` to the bit.

The strongest test the networked code path has: every message between real processes over zenoh, decoded,
validated and used by the agents' own receive path, and the vehicles' states, estimates and summary come out
equal to the in-process simulator's, under bursty loss, jitter that reorders messages, a disabled robot, a cut
link and a robot that joins late. A dead agent does not hang such a run.
"""

import os
import signal
import threading
import time

import numpy as np
import pytest

from swarmshape import protocol
from swarmshape.deploy.launch.run import run_deployment
from swarmshape.deploy.recording.log_series import series_from_log
from swarmshape.metrics import summarize
from swarmshape.scenario import dump_toml, load, load_table
from swarmshape.transport import ZenohOptions
from swarmshape.world.process import World
from swarmshape.world.sim import SimOptions, simulate
from tests.test_processes import wait_sim_time

pytestmark = pytest.mark.slow


def lossy_paper(tmp_path, duration_s: float, faults: list[dict]):
    """The paper's swarm and a tenth robot that joins at 3 s, on a radio with 20 % loss in bursts of 2 and
    30 +- 20 ms of delay (messages overtake each other)."""
    t = load_table(None)
    t.update(duration_s=duration_s, metrics={"window_start_s": duration_s / 2}, faults=faults)
    t["robots"] = [*t["robots"], {"id": 10, "state": [5.0, 3.0, 0.0, 0.0], "join_at": 3.0}]
    t["graph"] = {"edges": [*t["graph"]["edges"], [8, 10], [9, 10]]}
    t["radio"] = {"loss": 0.2, "delay_s": 0.03, "jitter_s": 0.02, "burst": {"mean_length": 2.0}}
    path = tmp_path / "lossy.toml"
    path.write_text(dump_toml(t))
    return load(path), str(path)


def test_a_lockstep_run_of_the_processes_is_the_simulator_exactly(tmp_path):
    """... also while a stranger holds a token alive/03 from t = 1 s to 2 s (issue 33: the world read it as robot 3's,
    and when it went away took robot 3 for silent for the rest of the run)."""
    sc, path = lossy_paper(tmp_path, 9.0, [
        {"kind": "cut", "at": 2.0, "link": [2, 5]}, {"kind": "restore", "at": 4.0, "link": [2, 5]},
        {"kind": "loss", "at": 5.0, "loss": 0.3}, {"kind": "disable", "at": 6.0, "robot": 2}])

    def stranger(dep):
        with ZenohOptions(connect=[dep.endpoint]).open() as s:
            wait_sim_time(dep, 1.0)
            token = s.liveliness().declare_token(f"swarm/{sc.name}/alive/03")
            wait_sim_time(dep, 2.0)
            token.undeclare()
            wait_sim_time(dep, 3.0)

    summary = run_deployment(sc, path, tmp_path / "run", figures=False, quiet=True, lockstep=True, during=stranger)
    assert summary["failures"] == [] and summary["lockstep"] and "lockstep_silent" not in summary
    assert "'alive.bad_key'" in (tmp_path / "run" / "logs" / "world.log").read_text()
    ran, facts = series_from_log(tmp_path / "run" / "swarm.mcap", sc)
    ref = simulate(sc, SimOptions(mode="rate"))
    sim = ref.series
    assert facts["missing_telemetry"] == 0 and np.array_equal(ran.t, sim.t)
    assert np.array_equal(ran.alive, sim.alive)
    alive = sim.alive
    assert alive[-1].sum() == 9 and not alive[-1, sim.ids.index(2)]  # robot 10 joined, robot 2 failed
    for name in ("x", "estimate", "u"):
        gap = np.abs(getattr(ran, name) - getattr(sim, name))[alive].max()
        assert gap <= 1e-9, (name, gap)
    want = summarize(sim, scenario=sc.name, duration_s=sc.duration_s, rate_hz=ref.rate_hz, wall_s=ref.wall_s,
                     metric_start_s=sc.metric_start_s)
    for key in ("tracking_rms", "estimator_max_error"):
        for channel, value in want[key].items():
            assert summary[key][channel] == pytest.approx(value, abs=1e-9), (key, channel)
    assert summary["never_moved"] == want["never_moved"]


def test_a_dead_agent_does_not_hang_a_lockstep_run(tmp_path):
    """Robot 4's agent is killed at 2 s: the world waits for its command no longer than its timeout, goes on as
    a free-running run would (the vehicle stops once its command is stale), and the summary names it."""
    sc, path = lossy_paper(tmp_path, 5.0, [])

    def kill(dep):
        wait_sim_time(dep, 2.0)
        agent = next(p for p in dep.procs if p.name == "agent4")
        os.kill(agent.popen.pid, signal.SIGKILL)

    summary = run_deployment(sc, path, tmp_path / "run", figures=False, quiet=True, lockstep=True, during=kill)
    silent = summary["lockstep_silent"]
    assert [s["robot"] for s in silent] == [4] and 2.0 <= silent[0]["t"] <= 3.0, silent
    assert summary["processes"]["world"] == 0 and summary["achieved_speed"] is not None
    assert set(summary["alive_at_end"]) >= set(sc.ids) - {4}


class Events:
    """What the world publishes on its events key, kept (the world's own publisher is a zenoh one)."""

    def __init__(self):
        self.sent = []

    def put(self, payload: bytes) -> None:
        self.sent.append(protocol.decode("event", payload))


def test_the_world_stops_waiting_for_a_silent_agent_and_waits_again_once_it_answers():
    """The lock-step world's wait, without processes: a hung agent (no command, token still held) is waited for
    until the timeout, one whose token is gone not at all; both are named in an event; the hung one is waited for
    again once its command of the tick before comes."""
    sc = load(None)
    world = World(sc, ZenohOptions(), lockstep=True, lockstep_timeout_s=0.3)
    world.alive_tokens = set(sc.ids) - {5}
    world._tokens_seen = set(sc.ids)
    for rid in set(sc.ids) - {3, 5}:
        world._cmd_tick[rid] = 10
    events, seq, stop = Events(), [0], threading.Event()
    t0 = time.monotonic()
    answered = world._await_commands(10, stop, events, seq)
    waited = time.monotonic() - t0
    assert answered == set(sc.ids) - {3, 5} and world.silent == {3, 5}
    assert 0.3 <= waited < 2.0, waited
    assert [(e["kind"], e["detail"]["robots"]) for e in events.sent] == [("lockstep_silent", [5]),
                                                                        ("lockstep_silent", [3])]
    assert "token" in events.sent[0]["detail"]["why"] and "no command" in events.sent[1]["detail"]["why"]
    world._cmd_tick[5] = 10  # the dead one's last command came after its token went: it is not back
    for rid in set(sc.ids) - {5}:  # robot 3 answers again, in time for tick 11
        world._cmd_tick[rid] = 11
    t0 = time.monotonic()
    assert world._await_commands(11, stop, events, seq) == set(sc.ids) - {5}
    assert world.silent == {5} and time.monotonic() - t0 < 0.3
    assert len(events.sent) == 2  # neither was named again
