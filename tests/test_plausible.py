"""Every decoder and every plausibility check on arbitrary well-formed messages (hypothesis), and the pure parts
of the receivers that judge them: the clock, the mission plan, the recorder's inbox, the summary's reader.

The properties: nothing raises but the protocol's own error, and nothing accepted lies outside the stated bounds.
"""

from __future__ import annotations

import contextlib
import math
import warnings

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmshape import plausible, protocol
from swarmshape.agent.robot import MissionPlan
from swarmshape.clock import AHEAD_REFILL_S, MAX_AHEAD_S, RESYNC_S, RUN_ON_S, SimClock, world_clock
from swarmshape.core.frame import MAX_CONDITION, MAX_SPREAD, Anchor, anchor_problem
from swarmshape.protocol import MAP_DEPTH, MAP_ITEMS, MAX_PAYLOAD_BYTES, SCHEMAS, ProtocolError, decode
from swarmshape.scenario import load
from swarmshape.trajectory import TRAJECTORIES, TrajectoryError, from_dict

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

numbers = st.one_of(st.integers(-2**70, 2**70), st.floats(allow_nan=True, allow_infinity=True))
ids = st.integers(-5, 2**64)
texts = st.one_of(st.text(max_size=8), st.sampled_from(["x" * 256, "y" * 257, "\x1b[2J"]))
leaves = st.one_of(st.none(), st.booleans(), numbers, texts, st.binary(max_size=20))
free_form = st.recursive(leaves, lambda c: st.one_of(st.lists(c, max_size=6), st.dictionaries(
    st.one_of(st.text(max_size=5), st.integers(-3, 3)), c, max_size=6)), max_leaves=40)


def field_value(spec):
    """Values of a schema field's type, in and out of its bounds (sizes, finiteness, signs)."""
    if isinstance(spec, str) and spec.endswith("?"):
        return st.one_of(st.none(), field_value(spec[:-1]))
    if isinstance(spec, tuple):  # mostly the right length, finite: the checks past the length are reached
        finite = st.floats(-1e300, 1e300)
        return st.one_of(st.lists(finite, min_size=spec[1], max_size=spec[1]),
                         st.lists(numbers, min_size=spec[1] - 1, max_size=spec[1] + 1))
    return {
        "float": numbers, "int": st.integers(-2**65, 2**65), "bool": st.booleans(),
        "str": texts, "map": st.dictionaries(st.text(max_size=8), free_form, max_size=8),
        "ids": st.lists(ids, max_size=8),
        "counts": st.dictionaries(st.one_of(texts, ids), st.integers(-2**64, 2**64), max_size=8),
        "ticks": st.dictionaries(ids, st.integers(-2**64, 2**64), max_size=8),
        "edges": st.dictionaries(ids, st.lists(numbers, min_size=5, max_size=7), max_size=4),
        "pairs": st.lists(st.lists(ids, min_size=1, max_size=3), max_size=4),
        "pairloss": st.lists(st.tuples(ids, ids, numbers), max_size=4),
        "anchor": st.one_of(st.tuples(ids, ids).flatmap(lambda kb: st.lists(numbers, min_size=9, max_size=9).map(
            lambda rest: [*kb, *rest])), st.lists(numbers, max_size=12)),
        "seen": st.lists(st.one_of(st.tuples(ids, st.integers(-2**64, 2**64)).flatmap(
            lambda it: st.lists(numbers, min_size=4, max_size=4).map(lambda rest: [*it, *rest])),
            st.lists(numbers, max_size=7)), max_size=4),
        "bodies": st.lists(st.one_of(ids.flatmap(lambda i: st.lists(numbers, min_size=6, max_size=6).map(
            lambda rest: [i, *rest])), st.lists(numbers, max_size=8)), max_size=4),
    }[spec]


@st.composite
def message(draw, kind):
    """A message of ``kind`` as a peer may pack it: every field of its type (some out of bounds), some missing,
    some extra."""
    out = {"v": draw(st.sampled_from([protocol.SCHEMA_VERSION] * 9 + [protocol.SCHEMA_VERSION + 1]))}
    for name, spec in SCHEMAS[kind].items():
        if name != "v" and draw(st.integers(0, 40)):
            out[name] = draw(field_value(spec))
    if draw(st.booleans()):
        out[draw(st.text(max_size=6))] = draw(leaves)
    return out


def check_accepted(kind: str, m: dict) -> None:
    """What decode hands on is within the schema's bounds."""
    for name, spec in SCHEMAS[kind].items():
        v = m.get(name)
        base = spec[:-1] if isinstance(spec, str) and spec.endswith("?") else spec
        if v is None:
            assert base is not spec, f"{kind}.{name} is required"
            continue
        if base == "float":
            assert isinstance(v, float) and math.isfinite(v)
        elif isinstance(base, tuple):
            assert len(v) == base[1] and all(isinstance(x, float) and math.isfinite(x) for x in v)
        elif base == "str":
            assert isinstance(v, str) and len(v) <= 256
        elif base == "map":
            assert protocol._bounded_map(v)
        elif base == "counts":
            assert len(v) <= protocol.COUNTS_ITEMS
            assert all(isinstance(k, str) and len(k) <= protocol.COUNTS_LABEL and isinstance(n, int) and n >= 0
                       for k, n in v.items())
        elif base in ("ids",):
            assert all(isinstance(i, int) and i >= 0 for i in v)
        elif base == "seen":
            assert all(len(e) == 6 and isinstance(e[0], int) and e[0] >= 0 and isinstance(e[1], int)
                       and all(isinstance(x, float) and math.isfinite(x) for x in e[2:]) for e in v)
        elif base == "anchor":
            assert len(v) == protocol.ANCHOR_LENGTH and all(isinstance(i, int) and i >= 0 for i in v[:2])
            assert all(isinstance(x, float) and math.isfinite(x) for x in v[2:])
    assert m["v"] == protocol.SCHEMA_VERSION and m["seq"] >= 0


@pytest.mark.parametrize("kind", sorted(SCHEMAS))
def test_every_decoder_raises_only_protocol_errors_and_accepts_only_bounded_values(kind):
    @SETTINGS
    @given(m=message(kind), sender=st.one_of(st.none(), st.integers(0, 9)))
    def prop(m, sender):
        try:
            payload = msgpack.packb(m, use_bin_type=True)
        except (OverflowError, ValueError):  # msgpack itself cannot carry this (an int beyond 64 bits)
            return
        try:
            out = decode(kind, payload, sender=sender)
        except ProtocolError:
            return
        check_accepted(kind, out)
        if sender is not None and "id" in out:
            assert out["id"] == sender

    prop()


@SETTINGS
@given(payload=st.binary(max_size=2000))
def test_every_decoder_refuses_arbitrary_bytes_with_its_own_error(payload):
    for kind in SCHEMAS:
        with contextlib.suppress(ProtocolError):
            check_accepted(kind, decode(kind, payload))


def test_a_payload_beyond_the_size_limit_is_refused_before_unpacking():
    with pytest.raises(ProtocolError) as exc:
        decode("event", b"\x90" * (MAX_PAYLOAD_BYTES + 1))
    assert exc.value.reason == "oversized"


# ----------------------------------------------------------------------------- plausibility
@SETTINGS
@given(t=numbers, now=st.floats(-1e6, 1e6))
def test_check_time_accepts_only_times_within_the_window(t, now):
    try:
        got = plausible.check_time(t, now, "state")
    except ProtocolError as exc:
        assert exc.reason == "implausible_time"
        return
    assert abs(got - now) <= plausible.TIME_WINDOW_S


@SETTINGS
@given(k=st.integers(-2**70, 2**70), k_now=st.integers(-10**6, 10**9), ahead=st.integers(0, 100),
       behind=st.integers(0, 100))
def test_check_tick_accepts_only_ticks_within_the_window(k, k_now, ahead, behind):
    try:
        got = plausible.check_tick(k, k_now, ahead, behind, "telemetry")
    except ProtocolError as exc:
        assert exc.reason == "implausible_tick"
        return
    assert k_now - behind <= got <= k_now + ahead


@SETTINGS
@given(m=message("clock"))
def test_clock_samples_are_decoded_and_judged_or_refused(m):
    try:
        payload = msgpack.packb(m)
    except (OverflowError, ValueError):  # msgpack itself cannot carry this (an int beyond 64 bits)
        return
    try:
        out = plausible.check_clock(decode("clock", payload))
    except ProtocolError:
        return
    assert 0 < out["speed"] <= plausible.MAX_CLOCK_SPEED


SC = load(None)
LIMITS = plausible.Limits.for_scenario(SC)
param = st.one_of(numbers, st.lists(numbers, min_size=2, max_size=5),
                  st.lists(st.lists(st.floats(-1e7, 1e7), min_size=2, max_size=2), min_size=2, max_size=8))


@st.composite
def trajectory_table(draw):
    kind = draw(st.sampled_from(sorted(TRAJECTORIES)))
    fields = [f for f in TRAJECTORIES[kind].__dataclass_fields__]
    return {"kind": kind, **{f: draw(param) for f in draw(st.lists(st.sampled_from(fields), max_size=4))}}


@settings(max_examples=200, deadline=None)
@given(d=trajectory_table(), now=st.floats(-10.0, 100.0), probe=st.lists(st.floats(0.0, 1.0), min_size=5,
                                                                       max_size=5))
def test_an_accepted_mission_stays_within_the_limits_over_its_span(d, now, probe):
    """Arbitrary parameters (huge, tiny, non-finite): only TrajectoryError or ProtocolError, and no numpy warning
    on a receiver's stderr (a winding road at 5e-244 m/s overflowed, judged and ticked on), and what is accepted
    starts within the horizon and stays within the limits wherever it is looked at in its span."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        try:
            traj = plausible.check_trajectory(from_dict(d, where="mission"), now, LIMITS)
        except (TrajectoryError, ProtocolError):
            return
        assert traj.start <= now + plausible.MISSION_HORIZON_S
        t0 = max(traj.start, now)
        t = t0 + np.array(probe) * (max(LIMITS.end_s, t0 + 1.0) - t0)
        zeta, rate = traj.evaluate(t)
    assert np.isfinite(zeta).all() and np.isfinite(rate).all()
    assert np.abs(zeta[:, :2]).max() <= plausible.MAX_POSITION_M
    assert np.hypot(rate[:, 0], rate[:, 1]).max() <= LIMITS.max_speed * (1 + 1e-9)


@pytest.mark.parametrize("table, why", [
    ({"kind": "line", "speed": 1e308}, "not finite"),
    ({"kind": "line", "speed": 30.0}, "faster"),
    ({"kind": "circle", "speed": 1e308}, "not finite"),
    ({"kind": "line", "start": 1e9}, "more than"),
    ({"kind": "hold", "shape": [1e9, 0, 0, 1, 1]}, "centre leaves"),
    ({"kind": "hold", "shape": [0, 0, 0, 1, 1e9]}, "spread leaves"),
    ({"kind": "line", "origin": [999_990.0, 0.0], "speed": 1.0}, "centre leaves"),  # leaves later in its span
])
def test_hostile_missions_of_the_issue_are_refused_by_reason(table, why):
    with pytest.raises(ProtocolError, match=why) as exc:
        plausible.check_trajectory(from_dict(table), 0.0, LIMITS)
    assert exc.value.reason == "implausible_mission"


def test_the_scenarios_own_trajectories_and_the_shipped_examples_are_plausible():
    plausible.check_trajectory(SC.trajectory, 0.0, LIMITS)
    plausible.check_trajectory(from_dict({"kind": "waypoints", "points": [[0, 0], [20, 0], [40, 20]]}), 0.0, LIMITS)


# ----------------------------------------------------------------------------- receivers' state
@SETTINGS
@given(samples=st.lists(st.floats(-1e3, 1e12), min_size=1, max_size=50))
def test_the_clock_never_takes_a_jump_ahead_of_what_its_last_sample_says(samples):
    """Whatever a stream of samples says, the clock moves only forward, and by at most max_jump_s more than the
    wall time since its last sample (times its speed; well below a second here), unless nothing was taken for
    resync_after samples in a row went back (never, here)."""
    clock = SimClock(max_jump_s=1.0, resync_after=10**9)
    clock.update(0.0, 1.0)
    last = 0.0
    for t in samples:
        if clock.update(t, 1.0):
            assert last < clock.now() <= last + 1.0 + 1.0
            last = clock.now()
        assert clock.now() == last


def test_a_forged_first_sample_is_left_behind_but_a_forged_jump_is_never_taken():
    wall = [0.0]
    clock = SimClock(max_jump_s=1.0, resync_after=100, wall=lambda: wall[0])
    assert clock.update(1000.0, 1.0)  # forged, and the first: nothing to judge it by
    took = []
    for n in range(100):  # the world's own, all behind it, at 50 Hz
        wall[0] = 0.02 * n
        took.append(clock.update(5.0 + 0.02 * n, 1.0))
    assert took == [False] * 99 + [True] and clock.now() == pytest.approx(6.98)
    for n in range(1000):  # a flood of jumps ahead, with no sample of the world between: none taken
        assert not clock.update(2000.0 + n, 1.0)
    assert clock.now() == pytest.approx(6.98)


def test_a_clock_held_up_on_the_way_follows_the_fresh_samples_after_the_late_ones():
    """A stall of 3 s (the netlab at 30 % loss): the samples held up come in a burst, then the fresh ones, seconds
    ahead of the late ones, at once. Every one of them is taken, and the clock is the world's again; a jump beyond
    where the world can be is still refused."""
    wall = [0.0]
    clock = SimClock(max_jump_s=1.0, wall=lambda: wall[0])
    for n in range(501):  # t = 0 .. 10 s, on time
        wall[0] = 0.02 * n
        assert clock.update(0.02 * n, 1.0)
    wall[0] = 13.0  # nothing for 3 s; then the held-up samples of t = 10.02 .. 10.5 and the fresh ones
    assert all(clock.update(10.0 + 0.02 * n, 1.0) for n in range(1, 26))
    assert clock.update(13.0, 1.0) and clock.now() == 13.0
    for n in range(1, 50):
        wall[0] = 13.0 + 0.02 * n
        assert clock.update(13.0 + 0.02 * n, 1.0)
    assert not clock.update(clock.now() + 1.5, 1.0)  # the world cannot be there yet
    assert clock.now() == pytest.approx(13.98)


def test_a_clock_cut_off_while_the_world_sped_up_takes_the_world_again_as_a_stream():
    """A partition of 14 s during which the world's pace went from x0.74 back to x1: every sample after the heal is
    ahead of where the clock reckons the world can be. The clock takes them once they have come as a stream for
    RESYNC_S and resync_after samples, and not a flood of the same samples at one instant."""
    wall = [0.0]
    clock = SimClock(max_jump_s=1.0, resync_after=100, wall=lambda: wall[0])
    for n in range(100):
        wall[0] = 0.02 * n / 0.74
        assert clock.update(0.02 * n, 0.74)
    t0, w0 = 2.0 + 14.0, wall[0] + 14.0  # the heal: the world at x1 since
    took = []
    for n in range(200):
        wall[0] = w0 + 0.02 * n
        took.append(clock.update(t0 + 0.02 * n, 1.0))
    first = took.index(True)
    assert first + 1 == 100 and 0.02 * first >= RESYNC_S and all(took[first:])  # the 100th is taken
    assert clock.now() == pytest.approx(t0 + 0.02 * 199)
    flood = SimClock(max_jump_s=1.0, resync_after=100, wall=lambda: 0.0)
    assert flood.update(0.0, 1.0)
    assert not any(flood.update(5.0 + 0.5 * n, 1.0) for n in range(1000))


def test_a_flood_of_one_time_behind_the_clock_is_never_taken_however_long_it_comes_alone():
    """The hostile tests' clock flood: 1000 samples a second of one time 10 s behind, for 2 s, with the world's own
    samples (50 Hz) held up for the first second of it. The clock stays the world's: those samples do not run as a
    clock does. (It once took the 100th of them in a row, and a supervisor's clock went back 10 s.)"""
    wall = [0.0]
    clock = SimClock(max_jump_s=1.0, resync_after=100, wall=lambda: wall[0])
    for n in range(500):
        wall[0] = 0.02 * n
        assert clock.update(0.02 * n, 1.0)
    w0 = wall[0]
    for n in range(2000):
        wall[0] = w0 + 0.001 * n
        assert not clock.update(0.0, 1.0)
        if n >= 1000 and n % 20 == 0:  # the world again, between the forged ones
            assert clock.update(w0 + 0.001 * n, 1.0)
    assert clock.now() == pytest.approx(w0 + 1.98)


def test_pending_missions_are_bounded_and_a_later_plan_replaces_what_it_covers():
    plan = MissionPlan(SC.trajectory)
    for i in range(plausible.MAX_PENDING_MISSIONS):
        plan.add(from_dict({"kind": "line", "start": 10.0 + i}))
    with pytest.raises(ProtocolError) as exc:
        plan.add(from_dict({"kind": "line", "start": 100.0}))
    assert exc.value.reason == "too_many_missions"
    plan.add(from_dict({"kind": "hold", "start": 5.0}))  # replaces every plan from t = 5 s on
    assert len(plan.pending) == 1 and plan.at(20.0).kind == "hold"


def test_bounded_maps_are_judged_without_recursion():
    deep: dict = {"leaf": 1}
    for _ in range(100_000):
        deep = {"d": deep}
    assert not protocol._bounded_map(deep)
    assert protocol._bounded_map({"a": [1] * (MAP_ITEMS - 1)}) and MAP_DEPTH >= 2


@SETTINGS
@given(wire=st.tuples(st.integers(0, 2**40), st.integers(0, 2**40)).flatmap(
    lambda kb: st.lists(st.floats(-1e300, 1e300), min_size=9, max_size=9).map(lambda rest: [*kb, *rest])),
    k_msg=st.integers(0, 2**40))
def test_an_accepted_frame_anchor_is_within_its_bounds(wire, k_msg):
    """Whatever a decoded consensus message's anchor holds, the check answers (never raises) and what it accepts is
    a frame a swarm can be in: not from the message's future, finite, well-conditioned, with positive spreads."""
    anchor = Anchor.from_wire(wire)
    if anchor_problem(anchor, k_msg) is not None:
        return
    assert 0 <= anchor.k <= k_msg
    sv = np.linalg.svd(np.reshape(anchor.T, (2, 2)), compute_uv=False)
    assert sv[-1] > 0 and sv[0] / sv[-1] <= MAX_CONDITION and sv[0] <= MAX_CONDITION
    assert 0 < anchor.a[3] <= MAX_SPREAD and 0 < anchor.a[4] <= MAX_SPREAD


# ----------------------------------------------------------------------------- the swarm's clock rule (issue 33)
def _on_time(clock, wall, n0: int, n1: int, speed: float = 1.0) -> None:
    """The world's samples of ticks n0 .. n1 - 1 at 50 Hz, each on time."""
    for n in range(n0, n1):
        wall[0] = 0.02 * n / speed
        assert clock.update(0.02 * n, speed), n


def test_one_forged_sample_ahead_at_speed_1000_is_refused_and_the_clock_stays_the_worlds():
    """Issue 33: one sample 0.5 s ahead claiming speed 1000 ran every agent's clock to the scenario's end."""
    wall = [0.0]
    clock = world_clock(50.0, 30.0, 1.0, wall=lambda: wall[0])
    _on_time(clock, wall, 0, 100)
    assert not clock.update(clock.now() + 0.5, 1000.0) and clock.refusal == "implausible_speed"
    assert not clock.update(clock.now() + 0.5, 1.0) and clock.refusal == "implausible_jump"  # beyond MAX_AHEAD_S
    _on_time(clock, wall, 100, 110)
    assert clock.now() == pytest.approx(0.02 * 109)


def test_a_ratchet_of_samples_each_just_inside_the_jump_moves_the_clock_no_further_than_the_budget():
    """60 samples each MAX_AHEAD_S ahead of the clock's reckoning, between the world's own: the clock ends at most
    MAX_AHEAD_S (and what refilled meanwhile) ahead of the world, and the world's samples set it again after."""
    wall = [0.0]
    clock = world_clock(50.0, 30.0, 1.0, wall=lambda: wall[0])
    _on_time(clock, wall, 0, 100)
    for n in range(100, 160):
        wall[0] = 0.02 * n
        clock.update(clock.now() + MAX_AHEAD_S * 0.99, 1.0)  # forged
        clock.update(0.02 * n, 1.0)  # the world's, refused while the clock is ahead of it
    ahead = clock.now() - wall[0]
    assert 0 < ahead <= MAX_AHEAD_S * (1 + 1.2 / AHEAD_REFILL_S) + 1e-9
    took = []
    for n in range(160, 200):
        wall[0] = 0.02 * n
        took.append(clock.update(0.02 * n, 1.0))
    assert all(took[math.ceil(ahead / 0.02):])  # the world's again once it is past the last forged one
    assert clock.now() == pytest.approx(0.02 * 199)


def test_a_clock_in_holdover_runs_on_and_then_stops():
    wall = [0.0]
    clock = world_clock(50.0, 30.0, 1.0, wall=lambda: wall[0])
    _on_time(clock, wall, 0, 50)
    wall[0] += 100.0  # nothing from the world for 100 s
    assert clock.now() == pytest.approx(0.98 + RUN_ON_S)
    lock = world_clock(50.0, 30.0, 1.0, lockstep=True)
    assert lock.update(1.0, 1.0) and not lock.update(1.02, 2.0)  # never faster than the speed asked
