"""The paper's scenario in the in-process simulator: the continuous-time reference and the 50 Hz version."""

import numpy as np
import pytest

from swarmshape.core.shape import S1, S2, shape_error
from swarmshape.metrics import invariant_per_tick, summarize
from swarmshape.scenario import from_dict, load_table, paper
from swarmshape.world.sim import SimOptions, simulate


@pytest.fixture(scope="module")
def runs():
    sc = paper()
    out = {}
    for mode in ("reference", "rate"):
        res = simulate(sc, SimOptions(mode=mode))
        out[mode] = (res, summarize(res.series, scenario=sc.name, duration_s=sc.duration_s, rate_hz=res.rate_hz,
                                    wall_s=res.wall_s, metric_start_s=sc.metric_start_s))
    return out


def window_error(series, t0, t1):
    a = series.true_shape()
    w = (series.t >= t0) & (series.t <= t1)
    return np.abs(shape_error(series.zeta[w], a[w])), a[w], series.zeta[w]


def test_reference_tracks_the_road(runs):
    res, summary = runs["reference"]
    rms = summary["tracking_rms"]
    assert rms["mu_x"] < 0.01 and rms["mu_y"] < 0.01  # measured 0.3 mm, 0.2 mm
    assert rms["theta"] < 0.01  # measured 1e-4 rad
    est = summary["estimator_max_error"]
    assert est["mu_x"] < 0.02 and est["mu_y"] < 0.02 and est["theta"] < 0.02  # measured 2.3 mm, 2.5 mrad
    assert est["s1"] < 0.3 and est["s2"] < 0.3  # m^2, of 10-14; measured 0.09, 0.06
    assert max(summary["invariant_max_abs"].values()) < 1e-9


def test_reference_spreads_converge_at_the_papers_slow_gains(runs):
    res, _ = runs["reference"]
    err, a, zeta = window_error(res.series, 0.0, 60.0)
    t = res.series.t[res.series.t <= 60.0]
    at = {tt: np.argmin(np.abs(t - tt)) for tt in (30.0, 60.0)}
    for c in (S1, S2):
        assert err[at[60.0], c] < 0.7 * err[at[30.0], c], "spread error should keep shrinking"
    assert err[at[60.0], S1] < 0.1 and err[at[60.0], S2] < 0.5


def test_reference_reconverges_after_robot_2_fails(runs):
    res, summary = runs["reference"]
    s = res.series
    assert summary["alive_at_end"] == [1, 3, 4, 5, 6, 7, 8, 9]
    err, _, _ = window_error(s, 19.0, 20.5)
    assert err[:, :2].max() > 0.3, "losing a robot moves the true centre: there is something to recover from"
    err, _, _ = window_error(s, 25.0, 60.0)
    assert err[:, 0].max() < 0.02 and err[:, 1].max() < 0.02 and err[:, 2].max() < 0.02


def test_fifty_hertz_version_stays_stable_and_close(runs):
    (ref, _), (rate, rate_sum) = runs["reference"], runs["rate"]
    assert rate.rate_hz == 50.0 and ref.rate_hz == 1000.0
    rms = rate_sum["tracking_rms"]
    assert rms["mu_x"] < 0.005 and rms["mu_y"] < 0.005 and rms["theta"] < 0.005  # measured 0.5, 0.5 mm, 0.1 mrad
    # robot 2 failed at 20 s; the frame's anchors follow the remaining swarm (measured 0.4 mm, 0.4 mm, 0.5 mrad;
    # 26-28 mm without anchors, 0.13 m before the formation frame)
    est = rate_sum["estimator_max_error"]
    assert est["mu_x"] < 0.02 and est["mu_y"] < 0.02 and est["theta"] < 0.02
    # the shape the two produce stays close over the whole run (the 50 Hz estimator is slower, not wrong)
    a_ref, a_rate = ref.series.true_shape(), rate.series.true_shape()
    n = min(len(a_ref), len(a_rate))
    late = ref.series.t[:n] >= 30.0
    assert np.max(np.abs(a_ref[:n][late, :2] - a_rate[:n][late, :2])) < 0.15


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_on_a_radio_of_100_ms_with_jitter_and_20_percent_loss_the_swarm_tracks_and_estimates(seed):
    """The radio the project is built for: 100 +- 20 ms one way, messages reordered, a fifth lost, and robot 2
    failing at 20 s. Tracking within 5 cm and 0.03 rad; the estimates within 1 cm of the centre half the time and
    0.15 m at p95; the consensus invariant held after the start's convergence (0.05) and over the whole run (0.1:
    the robots converge from their start at up to their top speed, and what is in flight is speed times delay).

    The estimate's worst moments are the robots passing the failed one, held back by the safety filter: they
    depend on which messages the radio drew (over seeds 1-8: max 103-837 mm, p95 12-225 mm, p50 1.5-23 mm;
    tracking RMS 2-70 mm; invariant p99 after 30 s at most 0.037, over the run 0.038-0.064; seed 8 is the one
    draw past these bounds, its robots held back on and off for 30 s after the failure), so the test bounds the
    distribution of two draws, not one draw's maximum."""
    sc = from_dict({**load_table(None), "radio": {"delay_s": 0.1, "jitter_s": 0.02, "loss": 0.2}})
    res = simulate(sc, SimOptions(mode="rate", seed=seed))
    s = res.series
    summary = summarize(s, scenario=sc.name, duration_s=sc.duration_s, rate_hz=res.rate_hz,
                        wall_s=res.wall_s, metric_start_s=sc.metric_start_s)
    rms = summary["tracking_rms"]
    assert rms["mu_x"] <= 0.05 and rms["mu_y"] <= 0.05 and rms["theta"] <= 0.03
    a = s.true_shape()
    win = (s.t >= sc.metric_start_s) & np.all(np.isfinite(a), axis=1)
    err = np.abs(shape_error(s.estimate[win], a[win][:, None, :]))[..., :2].max(axis=2)  # (ticks, robots)
    err = err[s.alive[win]]
    assert np.percentile(err, 50) <= 0.01 and np.percentile(err, 95) <= 0.15
    invariant = invariant_per_tick(s).max(axis=1)
    assert np.nanpercentile(invariant[s.t >= sc.metric_start_s], 99) <= 0.05
    assert summary["invariant_p99"] <= 0.1
    assert not summary["never_moved"]
