"""How the suite shares the machine on two pytest-xdist workers (the default, pyproject.toml).

The swarm runs (many real-time processes each, network namespaces, routers) and the benches and tests that time
single processes go one after another on one worker, as they would without xdist: each of their timing claims is
about one swarm on the machine, not two. Everything else runs on the second worker beside them: first the bridge's
tests (an emulated rover and a bridge, light on the CPU, timed in real time), then the pages of the docs that run
(small swarms whose tests read what they print, never when) at a lower priority, then the tests that only compute
(in-process simulations, property tests, a wheel build) at the lowest, so that each takes what the swarm leaves: at
normal priority they would take the CPU the swarm's agents need, and the agents would skip ticks.
"""

from __future__ import annotations

import os

import pytest

# the modules whose tests run swarms of real processes in real time, in network namespaces, or time processes
SWARM_MODULES = frozenset({
    "test_bench_floor", "test_bench_latency", "test_hostile", "test_hosts", "test_lockstep", "test_mixed_run",
    "test_netlab", "test_netns", "test_operator_stop", "test_processes", "test_record", "test_router", "test_scene",
    "test_security", "test_status", "test_safety_processes",
})
# the modules that run small swarms and check only what they print: beside the swarm runs, at a lower priority
PRINTING_SWARM_MODULES = frozenset({"test_docs_run"})
# the modules that keep a core busy and time nothing: last on their worker, at the lowest priority
CPU_BOUND_MODULES = frozenset({
    "test_agent_controller", "test_estimator", "test_fast_reference", "test_paper_scenario", "test_plausible",
    "test_start_and_gains", "test_sweep", "test_sweep_cluster", "test_wheel", "test_safety", "test_safety_suite",
})
NICE = {**dict.fromkeys(PRINTING_SWARM_MODULES, 10), **dict.fromkeys(CPU_BOUND_MODULES, 19)}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Two xdist groups, the swarm runs and the rest; beside them the nicer modules later (a stable sort keeps the
    order of everything else, module fixtures included)."""
    items.sort(key=lambda item: NICE.get(item.path.stem, 0))
    for item in items:
        item.add_marker(pytest.mark.xdist_group("swarms" if item.path.stem in SWARM_MODULES else "beside"))


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Under xdist, the worker of a module in NICE drops to that priority, for good (only root could raise it
    again; nothing after it on that worker needs it: the order above)."""
    nice = NICE.get(item.path.stem, 0)
    if os.environ.get("PYTEST_XDIST_WORKER") and os.nice(0) < nice:
        os.nice(nice - os.nice(0))
