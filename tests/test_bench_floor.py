"""``swarm bench --floor`` and the idle controller case measure what they say. The floor: a swarm of real processes
with the agents' message pattern, every message flowing, at the sizes the agents' messages have, and the CPU that
costs. The idle case: the controllers' ticks, with a sleep before each."""

import pytest

from swarmshape import protocol
from swarmshape.bench.floor import bench_floor, message_sizes
from swarmshape.scenario import load

pytestmark = pytest.mark.slow


def test_the_skeleton_messages_are_the_agents_sizes():
    sizes = message_sizes(load(None))
    # a consensus message of a robot with edges carries its edge states and peers: larger than a bare one
    bare = protocol.encode("consensus", {"id": 1, "t": 0.0, "seq": 1, "k": 0, "gamma": [0.0] * 6, "degree": 0,
                                         "edges": {}, "peers": {}, "start_k": None, "anchor": None})
    assert sizes["consensus"] > len(bare)
    assert sizes["telemetry"] > sizes["consensus"] > sizes["cmd"] > sizes["clock"] > 0


def test_the_floor_bench_runs_the_swarms_messages_between_processes():
    r = bench_floor(None, duration_s=3.0)
    assert r["robots"] == 9 and r["rate_hz"] == 50
    # every subscription got nearly a sample per tick of its sender (the first ticks precede the routes)
    assert r["received_share_min"] >= 0.8, r
    assert 0 < r["agent_cpu_ms_per_tick"] < 20 and r["world_cores"] > 0 and r["router_cores"] > 0, r


def test_the_idle_controller_case_times_the_same_ticks_with_a_sleep_before_each():
    from swarmshape.bench.cli import bench

    (row,) = bench(["paper-controllers-idle"], duration_s=0.2)
    assert row["ticks"] == 10 and row["robots"] == 9
    assert row["step_us"] > 0 and row["back_to_back_us_per_robot_tick"] > 0
    assert row["idle_over_back_to_back"] == pytest.approx(
        row["cpu_us_per_robot_tick"] / row["back_to_back_us_per_robot_tick"], abs=0.01)
