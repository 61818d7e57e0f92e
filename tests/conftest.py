"""How the suite shares the machine when pytest-xdist runs it on two workers (the default, pyproject.toml).

The swarm runs (many real-time processes each, namespaces, routers) go one after another on one worker, as
they would without xdist: each of their timing claims is about one swarm on the machine, not two. Every other
module runs whole on a worker of its own choosing, next to at most one swarm; most of them wait on timeouts
or on an emulated vehicle, so a swarm run and they fit the machine's two cores together.
"""

from __future__ import annotations

import pytest

# the modules whose tests run swarms of real processes in real time, or network namespaces
SWARM_MODULES = frozenset({
    "test_hostile", "test_hosts", "test_lockstep", "test_mixed_run", "test_netlab", "test_netns",
    "test_processes", "test_scene", "test_security", "test_start_and_gains",
})


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """One xdist group for the swarm runs; one per module for the rest, so a module's fixtures are built once."""
    for item in items:
        module = item.path.stem
        item.add_marker(pytest.mark.xdist_group("swarms" if module in SWARM_MODULES else module))
