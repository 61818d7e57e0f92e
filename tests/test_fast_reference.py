"""The compiled continuous-time reference (world/reference_kernel.py) gives the numbers of the numpy loop it
replaces: the paper's 60 s against a stored run of the numpy loop (tests/data/reference_paper.npz, written before
the kernel existed), and faults, cuts and a late join against the numpy loop itself."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from swarmshape.metrics import summarize
from swarmshape.scenario import PAPER_TOML, from_dict
from swarmshape.world.sim import SimOptions, simulate

FIXTURE = Path(__file__).parent / "data" / "reference_paper.npz"
TOL = 1e-9


def test_the_paper_run_equals_the_stored_reference():
    """The stored run is the paper's law alone: without the safety filter, which slows the robots in their first
    0.3 s (they start at full speed, 2 m apart)."""
    sc = from_dict({**tomllib.loads(PAPER_TOML), "safety": {"enabled": False}})
    ref = np.load(FIXTURE)
    res = simulate(sc, SimOptions(mode="reference"))
    s, every = res.series, int(ref["every"])
    assert res.ticks == int(ref["ticks"]) and res.substeps == int(ref["substeps"])
    assert res.saturated_ticks == int(ref["saturated_ticks"])
    assert np.array_equal(s.t[::every], ref["t"]) and np.array_equal(s.moving[::every], ref["moving"])
    for key, name in (("x", "x"), ("u", "u"), ("estimate", "estimate"), ("gamma", "gamma")):
        assert np.abs(getattr(s, name)[::every] - ref[key]).max() <= TOL, key
    summary = summarize(s, scenario=sc.name, duration_s=sc.duration_s, rate_hz=res.rate_hz, wall_s=0.0,
                        metric_start_s=sc.metric_start_s)
    for key in ("tracking_rms", "estimator_max_error", "invariant_max_abs"):
        assert np.abs(np.array(list(summary[key].values())) - ref[key]).max() <= TOL, key


def test_faults_cuts_and_a_late_join_match_the_numpy_loop():
    d = tomllib.loads(PAPER_TOML)
    d["duration_s"], d["metrics"]["window_start_s"] = 2.0, 0.5
    d["robots"][8]["join_at"] = 0.7
    d["faults"] = [{"kind": "disable", "at": 0.4, "robot": 2}, {"kind": "cut", "at": 0.9, "link": [5, 6]},
                   {"kind": "restore", "at": 1.3, "link": [5, 6]}]
    sc = from_dict(d)
    fast = simulate(sc, SimOptions(mode="reference"))
    slow = simulate(sc, SimOptions(mode="reference", compiled=False))
    assert fast.saturated_ticks == slow.saturated_ticks
    for name in ("x", "u", "q", "estimate", "gamma", "z", "zeta"):
        assert np.abs(getattr(fast.series, name) - getattr(slow.series, name)).max() <= TOL, name
    for name in ("alive", "running", "moving"):
        assert np.array_equal(getattr(fast.series, name), getattr(slow.series, name)), name
    assert not fast.series.alive[-1, 1] and fast.series.running[:, 8].any() and not fast.series.running[0, 8]
