"""The hostile scenarios of the safety filter, in-process (world/safety_suite.py; the whole suite is
``swarm safety``): a few of each kind, each held to what docs/safety.md promises."""

from __future__ import annotations

import tomllib

import pytest

from swarmshape.scenario import dump_toml, from_dict
from swarmshape.world.safety_suite import QUICK, _paper, cases, format_row, run_in_process


@pytest.mark.slow
@pytest.mark.parametrize("name", QUICK)
def test_the_filter_holds_in_the_hostile_scenarios(name):
    row = run_in_process(name, cases()[name])
    assert row["passed"], format_row(row)


@pytest.mark.slow
def test_on_the_papers_road_the_filter_changes_the_tracking_by_under_ten_percent():
    """Robot 2 fails at 20 s, as in the paper: the filter acts in the first 0.3 s (the robots start at full speed)
    and hardly after; the centre and orientation track as without it."""
    on = run_in_process("paper-on", _paper(faults=[{"kind": "disable", "at": 20.0, "robot": 2}]))
    off = run_in_process("paper-off", _paper(faults=[{"kind": "disable", "at": 20.0, "robot": 2}],
                                             safety={"enabled": False}))
    assert on["passed"]
    assert abs(on["tracking_rms_mu"] - off["tracking_rms_mu"]) <= 0.1 * off["tracking_rms_mu"], (on, off)


def test_every_case_is_written_as_a_scenario_the_processes_read_back_the_same():
    """`swarm safety --processes` writes each case's table for `swarm run`: numbers computed with numpy included."""
    for name, table in cases().items():
        assert from_dict(tomllib.loads(dump_toml(table))) == from_dict(table), name
    with pytest.raises(TypeError, match="as a TOML value"):
        dump_toml({"x": object()})
