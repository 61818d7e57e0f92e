"""core.scalar (one robot's tick in floats, an agent's) against the vectorised core (the simulator's), over random
inputs: the twins must compute the same, so that they cannot drift apart."""

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmshape.core import consensus, control, frame, scalar, shape, vehicle
from swarmshape.core.edges import NEVER, EdgeEnds, RobotEstimator, SwarmEstimator

TOL = 1e-12
coord = st.floats(-50, 50)
angle = st.floats(-10, 10)
spread = st.floats(0, 30)
vec6 = st.tuples(*[st.floats(-20, 20)] * 6)
point = st.tuples(coord, coord)
a_shape = st.tuples(coord, coord, angle, spread, spread)  # (mu_x, mu_y, theta, s2, s1)
state = st.tuples(coord, coord, angle, st.floats(-1.19, 1.19))
matrix = st.tuples(st.floats(0.2, 3), st.floats(-0.15, 0.15), st.floats(-0.15, 0.15), st.floats(0.2, 3))  # det > 0
VP = vehicle.VehicleParams()


def close(scalar_value, vector_value):
    np.testing.assert_allclose(np.asarray(scalar_value, dtype=float), np.asarray(vector_value, dtype=float),
                               rtol=TOL, atol=TOL)


@given(angle)
def test_wrap_axis(a):
    close(shape.wrap_axis_float(a), shape.wrap_axis(a))


@given(point, vec6, vec6)
def test_estimates_and_disagreement(q, xi_sum, other):
    z, gamma = scalar.estimates(q, xi_sum)
    vz, vgamma = consensus.estimates(np.array(q), np.array(xi_sum))
    close(z, vz)
    close(gamma, vgamma)
    close(scalar.disagreement(gamma, other), consensus.disagreement(vgamma, np.array(other)))


@given(point, matrix, point, vec6)
def test_frame_conversions(q, T, centre, gamma):
    gamma = (*gamma[:4], abs(gamma[4]), abs(gamma[5]))
    T2 = np.reshape(T, (2, 2))
    close(scalar.to_frame(q, T, centre), frame.to_frame(np.array(q), T2, np.array(centre)))
    close(scalar.shape_from_frame(gamma, T, centre), frame.shape_from_frame(np.array(gamma), T2, np.array(centre)))


@given(a_shape, a_shape, st.floats(1e-3, 0.5))
def test_anchor_due(estimate, nominal, tol):
    assert scalar.anchor_due(estimate, nominal, tol) == bool(frame.anchor_due(np.array(estimate), np.array(nominal),
                                                                              tol))


@given(state, st.tuples(st.floats(-5, 5), st.floats(-5, 5)), st.floats(1e-4, 0.05))
def test_integrate(x, u, dt):
    close(scalar.integrate(x, u, dt, VP), vehicle.integrate(np.array(x), np.array(u), dt, VP))


@given(state, point, point, st.floats(0, 5), st.tuples(st.floats(-10, 10), st.floats(-10, 10)))
def test_vehicle(x, q_ref, qdot_ref, gain, u):
    xa = np.array(x)
    q = scalar.output(x, VP)
    close(q, vehicle.output(xa, VP))
    close(scalar.tracking_input(x, q_ref, qdot_ref, gain, VP, q),
          vehicle.tracking_input(xa, np.array(q_ref), np.array(qdot_ref), gain, VP))
    sat, flag = scalar.saturate(u, x, 0.02, VP)
    vsat, vflag = vehicle.saturate(np.array(u), xa, 0.02, VP)
    close(sat, vsat)
    assert flag == bool(vflag)


@given(state, point, a_shape, a_shape, st.tuples(*[st.floats(-2, 2)] * 5), st.booleans(),
       st.tuples(*[st.floats(0, 3)] * 5), st.floats(0, 5), st.floats(0.01, 1))
def test_robot_command(x, q_ref, estimate, zeta, zeta_dot, moving, kbar, kchk, floor):
    q = scalar.output(x, VP)
    w = scalar.shape_rate_command(zeta, zeta_dot, estimate, kbar)
    close(w, control.shape_rate_command(np.array(zeta), np.array(zeta_dot), np.array(estimate), np.array(kbar)))
    close(scalar.reference_velocity(q, estimate, w, floor),
          control.reference_velocity(np.array(q), np.array(estimate), np.array(w), floor))
    u, q_next, v_ref, saturated = scalar.robot_command(x, q_ref, estimate, zeta, zeta_dot, moving, kbar, kchk, floor,
                                                       VP, 0.02, q)
    vu, vq, vv, vs = control.robot_command(np.array(x), np.array(q_ref), np.array(estimate), np.array(zeta),
                                           np.array(zeta_dot), moving, np.array(kbar), kchk, floor, VP, 0.02)
    for a, b in ((u, vu), (q_next, vq), (v_ref, vv)):
        close(a, b)
    assert saturated == bool(vs)


ticks = st.integers(-5, 5) | st.sampled_from([control.NOT_STARTED])


@given(st.floats(-1, 1), st.booleans(), st.booleans(), st.integers(0, 10), st.integers(1, 10), ticks, ticks,
       st.integers(0, 5), st.booleans(), st.booleans(), st.booleans())
def test_start_and_mode_rules(t, settled, neighbour_started, edge_ticks, patience, start_k, heard, tick, fresh,
                              vehicle_ok, has_edges):
    starts = scalar.may_start(t, settled, neighbour_started, edge_ticks, patience)
    assert starts == bool(control.may_start(t, settled, neighbour_started, edge_ticks, patience))
    assert scalar.swarm_start(start_k, starts, heard, tick) == int(control.swarm_start(start_k, starts, heard, tick))
    started = start_k < control.NOT_STARTED
    assert scalar.motion_mode(t, fresh, vehicle_ok, started, has_edges) == str(
        control.motion_mode(t, fresh, vehicle_ok, started, has_edges))


@st.composite
def message_stream(draw):
    """One robot, its neighbours and per tick what it receives: messages of any age, order and content (lost,
    late, early, reordered, a neighbour that stops listing it, one that stalls), edges forgotten, ticks skipped."""
    rid = draw(st.integers(1, 6))
    neighbours = draw(st.lists(st.integers(0, 7).filter(lambda j: j != rid), min_size=1, max_size=4, unique=True))
    events = []
    tick = 0
    for _ in range(draw(st.integers(20, 80))):
        tick += draw(st.sampled_from([1, 1, 1, 1, 2, 3]))  # a late loop skips ticks now and then
        msgs = []
        for j in neighbours:
            if draw(st.floats(0, 1)) < 0.3:
                continue  # lost
            k = tick - draw(st.integers(-2, 6))  # 0 and below: a sender ahead on its tick, or a forged stamp
            hears = draw(st.floats(0, 1)) < 0.9
            held = k - draw(st.integers(1, 8)) if hears else None
            msgs.append((j, k, draw(vec6), draw(st.integers(1, 4)), draw(vec6), hears, held))
        forget = [j for j in neighbours if draw(st.floats(0, 1)) < 0.02]
        q = draw(point)
        events.append((tick, msgs, forget, q))
    return rid, neighbours, events


# a stream of up to 80 ticks of messages is large by design: hypothesis's size check fails on some draws of it
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.data_too_large])
@given(message_stream())
def test_the_robot_estimator_is_edge_ends_of_one_robot(stream):
    """RobotEstimator (floats) and EdgeEnds of one robot (arrays) fed the same messages, tick by tick."""
    rid, neighbours, events = stream
    P, dt, timeout = consensus.EstimatorParams(), 0.02, 5
    robot = RobotEstimator(rid, neighbours, P, dt, timeout)
    rows = sorted(neighbours, key=lambda j: j < rid)
    ends = EdgeEnds([rid], np.zeros(len(rows), dtype=int), rows, P, dt, timeout)
    row = {j: r for r, j in enumerate(rows)}
    for tick, msgs, forget, q in events:
        for j, k, gamma, degree, xi, hears, held in msgs:
            owner_xi = xi if j < rid else None  # only the edge's owner sends its state
            taken = robot.receive(j, k, gamma, degree, {} if owner_xi is None else {rid: list(xi)},
                                  {} if held is None else {rid: held})
            assert taken == bool(ends.receive(row[j], k, np.array(gamma), degree,
                                              np.zeros(6) if owner_xi is None else np.array(xi), hears,
                                              NEVER if held is None else held))
        for j in forget:
            robot.forget(j)
            ends.forget(row[j])
        out = robot.step(tick, q)
        v = ends.step(tick, np.array([q]))
        close(out.z, v.z[0])
        close(out.gamma, v.gamma[0])
        assert out.degree == int(v.degree[0])
        assert (out.disagreement == math.inf) == (v.disagreement[0] == math.inf)
        if out.disagreement < math.inf:
            close(out.disagreement, v.disagreement[0])
        active = ends.active.tolist()
        assert out.live == [j for j in neighbours if active[row[j]]]
        assert set(out.message["edges"]) == {j for j in neighbours if row[j] < ends.n_owned and active[row[j]]}
        for j, xi in out.message["edges"].items():
            close(xi, v.xi[row[j]])
        assert out.message["peers"] == {j: int(v.held[row[j]]) for j in neighbours if v.heard[row[j]]}


@st.composite
def lossy_swarm(draw):
    """A connected random graph, per-message losses and delays, and robots that fail for good."""
    n = draw(st.integers(2, 7))
    edges = [(draw(st.integers(0, j - 1)), j) for j in range(1, n)]  # a random tree: connected
    extra = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=6))
    edges = sorted({(min(a, b), max(a, b)) for a, b in edges + extra if a != b})
    return n, np.array(edges), draw(st.floats(0, 0.4)), draw(st.integers(0, 2 ** 32 - 1)), draw(st.integers(0, 3))


@settings(max_examples=25, deadline=None)
@given(lossy_swarm())
def test_robot_estimators_over_messages_are_the_swarm_estimator(swarm):
    """One RobotEstimator per robot, wired by message dicts, against the simulator's SwarmEstimator over random
    graphs, losses, delays up to three ticks and a robot that fails (its links carry nothing from then)."""
    n, edges, loss, seed, max_delay = swarm
    rng = np.random.default_rng(seed)
    P, dt, timeout = consensus.EstimatorParams(), 0.02, 5
    E = len(edges)
    vec = SwarmEstimator(n, edges, P, dt, timeout)
    robots = [RobotEstimator(r, [int(b) if a == r else int(a) for a, b in edges if r in (a, b)], P, dt, timeout)
              for r in range(n)]
    failed, fail_at = int(rng.integers(n)), int(rng.integers(20, 80))
    base = rng.normal(size=(n, 2)) * 3
    in_flight = []
    for tick in range(120):
        q = base + 0.1 * tick * np.array([1.0, 0.3]) + 0.2 * np.sin(0.1 * tick + np.arange(n))[:, None]
        out = vec.step(tick, q)
        msgs = [robots[r].step(tick, q[r]) for r in range(n)]
        for r in range(n):
            close(msgs[r].gamma, out.gamma[r])
        arrived = rng.random((E, 2)) >= loss
        if tick >= fail_at:
            arrived[(edges == failed).any(axis=1)] = False
        delay = rng.integers(0, max_delay + 1, size=(E, 2))
        vec.deliver(arrived, delay)
        for e, (a, b) in enumerate(edges):
            for d, (src, dst) in enumerate(((a, b), (b, a))):
                if arrived[e, d]:
                    in_flight.append((tick + delay[e, d], int(dst), int(src), msgs[src].message))
        for item in sorted((f for f in in_flight if f[0] <= tick), key=lambda f: f[0]):
            in_flight.remove(item)
            _, dst, src, m = item
            robots[dst].receive(src, m["k"], m["gamma"], m["degree"], m["edges"], m["peers"])

