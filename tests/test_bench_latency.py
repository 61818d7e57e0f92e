"""``swarm bench --latency`` measures what it says: messages between two real processes through a zenoh router,
both paths received, one-way times that a loopback link can have."""

import pytest

from swarmshape.bench.latency import bench_latency

pytestmark = pytest.mark.slow


def test_the_latency_bench_times_both_paths_between_two_processes():
    r = bench_latency(rounds=1, count=30)
    for path in ("zenoh", "agent"):
        # best-effort on loopback TCP loses nothing but what a starved process's queue drops
        assert r[f"{path}_received"] >= 27, r
        assert 0 < r[f"{path}_p50_us"] <= r[f"{path}_p99_us"] < 1e6, r  # under a second, or the clocks differ
    assert r["ratio_p50"] > 0
