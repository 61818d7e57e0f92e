"""No robot is locked out of the start, at any delay or rate; the estimator's gain rule meets its stability
condition (docs/network.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarmshape.core.consensus import EstimatorParams, closed_loop_margin, delay_safe_beta, step_slope
from swarmshape.core.control import may_start
from swarmshape.metrics import summarize
from swarmshape.scenario import from_dict, load, load_table
from swarmshape.world.sim import SimOptions, simulate


def test_a_robot_starts_when_settled_or_after_a_neighbour_once_its_edges_have_been_up():
    # (t, settled, neighbour started, ticks with edges) -> starts, with a patience of 25 ticks
    cases = [((-0.1, True, True, 100), False),  # warm-up: nobody starts
             ((0.0, True, False, 1), True),  # settled
             ((0.0, False, True, 100), True),  # a neighbour moves: waiting would not settle it
             ((0.0, False, True, 10), False),  # ... but its own edges are too fresh (a robot that just joined)
             ((0.0, True, True, 0), False),  # no live edge
             ((5.0, False, False, 1000), False)]  # nobody moves: the static swarm settles, wait for it
    for (t, settled, heard, ticks), expected in cases:
        assert bool(may_start(t, settled, heard, ticks, 25)) is expected


def paper(**over) -> dict:
    d = load_table(None)
    for key, value in over.items():
        section, name = key.split("__")
        d.setdefault(section, {})[name] = value
    return d


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.04, 0.1])
def test_delayed_swarm_starts_whole_with_the_default_warmup(delay):
    """At 40 ms one-way delay the settle gate used to lock robots 2, 4, 6, 8 out for good and the shape flew
    apart (RMS 3 m); every robot now moves, and the swarm tracks (no robot failure here: this is the start)."""
    sc = from_dict({**paper(radio__delay_s=delay), "duration_s": 30.0, "metrics": {"window_start_s": 10.0},
                    "faults": []})
    s = simulate(sc, SimOptions(mode="rate")).series
    never = [i for i, m in zip(s.ids, s.moving.any(axis=0), strict=True) if not m]
    assert not never, f"never moved: {never}"
    late = s.t >= 10.0
    err = np.abs(s.zeta[late, :2] - s.true_shape()[late, :2])
    assert np.sqrt(np.mean(err**2)) < 0.05  # measured 4-12 mm (docs/results.md); the old collapse is metres


@pytest.mark.slow
def test_a_large_slow_swarm_starts_whole():
    """25 robots on a 5 x 5 grid at 20 Hz: 16 of 25 never moved under the settle gate."""
    sc = from_dict({"name": "grid25", "duration_s": 20.0, "metrics": {"window_start_s": 10.0},
                    "rates": {"control_hz": 20.0},
                    "layout": {"kind": "grid", "count": 25, "spacing": 2.0}, "graph": {"kind": "grid"},
                    "trajectory": {"kind": "line", "origin": [4.0, 4.0], "speed": 0.5, "s2": 6.0, "s1": 10.0}})
    s = simulate(sc, SimOptions(mode="rate")).series
    assert s.moving.any(axis=0).all()
    first = s.moving.argmax(axis=0) * (s.t[1] - s.t[0])
    assert first.max() - first.min() < 1.0  # one robot's start reaches the rest within a second


def test_the_default_margin_keeps_a_large_slow_swarm_accurate():
    """49 robots on a 7 x 7 grid at 20 Hz on the winding road (scenarios/grid49-road.toml). At the one-tick
    stability limit (beta = 0.5) the fastest consensus modes ring, the controller feeds on the ringing, and the
    estimates were 0.26 m off; at the default 0.4 they are within 6 mm (docs/network.md). 0.05 m is far from
    both, and a quarter of the issue's 0.2 m."""
    sc = load(Path(__file__).parent.parent / "scenarios" / "grid49-road.toml")
    assert sc.estimator.beta == EstimatorParams().beta == 0.4
    r = simulate(sc, SimOptions(mode="rate", record_hz=20.0))
    m = summarize(r.series, scenario=sc.name, duration_s=sc.duration_s, rate_hz=r.rate_hz, wall_s=r.wall_s,
                  metric_start_s=sc.metric_start_s)
    assert max(m["estimator_max_error"]["mu_x"], m["estimator_max_error"]["mu_y"]) < 0.05, m["estimator_max_error"]
    assert max(m["tracking_rms"]["mu_x"], m["tracking_rms"]["mu_y"]) < 0.01 and not m["never_moved"]


def companion(W: np.ndarray, d: int) -> np.ndarray:
    """The state matrix of ``x(k+1) = x(k) - W x(k - d)`` over ``(x(k), ..., x(k - d))``."""
    n = len(W)
    A = np.zeros((n * (d + 1), n * (d + 1)))
    A[:n, :n] = np.eye(n)
    A[:n, n * d:] -= W
    A[n:, :-n] = np.eye(n * d)
    return A


@pytest.mark.parametrize("d", [1, 2, 3, 5, 8, 12])
def test_the_delay_bound_is_the_exact_stability_limit_of_a_delayed_step(d):
    """A mode of gain ``lam`` stepped on values ``d`` ticks old is stable exactly below ``2 sin(pi / (2 (2d+1)))``;
    ``delay_safe_beta`` is half of it (times the closed loop's margin), and the Metropolis weights keep every mode
    below ``2 beta``."""
    limit = 2 * np.sin(np.pi / (2 * (2 * d + 1)))
    assert np.isclose(delay_safe_beta(1.0, d), closed_loop_margin(d) * limit / 2)
    radius = [np.abs(np.linalg.eigvals(companion(np.array([[lam]]), d))).max() for lam in (0.98 * limit,
                                                                                           1.02 * limit)]
    assert radius[0] < 1.0 < radius[1]


@pytest.mark.parametrize("d", [1, 2, 4, 8])
@pytest.mark.parametrize("seed", [0, 1])
def test_the_gain_rule_keeps_a_delayed_swarm_stable(d, seed):
    """Per-edge slopes from ``step_slope`` (degrees and loop delay) on a random graph: every mode but the average
    decays, and the largest weighted mode stays under the closed loop's share of the delay limit. The limit is
    tight: the same weights scaled so that mode passes it by 5 % do not decay."""
    rng = np.random.default_rng(seed)
    n = 12
    edges = {(i, i + 1) for i in range(n - 1)} | {tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(14)}
    deg = np.zeros(n, dtype=int)
    for i, j in edges:
        deg[i] += 1
        deg[j] += 1
    params, dt = EstimatorParams(), 0.02
    W = np.zeros((n, n))
    for i, j in edges:
        w = float(step_slope(params, dt, deg[i], deg[j], lag=d))
        W[i, j] = W[j, i] = -w
        W[i, i] += w
        W[j, j] += w

    def decays(W: np.ndarray) -> bool:
        radius = np.sort(np.abs(np.linalg.eigvals(companion(W, d))))[::-1]
        return np.isclose(radius[0], 1.0) and radius[1] < 1.0  # the average is kept, all else decays

    limit = 2 * np.sin(np.pi / (2 * (2 * d + 1)))
    top = np.linalg.eigvalsh(W).max()
    assert top <= closed_loop_margin(d) * limit
    assert decays(W)
    assert not decays(W * 1.05 * limit / top)
