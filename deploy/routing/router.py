"""``swarm router``: the host's router, one per host; the swarm's processes are its clients.

It runs zenoh in peer mode, linked to every other host's router: it forwards its clients' samples to the
routers it links to, and theirs to its clients, one hop, without zenoh routers' link-state graph
(swarmshape/transport.py says why).

It beats to the other hosts' routers and listens for theirs (deploy/routing/beats.py). When their beats show that one
of them no longer routes to this host, the router starts afresh: it closes its session and executes itself again,
the same process with a new zenoh id, so every transport and declaration is made anew. Its clients reconnect by
themselves, as after a restart. (A session opened again in the same process could not listen while the old one
was still closing a stalled transport: measured, the port stayed taken for more than 5 s.)

On SIGTERM or Ctrl-C it ends within a second whatever its clients do: closing the session waits for every
transport to close, and one whose client disconnects at that moment held it for more than 10 s; a router has
nothing to flush, so after ``CLOSE_BOUND_S`` it exits without waiting.
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import zenoh

from swarmshape.deploy.routing.beats import (
    BEAT_GAP_S,
    BEAT_KEY,
    BEAT_PERIOD_S,
    Beat,
    BeatWatch,
    decode_beat,
    encode_beat,
)
from swarmshape.deploy.routing.probes import MAX_DATAGRAMS, ProbeSender, probe_socket
from swarmshape.security import LOCAL_ROUTER, Credentials, open_notice, router_config, secure
from swarmshape.transport import LINKS, close_within, endpoint_address, install_stop_handlers, router_options

CLOSE_BOUND_S = 0.8  # how long a stopping router waits for its session to close


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run the host's router (one per host)",
                       description="The host's router: a zenoh peer with scouting off that routes for its clients. "
                                   "Agents, world, bridges and the recorder on this host connect to it; --connect "
                                   "links it to another host's router, and every pair of hosts needs a link (it "
                                   "forwards one hop only).")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", help="endpoint to listen on")
    p.add_argument("--connect", action="append", default=[], help="another router's endpoint (repeatable)")
    p.add_argument("--lease-ms", type=int, default=1000,
                   help="this router's lease: how long its peers wait on a silent link from it before they close it "
                        "(zenoh expires a link after the other end's lease)")
    p.add_argument("--link", choices=LINKS, default="tcp",
                   help="to other routers: one TCP link, or TCP for reliable and UDP for best-effort samples "
                        "(consensus, state, commands), free of TCP's head-of-line blocking under loss; with "
                        "--keys, TLS and QUIC datagrams. Both ends need the same")
    p.add_argument("--keys", type=Path, default=None, metavar="DIR",
                   help="the swarm's keys folder: listen and link on TLS only, require every session's certificate "
                        "and enforce the scenario's permissions (needs --scenario)")
    p.add_argument("--scenario", default=None,
                   help="the swarm's scenario, whose permissions it enforces (its security.keys is --keys' default)")
    p.add_argument("--identity", default=LOCAL_ROUTER, help=f"this router's identity (default {LOCAL_ROUTER})")
    p.add_argument("--trust-router", action="append", default=[], metavar="IDENTITY",
                   help="another router of the swarm (router-HOST), given all rights on its links (repeatable)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    zenoh.init_log_from_env_or("warn")  # a router's link failures and closed transports go to its log (RUST_LOG)
    stop = threading.Event()
    install_stop_handlers(stop)
    opts = router_options(args.listen, args.connect, args.link)
    opts.lease_ms = args.lease_ms
    sc = None
    if args.scenario is not None:
        from swarmshape.scenario import load  # only here: an open router starts without numpy

        sc = load(args.scenario)
    keys = args.keys or (sc.security.keys if sc is not None else None)
    if keys is not None:
        if sc is None:
            raise ValueError("--keys needs --scenario: the router enforces that swarm's permissions")
        routers = list(dict.fromkeys([args.identity, *args.trust_router]))
        opts = secure(opts, router_config(sc, Credentials(keys, args.identity), routers))
    else:
        _log(open_notice(args.listen))
    session = opts.open()
    _log(f"listening on {args.listen}" + (f", linked to {args.connect}" if args.connect else "")
         + f" ({args.link}" + (f", TLS as {args.identity}" if keys else "") + ")")
    why = _route(session, stop, args.listen)
    closed = close_within(session, CLOSE_BOUND_S)  # a session that closes tells the other routers at once
    if why is not None and not stop.is_set():
        _log(f"{why}; starting afresh")
        os.execv(sys.executable, [sys.executable, *sys.orig_argv[1:]])
    if not closed:
        _log(f"session not closed within {CLOSE_BOUND_S:g} s (a client link still closing); exiting")
        os._exit(0)
    return 0


def _route(session: zenoh.Session, stop: threading.Event, listen: str) -> str | None:
    """Beat and probe, and judge the other routers' beats and probes, until ``stop`` (None) or until they show that
    one no longer routes to this host (then why: deploy/routing/beats.py). A new process has a new zenoh id, so no
    other router holds a transport to it that any sign could judge before there is new evidence: no cooldown is
    needed."""
    me = str(session.info.zid())
    watch = BeatWatch(me)
    # drained each beat, so zenoh never waits on this process (256 events in 0.1 s would be a storm of links)
    transports = session.info.declare_transport_events_listener(zenoh.handlers.RingChannel(256), history=True)
    beats = session.declare_subscriber(BEAT_KEY, zenoh.handlers.RingChannel(256))
    # best-effort: on a tcp+udp link, a datagram, free of a stalled stream; its key is not declared to the links
    # (no declare_keyexpr), so a link whose mapping of declared keys is off still carries it
    beat = session.declare_publisher(BEAT_KEY, reliability=zenoh.Reliability.BEST_EFFORT,
                                     priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
    with probe_socket(listen) as probes:
        prober = ProbeSender(probes.getsockname()[1])
        malformed, refused, why = 0, Counter(), None
        while why is None and not stop.wait(BEAT_PERIOD_S):
            now = time.monotonic()
            while (event := transports.try_recv()) is not None:
                if event.transport.whatami == zenoh.WhatAmI.PEER:  # another host's router; clients are not judged
                    zid = str(event.transport.zid)
                    if event.kind == zenoh.SampleKind.PUT:
                        watch.opened(zid, now)
                    else:
                        watch.closed(zid)
            links = session.info.links()
            watch.links(Counter(str(link.zid) for link in links), now)
            beat.put(encode_beat(Beat(me, watch.ages(now), prober.key)))
            hosts = {str(link.zid): endpoint_address(link.dst)[0] for link in links}
            _probe(probes, prober.next(), hosts, watch.probes.ports())
            for _ in range(MAX_DATAGRAMS):
                try:
                    if (reason := watch.probes.heard(probes.recv(64), now)) is not None:
                        refused[reason] += 1
                except BlockingIOError:
                    break
                except OSError:  # an ICMP error a send left on the socket: the next read goes on
                    refused["socket errors"] += 1
            while (sample := beats.try_recv()) is not None:
                heard = decode_beat(sample.payload.to_bytes())
                if heard is None:
                    malformed += 1
                elif (gap := watch.beat(heard, now)) is not None and gap >= BEAT_GAP_S:
                    again = "" if math.isinf(gap) else f" again after {gap:.1f} s"
                    _log(f"beats from router {heard.zid}{again}")
            lost = watch.lost(now)
            if lost:
                why = "; ".join(f"router {zid} no longer routes to this host: {reason}" for zid, reason in lost)
    if malformed:
        _log(f"{malformed} malformed beats dropped")
    if refused:  # "unknown" ones are mostly a router's probes that came before its first beat here
        _log("probes dropped: " + ", ".join(f"{n} {reason}" for reason, n in sorted(refused.items())))
    return why


def _log(text: str) -> None:
    """A line of the router's log, with its time (UTC, as zenoh's own lines have theirs)."""
    now = time.time()
    stamp = time.strftime("%H:%M:%S", time.gmtime(now)) + f".{int(now % 1 * 1000):03d}Z"
    print(f"router: {text} [{stamp}]", file=sys.stderr, flush=True)


def _probe(sock: socket.socket, datagrams: list[bytes], hosts: dict[str, str], ports: dict[str, int]) -> None:
    """Send one beat's probes to each linked router whose probes' port its beats gave."""
    for zid, port in ports.items():
        if zid in hosts:
            for d in datagrams:
                try:
                    sock.sendto(d, (hosts[zid], port))
                except OSError:  # no route now (a partition, an interface down): the probes' loss says it
                    break
