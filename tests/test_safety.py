"""The safety filter (swarmshape/core/safety.py): the exact projection, the barrier's guarantee, the tie-break, the
scenario's checks and the world's judgement of contact."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmshape.core.safety import (
    ANNOUNCE_EVERY,
    Circle,
    Decoupling,
    SafetyParams,
    Seen,
    SpeedPromise,
    constraints,
    contacts_at,
    convex_polygon,
    filter_velocity,
    guard,
    least_change,
    not_closer,
    polygon_distance,
    project,
    satisfies,
    speed_cap,
)
from swarmshape.core.vehicle import VehicleParams, integrate, output, saturate, tracking_input
from swarmshape.scenario import ScenarioError, from_dict, load_table, safety_warnings

finite = st.floats(-3.0, 3.0, allow_nan=False)
angle = st.floats(0.0, 2 * math.pi, allow_nan=False)
plane = st.tuples(angle, st.floats(-1.0, 3.0, allow_nan=False)).map(lambda ab: (math.cos(ab[0]), math.sin(ab[0]),
                                                                                ab[1]))


def brute_projection(v: tuple[float, float], planes: list, eps: float = 1e-7) -> tuple[float, float] | None:
    """The nearest feasible point by enumeration: the optimum of a projection onto a polygon in the plane is the
    point itself, its projection onto one edge's line, or a vertex (two lines' intersection)."""
    cands = [v]
    for ax, ay, b in planes:
        t = (ax * v[0] + ay * v[1] - b) / (ax * ax + ay * ay)
        cands.append((v[0] - t * ax, v[1] - t * ay))
    for (a1, b1, c1), (a2, b2, c2) in itertools.combinations(planes, 2):
        det = a1 * b2 - a2 * b1
        if abs(det) > 1e-9:
            cands.append(((c1 * b2 - c2 * b1) / det, (a1 * c2 - a2 * c1) / det))
    ok = [c for c in cands if satisfies(*c, planes, eps=eps)]
    return min(ok, key=lambda c: math.hypot(c[0] - v[0], c[1] - v[1])) if ok else None


@settings(max_examples=400, deadline=None)
@given(st.tuples(finite, finite), st.lists(plane, max_size=10))
def test_projection_is_the_nearest_admissible_velocity(v, planes):
    got, loose = project(*v, planes), brute_projection(v, planes)
    if loose is None:  # empty, or as good as empty (a sliver thinner than rounding)
        assert got is None or satisfies(*got, planes, eps=1e-7)
        return
    want = brute_projection(v, planes, eps=1e-10)  # a point 1e-7 outside a thin wedge can be nearer than its tip
    if got is None:  # empty but for rounding: no point of the enumeration is inside to 1e-10
        assert want is None
        return
    assert satisfies(*got, planes, eps=1e-7)
    if want is not None:
        assert math.dist(got, v) <= math.dist(want, v) + 1e-7  # the least change


@settings(max_examples=300, deadline=None)
@given(st.tuples(finite, finite), st.lists(plane, max_size=8), st.floats(-1.0, 1.0), st.floats(0.0, 2 * math.pi),
       st.booleans())
def test_the_filter_meets_every_constraint_or_brakes(v, safety_planes, phi, heading, pinched):
    vp = VehicleParams()
    x = (0.0, 0.0, heading, phi)
    dec = Decoupling.at(x, vp, 0.02)
    box = dec.box(vp.max_speed)
    out, status = filter_velocity(v, v, safety_planes, box, pinched)
    if status == "free":
        assert satisfies(*v, safety_planes)
    elif status == "filtered":
        # every half-plane where one velocity meets them all; where none does, a pinched robot comes no closer to
        # a body it is too close to (core.safety.not_closer)
        strict = project(*v, [*box, *safety_planes]) is not None
        assert strict or pinched
        assert satisfies(*out, safety_planes if strict else not_closer(safety_planes), eps=1e-7)
        assert satisfies(*out, box, eps=1e-7)
        u = dec.command(out, vp.max_speed)
        assert math.dist(dec.velocity(u), out) < 1e-6  # realisable: the command needs no saturation
    else:
        assert out == (0.0, 0.0) and project(*v, [*box, *safety_planes]) is None
    # whenever every gap is not negative, standing still is admissible: the filter never has to brake there; nor
    # for a pinched robot, which standing still always lets come no closer
    if pinched or all(b >= 0 for *_, b in safety_planes):
        assert status != "braked"


@settings(max_examples=300, deadline=None)
@given(st.tuples(finite, finite), st.lists(plane, max_size=6), st.floats(0.0, 4.0))
def test_the_least_change_within_a_cap_is_no_faster_and_nearest(v, planes, cap):
    got = least_change(v, planes, cap)
    free = project(*v, planes)
    if free is None:
        assert got is None
        return
    if math.hypot(*free) <= cap:  # the cap does not bind: the projection onto the half-planes alone
        assert got == free
        return
    octagon = speed_cap(cap, v)
    want = brute_projection(v, [*planes, *octagon], eps=1e-10)
    if got is None:  # the half-planes leave nothing within the cap (but for rounding)
        assert want is None or not satisfies(*want, planes, eps=1e-9)
        return
    assert math.hypot(*got) <= cap + 1e-7 and satisfies(*got, planes, eps=1e-7)
    if want is not None:
        assert math.dist(got, v) <= math.dist(want, v) + 1e-7
    if not planes:  # nothing else: the nominal velocity slowed down to the cap, its direction kept
        assert math.isclose(math.hypot(*got), cap, abs_tol=1e-9)
        assert abs(got[0] * v[1] - got[1] * v[0]) <= 1e-9 * max(1.0, math.hypot(*v))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 5.0), angle, st.booleans()), min_size=1, max_size=80),
       st.floats(0.0, 1.0), st.floats(0.0, 8.0), st.floats(0.05, 1.0))
def test_a_robot_is_always_where_its_words_say(wishes, margin, speed_up, silent_after_s):
    """Whatever its controller asks (stops, dashes to full speed, turns), a robot that goes no faster than its
    SpeedPromise's cap is, at every instant, within SafetyParams.reach of every point it announced that a listener
    still takes as live, at that word's age: the receivers' assumption holds by construction. Half the wishes
    come with a half-plane through zero the filter also meets (a braked robot)."""
    p = SafetyParams(speed_margin=margin, speed_up=speed_up, silent_after_s=silent_after_s)
    dt, promise, q = 0.02, SpeedPromise(p), (0.0, 0.0)
    words, path = [], [(0.0, q, (0.0, 0.0))]  # (t, point, velocity held from t)
    for k, (speed, heading, braked) in enumerate(wishes):
        t = k * dt
        v_nom = (speed * math.cos(heading), speed * math.sin(heading))
        v = least_change(v_nom, [(math.cos(heading), math.sin(heading), 0.0)] if braked else [], promise.cap(t))
        assert v is not None
        if k % ANNOUNCE_EVERY == 0:
            promise.said(t, math.hypot(*v))
            words.append((t, q, math.hypot(*v)))
        path.append((t, q, v))
        q = (q[0] + v[0] * dt, q[1] + v[1] * dt)
    for t, q0, v in path[1:]:
        for frac in (0.0, 0.5, 1.0):  # within the tick too: the point moves on a line, the reach grows
            now = t + frac * dt
            here = (q0[0] + v[0] * frac * dt, q0[1] + v[1] * frac * dt)
            for tw, pw, sw in words:
                if 0.0 <= now - tw <= silent_after_s:
                    assert math.dist(here, pw) <= p.reach(sw, now - tw) + 1e-9


def test_a_robot_braked_to_a_stop_speeds_up_as_its_words_let_it_and_is_not_blocked_by_that():
    """After a word that says it stands, a robot whose controller asks 5 m/s goes at speed_margin at once and
    speeds up at speed_up: the others' reach of its word is where it can be. The cap is not a block (no tie-break
    turn): the filter's share is judged against the nominal velocity slowed down to the cap."""
    vp, dt, p = VehicleParams(), 0.02, SafetyParams(speed_margin=0.25, speed_up=4.0)
    x = (0.0, 0.0, 0.0, 0.0)
    q = tuple(output(np.array(x), vp))
    promise = SpeedPromise(p)
    promise.said(0.0, 0.0)
    g = guard(x, q, q, (5.0, 0.0), (5.0, 0.0), [], vp, 0.0, dt, 0.0, p, promise.cap(dt))
    assert g.status == "filtered" and math.isclose(math.hypot(*g.v), p.speed_margin + p.speed_up * dt, rel_tol=1e-6)
    assert not g.held_back and g.blocked_s == 0.0
    assert math.isclose(promise.cap(0.3), p.speed_margin + p.speed_up * 0.3)
    promise.said(0.3, 1.5)
    assert math.isclose(promise.cap(0.32), p.speed_margin + p.speed_up * 0.32)  # the older word still binds
    assert math.isclose(promise.cap(0.3 + p.silent_after_s), 1.5 + p.speed_margin + p.speed_up * p.silent_after_s)
    assert len(promise.words) == 1  # the word no listener takes as live any more is gone


def test_a_command_nothing_constrains_is_kept_to_the_bit():
    vp, dt = VehicleParams(), 0.02
    x = (0.0, 0.0, 0.3, 0.1)
    q = tuple(output(np.array(x), vp))
    far = [Seen(2, q[0] + 5.0, q[1], 0.0, 0.0, 0.3, dt)]
    p = SafetyParams()
    assert constraints(1, *q, 0.3, far, p, dt) == []
    near = [Seen(2, q[0] + 1.5, q[1] + 1.5, 0.0, 0.0, 0.3, dt)]
    planes = constraints(1, *q, 0.3, near, p, dt)
    g = guard(x, q, q, (0.1, 0.0), (0.1, 0.0), planes, vp, 0.0008, dt, 0.0, p)
    assert g.status == "free" and g.u == (0.1, 0.0)


def drive(x0, v_goal, bodies, p: SafetyParams, seconds: float, others=()):
    """One car driven by the tracking law towards a constant reference velocity, through the guard, among standing
    ``bodies`` (Seen); returns the points, the statuses and the longest time it was blocked."""
    vp, dt, kchk = VehicleParams(), 0.02, 0.5
    x = np.array(x0, dtype=float)
    q_ref = output(x, vp)
    blocked_s, longest, points = 0.0, 0.0, []
    for _ in range(int(seconds / dt)):
        q = output(x, vp)
        v_ref = np.array(v_goal)
        u, _ = saturate(tracking_input(x, q_ref, v_ref, kchk, vp, q), x, dt, vp)
        planes = constraints(1, *q, vp.radius, bodies, p, dt)
        g = guard(x, tuple(q), tuple(q_ref), tuple(v_ref), tuple(u), planes, vp, kchk, dt, blocked_s, p)
        blocked_s = 0.0 if g.status == "free" else g.blocked_s
        longest = max(longest, blocked_s)
        q_ref = q_ref + v_ref * dt if g.status == "free" else q + np.array(g.v) * dt
        x = integrate(x, np.array(g.u), dt, vp)
        points.append(output(x, vp))
    return np.array(points), longest


def test_a_robot_never_enters_a_standing_robots_disc_and_the_tie_break_takes_it_past():
    """A body straight ahead on the robot's path: the symmetric case where the least change is to stop. Without the
    tie-break the robot stands blocked in front of it for good; with it the robot passes, and never comes closer
    than the separation."""
    body = Seen(2, 4.0, 0.0, 0.0, 0.0, 0.3, 10.0)  # silent for long, not moving
    p = SafetyParams()
    stuck, longest = drive((0.0, 0.0, 0.0, 0.0), (1.0, 0.0), [body], replace_blocked(p, math.inf), 12.0)
    gap = np.hypot(stuck[:, 0] - 4.0, stuck[:, 1]) - p.min_separation
    assert gap.min() > -0.02 and stuck[-1, 0] < 4.0 and longest > 8.0
    passed, longest = drive((0.0, 0.0, 0.0, 0.0), (1.0, 0.0), [body], p, 12.0)
    gap = np.hypot(passed[:, 0] - 4.0, passed[:, 1]) - p.min_separation
    assert gap.min() > -0.02 and passed[-1, 0] > 6.0 and longest < 5.0


def replace_blocked(p: SafetyParams, seconds: float) -> SafetyParams:
    import dataclasses

    return dataclasses.replace(p, blocked_after_s=seconds)


def test_the_fence_and_an_obstacle_hold_a_robot_driven_at_them():
    p = SafetyParams(fence=convex_polygon([(-1, -3), (6, -3), (6, 3), (-1, 3)], "fence"),
                     obstacles=(Circle(3.0, 1.0, 0.5),))
    pts, _ = drive((0.0, 1.0, 0.0, 0.0), (1.5, 0.0), [], p, 10.0)
    r = VehicleParams().radius
    assert min(math.hypot(x - 3.0, y - 1.0) for x, y in pts) > 0.5 + r - 0.005
    assert min(-polygon_distance(p.fence, x, y)[0] for x, y in pts) > r - 0.005  # never closer to an edge


def test_two_robots_head_on_each_take_half_and_stay_apart():
    """Two robots driven at each other, each seeing the other as it announced itself a tick ago."""
    vp, dt, kchk, p = VehicleParams(), 0.02, 0.5, SafetyParams()
    xs = [np.array([0.0, 0.0, 0.0, 0.0]), np.array([6.0, 0.1, math.pi, 0.0])]
    goals = [np.array([1.0, 0.0]), np.array([-1.0, 0.0])]
    q_refs = [output(x, vp) for x in xs]
    said = [(output(x, vp), np.zeros(2)) for x in xs]
    blocked_s, closest = [0.0, 0.0], math.inf
    for _ in range(int(12 / dt)):
        qs, out = [output(x, vp) for x in xs], []
        for i in (0, 1):
            j = 1 - i
            seen = [Seen(j + 1, *said[j][0], *said[j][1], vp.radius, dt)]
            u, _ = saturate(tracking_input(xs[i], q_refs[i], goals[i], kchk, vp, qs[i]), xs[i], dt, vp)
            g = guard(xs[i], tuple(qs[i]), tuple(q_refs[i]), tuple(goals[i]), tuple(u),
                      constraints(i + 1, *qs[i], vp.radius, seen, p, dt), vp, kchk, dt, blocked_s[i], p)
            blocked_s[i] = 0.0 if g.status == "free" else g.blocked_s
            q_refs[i] = q_refs[i] + goals[i] * dt if g.status == "free" else qs[i] + np.array(g.v) * dt
            out.append(g)
        said = [(qs[i], np.array(out[i].v)) for i in (0, 1)]
        xs = [integrate(xs[i], np.array(out[i].u), dt, vp) for i in (0, 1)]
        a, b = (output(x, vp) for x in xs)
        closest = min(closest, float(np.hypot(*(a - b))))
    assert closest > p.min_separation - 0.02
    assert output(xs[0], vp)[0] > 6.0 and output(xs[1], vp)[0] < 0.5  # they passed each other


def test_contacts_are_judged_on_discs_around_the_points():
    p = SafetyParams(fence=convex_polygon([(0, 0), (10, 0), (10, 10), (0, 10)], "fence"),
                     obstacles=(Circle(5.0, 5.0, 1.0),))
    q = np.array([[1.0, 1.0], [1.5, 1.0], [9.9, 5.0], [5.0, 6.2]])
    c = contacts_at(q, np.array([True, True, True, True]), np.full(4, 0.3), p)
    assert c.closest == pytest.approx(0.5) and c.touching == {(0, 1)}
    assert c.outside == {2} and c.hitting == {(3, 0)}
    c = contacts_at(q, np.array([True, False, False, True]), np.full(4, 0.3), p)
    assert c.touching == set() and c.outside == set()


def scenario(**tables):
    t = load_table(None)
    t.update(tables)
    t["safety"] = {"enabled": True, **t.get("safety", {})}
    return from_dict(t)


def test_the_scenario_refuses_what_the_filter_cannot_hold():
    t = load_table(None)
    robots = [dict(r) for r in t["robots"]]
    robots[1]["state"] = [robots[0]["state"][0] + 0.3, robots[0]["state"][1], robots[0]["state"][2],
                          robots[0]["state"][3]]
    with pytest.raises(ScenarioError, match=r"robots 1 and 2 start 0.300 m apart"):
        from_dict({**t, "robots": robots, "safety": {"enabled": True}})
    with pytest.raises(ScenarioError, match="below the sum of the two largest robot radii"):
        scenario(safety={"min_separation_m": 0.5})
    with pytest.raises(ScenarioError, match="not convex"):
        scenario(safety={"fence": [[0, 0], [10, 0], [5, 2], [10, 10], [0, 10]]})
    with pytest.raises(ScenarioError, match="outside safety.fence"):
        scenario(safety={"fence": [[0, 0], [1, 0], [1, 1], [0, 1]]})
    with pytest.raises(ScenarioError, match="speed_margin_mps"):  # a robot standing could never start
        scenario(safety={"speed_margin_mps": 0.0})
    with pytest.raises(ScenarioError, match="speed_up_mps2"):
        scenario(safety={"speed_up_mps2": -1.0})
    with pytest.raises(ScenarioError, match=r"obstacles\[0\]"):
        x, y = t["robots"][0]["state"][:2]
        scenario(obstacles=[{"kind": "circle", "centre": [x, y], "radius_m": 0.5}])
    # a shape squeezed below what nine robots can take at the separation, and a road that leaves the fence
    squeezed = scenario(trajectory={"kind": "line", "origin": [0, 0], "speed": 0.5, "heading": 0.0,
                                    "s1": 0.2, "s2": 0.2})
    assert "below the" in safety_warnings(squeezed)[0]
    assert safety_warnings(scenario()) == []


def test_a_random_layout_keeps_the_separation():
    t = {"name": "r", "layout": {"kind": "random", "count": 30, "seed": 3, "area": 8.0}, "safety": {"enabled": True},
         "graph": {"kind": "random_geometric", "radius": 4.0}, "trajectory": {"kind": "winding_road"}}
    sc = from_dict(t)
    q = np.array([output(np.array(r.state), sc.vehicle) for r in sc.robots])
    d = np.hypot(*(q[:, None] - q[None]).transpose(2, 0, 1))
    assert d[np.triu_indices(len(q), 1)].min() >= sc.safety.min_separation
    with pytest.raises(ScenarioError, match="no place for robot"):
        from_dict({**t, "layout": {**t["layout"], "count": 200, "area": 4.0}})


def test_the_scene_draws_the_safety_discs_the_fence_and_the_obstacles():
    from swarmshape.deploy.recording.scene_plot import decoder
    from swarmshape.deploy.viewing.scene import CHANNELS, TOPIC_ROBOTS, TOPIC_SHAPES, SafetyField, SwarmScene

    sc = scenario(safety={"fence": [[-10, -20], [80, -20], [80, 20], [-10, 20]]},
                  obstacles=[{"kind": "circle", "centre": [34.0, -2.8], "radius_m": 0.5},
                             {"kind": "polygon", "vertices": [[10.0, 5.0], [12.0, 5.0], [11.0, 7.0]]}])
    scene = SwarmScene(field=SafetyField.of(sc))
    scene.telemetry(3, {"q": [1.0, 2.0], "estimate": [0.0] * 5, "heading": 0.0, "mode": "tracking", "k": 1,
                        "neighbours": [], "stats": {}, "gamma": [0.0] * 6, "z": [0.0] * 6, "zeta": [0.0] * 5,
                        "mission_t": 0.02}, 1)
    frames = {f.topic: f for f in scene.frame(2)}
    schema = CHANNELS
    decode = {t: decoder(schema[t].schema.name, schema[t].schema.data) for t in (TOPIC_ROBOTS, TOPIC_SHAPES)}
    robot = decode[TOPIC_ROBOTS](frames[TOPIC_ROBOTS].data).entities[0]
    assert robot.cylinders[0].size.x == pytest.approx(2 * sc.vehicle.radius)
    shapes = {e.id: e for e in decode[TOPIC_SHAPES](frames[TOPIC_SHAPES].data).entities}
    assert len(shapes["safety/fence"].lines[0].points) == 5
    assert shapes["safety/obstacle/0"].cylinders[0].size.x == pytest.approx(1.0)
    assert len(shapes["safety/obstacle/1"].lines[0].points) == 4
