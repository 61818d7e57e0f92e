"""``swarm router``: a zenoh router, one per host; the swarm's processes are its clients.

On SIGTERM or Ctrl-C it ends within a second whatever its clients do: closing the session waits for every
transport to close, and one whose client disconnects at that moment held it for more than 10 s; a router has
nothing to flush, so after ``CLOSE_BOUND_S`` it exits without waiting.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading

import zenoh

from swarmshape.transport import LINKS, close_within, install_stop_handlers, router_options

CLOSE_BOUND_S = 0.8  # how long a stopping router waits for its session to close


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run a zenoh router (one per host)",
                       description="A zenoh router with multicast scouting off. Agents, world, bridges and the "
                                   "recorder on this host connect to it; --connect links it to other hosts' routers.")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", help="endpoint to listen on")
    p.add_argument("--connect", action="append", default=[], help="another router's endpoint (repeatable)")
    p.add_argument("--lease-ms", type=int, default=1000, help="link lease: how soon a silent peer is declared gone")
    p.add_argument("--link", choices=LINKS, default="tcp",
                   help="to other routers: one TCP link, or TCP for reliable and UDP for best-effort samples "
                        "(consensus, state, commands), free of TCP's head-of-line blocking under loss; "
                        "both ends need the same")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    zenoh.init_log_from_env_or("warn")  # a router's link failures and closed transports go to its log (RUST_LOG)
    stop = threading.Event()
    install_stop_handlers(stop)
    opts = router_options(args.listen, args.connect, args.link)
    opts.lease_ms = args.lease_ms
    session = opts.open()
    print(f"router: listening on {args.listen}" + (f", linked to {args.connect}" if args.connect else "")
          + f" ({args.link})", file=sys.stderr, flush=True)
    stop.wait()
    if not close_within(session, CLOSE_BOUND_S):
        print(f"router: session not closed within {CLOSE_BOUND_S:g} s (a client link still closing); exiting",
              file=sys.stderr, flush=True)
        os._exit(0)
    return 0
