"""The safety filter in a swarm of real processes: each agent hears who is near over zenoh (agent/near.py), and
the world judges contact (world/process.py)."""

from __future__ import annotations

import pytest

from swarmshape.world.safety_suite import cases, format_row, run_as_processes


@pytest.mark.slow
def test_a_swarm_of_processes_drives_round_a_robot_that_failed_on_its_path(tmp_path):
    """Robot 9 fails at 5 s: without the filter robot 3, then 5.7 m from it, drives within 0.12 m of it by 15 s
    (measured in-process; 0.034 m and a collision as processes), so robot 3 knows of it only from the robots near
    it. With the filter every robot keeps the separation and the world counts no contact."""
    row = run_as_processes("failed-on-path", cases()["failed-on-path"], tmp_path / "run")
    assert row["passed"], format_row(row)
