"""Who is near (agent.near): which silent robots an agent keeps as bodies, judged as the simulator's board does."""

from __future__ import annotations

import numpy as np
import pytest

from swarmshape.agent.near import NearTable, cell_of
from swarmshape.core.safety import SafetyParams
from swarmshape.radio import NearBoard

P = SafetyParams()  # cell 4.9 m, silent after 0.5 s


def word(t: float, x: float, y: float, vx: float, vy: float, rid: int = 2) -> dict:
    return {"id": rid, "t": t, "seq": round(t * 50), "x": x, "y": y, "vx": vx, "vy": vy, "radius": 0.3}


def heard(t_word: float, x: float, here_t: float, here_x: float, v: float = 1.0, own_v: float = 1.0) -> NearTable:
    """Robot 1 at ``here_x`` (its own word of ``here_t``) hears robot 2's word of ``t_word`` at ``x``; both drive
    east, robot 2 at ``v`` and robot 1 at ``own_v``."""
    table = NearTable(1, [1, 2], P)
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
