"""``swarm run --lockstep``: the real processes, tick by tick, are ``swarm sim --mode rate`` to the bit.

The strongest test the networked code path has: every message between real processes over zenoh, decoded,
validated and used by the agents' own receive path, and the vehicles' states, estimates and summary come out
equal to the in-process simulator's, under bursty loss, jitter that reorders messages, a disabled robot, a cut
link and a robot that joins late. A dead agent does not hang such a run.
"""

import os
import signal

import numpy as np
import pytest

from swarmshape.deploy.log_series import series_from_log
from swarmshape.deploy.run import run_deployment
from swarmshape.metrics import summarize
from swarmshape.scenario import dump_toml, load, load_table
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
    sc, path = lossy_paper(tmp_path, 9.0, [
        {"kind": "cut", "at": 2.0, "link": [2, 5]}, {"kind": "restore", "at": 4.0, "link": [2, 5]},
        {"kind": "loss", "at": 5.0, "loss": 0.3}, {"kind": "disable", "at": 6.0, "robot": 2}])
    summary = run_deployment(sc, path, tmp_path / "run", figures=False, quiet=True, lockstep=True)
    assert summary["failures"] == [] and summary["lockstep"] and "lockstep_silent" not in summary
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
