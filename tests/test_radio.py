"""The simulated radio's jitter and bursty loss (swarmshape.radio), as the agents and the simulator draw them."""

from __future__ import annotations

import numpy as np
import pytest

from swarmshape.core.safety import ANNOUNCE_EVERY
from swarmshape.radio import LinkChannels, LockstepReceiver, NearBoard, RadioModel, RadioReceiver


def test_jitter_is_uniform_around_the_delay_and_never_negative():
    ch = LinkChannels(0, np.random.default_rng(1))
    d = ch.delays(0.1, 0.02, 200_000)
    assert d.min() >= 0.08 and d.max() <= 0.12
    # uniform on [0.08, 0.12]: mean 0.1, standard deviation 0.04 / sqrt(12); 200k draws give ~3e-5 of noise
    assert abs(d.mean() - 0.1) < 2e-4
    assert abs(d.std() - 0.04 / np.sqrt(12)) < 2e-4
    assert np.all(np.histogram(d, bins=8, range=(0.08, 0.12))[0] > 0.9 * 200_000 / 8)
    assert ch.delays(0.01, 0.05, 10_000).min() == 0.0  # clipped at zero, not negative


def test_a_receiver_with_jitter_reorders_messages():
    rx = RadioReceiver(me=1, seed=3)
    rx.set_model(RadioModel(delay_s=0.05, jitter_s=0.04))
    for k in range(200):
        rx.offer(2, now=k * 0.02, item=k)
    got = rx.due(100.0)
    assert sorted(got) == list(range(200))  # nothing lost
    assert sum(b < a for a, b in zip(got, got[1:], strict=False)) > 20  # but many overtook an earlier one


def test_a_message_is_judged_by_the_radio_in_force_when_it_was_sent():
    """Robot 2 fails at t = 20 s. Its message of the tick before, arriving after the world's word of the failure,
    is delivered, as the simulator delivers it; one sent at 20 s or after is lost, however early it arrives. Both
    ends of an edge then hold each other's last message of the same tick (module docstring)."""
    rx = RadioReceiver(me=1, seed=3)
    rx.set_model(RadioModel(), since=-2.0)  # the world's first word holds from the start
    assert rx.model_at(-100.0) == RadioModel()
    rx.set_model(RadioModel(disabled=frozenset({2})), since=20.0)
    rx.set_model(RadioModel(disabled=frozenset({2})), since=21.0)  # said again, the same: not a change
    rx.offer(2, now=20.001, item="sent before the failure", sent=19.98)
    rx.offer(2, now=20.001, item="sent at it", sent=20.0)
    rx.offer(2, now=20.03, item="sent after it", sent=20.02)
    rx.offer(3, now=20.03, item="from a robot still up", sent=20.02)
    assert rx.due(20.04) == ["sent before the failure", "from a robot still up"]
    assert rx.lost == 2
    assert rx.model_at(20.5) is rx.model_at(22.0) is rx.model
    assert rx.model_at(19.99) == RadioModel()


def test_a_receiver_keeps_a_bounded_history_of_radio_models():
    """A flood of models (a forged radio key in an open swarm) is held to MODELS_KEPT; a message sent before all of
    them is judged by the oldest kept."""
    from swarmshape.radio import MODELS_KEPT

    rx = RadioReceiver(me=1, seed=3)
    for n in range(1, 200):
        rx.set_model(RadioModel(loss=n / 1000), since=float(n))
    assert len(rx._models) == MODELS_KEPT
    assert rx.model_at(0.0) == RadioModel(loss=(200 - MODELS_KEPT) / 1000)
    assert rx.model_at(190.5) == RadioModel(loss=0.19)


def burst_lengths(lost: np.ndarray) -> np.ndarray:
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


@pytest.mark.parametrize("loss, mean_length", [(0.2, 1.0), (0.2, 5.0), (0.3, 10.0), (0.05, 3.0)])
def test_bursts_have_the_model_stationary_loss_and_mean_length(loss, mean_length):
    """Gilbert-Elliott with a lossless good and a lossy bad state: the fraction lost is ``loss``; bursts are
    geometric with mean ``mean_length`` (for independent loss, 1 / (1 - loss))."""
    n_links, n_msgs = 50, 4000
    ch = LinkChannels(n_links, np.random.default_rng(7))
    lost = np.array([ch.lost(np.full(n_links, loss), mean_length) for _ in range(n_msgs)])  # (messages, links)
    assert abs(lost.mean() - loss) < 0.01  # 200k draws, correlated in runs of ~10: a few 1e-3 of noise
    lengths = np.concatenate([burst_lengths(lost[:, j]) for j in range(n_links)])
    expected = mean_length if mean_length > 1 else 1.0 / (1.0 - loss)
    assert abs(lengths.mean() - expected) < 0.05 * expected


def test_a_receiver_loses_in_bursts_per_sender():
    rx = RadioReceiver(me=1, seed=5)
    rx.set_model(RadioModel(loss=0.25, burst_length=8.0))
    kept = {2: [], 3: []}
    for k in range(20_000):
        for src in (2, 3):
            rx.offer(src, now=0.0, item=(src, k))
    for src, k in rx.due(0.0):
        kept[src].append(k)
    for src in (2, 3):
        lost = np.ones(20_000, dtype=bool)
        lost[kept[src]] = False
        assert abs(lost.mean() - 0.25) < 0.03
        assert abs(burst_lengths(lost).mean() - 8.0) < 1.2


def test_the_radio_model_travels_whole_in_its_message():
    m = RadioModel(loss=0.1, delay_s=0.05, jitter_s=0.01, burst_length=4.0, disabled=frozenset({3}),
                   cut=frozenset({(1, 2)}), link_loss={(2, 5): 0.5})
    assert RadioModel.from_message(m.to_message()) == m


def test_a_lockstep_receiver_holds_what_the_world_lets_through_until_it_is_due():
    """The world's word on tick 9: robot 2's message is first used at tick 12, robot 3's is lost. Tick 10 waits
    for both messages the word names, releases nothing before tick 12 and drops the lost one."""
    dt = 0.02
    rx = LockstepReceiver(dt, horizon=5)
    rx.offer(2, 0.0, {"k": 9, "id": 2})
    assert not rx.ready(10) and rx.missing(10) == [-1]  # no word yet
    rx.decide(9, {2: 12, 4: 10})
    assert not rx.ready(10) and rx.missing(10) == [4]
    rx.offer(3, 0.0, {"k": 9, "id": 3})
    rx.offer(4, 0.0, {"k": 9, "id": 4})
    assert rx.ready(10)
    assert [m["id"] for m in rx.due(10 * dt)] == [4] and rx.lost == 1
    assert rx.due(11 * dt) == [] and [m["id"] for m in rx.due(12 * dt)] == [2]


def test_a_lockstep_receiver_does_not_wait_for_a_neighbour_whose_token_is_gone():
    """Robot 4's agent was killed after its command of tick 9 went out and before its message did: the world's
    word names the message, which never comes. Once 4's token is gone tick 10 waits for it no longer; a new
    token (the agent restarted) makes its messages awaited again."""
    dt = 0.02
    rx = LockstepReceiver(dt, horizon=5)
    rx.decide(9, {2: 10, 4: 10})
    rx.offer(2, 0.0, {"k": 9, "id": 2})
    assert rx.missing(10) == [4]
    rx.alive(4, False)
    assert rx.ready(10) and [m["id"] for m in rx.due(10 * dt)] == [2]
    rx.alive(4, True)
    rx.decide(10, {4: 11})
    assert rx.missing(11) == [4]


def test_a_lockstep_receiver_refuses_what_no_honest_world_or_neighbour_sends_and_stays_bounded():
    dt = 0.02
    rx = LockstepReceiver(dt, horizon=5)
    rx.decide(-1, {})
    rx.due(0.0)
    rx.decide(1000, {})  # a word far from now
    rx.decide(3, {2: 50})  # a message used beyond the horizon
    rx.offer(2, 0.0, {"k": 10**9, "id": 2})
    assert rx.refused == 3 and not rx.ready(1001)
    # a robot that joins later hears its neighbours long before, and no word of the world: its agent lets go of
    # what its radio would deliver every tick, as it does on the free-running clock
    joiner, free = LockstepReceiver(dt, horizon=5), RadioReceiver(me=1, seed=5)
    for k in range(10_000):
        for rx in (joiner, free):
            rx.offer(2, k * dt, {"k": k, "id": 2})
            rx.due(k * dt)
    assert len(joiner._msgs) <= 40 and len(joiner._word) <= 11 and not free._held


@pytest.mark.parametrize(("delay_s", "jitter_s"), [(0.0, 0.0), (0.02, 0.0), (0.1, 0.02), (0.05, 0.03)])
def test_the_near_board_judges_a_body_from_where_its_receiver_last_announced_whatever_the_delay(delay_s, jitter_s):
    """Robots announce every ANNOUNCE_EVERY ticks; an announcement that arrives on a tick after one its receiver
    did not announce on must still be judged from the receiver's own last word (as agent.near does): a body heard
    1 m away, both standing, stays a body if it falls silent, whenever its word arrives."""
    board = NearBoard(2, 50.0, 1.0, delay_s, jitter_s, 7, reach_m=4.9, silent_ticks=25)
    point, still = np.array([[0.0, 0.0], [1.0, 0.0]]), np.zeros((2, 2))
    arrivals = 0
    for k in range(60):
        before = board.held.copy()
        board.receive(k)
        arrived = board.held != before
        arrivals += arrived.sum()
        assert board.deep[arrived].all(), f"tick {k}"
        if k % ANNOUNCE_EVERY == 0:
            board.send(k, point, still, np.array([True, True]), 0.0)
    assert arrivals >= 40
