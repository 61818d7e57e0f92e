"""Who is near (agent.near): which silent robots an agent keeps as bodies, judged as the simulator's board does."""

from __future__ import annotations

import numpy as np
import pytest

from swarmshape.agent.near import Cleared, NearTable, cell_of
from swarmshape.core.safety import SafetyParams
from swarmshape.protocol import ProtocolError
from swarmshape.radio import NearBoard

P = SafetyParams()  # cell 4.9 m, silent after 0.5 s


def word(t: float, x: float, y: float, vx: float, vy: float, rid: int = 2) -> dict:
    return {"id": rid, "t": t, "seq": round(t * 50), "x": x, "y": y, "vx": vx, "vy": vy, "radius": 0.3}


def heard(t_word: float, x: float, here_t: float, here_x: float, v: float = 1.0, own_v: float = 1.0) -> NearTable:
    """Robot 1 at ``here_x`` (its own word of ``here_t``) hears robot 2's word of ``t_word`` at ``x``; both drive
    east, robot 2 at ``v`` and robot 1 at ``own_v``."""
    table = NearTable(1, [1, 2, 3], P)
    m = word(t_word, x, 0.0, v, 0.0)
    table.take(cell_of(x, 0.0, table.size), m, now=here_t + 0.02, here=(here_t, here_x, 0.0, own_v, 0.0))
    return table


def kept_after_silence(table: NearTable, t_word: float) -> bool:
    later = t_word + P.silent_after_s + 1.0
    return any(s.rid == 2 for s in table.seen(later))


def test_a_robot_heard_well_inside_the_hearing_stays_a_body_when_it_falls_silent():
    assert kept_after_silence(heard(10.0, 3.0, 10.1, 0.0), 10.0)


def test_a_late_word_is_judged_where_its_sender_has_gone_since():
    """Two robots driving east side by side at 4 m/s, 4.95 m apart: at the edge of a 4.9 m hearing, where a robot
    that goes unheard may just have gone out of earshot, and is forgotten. A word 0.1 s old puts the sender at
    4.55 m as it was said; judged as if it were said at the listener's own word, it would be kept: a phantom body
    where no robot is, for as long as the two stay apart."""
    late = heard(10.0, 4.55, 10.1, 0.0, v=4.0, own_v=4.0)
    assert not kept_after_silence(late, 10.0)
    near = heard(10.0, 4.0, 10.1, 0.0, v=4.0, own_v=4.0)  # 4.4 m at the listener's word: inside
    assert kept_after_silence(near, 10.0)


@pytest.mark.parametrize("ahead_s", [-0.02, 0.0, 0.04, 0.1, 0.14])
def test_the_agent_and_the_simulators_board_judge_a_word_alike(ahead_s):
    """NearTable (an agent) and radio.NearBoard (the simulator) carry a word on to the listener's own last word in
    the same way: the same distance decides for both."""
    rate = 50.0
    for x in np.linspace(3.0, 4.9, 12):
        table = heard(10.0, float(x), 10.0 + ahead_s, 0.0, v=1.6)
        board = NearBoard(2, rate, 1.0, 0.0, 0.0, 1, reach_m=P.cell_m, silent_ticks=P.silent_after_s * rate)
        k_word, k_here = 500, 500 + round(ahead_s * rate)
        board.own[0], board.own_tick[0] = (0.0, 0.0, 1.0, 0.0), k_here
        board.sent[k_word % board.ring, 1] = (x, 0.0, 1.6, 0.0)
        board.arrive[(k_word + 1) % board.ring].append((np.array([0]), np.array([1]), k_word))
        board.receive(k_word + 1)
        assert bool(board.deep[0, 1]) == table.latest[2][6], x


def test_a_cleared_body_is_gone_and_no_word_of_it_from_before_comes_back():
    """The operator's clear at swarm time 20 s: robot 2's body (heard last at 10 s) goes; its old word is refused
    when heard late and when another robot passes it on; a word it says after the clear (it is back) is taken."""
    table = heard(10.0, 3.0, 10.1, 0.0)
    assert table.bodies(20.0) == [2]
    wall = 1.8e9
    assert table.cleared.take({"t": wall, "seq": 1, "robot": 2}, 20.0, wall) == 2
    table.forget_cleared()
    assert table.bodies(20.0) == [] and not table.seen(20.0)
    with pytest.raises(ProtocolError, match="cleared"):
        table.take(cell_of(3.0, 0.0, table.size), word(19.0, 3.0, 0.0, 0.0, 0.0), now=20.1)
    gossip = {**word(20.1, 1.0, 0.0, 0.0, 0.0, rid=3), "silent": [[2, 3.0, 0.0, 0.0, 0.0, 0.3, 10.0]]}
    table.take(cell_of(1.0, 0.0, table.size), gossip, now=20.1)
    assert 2 not in table.latest
    table.take(cell_of(3.5, 0.0, table.size), word(20.5, 3.5, 0.0, 0.0, 0.0), now=20.6)
    assert sorted(s.rid for s in table.seen(20.6)) == [2, 3]


@pytest.mark.parametrize(("robot", "ago_s", "reason"), [(9, 0.0, "unknown_robot"), (2, 31.0, "implausible_time"),
                                                         (2, -6.0, "implausible_time")])
def test_a_clear_of_no_robot_of_the_swarm_or_from_another_time_is_refused(robot, ago_s, reason):
    cleared = Cleared([1, 2])
    wall = 1.8e9
    with pytest.raises(ProtocolError) as err:
        cleared.take({"t": wall - ago_s, "seq": 1, "robot": robot}, 20.0, wall)
    assert err.value.reason == reason and not cleared.until


def test_a_graph_neighbour_that_falls_silent_anywhere_stays_a_body():
    """A graph neighbour is heard wherever it is: 20 m away (four cells) it did not go out of earshot when it
    falls silent, it stopped; a robot that is no neighbour, as far, may have driven off and is forgotten."""
    m = word(10.0, 20.0, 0.0, 1.0, 0.0)
    for neighbours, kept in ((frozenset({2}), True), (frozenset(), False)):
        table = NearTable(1, [1, 2, 3], P, neighbours=neighbours)
        table.take(cell_of(20.0, 0.0, table.size), m, now=10.02, here=(10.0, 0.0, 0.0, 1.0, 0.0))
        assert kept_after_silence(table, 10.0) is kept


def test_the_board_holds_a_graph_neighbour_far_off_and_spreads_its_body_along_the_graph():
    """Three robots 20 m apart on a line, graph 0 - 1 - 2, none within a cell of another. Robot 0 falls silent:
    robot 1 (its neighbour) holds its body, and passes it on to robot 2, which never heard robot 0 itself; the
    board (the simulator's) and an agent's table (above) judge alike. Without the graph nobody would know it."""
    rate, silent_ticks = 50.0, P.silent_after_s * 50.0
    board = NearBoard(3, rate, 1.0, 0.0, 0.0, 1, reach_m=P.cell_m, silent_ticks=silent_ticks,
                      graph=np.array([[0, 1], [1, 2]]))
    point, still = np.array([[0.0, 0.0], [20.0, 0.0], [40.0, 0.0]]), np.zeros((3, 2))
    for k in range(80):
        board.receive(k)
        board.send(k, point, still, np.array([k < 10, True, True]), 0.0)
    kept = board.kept(80)
    assert kept[1, 0] and kept[2, 0] and board.held[2, 0] == 9 and tuple(board.value[2, 0, :2]) == (0.0, 0.0)
    assert kept[2, 1] and not kept[0, 2]  # a neighbour heard lately; no word of a robot far and no neighbour
