"""The safety filter in a swarm of real processes: each agent hears who is near over zenoh (agent/near.py), and
the world judges contact (world/process.py)."""

from __future__ import annotations

import pytest

from swarmshape.world.safety_suite import _paper, format_row, run_as_processes


@pytest.mark.slow
def test_a_swarm_of_processes_drives_round_a_robot_that_failed_on_its_path(tmp_path):
    """Robot 9 fails at 5 s: without the filter another robot drives within 0.12 m of it by 15 s (in-process, measured);
    with it every robot keeps the separation and the world counts no contact."""
    table = _paper(name="failed-on-path", duration_s=15.0, metrics={"window_start_s": 10.0},
                   faults=[{"kind": "disable", "at": 5.0, "robot": 9}])
    row = run_as_processes("failed-on-path", table, tmp_path / "run")
    assert row["passed"], format_row(row)
