"""The safety filter in a swarm of real processes: each agent hears who is near over zenoh (agent/near.py), and
the world judges contact (world/process.py)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from test_processes import small_scenario, wait_sim_time

from swarmshape import protocol
from swarmshape.deploy.launch.run import run_deployment
from swarmshape.protocol import Keys
from swarmshape.transport import ZenohOptions
from swarmshape.world.safety_suite import cases, format_row, run_as_processes


def test_swarm_clear_makes_every_agent_forget_a_silent_robots_body(tmp_path):
    """Robot 6 fails at 3 s; the agents near it hold it as a standing body (their telemetry says so). `swarm
    clear --robot 6` at 6 s: every other agent confirms, no agent holds it as a body after, and none takes it back
    from another's announcements (which passed it on until then)."""
    sc, path = small_scenario(tmp_path, "clear", duration_s=14.0, window_start_s=8.0,
                              faults=[{"kind": "disable", "at": 3.0, "robot": 6}])
    k = Keys(sc.name)
    bodies: dict[int, list[tuple[float, list[int]]]] = {i: [] for i in sc.ids}
    facts: dict = {}

    def on_telemetry(sample):
        rid = k.robot_id(str(sample.key_expr))
        m = protocol.decode("telemetry", sample.payload.to_bytes(), sender=rid)
        bodies[rid].append((m["t"], list(m["stats"].get("bodies", []))))

    def during(dep):
        with ZenohOptions(connect=[dep.endpoint]).open() as s:
            sub = s.declare_subscriber(f"{k.prefix}/robot/*/telemetry", on_telemetry)
            wait_sim_time(dep, 6.0)
            facts["clear"] = subprocess.run([sys.executable, "-m", "swarmshape.cli", "clear", path, "--robot", "6",
                                             "--connect", dep.endpoint], capture_output=True, text=True, timeout=60)
            facts["cleared_by"] = dep.progress.t
            # the command's own start-up can take seconds of a loaded machine: wait past what is judged below
            wait_sim_time(dep, min(sc.duration_s - 0.5, max(10.0, facts["cleared_by"] + 3.5)))
            sub.undeclare()

    run_deployment(sc, path, tmp_path / "out", figures=False, quiet=True, during=during, open_swarm=True)
    r = facts["clear"]
    assert r.returncode == 0 and "5 of 5 other agents confirmed" in r.stderr, r.stderr
    held_before = [i for i in sc.ids if any(6 in b for t, b in bodies[i] if 4.0 <= t <= 5.5)]
    assert len(held_before) >= 3, {i: bodies[i][-1:] for i in sc.ids}  # its neighbours, at least, kept its body
    after = facts["cleared_by"] + 1.0
    assert all(not any(6 in b for t, b in bodies[i] if t >= after) for i in sc.ids if i != 6)
    assert all(any(t >= after + 2.0 for t, _ in bodies[i]) for i in sc.ids if i != 6)  # they ran on, and said so


@pytest.mark.slow
def test_a_swarm_of_processes_knows_of_a_robot_that_failed_where_no_robot_was_near(tmp_path):
    """Robot 9 fails at 1 s on the road 11 m ahead of the swarm, beyond every other robot's cells: only its graph
    neighbours hear it there (agent/near.py), and its body reaches the robots that drive up to it through their
    announcements. Heard by cells alone, robot 5 drives within 0.06 m of it by 15 s in-process, 0.41 m (a
    collision) as processes. (`failed-on-path`, a robot failing near others, runs in tests/test_safety_suite.py.)"""
    row = run_as_processes("fail-unheard", cases()["fail-unheard"], tmp_path / "run")
    assert row["passed"], format_row(row)
