"""The formation frame (core.frame): a swarm that tracks its shape stands still in it, the shape maps back exactly,
an agent integrating it tick by tick computes the simulator's matrices, and anchors continue it."""

from __future__ import annotations

import numpy as np
import pytest

from swarmshape.core.control import reference_velocity
from swarmshape.core.frame import (
    Anchor,
    FormationFrame,
    FrameBook,
    anchor_due,
    anchor_problem,
    flow_matrix,
    shape_from_frame,
    to_frame,
)
from swarmshape.core.shape import abstract_shape, rotation, shape_error
from swarmshape.trajectory import Circle, Line, WindingRoad


def points_of_shape(a: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` random points whose abstract shape is exactly ``a``."""
    p = np.random.default_rng(seed).normal(size=(n, 2))
    p -= p.mean(axis=0)
    p = p @ np.linalg.inv(np.linalg.cholesky(np.cov(p.T, bias=True))).T  # zero mean, identity covariance
    return (p * np.sqrt([a[4], a[3]])) @ rotation(a[2]).T + a[:2]


def exact_averages(y: np.ndarray) -> np.ndarray:
    """What a converged estimator holds: the six channel averages of points ``y`` about their own centre."""
    d = y - y.mean(axis=0)
    th = 0.5 * np.arctan2(np.mean(2 * d[:, 0] * d[:, 1]), np.mean(d[:, 0] ** 2 - d[:, 1] ** 2))
    px = np.cos(th) * d[:, 0] + np.sin(th) * d[:, 1]
    py = -np.sin(th) * d[:, 0] + np.cos(th) * d[:, 1]
    return np.array([*y.mean(axis=0), np.mean(2 * d[:, 0] * d[:, 1]), np.mean(d[:, 0] ** 2 - d[:, 1] ** 2),
                     np.mean(px**2), np.mean(py**2)])


@pytest.mark.parametrize("traj", [WindingRoad(), Circle(), Line(heading=0.7)], ids=lambda t: t.kind)
def test_a_swarm_that_tracks_its_shape_stands_still_in_the_formation_frame(traj):
    """Robots driven by the minimum-norm law with an exact estimate: in the frame their points do not move (the
    frame's flow is that law's flow), although in the world they turn, travel and change spread."""
    dt, n = 0.02, 9
    zeta0, _ = traj.evaluate(0.0)
    q = points_of_shape(zeta0, n, seed=3)
    frame = FormationFrame(dt, zeta0, kbar=np.zeros(5))  # exact shape from the start: the nominal is zeta itself

    def velocity(t, q):
        zeta, zeta_dot = traj.evaluate(t)
        return reference_velocity(q, np.broadcast_to(zeta, (n, 5)), np.broadcast_to(zeta_dot, (n, 5)), 0.05)

    y0 = to_frame(q, frame.matrix(0, lambda t: traj), zeta0[:2])
    offsets0, moved_in_world = q - zeta0[:2], 0.0
    for k in range(1500):  # 30 s, RK4
        t = k * dt
        k1 = velocity(t, q)
        k2 = velocity(t + dt / 2, q + dt / 2 * k1)
        k3 = velocity(t + dt / 2, q + dt / 2 * k2)
        k4 = velocity(t + dt, q + dt * k3)
        q = q + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        zeta, _ = traj.evaluate((k + 1) * dt)
        y = to_frame(q, frame.matrix(k + 1, lambda t: traj), zeta[:2])
        assert np.abs(y - y0).max() < 1e-8
        moved_in_world = max(moved_in_world, np.abs(q - zeta[:2] - offsets0).max())
        # and the estimate read back from the frame is the true shape
        a = shape_from_frame(exact_averages(y), frame.matrix(k + 1, lambda t: traj), zeta[:2])
        assert np.abs(shape_error(a, abstract_shape(q))).max() < 1e-8
    if traj.kind != "line":
        assert moved_in_world > 0.5  # the test is not vacuous: relative to the centre the robots moved


def test_shape_reads_back_exactly_through_any_frame():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(scale=3.0, size=(7, 2)) + rng.normal(scale=20, size=2)
        T = np.eye(2) + rng.normal(scale=0.4, size=(2, 2))
        centre = rng.normal(scale=10, size=2)
        a = shape_from_frame(exact_averages(to_frame(q, T, centre)), T, centre)
        assert np.abs(shape_error(a, abstract_shape(q))).max() < 1e-9


def test_the_flow_is_a_pure_strain_and_unchanged_by_a_half_turn():
    """``B`` is symmetric (the minimum-norm law never turns the points rigidly) and the same for theta and
    theta + pi, so the orientation's wrap never shows in the frame."""
    rng = np.random.default_rng(2)
    zeta = np.column_stack([rng.normal(size=(20, 2)), rng.uniform(-1.5, 1.5, 20), rng.uniform(1, 20, (20, 2))])
    rate = rng.normal(size=(20, 5))
    b = flow_matrix(zeta, rate)
    assert np.allclose(b, np.swapaxes(b, -1, -2))
    turned = zeta.copy()
    turned[:, 2] += np.pi
    assert np.allclose(flow_matrix(turned, rate), b)


def test_a_frame_asked_tick_by_tick_equals_one_that_jumps_ahead():
    """An agent asks tick by tick; one that starts late (or skipped ticks) jumps ahead: the same matrices."""
    traj, dt = WindingRoad(), 0.02
    a0 = np.array([1.0, 2.0, 0.0, 2.7, 2.7])
    kbar = np.array([2.5, 2.5, 3.0, 0.06, 0.08])
    stepwise = FormationFrame(dt, a0, kbar, origin=40)
    every = [stepwise.matrix(k, lambda t: traj).copy() for k in range(701)]
    jumping = FormationFrame(dt, a0, kbar, origin=40)
    for k in (700, 0, 1, 40, 41, 45, 300, 299, 650):  # ahead first, then ticks already computed
        assert np.abs(jumping.matrix(k, lambda t: traj) - every[k]).max() < 1e-12
    assert np.array_equal(every[40], np.eye(2)) and not np.allclose(every[700], np.eye(2))  # T = I to the origin
    for k in range(701, 20_000):  # a long mission keeps a bounded window, not every tick since the start
        stepwise.matrix(k, lambda t: traj)
    assert len(stepwise.matrices) <= FormationFrame.KEEP + FormationFrame.AHEAD + 1


def test_a_frame_asked_tick_by_tick_integrates_a_few_ticks_at_a_time(monkeypatch):
    """Every robot integrates the same ticks at the same moment: one that integrated 256 at once stalled every
    agent of a 16-robot run on two cores for a tick of 300-450 ms. Tick by tick, no call integrates more than AHEAD."""
    traj, dt = WindingRoad(), 0.02
    frame = FormationFrame(dt, np.array([1.0, 2.0, 0.0, 2.7, 2.7]), np.array([2.5, 2.5, 3.0, 0.06, 0.08]), origin=40)
    sizes, integrate = [], frame._integrate

    def counted(have, upto, trajectory_at):
        sizes.append(upto - have)
        return integrate(have, upto, trajectory_at)

    monkeypatch.setattr(frame, "_integrate", counted)
    for k in range(2000):
        frame.matrix(k, lambda t: traj)
    assert max(sizes) == FormationFrame.AHEAD <= 16 and sum(sizes) >= 2000 - 40 - 1


def test_a_new_mission_takes_over_the_frame_from_its_start():
    dt, a0, kbar = 0.02, np.array([0.0, 0.0, 0.0, 4.0, 9.0]), np.array([2.5, 2.5, 3.0, 0.06, 0.08])
    road, circle = WindingRoad(), Circle(start=4.0)
    frame = FormationFrame(dt, a0, kbar)
    frame.matrix(100, lambda t: road)  # an agent at t = 2 s has integrated ahead under the road
    frame.forget_after(100)
    plan = lambda t: circle if t >= circle.start else road  # noqa: E731
    T = frame.matrix(400, plan)
    only_road = FormationFrame(dt, a0, kbar)
    assert np.abs(frame.matrix(200, plan) - only_road.matrix(200, lambda t: road)).max() < 1e-12
    assert np.abs(T - only_road.matrix(400, lambda t: road)).max() > 1e-3


DT, A0, KBAR = 0.02, np.array([1.0, 2.0, 0.3, 2.0, 5.0]), np.array([2.5, 2.5, 3.0, 0.06, 0.08])


def test_an_anchor_on_the_frames_own_state_continues_it_exactly():
    """An anchor says "from tick k the frame is T with nominal shape a"; anchored on the frame's own T and a_nom it
    is the same frame, so a robot that adopts it (or joins late and starts from it) computes the others' matrices
    without their history."""
    road = WindingRoad()
    start = FormationFrame(DT, A0, KBAR, origin=40)
    k = 333
    anchor = Anchor.make(k, 7, start.matrix(k, lambda t: road), start.nominal(k, lambda t: road))
    assert Anchor.from_wire(anchor.to_wire()) == anchor
    joined = FrameBook(DT, A0, KBAR).frame(40, anchor)
    for tick in (k, k + 1, k + 250, k + 1200):
        assert np.abs(joined.matrix(tick, lambda t: road) - start.matrix(tick, lambda t: road)).max() < 1e-12
    moved = Anchor.make(k, 7, anchor.T, np.array(anchor.a) * [1, 1, 1, 1.3, 1.0])  # spreads the nominal misses
    other = FrameBook(DT, A0, KBAR).frame(40, moved)
    assert np.abs(other.matrix(k + 500, lambda t: road) - start.matrix(k + 500, lambda t: road)).max() > 1e-3


def test_a_robot_anchors_only_when_its_estimate_left_the_nominal():
    nominal = np.array([[5.0, 5.0, 0.2, 4.0, 9.0]] * 5)
    est = nominal.copy()
    est[1, 4] *= 1.03  # s1 3 % off
    est[2, 3] *= 0.99  # s2 1 % off: within 2 %
    est[3, 2] += 0.03  # 0.03 rad turned
    est[4, 3] = -0.1  # no shape
    est[0, :2] += 3.0  # the centre does not enter the frame's flow
    assert anchor_due(est, nominal, 0.02).tolist() == [False, True, False, True, False]


@pytest.mark.parametrize("bad", [
    dict(k=111), dict(k=-1), dict(by=-3), dict(T=(0.0, 0.0, 0.0, 0.0)), dict(T=(1e4, 0.0, 0.0, 1.0)),
    dict(T=(float("nan"), 0.0, 0.0, 1.0)), dict(a=(0.0, 0.0, 0.0, -1.0, 2.0)), dict(a=(0.0, 0.0, 0.0, 1.0, 1e9)),
], ids=lambda d: next(iter(d)))
def test_an_anchor_no_honest_robot_sends_is_refused(bad):
    """From the future of its message, a singular or absurd frame, a shape that is none: refused, so one forged
    message cannot move every robot's frame."""
    good = Anchor(100, 3, (1.1, 0.1, 0.0, 0.9), (1.0, 2.0, 0.3, 2.0, 5.0))
    assert anchor_problem(good, 110) is None
    fields = {**good.__dict__, **bad}
    assert anchor_problem(Anchor(**fields), 110) is not None


def test_a_frame_book_shares_frames_and_keeps_a_few():
    book = FrameBook(DT, A0, KBAR)
    a = Anchor(50, 1, (1.0, 0.0, 0.0, 1.0), tuple(A0))
    assert book.frame(10, a) is book.frame(3, a)  # the anchor decides, not the start tick
    assert book.frame(10, None) is not book.frame(11, None)
    for k in range(100, 100 + 3 * FrameBook.KEEP):
        book.frame(0, Anchor(k, 2, (1.0, 0.0, 0.0, 1.0), tuple(A0)))
    assert len(book._frames) == FrameBook.KEEP


def test_far_from_the_desired_shape_the_frame_holds_still_rather_than_outrun_the_vehicles():
    """A nominal anchored on an elongated shape turned 0.5 rad from zeta (robots that rejoined far behind): the
    orientation gain asks for a strain that would move a robot at the RMS radius at over 10 m/s. The frame
    holds still instead (its T does not compound over a long disturbance), and follows again once the nominal
    asks for what the vehicles can do; near the desired shape (the paper's start) nothing changes, to the bit."""
    road, speed = WindingRoad(), 5.0
    zeta, _ = road.evaluate(20.0)
    far = np.array([*zeta[:2], zeta[2] + 0.5, 5.0, 130.0])  # theta off by 0.5 rad, s1 130 m^2 against 13.6
    T0 = np.array([[2.0, 0.3], [0.1, 1.8]])
    free = FormationFrame(DT, far, KBAR, 1000, T0)
    held = FormationFrame(DT, far, KBAR, 1000, T0, max_speed=speed)
    k1 = 1000 + 50  # one second on: the free frame strained by a third, the held one hardly (it follows again
    moved = [np.abs(f.matrix(k1, lambda t: road) - T0).max() for f in (free, held)]  # once theta has turned)
    assert moved[0] > 0.3 and moved[1] < 0.2 * moved[0]
    later = 1000 + 60 * 50  # a minute on the nominal has converged, and the frame follows it again
    assert np.abs(held.matrix(later, lambda t: road) - held.matrix(later - 50, lambda t: road)).max() > 1e-3
    grid = np.array([2.0, 2.0, 0.0, 8 / 3, 8 / 3])  # the paper's 3 x 3 grid, spreads growing to the road's
    start_free, start_capped = FormationFrame(DT, grid, KBAR, 40), FormationFrame(DT, grid, KBAR, 40, None, speed)
    for k in (100, 1000, 3000):
        assert np.array_equal(start_free.matrix(k, lambda t: road), start_capped.matrix(k, lambda t: road))
