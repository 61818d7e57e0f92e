"""The consensus estimator: the invariant, discrete-time stability, and the networked protocol."""

import numpy as np
import pytest

from swarmshape.core.consensus import (
    EstimatorParams,
    edge_increment,
    estimates,
    laplacian_lambda_max,
    paper_substeps,
    shape_estimate,
    step_rate,
)
from swarmshape.core.edges import AGE_WINDOW, IdealSwarmEstimator, RobotEstimator, SwarmEstimator
from swarmshape.core.shape import abstract_shape, shape_error
from swarmshape.scenario import paper

P = EstimatorParams()


def random_connected_graph(n, p, rng):
    while True:
        edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < p]).reshape(-1, 2)
        reach, todo = {0}, [0]
        while todo:
            k = todo.pop()
            for a, b in edges:
                for u, v in ((a, b), (b, a)):
                    if u == k and v not in reach:
                        reach.add(v)
                        todo.append(v)
        if len(reach) == n:
            return edges


def moving_points(n, t, rng_seed=0):
    """Points on an elongated, turning, travelling formation: every z_i keeps changing."""
    rng = np.random.default_rng(rng_seed)
    base = rng.normal(size=(n, 2)) * [3.0, 1.0]
    th = 0.3 * t
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return base @ R.T + np.array([t, 2 * np.sin(0.2 * t)])


def paper_graph():
    sc = paper()
    ids = sorted(sc.ids)
    return len(ids), np.array([(ids.index(i), ids.index(j)) for i, j in sc.edges])


@pytest.mark.parametrize("seed", range(4))
def test_invariant_holds_on_random_graphs_and_after_removals(seed):
    rng = np.random.default_rng(seed)
    n = 12
    edges = random_connected_graph(n, 0.3, rng)
    est = IdealSwarmEstimator(n, edges, P, dt=1e-3, substeps=paper_substeps(P, 1e-3, laplacian_lambda_max(n, edges)))
    present = np.ones(n, dtype=bool)
    active = np.ones(len(edges), dtype=bool)
    for tick in range(600):
        if tick == 200:  # a robot goes: both ends of its edges drop them
            present[3] = False
        if tick == 400:  # and two links are cut
            active[:2] = False
        est.set_active(active & present[edges[:, 0]] & present[edges[:, 1]])
        out = est.step(tick, moving_points(n, tick * 1e-3, seed))
        np.testing.assert_allclose(out.gamma[present].sum(0), out.z[present].sum(0), atol=1e-9)


def test_estimates_reach_the_true_shape():
    n, edges = paper_graph()
    q = moving_points(n, 0.0)
    est = IdealSwarmEstimator(n, edges, P, dt=1e-3, substeps=2)
    est.set_active(np.ones(len(edges), dtype=bool))
    for tick in range(300):
        out = est.step(tick, q)
    err = shape_error(shape_estimate(out.gamma), abstract_shape(q)[None])
    assert np.max(np.abs(err)) < 1e-6


@pytest.mark.parametrize("rate_hz", [20, 50, 100])
def test_discrete_estimator_is_stable_where_the_paper_gains_stepped_naively_diverge(rate_hz):
    n, edges = paper_graph()
    dt = 1.0 / rate_hz
    q = moving_points(n, 0.0)
    truth = abstract_shape(q)
    ours = SwarmEstimator(n, edges, P, dt, timeout_ticks=25)
    naive = IdealSwarmEstimator(n, edges, P, dt, substeps=1)  # the paper's rho, c stepped once per tick
    naive.set_active(np.ones(len(edges), dtype=bool))
    everything = np.ones((len(edges), 2), dtype=bool)
    naive_late = []
    for tick in range(20 * rate_hz):
        out = ours.step(tick, q)
        ours.deliver(everything)
        gamma_naive = naive.step(tick, q).gamma
        if tick >= 10 * rate_hz:
            naive_late.append(np.max(np.abs(gamma_naive[:, :2] - truth[:2])))
    err = np.abs(shape_error(shape_estimate(out.gamma), truth[None]))
    assert np.max(err) < 1e-3, f"discrete estimator did not converge at {rate_hz} Hz"
    assert 2 * P.rho * P.c * dt * laplacian_lambda_max(n, edges) > 2  # outside the explicit-step bound
    # the paper's law stepped once per tick never settles: tanh bounds each step at 2 rho dt, so the
    # centre estimates keep jumping by metres (a limit cycle) instead of converging
    assert min(naive_late) > 0.5, "the paper's gains stepped once per tick should not converge"


def run_lossy(estimator_kind, loss, ticks, seed=3):
    """Mean |sum gamma - sum z| / N over time, for ours or a naive both-ends-step estimator."""
    n, edges = paper_graph()
    dt = 0.02
    rng = np.random.default_rng(seed)
    E = len(edges)
    if estimator_kind == "ours":
        est = SwarmEstimator(n, edges, P, dt, timeout_ticks=25)
    xi = np.zeros((E, 2, 6))  # naive: each end's own copy (xi_ij at i, xi_ji at j)
    heard = np.zeros((E, 2, 6))  # naive: what each end last heard of the other's gamma
    errs = []
    for tick in range(ticks):
        q = moving_points(n, tick * dt)
        if estimator_kind == "ours":
            out = est.step(tick, q)
            z, gamma = out.z, out.gamma
            est.deliver(rng.random((E, 2)) >= loss)
        else:
            s = np.zeros((n, 6))
            np.add.at(s, edges[:, 0], xi[:, 0])
            np.add.at(s, edges[:, 1], xi[:, 1])
            z, gamma = estimates(q, s)
            slope = P.beta / 5.0
            for end, me in enumerate((0, 1)):
                xi[:, end] += edge_increment(gamma[edges[:, me]], heard[:, end], step_rate(P, dt), slope)
            got = rng.random((E, 2)) >= loss
            heard[got[:, 1], 0] = gamma[edges[got[:, 1], 1]]
            heard[got[:, 0], 1] = gamma[edges[got[:, 0], 0]]
        errs.append(np.max(np.abs(gamma.sum(0) - z.sum(0))) / n)
    return np.array(errs)


def test_invariant_stays_bounded_under_loss_while_the_naive_update_drifts():
    ticks = 3000  # 60 s at 50 Hz
    assert run_lossy("ours", 0.0, ticks).max() < 1e-9  # no loss: exact at every tick
    ours = run_lossy("ours", 0.2, ticks)
    naive = run_lossy("naive", 0.2, ticks)
    first, last = slice(ticks // 10, ticks // 2), slice(ticks // 2, ticks)
    # ours: a mirror lags by the increments of the ticks its owner's messages were lost, never more.
    # These points spin (channels change by up to ~10 m^2/s), so a few lost ticks are a few tenths;
    # what matters is that the error does not grow from the first half of the run to the second.
    assert ours.max() < 0.5
    assert ours[last].max() < 1.5 * ours[first].max()
    # naive: every missed exchange leaves a permanent residue, so the error keeps growing
    assert naive[last].mean() > 3 * naive[first].mean()
    assert naive[-1] > 20 * ours.max()


@pytest.mark.parametrize("delay", [0, 2])
def test_per_robot_estimators_over_messages_equal_the_vectorised_one(delay):
    """The agent's RobotEstimator, wired by message dicts, is the simulator's SwarmEstimator."""
    n, edges = paper_graph()
    dt, E = 0.02, len(edges)
    rng = np.random.default_rng(11)
    vec = SwarmEstimator(n, edges, P, dt, timeout_ticks=5)
    robots = [RobotEstimator(r, [int(b) if a == r else int(a) for a, b in edges if r in (a, b)], P, dt, 5)
              for r in range(n)]
    in_flight = []  # (deliver after tick, to, from, message)
    for tick in range(400):
        q = moving_points(n, tick * dt)
        out = vec.step(tick, q)
        msgs = [robots[r].step(tick, q[r]).message for r in range(n)]
        for r in range(n):
            np.testing.assert_allclose(msgs[r]["gamma"], out.gamma[r], atol=1e-9)
        arrived = rng.random((E, 2)) >= 0.3
        if 150 <= tick < 170:
            arrived[0] = False  # a link outage long enough to time the edge out
        if 250 <= tick < 265:
            arrived[1, 0] = False  # a one-way stall: the owner stops stepping the edge
        vec.deliver(arrived, delay)
        for e, (a, b) in enumerate(edges):
            for d, (src, dst) in enumerate(((a, b), (b, a))):
                if arrived[e, d]:
                    in_flight.append((tick + delay, dst, src, msgs[src]))
        for item in [f for f in in_flight if f[0] <= tick]:
            in_flight.remove(item)
            _, dst, src, m = item
            robots[dst].receive(int(src), m["k"], m["gamma"], m["degree"], m["edges"], m["peers"])


@pytest.mark.parametrize("delay", [1, 3])
def test_a_constant_delay_costs_the_invariant_nothing(delay):
    """The owner counts the value it sent `lag` ticks ago, the value its mirror holds: exact under delay."""
    n, edges = paper_graph()
    est = SwarmEstimator(n, edges, P, 0.02, timeout_ticks=25)
    worst = 0.0
    for tick in range(600):
        out = est.step(tick, moving_points(n, tick * 0.02))
        est.deliver(np.ones((len(edges), 2), dtype=bool), delay)
        if tick > 3 * AGE_WINDOW:
            worst = max(worst, float(np.max(np.abs(out.gamma.sum(0) - out.z.sum(0)))))
    assert worst < 1e-9


def one_way_stall_invariant(stall_ticks: int) -> tuple[np.ndarray, int, int]:
    """Per tick, the invariant's error when every owner -> other-end message is held back for ``stall_ticks``
    (shorter than the timeout) while the other way keeps flowing: what TCP does on a lossy link."""
    n, edges = paper_graph()
    est = SwarmEstimator(n, edges, P, 0.02, timeout_ticks=25)
    err, start, end = [], 200, 200 + stall_ticks
    for tick in range(end + 60):
        out = est.step(tick, moving_points(n, tick * 0.02))
        arrived = np.ones((len(edges), 2), dtype=bool)
        arrived[:, 0] = not start <= tick < end
        est.deliver(arrived)
        err.append(float(np.max(np.abs(out.gamma.sum(0) - out.z.sum(0)))))
    return np.array(err), start, end


def test_a_one_way_stall_costs_the_invariant_only_the_steps_before_it_was_noticed():
    """The other end echoes which of the owner's messages it holds, so in a stall the owner counts that value and
    stops stepping the edge (the old protocol counted the fresh value: the error grew every tick of the stall,
    to 14.5 after 20 ticks here). What is left is the steps taken before the stall was noticed, on the ticks
    before the first stale echo came back (two here) and once more on the tick after it ends."""
    err, start, end = one_way_stall_invariant(20)
    assert err[start - 50:start].max() < 1e-9  # a clean link: exact
    assert err[start + 3:end].max() < 1e-9, err[start:end]  # noticed: exact for the rest of the stall
    assert err[end + 2:].max() < 1e-9, err[end:end + 5]  # the fresh value's echo is back: exact again
    before_noticed = err[start:start + 3].max()  # one and two steps' worth
    assert 0 < err[end:end + 2].max() <= 2 * before_noticed  # the three steps, once, not the stall's twenty


def test_agents_that_skip_ticks_keep_the_invariant_under_delay():
    """A late agent loop runs the latest tick and skips the ones it missed: it sends nothing for those. An owner
    counts the latest value it sent by the tick its neighbour's copy dates from, so on every tick all robots
    ran the invariant is exact, with a two-tick delay and 5 % of every robot's ticks skipped."""
    n, edges = paper_graph()
    rng = np.random.default_rng(5)
    robots = [RobotEstimator(r, [int(b) if a == r else int(a) for a, b in edges if r in (a, b)], P, 0.02, 25)
              for r in range(n)]
    in_flight, worst, checked = [], 0.0, 0
    for tick in range(600):
        q = moving_points(n, tick * 0.02)
        ran = rng.random(n) >= 0.05
        for item in [f for f in in_flight if f[0] <= tick]:
            in_flight.remove(item)
            _, dst, src, m = item
            robots[dst].receive(src, m["k"], m["gamma"], m["degree"], m["edges"], m["peers"])
        outs = {r: robots[r].step(tick, q[r]) for r in range(n) if ran[r]}
        for src, out in outs.items():
            for dst in robots[src].neighbours:
                in_flight.append((tick + 2, dst, src, out.message))
        if tick > 100 and len(outs) == n:
            err = np.sum([o.gamma for o in outs.values()], axis=0) - np.sum([o.z for o in outs.values()], axis=0)
            worst, checked = max(worst, float(np.max(np.abs(err)))), checked + 1
    assert checked > 100
    assert worst < 1e-9, worst


@pytest.mark.parametrize("late, early", [(0, 0), (1, 0), (0, 1), (1, 1)])
def test_both_ends_time_out_an_edge_at_the_same_tick_however_its_last_messages_came(late, early):
    """Robots 0 and 1 go silent to each other at tick 40 (a failure): both last messages are of tick 39. Robot 1's
    comes to robot 0 ``late`` ticks late; robot 0's came to robot 1 ``early``, before robot 1 ran tick 39 (robot 0
    ahead on its tick). Each end drops the edge when its latest message is ``timeout`` ticks old, counted from the
    tick it was sent: at the same tick, so for no tick does one end count the edge's state and the other not.
    (Counted from when each message was taken, a late or early one moved its end's drop by a tick, and the
    swarm's invariant jumped by the edge's state for that tick.)"""
    timeout, silent_at = 5, 40
    robots = [RobotEstimator(0, [1], P, 0.02, timeout), RobotEstimator(1, [0], P, 0.02, timeout)]
    inbox: dict[int, list] = {0: [], 1: []}  # (tick before whose step it is taken, message)
    dropped: dict[int, int] = {}
    for tick in range(80):
        q = moving_points(2, tick * 0.02)
        for r in (0, 1):
            for due, m in [item for item in inbox[r] if item[0] <= tick]:
                inbox[r].remove((due, m))
                robots[r].receive(1 - r, m["k"], m["gamma"], m["degree"], m["edges"], m["peers"])
            out = robots[r].step(tick, q[r])
            if not out.live and tick > 10:
                dropped.setdefault(r, tick)
            if tick < silent_at:
                delay = late if r == 1 and tick == silent_at - 1 else 0
                # robot 0's last message taken by robot 1 before its own step of that tick: it ran ahead
                due = tick if r == 0 and tick == silent_at - 1 and early else tick + 1 + delay
                inbox[1 - r].append((due, out.message))
    assert dropped[0] == dropped[1] == silent_at + timeout + 1  # the last heard of tick 39: live up to 45


def run_reordering(ticks: int, delays=(1, 2, 3), loss: float = 0.0, seed: int = 21):
    """The paper's graph with every directed message delayed by a delay drawn from ``delays``, so that messages on
    a link overtake each other; the simulator's estimator and one RobotEstimator per robot get the same arrivals
    (the agents take each tick's messages newest first, the simulator oldest first). Returns per tick
    the largest |gamma| difference between the two, the invariant's error, and the bound that error must respect;
    and the number of messages the agents dropped as older than what they held."""
    n, edges = paper_graph()
    dt, E = 0.02, len(edges)
    rng = np.random.default_rng(seed)
    vec = SwarmEstimator(n, edges, P, dt, timeout_ticks=25)
    robots = [RobotEstimator(r, [int(b) if a == r else int(a) for a, b in edges if r in (a, b)], P, dt, 25)
              for r in range(n)]
    window = 2 * (1 + max(delays)) + 1  # see test_reordered_messages_cost_the_invariant_only_a_bounded_residue
    sent_xi, in_flight, dropped = [], [], 0  # in flight: (release tick, send tick, to, from, message)
    apart, err, bound = [], [], []
    for tick in range(ticks):
        for item in sorted((f for f in in_flight if f[0] <= tick), key=lambda f: -f[1]):
            in_flight.remove(item)
            _, _, dst, src, m = item
            dropped += not robots[dst].receive(src, m["k"], m["gamma"], m["degree"], m["edges"], m["peers"])
        q = moving_points(n, tick * dt)
        out = vec.step(tick, q)
        outs = [robots[r].step(tick, q[r]) for r in range(n)]
        apart.append(max(float(np.max(np.abs(o.gamma - out.gamma[r]))) for r, o in enumerate(outs)))
        err.append(np.abs(out.gamma.sum(0) - out.z.sum(0)))
        # the owners' edge states as sent at this tick, from the wire messages
        sent_xi.append(np.array([outs[a].message["edges"].get(int(b), np.zeros(6)) for a, b in edges]))
        recent = np.array(sent_xi[-window - 1:-1]) if tick else np.zeros((1, E, 6))
        bound.append((recent.max(0) - recent.min(0)).sum(0))
        arrived = rng.random((E, 2)) >= loss
        delay = rng.choice(delays, size=(E, 2))
        vec.deliver(arrived, delay)
        for e, (a, b) in enumerate(edges):
            for d, (src, dst) in enumerate(((a, b), (b, a))):
                if arrived[e, d]:
                    in_flight.append((tick + 1 + delay[e, d], tick, int(dst), int(src), outs[src].message))
    return np.array(apart), np.array(err), np.array(bound), dropped


def test_reordered_messages_reach_agents_and_simulator_alike():
    """Per-message delays reorder messages on a link (and 10 % are lost); a receiver drops one older than the one
    it holds, so what it holds is the newest message whatever the order they came in (the agents here take them
    newest first, the simulator oldest first). The simulator's deliver() with an (E, 2) delay array and the agents'
    receive() then hold the same state: the estimates agree to rounding at every tick."""
    apart, _, _, dropped = run_reordering(600, loss=0.1)
    assert dropped > 100  # reordering happened and the drop rule was exercised
    assert apart.max() < 1e-9, apart.max()


def test_reordered_messages_cost_the_invariant_only_a_bounded_residue():
    """sum gamma - sum z is, per channel, the sum over edges of the owner's counted value minus the other end's
    mirror. With delays of 1 .. D ticks and no loss, the other end holds the owner's value of a tick in [t - D - 1,
    t - 1]; the owner counts the one `lag` <= D + 1 ticks ago, or in a stall the one the echo shows, which is at
    most D + 1 + D + 1 ticks old. Both are values sent in the last 2 (D + 1) ticks, so the error is at most the
    sum over edges of how far each edge state moved in that window: a residue of recent steps that a reordered
    message cannot make accumulate."""
    ticks = 3000
    _, err, bound, _ = run_reordering(ticks)
    late = slice(50, ticks)  # after start-up, when every edge is up
    assert np.all(err[late] <= bound[late] + 1e-9), float(np.max(err[late] - bound[late]))
    first, last = err[ticks // 10:ticks // 2].max(), err[ticks // 2:].max()
    assert last < 1.5 * first  # bounded: no growth from the first half of the run to the second
    assert err[late].max() > 1e-3  # the reordering costs something (else the bound above tests nothing)


def test_deliver_rejects_bad_arrivals_and_delays():
    n, edges = paper_graph()
    est = SwarmEstimator(n, edges, P, 0.02, timeout_ticks=25)
    est.step(0, moving_points(n, 0.0))
    everything = np.ones((len(edges), 2), dtype=bool)
    for arrived, delay, match in ((everything[:-1], 0, "arrived must be"), (everything, -1, ">= 0"),
                                  (everything, np.ones(len(edges), dtype=int), "delay_ticks must be"),
                                  (everything, 1.5, "delay_ticks must be")):
        with pytest.raises(ValueError, match=match):
            est.deliver(arrived, delay)
    with pytest.raises(ValueError, match="ticks must increase"):
        est.step(0, moving_points(n, 0.0))
