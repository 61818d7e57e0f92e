"""Whether another host's router still routes to this one: the routers' beats.

Every host's router puts a beat on :data:`BEAT_KEY` each :data:`BEAT_PERIOD_S`: its zenoh id, for each router
it has a transport to how old that transport is, and its probes' key (deploy/routing/probes.py). It listens for
the others' beats and probes. Three signs say that a transport to another router no longer carries this host's
routes, and the router then starts afresh (deploy/routing/router.py): a new zenoh id, new transports at both
ends, every declaration made again.

- *Replaced*: the other router's transport to this one is older than this one's to it by :data:`AGE_SKEW_S`.
  Zenoh 1.10 gets there two ways: a partitioned host's router kept a transport whose links had all expired,
  and under loss with two links per transport (``tcp+udp``) one end lost both links and closed its transport
  while the other lost only its stream link and kept the transport on the datagram one. Either way the redial
  joined the old transport at one end and made a new one at the other, and the end that kept its transport
  never declared its subscriptions again. The two ends of one transport open it within a handshake, and a beat
  that comes late only makes its sender's age look younger; so the end that made the new transport judges, on
  the first beat it hears from the other.
- *Deaf*: a router that beat on its present transport, linked throughout, and not for :data:`DEAF_S`, while
  its probes show the path from it clear (deploy/routing/probes.py): the network carries its datagrams, so its
  transport has lost this router's routes or stalls past the loss (TCP backed off). Judged within about a
  second of a loss's or a partition's end. A transport that has not beaten yet is not judged so: a new one
  takes a second or two to carry beats (its links race at the start), and its other end judges the old one.
- *Silent*: a router that beat on its present transport, linked throughout, and not for :data:`SILENT_S`, its
  probes unheard or lossy (a firewall between the hosts that drops them, a radio that stays lossy). Its links'
  lease proves it reachable, so it has lost this router's subscriptions: a pair deaf both ways, as one was for
  three minutes in a three-host lab cycling partitions and 30 % loss. Under that loss beats stopped for up to
  8.9 s and came back by themselves, on links that stayed up; so this sign waits longer than that.

Only routers that beat are judged, so a peer that is not one of the swarm's routers (a user's zenoh tool) never
counts, and a transport with no link left (zenoh closing it) is not judged silent. The measurements are in
docs/operations.md, *The routers' beats* (tests/router_links_lab.py).
"""

from __future__ import annotations

import math
from typing import Annotated

import msgspec

from swarmshape.deploy.routing.probes import ProbeKey, ProbeWatch

BEAT_KEY = "swarmshape/router/beat"  # outside every swarm's keys (swarm/NAME/...), so no swarm process sees it
BEAT_PERIOD_S = 0.1
BEAT_GAP_S = 1.0  # a linked router's beats that come again after at least this long are logged: a stalled link
AGE_SKEW_S = 5.0  # beyond a handshake's time under heavy loss (TCP's retransmissions of its last message)
DEAF_S = 1.0  # ten beats in a row lost on a clear path: no stall of a working transport
SILENT_S = 10.0
MAX_PEERS = 64  # transports a beat may list

_Zid = Annotated[str, msgspec.Meta(pattern=r"^[0-9a-f]{1,32}$")]  # a zenoh id as zenoh prints it (16 bytes, hex)
_Age = Annotated[float, msgspec.Meta(ge=0.0, le=1e9)]


class Beat(msgspec.Struct, array_like=True, forbid_unknown_fields=True):
    """One router's beat: its zenoh id, the age in seconds of its transport to each router it links to, and its
    probes' key."""

    zid: _Zid
    ages: Annotated[dict[_Zid, _Age], msgspec.Meta(max_length=MAX_PEERS)]
    probe: ProbeKey | None = None


_decoder = msgspec.msgpack.Decoder(Beat)
encode_beat = msgspec.msgpack.Encoder().encode


def decode_beat(payload: bytes) -> Beat | None:
    """The beat in ``payload``, or None if it is not one (dropped, counted by the caller)."""
    try:
        return _decoder.decode(payload)
    except msgspec.DecodeError:
        return None


class BeatWatch:
    """Fed the transports to other routers as zenoh opens and closes them, their links (each poll), their
    beats and their probes (:attr:`probes`); :meth:`lost` names the routers whose routes here are lost, and
    why."""

    def __init__(self, me: str) -> None:
        self.me = me  # this router's zenoh id, under which the others' beats give their transport's age
        self._opened: dict[str, float] = {}  # zid of a router with a transport here -> when that transport opened
        self._beat: dict[str, float] = {}  # ... the latest beat on that transport, once it has beaten
        self._linked_since: dict[str, float] = {}  # ... since when it has had a link without a break
        self._replaced: set[str] = set()  # ... whose beats say they kept a transport this end replaced
        self.probes = ProbeWatch()  # the probes of the routers whose beats gave their key

    def opened(self, zid: str, now: float) -> None:
        """A transport to ``zid`` opened: what its last transport showed does not count for this one."""
        self.closed(zid)
        self._opened[zid] = now

    def closed(self, zid: str) -> None:
        for table in (self._opened, self._beat, self._linked_since):
            table.pop(zid, None)
        self._replaced.discard(zid)

    def links(self, counts: dict[str, int], now: float) -> None:
        """How many links each router's transport has now (a transport zenoh is closing can have none)."""
        for zid in self._opened:
            if counts.get(zid, 0) > 0:
                self._linked_since.setdefault(zid, now)
            else:
                self._linked_since.pop(zid, None)

    def ages(self, now: float) -> dict[str, float]:
        """This router's transports and their ages, for its beat."""
        return {zid: round(now - t, 3) for zid, t in list(self._opened.items())[:MAX_PEERS]}

    def beat(self, beat: Beat, now: float) -> float | None:
        """A router's beat arrived: how long since its last on this transport (inf for the first), or None if no
        transport to it is open here (this router's own beats among them)."""
        opened = self._opened.get(beat.zid)
        if opened is None:
            return None
        theirs = beat.ages.get(self.me)
        if theirs is not None and theirs - (now - opened) > AGE_SKEW_S:
            self._replaced.add(beat.zid)
        if beat.probe is not None:
            self.probes.learn(beat.zid, beat.probe)
        gap = now - self._beat.get(beat.zid, -math.inf)
        self._beat[beat.zid] = now
        return gap

    def lost(self, now: float) -> list[tuple[str, str]]:
        """(zid, why) of each router whose routes here are lost (module docstring)."""
        clear = self.probes.clear(now)
        out = [(z, "it kept a transport to this router that this one replaced") for z in sorted(self._replaced)]
        for z, t in sorted(self._beat.items()):
            silent, linked = now - t, now - self._linked_since.get(z, now)
            if z in self._replaced or min(silent, linked) < DEAF_S:
                continue
            if z in clear:
                out.append((z, f"its probes arrive and no beat from it for {silent:.1f} s"))
            elif min(silent, linked) >= SILENT_S:
                out.append((z, f"linked, and no beat from it for {silent:.1f} s"))
        return out
