"""The search of ``swarm bench --largest`` (bench/largest.py) and the swarms it tries."""

import pytest

from swarmshape.bench.cli import _rates
from swarmshape.bench.largest import grid_table, largest_holding
from swarmshape.scenario import dump_toml, load


@pytest.mark.parametrize("limit, cap, expected", [(11, 64, 10), (37, 64, 36), (4, 64, 4), (100, 64, 64),
                                                  (3, 64, None), (63, 64, 62)])
def test_doubling_then_bisection_finds_the_largest_size_that_holds(limit, cap, expected):
    tried = []

    def holds(n: int) -> bool:
        tried.append(n)
        return n <= limit

    assert largest_holding(holds, cap=cap, resolution=2) == expected
    assert len(tried) == len(set(tried)) and max(tried) <= cap  # each size once, none beyond the cap
    assert len(tried) <= 2 * 6  # doublings from 4 to 64, then halvings of the last interval down to 2


@pytest.mark.parametrize("n", [4, 12, 50])
def test_the_trial_swarms_are_valid_grids_at_the_rate_asked(tmp_path, n):
    path = tmp_path / "grid.toml"
    path.write_text(dump_toml(grid_table(n, 20.0, 12.0)))
    sc = load(path)
    assert len(sc.robots) == n and sc.rate_hz == 20.0 and sc.duration_s == 12.0


def test_bad_rates_are_refused_before_anything_runs():
    assert _rates("50,20") == [50.0, 20.0]
    for bad in ("fast", "", "0", "50,-1"):
        with pytest.raises(ValueError, match="--largest"):
            _rates(bad)
