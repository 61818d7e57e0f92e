"""How the suite shares the machine on two pytest-xdist workers (the default, pyproject.toml).

The swarm runs (many real-time processes each, network namespaces, routers) and the benches and tests that time
single processes go one after another on one worker, as they would without xdist: each of their timing claims is
about one swarm on the machine, not two. Everything else runs on the second worker beside them: first the bridge's
tests (an emulated rover and a bridge, light on the CPU, timed in real time), then the tests that only compute
(in-process simulations, property tests, a wheel build) at the lowest CPU priority, so that they take what the
swarm leaves. A fresh-clone run with those at normal priority slowed the hostile run's clock to x0.15: its agents
skipped 72 % of their ticks.
"""

from __future__ import annotations

import os

import pytest

# the modules whose tests run swarms of real processes in real time, in network namespaces, or time processes
SWARM_MODULES = frozenset({
    "test_bench_floor", "test_bench_latency", "test_hostile", "test_hosts", "test_lockstep", "test_mixed_run",
    "test_netlab", "test_netns", "test_operator_stop", "test_processes", "test_record", "test_router", "test_scene",
    "test_security", "test_docs_run", "test_status", "test_safety_processes",
})
# the modules that keep a core busy and time nothing: last on their worker, at the lowest priority
CPU_BOUND_MODULES = frozenset({
    "test_agent_controller", "test_estimator", "test_fast_reference", "test_paper_scenario", "test_plausible",
    "test_start_and_gains", "test_sweep", "test_sweep_cluster", "test_wheel", "test_safety", "test_safety_suite",
})
BACKGROUND_NICE = 19


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Two xdist groups, the swarm runs and the rest; the CPU-bound modules last (a stable sort keeps the order
    of everything else, module fixtures included)."""
    items.sort(key=lambda item: item.path.stem in CPU_BOUND_MODULES)
    for item in items:
        item.add_marker(pytest.mark.xdist_group("swarms" if item.path.stem in SWARM_MODULES else "beside"))


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Under xdist, a CPU-bound module's worker drops to the lowest priority, for good (only root could raise it
    again; nothing after it on that worker needs it)."""
    if os.environ.get("PYTEST_XDIST_WORKER") and item.path.stem in CPU_BOUND_MODULES:
        current = os.nice(0)
        if current < BACKGROUND_NICE:
            os.nice(BACKGROUND_NICE - current)
