"""The world's pacing rule (swarmshape/pace.py): slow on skipped ticks, back up when the agents keep up."""

import pytest
from hostile import telemetry
from zenoh_fakes import Sample

from swarmshape import protocol
from swarmshape.pace import (
    CORROBORATION,
    FAST_BELOW,
    HOLD_BELOW,
    MAX_PROBE_WINDOWS,
    MIN_SHARE,
    OVER_WINDOWS,
    PROBE_WINDOWS,
    QUIET_WINDOWS,
    SLOW_ABOVE,
    SPEED_UP,
    Pace,
    SkipMeter,
)
from swarmshape.ring import CountingRing
from swarmshape.scenario import from_dict
from swarmshape.transport import ZenohOptions
from swarmshape.world.process import World


def test_sustained_skipping_cuts_the_speed_in_proportion_at_most_by_half():
    p = Pace(4.0)
    assert p.update(0.90) == 4.0  # one window's spike is no overload
    assert p.update(0.05) == 4.0  # and it does not count towards the next
    assert p.update(0.20) == 4.0
    assert p.update(0.20) == pytest.approx(4.0 * 0.8)
    assert p.update(0.60) == pytest.approx(4.0 * 0.8 * 0.5)  # by half at most per window
    for _ in range(50):
        p.update(1.0)
    assert p.speed == pytest.approx(4.0 * MIN_SHARE)  # never below the floor


def test_it_holds_between_the_thresholds_and_returns_to_the_speed_asked_never_beyond():
    p = Pace(2.0)
    p.update(0.25)
    p.update(0.25)
    held = p.speed
    assert held < 2.0
    assert p.update(SLOW_ABOVE) == held  # the threshold itself is not overload
    for _ in range(10):
        assert p.update((SLOW_ABOVE + FAST_BELOW) / 2) == held  # no hunting
    for _ in range(QUIET_WINDOWS - 1):
        assert p.update(0.0) == held
    assert p.update(0.0) > held  # QUIET_WINDOWS quiet windows in a row: faster
    for _ in range(100):
        p.update(0.0)
    assert p.speed == 2.0
    with pytest.raises(ValueError):
        Pace(0.0)


def test_it_settles_below_the_speed_that_proved_too_fast_instead_of_climbing_back_into_it():
    """Issue 30: without a memory the rule cut x6 to x3 and climbed back (x3.75, x4.69, x5.86) into the overload
    every few windows. A machine that holds x4.5 and skips 30 % of the ticks beyond: after the descent the clock
    stays at or below x4.5 but for its probes, each of which waits twice as long as the one before."""
    holds = 4.5

    def share(speed: float) -> float:
        return 0.0 if speed <= holds else 0.3

    p = Pace(6.0)
    speeds = [p.update(share(p.speed)) for _ in range(200)]
    over = [share(s) > 0 for s in speeds]
    descent = next(i for i in range(len(speeds)) if not any(over[i:i + PROBE_WINDOWS]))
    assert descent < 20  # three cuts, four windows apart
    assert min(speeds[descent:]) >= HOLD_BELOW * holds * (1.0 - 0.3) * HOLD_BELOW
    probes = [i for i in range(descent, len(speeds)) if over[i] and not over[i - 1]]
    gaps = [b - a for a, b in zip(probes, probes[1:], strict=False)]
    assert len(probes) <= 5 and all(b > a for a, b in zip(gaps, gaps[1:], strict=False)), probes  # backing off
    assert sum(over[descent:]) <= OVER_WINDOWS * len(probes)  # each probe costs the windows that end it


def test_a_probe_that_holds_becomes_the_limit_up_to_the_speed_asked():
    """The load that made the clock slow may go away: after PROBE_WINDOWS quiet windows at the limit it rises,
    and keeps rising while the machine keeps up, never beyond the speed asked."""
    p = Pace(4.0)
    p.update(0.5)
    p.update(0.5)
    assert p.speed == pytest.approx(2.0) and p.limit == pytest.approx(HOLD_BELOW * 4.0)
    for _ in range(QUIET_WINDOWS * 3):
        p.update(0.0)
    assert p.speed == pytest.approx(HOLD_BELOW * 4.0)  # up to the limit, and held there
    for _ in range(PROBE_WINDOWS - 1):
        assert p.update(0.0) == pytest.approx(HOLD_BELOW * 4.0)
    assert p.update(0.0) == pytest.approx(4.0)  # the probe, never beyond the speed asked
    for _ in range(3 * MAX_PROBE_WINDOWS):
        assert p.update(0.0) == pytest.approx(4.0)


def test_a_probe_that_overloads_goes_back_to_what_held_and_waits_twice_as_long():
    p = Pace(8.0)
    for _ in range(3):
        p.update(0.5)  # cuts: x4 (limit x7.2), x2 (limit x3.6)
    for _ in range(QUIET_WINDOWS * 3 + PROBE_WINDOWS):  # up to the limit (x2.5, x3.125, x3.6), then held there
        p.update(0.0)
    assert p.speed == pytest.approx(HOLD_BELOW * 4.0 * SPEED_UP)  # the probe
    p.update(0.3)
    p.update(0.3)  # it overloaded
    assert p.limit == pytest.approx(HOLD_BELOW * 4.0) and p.speed < p.limit
    assert p.probe_after == 2 * PROBE_WINDOWS
    for _ in range(QUIET_WINDOWS * 2 + 2 * PROBE_WINDOWS):
        p.update(0.0)
    p.update(0.12)
    p.update(0.12)  # a probe that overloads a little: the cut goes no higher than what held
    assert p.speed <= p.limit == pytest.approx(HOLD_BELOW * 4.0)


def test_the_skip_meter_takes_the_worst_robot_as_far_as_the_second_worst_bears_it_out():
    """One robot's report alone does not move the clock (issue 33: telemetry forged on one robot's key slowed an
    open swarm's world from x0.69 to x0.17); with one robot reporting, it is that one."""
    m = SkipMeter(50.0)
    assert m.share({1: (1.0, 0), 2: (1.0, 5), 3: (1.0, 0)}) is None  # one read each: no interval yet
    # robot 1 skipped 5 of 50 ticks, robot 2 all of them, robot 3 none
    assert m.share({1: (2.0, 5), 2: (2.0, 55), 3: (2.0, 0)}) == pytest.approx(CORROBORATION * 0.1)
    assert m.share({1: (3.0, 6), 2: (3.0, 105), 3: (3.0, 0)}) == pytest.approx(CORROBORATION * 0.02)
    assert CORROBORATION * 0.02 < SLOW_ABOVE  # so a forged 100 % beside honest agents' 2 % slows nothing
    assert m.share({1: (4.0, 16), 2: (4.0, 117), 3: (4.0, 0)}) == pytest.approx(0.24)  # the worst, borne out
    assert m.share({1: (2.0, 5)}) is None  # nothing newer
    # robot 2 restarted (its count from 0): a new baseline, not a negative share
    assert m.share({2: (3.0, 0)}) is None
    assert m.share({2: (4.0, 50)}) == pytest.approx(1.0)


class _Events:
    """The world's event publisher: what it announces must decode."""

    def put(self, payload: bytes) -> None:
        protocol.decode("event", payload)


def test_the_world_paces_on_an_agent_far_behind_its_clock():
    """An agent starved at x6 ran 8 s behind the world's clock and skipped most of its ticks: the world used to
    refuse its telemetry (more than 5 s behind was "implausible") and never slowed (a fresh-clone run: agents
    skipped 30-86 % of their ticks, the clock held x6). Behind the clock is where an overloaded agent is; ahead of
    the next tick is not, and is dropped and counted."""
    sc = from_dict({"name": "pace", "duration_s": 20.0, "metrics": {"window_start_s": 1.0},
                    "graph": {"edges": [[1, 2]]},
                    "robots": [{"id": i, "state": [float(i), 0.0, 0.0, 0.0]} for i in (1, 2)]})
    world = World(sc, ZenohOptions(), speed=6.0)
    world.t = 12.0
    seq = [0]
    slowed = []
    for window in range(4):  # the agents' newest telemetry in each pace window: 8 s behind, skipping 80 %
        t = 4.0 + 2.0 * window
        tel = {rid: CountingRing(4) for rid in (1, 2)}
        for rid, ring in tel.items():
            ring(Sample(telemetry(rid, round(t * 50), stats={"skipped": 80 * window})))
        slowed.append(world._repace(tel, _Events(), seq))
        world.t += 2.0
    assert any(slowed) and world.speed < 6.0 and not world.counter.dropped
    ahead = telemetry(1, round((world.t + 2.0) * 50), stats={"skipped": 0})  # from beyond the next tick: refused
    ring = CountingRing(4)
    ring(Sample(ahead))
    world._repace({1: ring}, _Events(), seq)
    assert world.counter.dropped["telemetry.implausible_telemetry"] == 1
