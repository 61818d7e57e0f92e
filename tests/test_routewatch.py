"""The route watch (deploy/routewatch.py): when a host's supervisor restarts its router for lost routes, and when
it must not (a partition, a dead host, start-up, right after a restart)."""

from swarmshape.deploy.routewatch import COOLDOWN_S, ROUTE_LOSS_S, VOUCH_S, RouteWatch

LOCAL, REMOTE = {3, 5, 6}, {1, 2, 4, 7, 8, 9}  # host b of scenarios/paper-3hosts.toml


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
    everyone = {3: [2, 4], 5: [2, 4, 8], 6: [9], 1: [2], 2: [1, 3, 5], 4: [5, 7], 7: [4, 8], 8: [5, 7, 9], 9: [6, 8]}
    assert not any(feed(w, 0.0, 10.0, everyone))
    # the routes from c's robots to this host go: a still hears them (robot 4 lists 7), this host does not, and
    # its own robots' edges to them time out
    without_c = {r: [j for j in v if j not in (7, 8, 9) or r == 4] for r, v in everyone.items() if r not in (7, 8, 9)}
    said = feed(w, 10.0, 10.0 + ROUTE_LOSS_S + 1.0, without_c)
    first = next(i for i, s in enumerate(said) if s)
    assert said[first] == [7] and 10.0 + 0.2 * first > 10.0 + ROUTE_LOSS_S  # 8 and 9: nobody heard here lists them
    w.restarted(15.0)  # held for the cooldown even though nothing changed
    assert not any(feed(w, 15.0, 15.0 + COOLDOWN_S - 0.01, without_c))
    assert feed(w, 15.0 + COOLDOWN_S, 15.0 + COOLDOWN_S + 0.5, without_c)[-1] == [7]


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
    nor for agents that are not running."""
    w = RouteWatch(REMOTE, now=0.0)
    assert w.deaf(10.0, LOCAL) == []  # never heard: starting up
    feed(w, 0.0, 5.0, {3: [2, 4], 5: [2, 4, 8], 6: [9]})
    assert w.deaf(5.0 + ROUTE_LOSS_S - 0.3, LOCAL) == []
    assert w.deaf(5.0 + ROUTE_LOSS_S, LOCAL) == [3, 5, 6]
    assert w.deaf(5.0 + ROUTE_LOSS_S, {3, 5}) == [3, 5]  # robot 6's agent has exited: it is no sign
    assert w.deaf(5.0 + ROUTE_LOSS_S, set()) == []
    feed(w, 5.0, 10.0, {6: [9]})  # one agent still heard: the others are stuck, the router carries
    assert w.deaf(10.0, LOCAL) == []
    w.restarted(10.0)
    assert w.deaf(10.0 + COOLDOWN_S - 0.01, LOCAL) == []
    assert w.deaf(10.0 + COOLDOWN_S, LOCAL) == [3, 5, 6]
