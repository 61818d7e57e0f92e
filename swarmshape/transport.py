"""Zenoh session configuration shared by every process.

One topology everywhere: a router per host, every swarm process a client of
its host's router, and the routers of all hosts linked in a full mesh. Multicast
scouting is always off: endpoints are explicit.

A host's router is a zenoh *peer*, not a zenoh router. Zenoh routers keep a
link-state graph of each other and route over several hops; under the netlab's
faults (a restarted router, a healed partition, links that a lease ended at
30 % loss) zenoh 1.10's routers lost routes, logging up to thousands of
``unknown routing context`` errors in a run, and a host could stay deaf to the
world's clock or to another host's robots until its router was restarted. Peers in
zenoh's default peer-to-peer routing forward what their clients publish to
every peer they are linked to, and what those send them to their clients: one
hop, no graph to get wrong. A link that comes back declares its interests
afresh (in one netlab heal of five it came back with its keys mismapped, which
the route watch mends: deploy/routing/routewatch.py). The price is that every pair of
hosts needs its own link (hosts.py refuses a mesh with a pair missing), which
on an IP network costs one connection. Gossip is off: a peer dials only the
hosts its scenario names, so no two peers dial each other (docs/operations.md,
*Peers, not zenoh routers*).

Between routers the link may be ``tcp`` (one stream link) or ``tcp+udp``: every
stream endpoint gets a datagram twin on the same address and port, and the two
routers keep both links in one transport (``transport/unicast/max_links`` 2).
The twin of ``tcp/H:P`` is ``udp/H:P``; in a secured swarm, whose routers link
by ``tls/H:P``, it is ``quic/H:P?rel=0``: QUIC's unreliable datagrams, under the
same mutual TLS 1.3 authentication and encryption as the TLS link. Zenoh sends
each message on the link whose reliability matches the message's, hop by hop,
so the samples that are only worth their latest value (consensus, vehicle state
and commands, published best-effort) cross as datagrams, where a lost one costs
that sample alone, not the head-of-line blocking of a stream; everything
reliable (declarations, liveliness, mission, events, telemetry) stays on the
stream. If one link goes, zenoh uses the other for both. On one stream link
best-effort samples travel like reliable ones, so the publishers' choice changes
nothing there.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+$")
LINKS = ("tcp", "tcp+udp")  # how routers link to each other (module docstring)
# With a datagram link, one batch is one datagram: zenoh's default (65535, capped at 65487 for UDP) lets a backlog
# go out as datagrams of up to 45 IP fragments, and one lost fragment loses all of it (at 20 % loss nearly
# every such datagram: measured, the UDP link then expired and took the transport with it). 1400 bytes fit
# an Ethernet or Wi-Fi MTU of 1500 with the IP and UDP headers; larger messages are split by zenoh. A QUIC
# datagram link sets its own, lower limit (its MTU: 1162 bytes in zenoh 1.10's log).
UDP_BATCH_SIZE = 1400
# ... and a router's queue per link of its data priority holds this many batches (zenoh's default: 4). Four
# batches of 1400 bytes are 5.6 kB, less than what a host's robots publish in the instant of one tick (states,
# consensus, commands, telemetry), so a router dropped samples of every tick, lossless links included. Measured in
# the netlab's loss schedule, three runs each alternated (tests/test_netlab.py -k loss, two busy loops beside):
# the lossless window had every robot's telemetry at the recorder on 135-161 of its 200 ticks with 4 batches and
# on all 200 with 16, and the recorder's centre error there was 3.2-4.3 mm against 0.71 mm
DATA_QUEUE_BATCHES = 16


# A lock-step run (swarm run --lockstep) loses only what its radio model decides: every sample reliable, and a
# full queue holds the publisher up rather than dropping (the run waits for every sample anyway).
LOCKSTEP_QOS = {"reliability": zenoh.Reliability.RELIABLE, "congestion_control": zenoh.CongestionControl.BLOCK}


def latest_value_qos(lockstep: bool) -> dict:
    """Publisher options of samples only worth their latest value (consensus, commands, states, the clock):
    best-effort, so a router link of TCP and UDP carries them on UDP (module docstring); in a lock-step run
    LOCKSTEP_QOS."""
    return LOCKSTEP_QOS if lockstep else {"reliability": zenoh.Reliability.BEST_EFFORT}


def direct(callback: Callable[[zenoh.Sample], None]) -> zenoh.handlers.Callback:
    """A subscription callback run on the zenoh thread that received the sample. zenoh-python's default runs each
    subscription's callback on a Python thread of its own, so every sample costs a thread wake-up and a hand-over
    of the interpreter lock; a callback given here must only append, count or notify, never block."""
    return zenoh.handlers.Callback(callback, indirect=False)


class TransportError(ValueError):
    pass


def check_endpoint(endpoint: str) -> str:
    if not _ENDPOINT_RE.match(endpoint):
        raise TransportError(f"zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7447")
    return endpoint


def endpoint_address(endpoint: str) -> tuple[str, int]:
    """The host and port of a zenoh endpoint or locator (``tls/10.0.0.2:7447``, ``quic/[::1]:7447?rel=0``)."""
    host, _, port = endpoint.split("/", 1)[-1].split("?", 1)[0].split("#", 1)[0].rpartition(":")
    return host.strip("[]"), int(port)


# zenoh's five runtimes (transmit, receive, accept, application, network) on one worker thread: a client that sends a
# few small messages a tick gains nothing from a pool per runtime and pays for the hand-offs between them. In one
# paper run with four agents on it and five without, each way round: 4-12 % less CPU per agent; p50 latency of
# a consensus message between two such processes 0.99-1.03 ms against 1.16 ms (swarm bench --latency).
LEAN_RUNTIME = ("(app: (worker_threads: 1), tx: (handover: app), rx: (handover: app), acc: (handover: app), "
                "net: (handover: app))")


def lean_runtime() -> None:
    """Run this process's zenoh on :data:`LEAN_RUNTIME`, unless ``ZENOH_RUNTIME`` says otherwise. Call it before the
    first session opens: zenoh reads the variable once, when it starts its runtimes."""
    os.environ.setdefault("ZENOH_RUNTIME", LEAN_RUNTIME)


CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


@dataclass
class ZenohOptions:
    """How a process joins the swarm's zenoh network."""

    mode: str = "client"  # client (every process) | peer (a host's router: module docstring)
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = field(default_factory=list)
    lease_ms: int = 3000  # how long the peers wait on a silent link from this session before they close it
    link: str = "tcp"  # the hosts' routers (peers) only: "tcp" or "tcp+udp" (module docstring)
    extra_json5: dict[str, str] = field(default_factory=dict)

    def config(self) -> zenoh.Config:
        if self.mode not in ("client", "peer"):
            raise TransportError(f"zenoh mode {self.mode!r} must be client or peer (a host's router is a zenoh peer)")
        if self.link not in LINKS:
            raise TransportError(f"zenoh link {self.link!r} must be one of {', '.join(LINKS)}")
        if self.link != "tcp" and self.mode == "client":
            # a client holds one link to one router: its host's, over loopback, where nothing is lost
            raise TransportError(f"link {self.link!r} is for routers; a {self.mode} uses its endpoints as given")
        for e in [*self.connect, *self.listen]:
            check_endpoint(e)
        connect: list[str | dict] = list(self.connect)
        listen = self.listen
        if self.link == "tcp+udp":
            # each router dialled once for both links (zenoh's "allOf"): dialled apart, the two links raced into
            # two transports to one router, and its routes were lost ("unknown routing context id 0")
            connect = [{"strategy": "allOf", "locators": with_datagram_twins([e])} for e in connect]
            listen = with_datagram_twins(listen)
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")  # nobody dials what the scenario does not name
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("transport/link/tx/lease", str(int(self.lease_ms)))
        # a lost router, or another host's, is tried again every second at most (zenoh: 1 s backing off to 4 s):
        # a healed link or a restarted router is back in about a second
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
        if self.link == "tcp+udp":
            conf.insert_json5("transport/unicast/max_links", "2")  # both ends: the stream and the datagram link
            conf.insert_json5("transport/link/tx/batch_size", str(UDP_BATCH_SIZE))
            conf.insert_json5("transport/link/tx/queue/size/data", str(DATA_QUEUE_BATCHES))
        if self.mode == "client":
            # keep retrying the router rather than failing the open if it is a moment late
            conf.insert_json5("connect/timeout_ms", "10000")
        for k, v in self.extra_json5.items():
            conf.insert_json5(k, v)
        return conf

    def open(self) -> zenoh.Session:
        return zenoh.open(self.config())


DATAGRAM_TWINS = {"tcp/": "udp/", "tls/": "quic/"}  # a stream link's datagram twin (module docstring)
QUIC_DATAGRAMS = "rel=0"  # a quic/ endpoint's option for QUIC's unreliable datagrams instead of a reliable stream


def with_datagram_twins(endpoints: list[str]) -> list[str]:
    """``endpoints`` and, after each ``tcp/...`` or ``tls/...`` one, its datagram twin on the same address and port
    (``udp/...``, ``quic/...?rel=0``), once each."""
    out: list[str] = []
    for e in endpoints:
        twin = next((DATAGRAM_TWINS[p] + e[len(p):] for p in DATAGRAM_TWINS if e.startswith(p)), None)
        if twin is not None and twin.startswith("quic/"):
            twin += ("&" if "?" in twin else "?") + QUIC_DATAGRAMS
        for x in (e,) if twin is None else (e, twin):
            if x not in out:
                out.append(x)
    return out


def router_options(listen: str, connect: list[str] | None = None, link: str = "tcp") -> ZenohOptions:
    """A host's router: a zenoh peer that routes for its clients, linked to the other hosts' (module docstring)."""
    return ZenohOptions(mode="peer", listen=[listen], connect=list(connect or []), link=link)


def client_options(router: str) -> ZenohOptions:
    return ZenohOptions(mode="client", connect=[router])


def options_from_env(default_router: str = "tcp/127.0.0.1:7447") -> ZenohOptions:
    """Client options from ``SWARM_ZENOH_CONNECT`` (comma-separated endpoints) or the default router."""
    eps = [e.strip() for e in os.environ.get("SWARM_ZENOH_CONNECT", default_router).split(",") if e.strip()]
    return ZenohOptions(mode="client", connect=eps)


def close_within(session: zenoh.Session, seconds: float) -> bool:
    """Close ``session``, waiting at most ``seconds``; False if it is still closing (a transport whose peer has
    stopped reading can hold a close for more than 10 s). A process that must end on time then exits anyway."""
    import threading

    closer = threading.Thread(target=session.close, name="zenoh-close", daemon=True)
    closer.start()
    closer.join(seconds)
    return not closer.is_alive()


def install_stop_handlers(stop) -> None:
    """SIGTERM and SIGINT set ``stop`` so a process leaves its ``with session`` block and exits cleanly."""
    import signal

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
