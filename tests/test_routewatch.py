"""The route watch (deploy/routing/routewatch.py): when a host's supervisor restarts its router for lost routes, and
when it must not (a partition, a dead host, start-up, right after a restart)."""

from swarmshape.deploy.routing.routewatch import (
    COOLDOWN_S,
    LINK_STALL_S,
    MISROUTED_S,
    NO_CLOCK_S,
    ROUTE_LOSS_S,
    VOUCH_S,
    RouteWatch,
)

LOCAL, REMOTE = {3, 5, 6}, {1, 2, 4, 7, 8, 9}  # host b of scenarios/paper-3hosts.toml
HOST_A, HOST_C = {1, 2, 4}, {7, 8, 9}  # the other two hosts' robots
# every robot of the paper's graph with its live neighbours, as its telemetry lists them when all is well
EVERYONE = {3: [2, 4], 5: [2, 4, 8], 6: [9], 1: [2], 2: [1, 3, 5], 4: [5, 7], 7: [4, 8], 8: [5, 7, 9], 9: [6, 8]}
# nothing of host c's robots comes here any more; robot 4 of host a still lists 7, so a still hears it
WITHOUT_C = {r: [j for j in v if j not in (7, 8, 9) or r == 4] for r, v in EVERYONE.items() if r not in (7, 8, 9)}


def feed(w: RouteWatch, t0: float, t1: float, heard: dict[int, list[int]], step: float = 0.2) -> list[list[int]]:
    """Telemetry of ``heard`` (robot -> its live neighbours) every ``step`` from t0 to t1; what lost() said."""
    said, t = [], t0
    while t < t1:
        for rid, live in heard.items():
            w.telemetry(rid, live, t)
        said.append(w.lost(t))
        t += step
    return said


def test_a_robot_vouched_for_but_unheard_is_a_lost_route_once_it_lasts():
    w = RouteWatch(REMOTE, now=0.0)
    assert not any(feed(w, 0.0, 10.0, EVERYONE))
    # the routes from c's robots to this host go: a still hears them (robot 4 lists 7), this host does not, and
    # its own robots' edges to them time out
    said = feed(w, 10.0, 10.0 + ROUTE_LOSS_S + 1.0, WITHOUT_C)
    first = next(i for i, s in enumerate(said) if s)
    assert said[first] == [7] and 10.0 + 0.2 * first > 10.0 + ROUTE_LOSS_S  # 8 and 9: nobody heard here lists them
    w.restarted(15.0)  # held for the cooldown even though nothing changed
    assert not any(feed(w, 15.0, 15.0 + COOLDOWN_S - 0.01, WITHOUT_C))
    assert feed(w, 15.0 + COOLDOWN_S, 15.0 + COOLDOWN_S + 0.5, WITHOUT_C)[-1] == [7]


def test_a_robot_this_hosts_robots_hear_is_no_lost_route_when_only_its_telemetry_is_held_up():
    """Heavy loss: the stream link that carries the telemetry stalls for seconds, the consensus datagrams still
    cross. This host's robots hear robots 2 and 4 of host a, whose telemetry does not come: no lost route."""
    w = RouteWatch(REMOTE, now=0.0)
    assert not any(feed(w, 0.0, 10.0, EVERYONE))
    stalled = {r: v for r, v in EVERYONE.items() if r not in (1, 2, 4)}
    assert not any(feed(w, 10.0, 10.0 + 3 * ROUTE_LOSS_S, stalled))


def test_a_host_whose_whole_link_is_silent_waits_longer_than_one_with_some_of_its_robots_heard():
    """With the hosts given, a silence of every robot of host c here (its link stalled under loss: 5-7 s in the
    netlab, then it came back) counts only after LINK_STALL_S; one robot of c unheard while c's others are heard
    (the link carries c, but not that robot's keys) after ROUTE_LOSS_S, as before."""
    w = RouteWatch(REMOTE, now=0.0, remote_hosts=[HOST_A, HOST_C])
    assert not any(feed(w, 0.0, 10.0, EVERYONE))
    said = feed(w, 10.0, 10.0 + LINK_STALL_S + 1.0, WITHOUT_C)
    first = next(i for i, s in enumerate(said) if s)
    assert said[first] == [7] and 10.0 + 0.2 * first > 10.0 + LINK_STALL_S
    assert "nothing of their host either" in w.verdict(10.0 + LINK_STALL_S + 1.0, LOCAL)
    w = RouteWatch(REMOTE, now=0.0, remote_hosts=[HOST_A, HOST_C])
    assert not any(feed(w, 0.0, 10.0, EVERYONE))
    without_7 = {r: v for r, v in EVERYONE.items() if r != 7}
    said = feed(w, 10.0, 10.0 + ROUTE_LOSS_S + 1.0, without_7)
    first = next(i for i, s in enumerate(said) if s)
    assert said[first] == [7] and 10.0 + ROUTE_LOSS_S < 10.0 + 0.2 * first < 10.0 + ROUTE_LOSS_S + 0.5
    assert w.verdict(10.0 + ROUTE_LOSS_S + 1.0, LOCAL).endswith(f"unheard here for {ROUTE_LOSS_S:g} s")


def test_a_partition_a_dead_host_and_the_start_are_no_lost_route():
    w = RouteWatch(REMOTE, now=0.0)
    # start-up: remote robots vouched for before their telemetry came: nothing before ROUTE_LOSS_S
    assert not any(feed(w, 0.0, ROUTE_LOSS_S - 0.1, {3: [2, 4], 5: [8]}))
    w = RouteWatch(REMOTE, now=0.0)
    feed(w, 0.0, 5.0, {3: [2, 4], 5: [2, 4, 8], 6: [9], 2: [3, 5], 4: [5, 7], 8: [5], 9: [6], 7: [4]})
    # this host cut off: only its own robots are heard, and their edges to the rest time out
    assert not any(feed(w, 5.0, 20.0, {3: [], 5: [], 6: []}))
    # host c dead: a's robots drop it from their lists within the neighbour timeout, so nobody vouches for it
    w = RouteWatch(REMOTE, now=0.0)
    feed(w, 0.0, 5.0, {3: [2, 4], 2: [3], 4: [7], 7: [4]})
    assert not any(feed(w, 5.0 + VOUCH_S, 20.0, {3: [2, 4], 2: [3], 4: []}))
    # a heal: a's robots hear b's again a moment before this host does; heard within ROUTE_LOSS_S, no loss
    w = RouteWatch(REMOTE, now=0.0)
    assert not any(feed(w, 0.0, 10.0, {3: [], 4: []}))  # robot 7 cut off, unheard here since the start
    assert not any(feed(w, 10.0, 10.0 + ROUTE_LOSS_S - 0.5, {3: [], 4: [7]}))  # 4 hears 7 again first
    assert not any(feed(w, 10.0 + ROUTE_LOSS_S - 0.5, 30.0, {3: [], 4: [7], 7: [4]}))
    # this host's own robots are never remote, whatever their neighbours say
    w = RouteWatch(REMOTE, now=0.0)
    assert not any(feed(w, 0.0, 20.0, {2: [3, 5], 4: [5]}))


WORLD_HOST = {1, 2, 4}  # host a runs the world


def feed_stale(w: RouteWatch, t0: float, t1: float, local: dict[int, tuple[list[int], bool]]) -> list[list[int]]:
    """Telemetry of this host's robots (robot -> (live neighbours, state stale)) every 0.2 s; what stale() said."""
    said, t = [], t0
    while t < t1:
        for rid, (live, stale) in local.items():
            w.telemetry(rid, live, t, stale)
        said.append(w.stale(t))
        t += 0.2
    return said


def test_robots_that_hear_the_worlds_host_but_get_no_state_from_it_are_a_lost_route():
    w = RouteWatch(REMOTE, now=0.0, world_host=WORLD_HOST)
    assert not any(feed_stale(w, 0.0, 10.0, {3: ([2, 4], False), 5: ([2, 4, 6, 8], False)}))
    # after a heal: robot 5 hears 2 and 4 of the world's host again, but its vehicle state stays stale
    said = feed_stale(w, 10.0, 10.0 + ROUTE_LOSS_S + 0.5, {3: ([2, 4], False), 5: ([2, 4, 6, 8], True)})
    assert said[-1] == [5] and not any(said[:int(ROUTE_LOSS_S / 0.2) - 1])
    w.restarted(14.0)
    assert not any(feed_stale(w, 14.0, 14.0 + COOLDOWN_S - 0.01, {5: ([2, 4], True)}))


def test_stale_states_are_no_lost_route_when_the_worlds_host_is_cut_off_or_here_or_the_heal_is_quick():
    # the world's host cut off: the states stop, and so do its robots' messages
    w = RouteWatch(REMOTE, now=0.0, world_host=WORLD_HOST)
    assert not any(feed_stale(w, 0.0, 20.0, {3: ([], True), 5: ([6, 8], True)}))
    # the world on this host: its states never cross a link
    w = RouteWatch(REMOTE, now=0.0, world_host={3, 5, 6})
    assert not any(feed_stale(w, 0.0, 20.0, {3: ([2, 4], True)}))
    # a heal whose states come back within ROUTE_LOSS_S
    w = RouteWatch(REMOTE, now=0.0, world_host=WORLD_HOST)
    feed_stale(w, 0.0, 5.0, {5: ([], True)})
    assert not any(feed_stale(w, 5.0, 5.0 + ROUTE_LOSS_S - 0.5, {5: ([2, 4], True)}))
    assert not any(feed_stale(w, 5.0 + ROUTE_LOSS_S - 0.5, 20.0, {5: ([2, 4], False)}))


def test_a_host_that_hears_none_of_its_own_running_agents_has_lost_its_router():
    """After a heal, host b's supervisor heard nothing through its own router, its own agents included, while they
    ran. The third sign: every running agent of this host heard before, none for ROUTE_LOSS_S. Not while one of
    them is still heard (that one agent is stuck, not the router), nor before one has ever been heard (start-up),
    nor for agents that are not running, nor while one of their tokens is up here (the router still tells this
    host about them: under heavy loss a supervisor missed its agents' telemetry for 3 s while a client of the same
    router heard it)."""
    w = RouteWatch(REMOTE, now=0.0)
    assert w.deaf(10.0, LOCAL) == []  # never heard: starting up
    for r in LOCAL:
        w.token(r, True, 0.0)
    feed(w, 0.0, 5.0, {3: [2, 4], 5: [2, 4, 8], 6: [9]})
    assert w.deaf(5.0 + ROUTE_LOSS_S - 0.3, LOCAL) == []
    assert w.deaf(5.0 + 3 * ROUTE_LOSS_S, LOCAL) == []  # unheard, but their tokens are up
    w.token(3, False, 6.0)
    w.token(5, False, 6.0)
    assert w.deaf(5.0 + ROUTE_LOSS_S, LOCAL) == []  # robot 6's token is still up
    w.token(6, False, 6.0)
    assert w.deaf(5.0 + ROUTE_LOSS_S, LOCAL) == [3, 5, 6]
    assert w.deaf(5.0 + ROUTE_LOSS_S, {3, 5}) == [3, 5]  # robot 6's agent has exited: it is no sign
    assert w.deaf(5.0 + ROUTE_LOSS_S, set()) == []
    feed(w, 5.0, 10.0, {6: [9]})  # one agent still heard: the others are stuck, the router carries
    assert w.deaf(10.0, LOCAL) == []
    w.restarted(10.0)
    assert w.deaf(10.0 + COOLDOWN_S - 0.01, LOCAL) == []
    assert w.deaf(10.0 + COOLDOWN_S, LOCAL) == [3, 5, 6]


def test_a_host_that_gets_the_others_tokens_back_but_none_of_their_messages_has_lost_its_routes():
    """After a heal, host b got the other hosts' tokens back and then nothing of theirs. The fourth sign: tokens
    that went and came back, of robots heard before, and nothing of the other hosts heard for ROUTE_LOSS_S since.
    Not at start-up (tokens only come), not during a partition (the tokens stayed until the heal in the netlab),
    not while any robot elsewhere is heard (one hung agent is no lost route)."""
    w = RouteWatch(REMOTE, now=0.0)
    for j in REMOTE | LOCAL:
        w.token(j, True, 0.0)
    everyone = {r: [] for r in REMOTE | LOCAL}
    assert w.unheard_elsewhere(ROUTE_LOSS_S + 5.0) == []  # start-up, even with nothing heard yet
    feed(w, 0.0, 5.0, everyone)
    feed(w, 5.0, 12.0, {r: [] for r in LOCAL})  # a partition: the tokens stay, nothing of the others is heard
    assert w.unheard_elsewhere(12.0) == []
    for j in REMOTE:  # the heal: the tokens go and come back, a message of each, then nothing from the others
        w.token(j, False, 12.0)
    for j in REMOTE:
        w.token(j, True, 12.2)
    feed(w, 12.2, 12.4, everyone)
    feed(w, 12.4, 12.4 + ROUTE_LOSS_S - 0.2, {r: [] for r in LOCAL})
    assert w.unheard_elsewhere(12.4 + ROUTE_LOSS_S - 0.3) == []
    assert w.unheard_elsewhere(12.4 + ROUTE_LOSS_S) == sorted(REMOTE)
    w.restarted(16.0)
    assert w.unheard_elsewhere(16.0 + COOLDOWN_S - 0.01) == []
    # a heal that heals: the others are heard again after their tokens came back
    w2 = RouteWatch(REMOTE, now=0.0)
    feed(w2, 0.0, 5.0, everyone)
    for j in REMOTE:
        w2.token(j, False, 5.0)
        w2.token(j, True, 6.0)
    feed(w2, 6.0, 6.0 + ROUTE_LOSS_S + 2.0, {r: [] for r in everyone if r != 7})  # robot 7's agent hung
    assert w2.unheard_elsewhere(6.0 + ROUTE_LOSS_S + 2.0) == []
    # ... and a partition long after that good return: nothing of the others heard, but the return was good
    feed(w2, 11.0, 11.0 + ROUTE_LOSS_S + 2.0, {r: [] for r in LOCAL})
    assert w2.unheard_elsewhere(11.0 + ROUTE_LOSS_S + 2.0) == []


def flapped(at: float) -> RouteWatch:
    """A watch on host b that heard everyone until ``at``, when host a's tokens went and came back 0.05 s later."""
    w = RouteWatch(REMOTE, now=0.0, remote_hosts=[HOST_A, HOST_C])
    feed(w, 0.0, at, EVERYONE)
    for j in HOST_A:
        w.token(j, False, at)
        w.token(j, True, at + 0.05)
    return w


def test_a_return_that_brings_no_routes_to_its_host_counts_while_another_host_is_heard():
    """In a fresh-clone run, after a heal a's link to b flapped: b's tokens went and came back at a, a heard b's
    robots for 0.3 s more, then nothing of b for 10 s while c was heard all along; the first sign waited
    LINK_STALL_S for a host silent as a whole. With the hosts given the fourth sign judges each host's return on
    that host's robots, so it shows ROUTE_LOSS_S after the last of b's messages (here host b watches host a)."""
    w = flapped(5.0)
    feed(w, 5.05, 5.35, EVERYONE)  # a's robots are heard a moment longer, then not at all
    without_a = {r: [j for j in v if j not in HOST_A] for r, v in EVERYONE.items() if r not in HOST_A}
    feed(w, 5.35, 5.35 + ROUTE_LOSS_S + 0.2, without_a)
    assert w.unheard_elsewhere(5.35 + ROUTE_LOSS_S - 0.3) == []
    assert w.unheard_elsewhere(5.35 + ROUTE_LOSS_S + 0.2) == sorted(HOST_A)
    assert "tokens are up" in w.verdict(5.35 + ROUTE_LOSS_S + 0.2, LOCAL)
    assert not w.lost(5.35 + ROUTE_LOSS_S + 0.2)  # the first sign would still wait for LINK_STALL_S
    # the same return followed by a's messages was a good one, c's or not
    w2 = flapped(5.0)
    feed(w2, 5.05, 5.05 + ROUTE_LOSS_S + 2.0, EVERYONE)
    assert w2.unheard_elsewhere(5.05 + ROUTE_LOSS_S + 2.0) == []


def test_the_verdict_names_the_first_sign_that_shows():
    """What the supervisor restarts its router for: the first sign that shows, in words, or nothing."""
    w = RouteWatch(REMOTE, now=0.0)
    feed(w, 0.0, 5.0, {3: [], 5: [], 6: [], 4: [7], **{j: [] for j in REMOTE - {4}}})
    assert w.verdict(5.0, LOCAL) is None
    # host c's robots go unheard here while robot 4 of host a still lists robot 7 live: the first sign
    feed(w, 5.0, 5.0 + ROUTE_LOSS_S + 0.2, {3: [], 5: [], 6: [], 1: [], 2: [], 4: [7]})
    assert "robots [7] are live to their neighbours" in w.verdict(5.0 + ROUTE_LOSS_S + 0.2, LOCAL)
    w.restarted(10.0)
    assert w.verdict(10.0 + COOLDOWN_S - 0.01, LOCAL) is None  # held


def test_a_host_whose_agents_are_up_but_never_get_the_clock_relinks_its_router():
    """Three routers linked at once, and the world's dropped host c's declarations: the world never saw c's
    agents, c never got the clock. The fifth sign, on a host without the world: every running agent's token up
    here, and no clock ever, for NO_CLOCK_S after the last of them came. Not once a clock came, not on the world's
    host (its world holds the clock back while it waits), not while an agent is not up yet, and once per cooldown."""
    w = RouteWatch(REMOTE, now=0.0, world_elsewhere=True)
    w.token(3, True, 1.0)
    w.token(5, True, 2.0)
    assert w.unclocked(40.0, LOCAL) == []  # robot 6's agent runs but is not up yet: it may be starting
    w.token(6, True, 4.0)
    assert w.unclocked(4.0 + NO_CLOCK_S - 0.1, LOCAL) == []
    assert w.unclocked(4.0 + NO_CLOCK_S, LOCAL) == [3, 5, 6]
    assert "no clock" in w.verdict(4.0 + NO_CLOCK_S, LOCAL)
    w.restarted(19.0)  # the agents reconnect to the restarted router: their tokens go and come back
    for r in LOCAL:
        w.token(r, False, 19.5)
        w.token(r, True, 20.5)
    assert w.unclocked(19.0 + COOLDOWN_S + NO_CLOCK_S - 0.1, LOCAL) == []
    assert w.unclocked(19.0 + COOLDOWN_S + NO_CLOCK_S, LOCAL) == [3, 5, 6]  # the world's host is still not up
    w.clock()
    assert w.unclocked(100.0, LOCAL) == []  # a clock came: a later silence is a partition or the world's end
    here = RouteWatch(REMOTE, now=0.0, world_elsewhere=False)
    for r in LOCAL:
        here.token(r, True, 1.0)
    assert here.unclocked(100.0, LOCAL) == []


def test_samples_under_keys_of_another_kind_for_a_second_relink_the_router():
    """Zenoh's mapping of keys on a link went off: the world's states came on the clock key. One such sample is a
    late one at a link's teardown; a second of them, still coming, is the sign (and nothing within the hold)."""
    w = RouteWatch(REMOTE, now=0.0)
    w.misrouted(5.0)  # one, then nothing
    assert not w.misrouting(5.0) and w.verdict(7.0, LOCAL) is None
    t = 10.0
    while t < 10.0 + MISROUTED_S:  # a stream of them, 20 a second
        w.misrouted(t)
        assert w.verdict(t, LOCAL) is None
        t += 0.05
    w.misrouted(t)
    assert "keys they were not put on" in w.verdict(t, LOCAL)
    assert w.verdict(t + VOUCH_S + 0.1, LOCAL) is None  # they stopped: the mapping is right again
    w.restarted(20.0)
    for dt in (0.0, 1.0, 2.0, COOLDOWN_S - 0.1):  # held through the cooldown while the restart settles
        w.misrouted(20.0 + dt)
        assert not w.misrouting(20.0 + dt)
