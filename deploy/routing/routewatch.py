"""When a host's router has lost its routes to another host, from what the host's supervisor hears.

The hosts' routers are zenoh peers, one hop each (swarmshape/transport.py); the signs were found when they were
zenoh routers, whose multi-hop graph zenoh 1.10 got wrong under the netlab's faults, and with peers a link can
still come back without its declarations or with its keys mismapped. A restart of this host's router links it
afresh. The runs that found each sign, and the false alarms that shaped its gates, are in docs/operations.md
(*Router links*, *Heavy loss, and what it taught the watch*). The signs, numbered as the docs and the logs name
them (:meth:`RouteWatch.verdict` tries the sixth first, then the others in order):

1. *Lost* (:meth:`~RouteWatch.lost`): a robot of another host that its neighbours have reported live for
   :data:`ROUTE_LOSS_S`, counted from the first report (routes come back one by one after a heal), while its own
   telemetry has not come here. Never for a robot one of this host's robots hears: its consensus comes through
   this router, so only its telemetry is held up (on the stream, by TCP's backoff under loss). Where nothing of
   its whole host is heard here, :data:`LINK_STALL_S`: one link carries a host, and under heavy loss its silence
   was a stall that ended by itself far more often than lost routes.
2. *Stale* (:meth:`~RouteWatch.stale`): a robot of this host whose vehicle state has been stale for
   :data:`ROUTE_LOSS_S` while robots of the world's host are heard all that time (the world's states lost, its
   other keys not). It cannot show where each agent simulates its own vehicle.
3. *Deaf* (:meth:`~RouteWatch.deaf`): every running agent of this host heard before, none for
   :data:`ROUTE_LOSS_S`, and none with its token up here: this router no longer carries even its own clients.
   The tokens count because a supervisor can miss telemetry its router delivers.
4. *Unheard elsewhere* (:meth:`~RouteWatch.unheard_elsewhere`): robots of another host whose tokens went and came
   back, and nothing of their host heard for :data:`ROUTE_LOSS_S` since but for what came within
   :data:`VOUCH_S` of the return: a return that brought no routes.
5. *Unclocked* (:meth:`~RouteWatch.unclocked`): on a host without the world, every running agent's token up
   here and no clock for :data:`NO_CLOCK_S` since: the world's router dropped this one's declarations at the
   start (or the world's host is not up yet, which costs its agents a reconnect before the mission).
6. *Misrouted* (:meth:`~RouteWatch.misrouting`): samples under keys of another kind (protocol.py,
   ``wrong_kind``) for :data:`MISROUTED_S`: zenoh's mapping of keys on a link is off. It counts only in a secured
   swarm, where nobody but a key's owner may put on it.

The first four need telemetry, so none shows before the world's clock starts. :class:`RouteWatch` says when to
restart this host's router, at most once per :data:`COOLDOWN_S`, and holds its judgement after every start of
the router.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

ROUTE_LOSS_S = 3.0  # vouched for, yet unheard here this long: the routes are lost (reconnects take 1-4 s)
LINK_STALL_S = 10.0  # ... when nothing of the robot's whole host is heard here: its link is silent, which under
# heavy loss lasted 5-7 s and recovered by itself (TCP's backoff is capped at 1 s, QUIC's is not)
VOUCH_S = 1.0  # a neighbour's report of a live edge counts this long
COOLDOWN_S = 20.0  # after a restart, the routes and the agents' reconnects settle before the next is judged
MISROUTED_S = 1.0  # samples under keys of another kind, without a break longer than VOUCH_S, this long
NO_CLOCK_S = 15.0  # this host's agents all up, and no clock this long: the world's host cannot hear them, or it is
# not up (its world waits for every agent, at most ``swarm run --wait-agents`` s, before the clock starts)


class RouteWatch:
    """Fed each robot's newest telemetry as it arrives (wall seconds); :meth:`lost` names the robots of other
    hosts whose routes are lost, and :meth:`restarted` holds the judgement for a cooldown."""

    def __init__(self, remote: Iterable[int], now: float, loss_s: float = ROUTE_LOSS_S,
                 cooldown_s: float = COOLDOWN_S, world_host: Iterable[int] = (), world_elsewhere: bool = False,
                 remote_hosts: Iterable[Iterable[int]] = ()):
        self.remote = frozenset(remote)  # the robots of the other hosts
        # remote robot -> the robots of its host (without the hosts given: all the other hosts' robots)
        self._host_of = {j: self.remote for j in self.remote}
        for robots in remote_hosts:
            self._host_of.update({j: frozenset(robots) & self.remote for j in robots if j in self.remote})
        self.world_elsewhere = world_elsewhere  # the world runs on another host
        self._clock_heard = False
        self._local_up: dict[int, float] = {}  # robot of this host -> since when its token is up here
        self.world_host = frozenset(world_host) & self.remote  # ... of the world's host, if it is another
        self._stale_since: dict[int, float] = {}  # robot of this host -> since when its vehicle state is stale
        self.loss_s, self.cooldown_s = loss_s, cooldown_s
        self._heard: dict[int, float] = {}  # robot -> when its telemetry last arrived
        self._reached: dict[int, float] = {}  # remote robot -> when a robot of this host last listed it live
        self._vouched: dict[int, float] = {}  # remote robot -> when a heard robot last listed it live
        self._vouched_since: dict[int, float] = {}  # ... and since when without a break longer than VOUCH_S
        self._judged_from = now  # nothing unheard counts from before this (the start, the last restart)
        self._token_went: set[int] = set()  # remote robots whose liveliness tokens went
        self._token_back: dict[int, float] = {}  # ... and came back since: when
        self._misrouted = (-math.inf, -math.inf)  # samples under another kind's key: since, and the latest

    def telemetry(self, rid: int, live: Iterable[int], now: float, stale: bool = False) -> None:
        """Robot ``rid``'s telemetry arrived: its live neighbours, and whether its vehicle state is stale."""
        self._heard[rid] = now
        if rid not in self.remote:
            if not stale:
                self._stale_since.pop(rid, None)
            else:
                self._stale_since.setdefault(rid, now)
        for j in live:
            if j in self.remote and j != rid:
                if now - self._vouched.get(j, -math.inf) > VOUCH_S:
                    self._vouched_since[j] = now
                self._vouched[j] = now
                if rid not in self.remote:
                    self._reached[j] = now

    def misrouted(self, now: float) -> None:
        """A sample arrived under the key of another kind than its own."""
        since, latest = self._misrouted
        self._misrouted = (now if now - latest > VOUCH_S else since, now)

    def misrouting(self, now: float) -> bool:
        """Whether samples have come under keys of other kinds for :data:`MISROUTED_S`, and still do (nothing
        while held)."""
        since, latest = self._misrouted
        return now - latest <= VOUCH_S and now - max(since, self._judged_from) >= MISROUTED_S

    def clock(self) -> None:
        """A sample of the world's clock arrived."""
        self._clock_heard = True

    def token(self, rid: int, up: bool, now: float) -> None:
        """Robot ``rid``'s liveliness token came (``up``) or went."""
        if rid not in self.remote:
            if up:
                self._local_up.setdefault(rid, now)
            else:
                self._local_up.pop(rid, None)
            return
        if not up:
            self._token_went.add(rid)
            self._token_back.pop(rid, None)
        elif rid in self._token_went:
            self._token_went.discard(rid)
            self._token_back[rid] = now

    def _lasted(self, now: float, *since: float, wait: float | None = None) -> bool:
        """Whether ``wait`` (default ``loss_s``) has passed since the latest of ``since`` and of the last restart's
        hold."""
        return now - max(*since, self._judged_from) >= (self.loss_s if wait is None else wait)

    def _host_silent(self, j: int, now: float) -> bool:
        """Nothing of remote robot ``j``'s host heard here within :data:`VOUCH_S`: the link to it is silent."""
        return all(now - self._heard.get(k, -math.inf) > VOUCH_S for k in self._host_of[j])

    def _vouched_from(self, j: int, now: float) -> float:
        """Since when ``j`` has been vouched for without a break (``inf``: it is not now)."""
        return self._vouched_since[j] if now - self._vouched.get(j, -math.inf) <= VOUCH_S else math.inf

    def lost(self, now: float) -> list[int]:
        """The remote robots vouched for without a break for ``loss_s`` and unheard all that time, but for those a
        robot of this host hears now: its consensus messages come through this host's router, so the routes to
        it are there, and only its telemetry is held up (nothing while held). Where nothing of the robot's whole
        host is heard here, :data:`LINK_STALL_S` instead: one link carries all of a host's robots (the routers
        are peers), and its silence under loss was a stall that ended by itself, while lost routes left some of
        that host heard."""
        return sorted(self._lost(now))

    def _lost(self, now: float) -> dict[int, bool]:
        """:meth:`lost`'s robots, each with whether its whole host is silent here (it waited LINK_STALL_S)."""
        out = {}
        for j in self.remote:
            if now - self._reached.get(j, -math.inf) > VOUCH_S:
                silent = self._host_silent(j, now)
                if self._lasted(now, self._vouched_from(j, now), self._heard.get(j, -math.inf),
                                wait=LINK_STALL_S if silent else None):
                    out[j] = silent
        return out

    def stale(self, now: float) -> list[int]:
        """The robots of this host whose vehicle state has been stale for ``loss_s`` while robots of the world's host
        were vouched for without a break all that time (nothing while held)."""
        if not self._lasted(now, min((self._vouched_from(j, now) for j in self.world_host), default=math.inf)):
            return []
        return sorted(r for r, since in self._stale_since.items()
                      if self._lasted(now, since) and now - self._heard[r] <= VOUCH_S)

    def deaf(self, now: float, running: Iterable[int]) -> list[int]:
        """The robots of this host whose agents run (``running``), if every one of them was heard here before and
        none has been for ``loss_s``, and none has its token up here: this host's router no longer carries even
        their telemetry (nothing while held, or while an agent has not been heard yet: it may be starting)."""
        mine = sorted(set(running) - self.remote)
        if not mine or any(r not in self._heard or r in self._local_up for r in mine):
            return []
        return mine if all(self._lasted(now, self._heard[r]) for r in mine) else []

    def unheard_elsewhere(self, now: float) -> list[int]:
        """The robots of another host whose tokens came back and which were heard here before, if nothing of their
        host has been heard for ``loss_s`` since the last of them came back (nothing while held). Per host where
        the hosts are given: in a fresh-clone run a's link to b flapped after a heal, b's tokens came back, and then
        nothing of b came while c was heard all along (with all the other hosts as one, c vouched for the return)."""
        back = sorted(j for j in self._token_back if j in self._heard)
        out: list[int] = []
        for host in {self._host_of[j] for j in back}:
            returned = [j for j in back if j in host]
            back_at = max(self._token_back[j] for j in returned)
            heard = max(self._heard.get(j, -math.inf) for j in host)
            if heard - back_at <= VOUCH_S and self._lasted(now, back_at, heard):  # else the return brought routes
                out += returned
        return sorted(out)

    def unclocked(self, now: float, running: Iterable[int]) -> list[int]:
        """On a host without the world, before any clock was heard: the robots of this host whose agents run, if
        every one of them has had its token up here for :data:`NO_CLOCK_S` (nothing while held)."""
        mine = sorted(set(running) - self.remote)
        if not self.world_elsewhere or self._clock_heard or not mine or any(r not in self._local_up for r in mine):
            return []
        since = max(self._local_up[r] for r in mine)
        held = self._judged_from + self.loss_s  # the start, or the end of the last restart's cooldown
        return mine if now - max(since, held) >= NO_CLOCK_S else []

    def verdict(self, now: float, running: Iterable[int]) -> str | None:
        """Why this host's router has lost its routes, by the first of the six signs that shows (``running``: the
        robots whose agents run on this host), or None."""
        s = f"{self.loss_s:g} s"
        if self.misrouting(now):
            return (f"samples have come under keys they were not put on for {MISROUTED_S:g} s (zenoh's mapping of "
                    "keys on a link of this router is off)")
        if lost := self._lost(now):
            return (f"robots {sorted(lost)} are live to their neighbours but unheard here for "
                    + (f"{LINK_STALL_S:g} s, and nothing of their host either" if all(lost.values()) else s))
        if stale := self.stale(now):
            return f"robots {stale} of this host hear the world's host but got no vehicle state from it for {s}"
        if deaf := self.deaf(now, running):
            return f"the agents of robots {deaf} run, yet nothing of them came through this host's router for {s}"
        if unheard := self.unheard_elsewhere(now):
            return f"robots {unheard} of the other hosts are present (their tokens are up) but unheard here for {s}"
        if unclocked := self.unclocked(now, running):
            return (f"the agents of robots {unclocked} are up, yet no clock came from the world's host in "
                    f"{NO_CLOCK_S:g} s (its router may have dropped this one's declarations at the start, or it "
                    f"is not up yet)")
        return None

    def restarted(self, now: float) -> None:
        """This host's router started again, whatever the cause: judge nothing for the cooldown."""
        self._judged_from = now + self.cooldown_s - self.loss_s
