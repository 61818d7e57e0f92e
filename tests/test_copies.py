"""``network.consensus_copies``: each consensus message sent again later in its tick, heard from the neighbours on
other hosts, taken once. Over a lossy link in the network lab: tests/test_netns.py (the best-effort link tests)."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest
from hostile import consensus

from swarmshape.agent.process import Agent, neighbours_elsewhere
from swarmshape.clock import SimClock
from swarmshape.scenario import PAPER_TOML, ScenarioError, from_dict, load
from swarmshape.transport import ZenohOptions

REPO = Path(__file__).resolve().parents[1]


def copying(sc, copies: int = 2):
    return dataclasses.replace(sc, network=dataclasses.replace(sc.network, consensus_copies=copies))


def sample(data: bytes) -> SimpleNamespace:
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data))


def test_copies_come_from_the_neighbours_on_other_hosts_only():
    three = load(REPO / "scenarios" / "paper-3hosts.toml")
    for host in three.hosts:
        for rid in host.robots:
            assert neighbours_elsewhere(three, rid) == set(three.neighbours(rid)) - set(host.robots)
    assert any(neighbours_elsewhere(three, rid) for rid in three.ids)
    paper = load(None)  # no hosts: agents started by hand anywhere, so every neighbour may be elsewhere
    assert all(neighbours_elsewhere(paper, rid) == set(paper.neighbours(rid)) for rid in paper.ids)
    assert Agent(paper, 1, ZenohOptions(), SimClock()).copied_from == set()  # one copy, the default: none heard
    assert Agent(copying(paper), 1, ZenohOptions(), SimClock(), lockstep=True).copied_from == set()


def test_a_message_is_taken_once_whichever_copy_comes_first():
    """Robot 1 hears robot 2 (a neighbour in the paper's graph) on both keys: the message of tick 5 and its copy,
    a copy of tick 4 overtaken by tick 5 (jitter), the copy of tick 6 whose message was lost, then that message
    late. Two messages reach the radio, each once; the rest are counted as redundant, not as drops."""
    agent = Agent(copying(load(None)), 1, ZenohOptions(), SimClock())
    assert 2 in agent.copied_from
    original, copy = agent._on_consensus(2), agent._on_consensus(2, "consensus_copy")
    for handler, k in ((original, 5), (copy, 5), (copy, 4), (copy, 6), (original, 6)):
        handler(sample(consensus(2, k)), 0.1)
    assert [m["k"] for m in agent.radio.due(1.0)] == [5, 6]
    assert agent.counter.accepted == {"consensus": 1, "consensus_copy": 1} and not agent.counter.dropped
    assert agent.stats.copies_redundant == 3


@pytest.mark.parametrize("copies", [0, 5, 1.5, True])
def test_consensus_copies_out_of_range_is_a_clear_error(copies):
    d = tomllib.loads(PAPER_TOML)
    assert from_dict(d).network.consensus_copies == 1
    d["network"] = {"consensus_copies": copies}
    with pytest.raises(ScenarioError, match="network.consensus_copies"):
        from_dict(d)
