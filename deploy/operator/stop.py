"""``swarm stop`` and ``swarm resume``: the operator stops every robot of a running swarm, or releases them.

The order (swarmshape/operator_stop.py) goes out as every operator's order does (session.send_watching); each
agent's telemetry says the newest order it holds, and the command reports which agents took this one.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from swarmshape import protocol
from swarmshape.operator_stop import StopOrder, order_problem
from swarmshape.protocol import Keys
from swarmshape.scenario import load
from swarmshape.security import add_keys_argument

from .session import CONFIRM_S, COPIES, COPY_SPAN_S, READER, send_watching


def _took(order: StopOrder) -> Callable[[dict[str, Any]], bool]:
    """Whether an agent's telemetry stats say it holds ``order`` or a newer one."""
    def took(stats: dict[str, Any]) -> bool:
        held = stats.get("stop_order")
        if not (isinstance(held, list) and len(held) == 3) or order_problem(h := StopOrder(*held), math.inf):
            return False
        return h.rank >= order.rank
    return took


def send_order(name: str, ids: list[int], order: StopOrder, connect: str, keys: Path | None,
               confirm_s: float = CONFIRM_S) -> dict[int, float] | None:
    """Publish ``order`` to swarm ``name`` through router ``connect`` and wait up to ``confirm_s`` for agents ``ids``
    to hold it (or a newer one). Returns, for each agent that did, how long after the first copy it said so (s);
    None when there is no way to read them."""
    return send_watching(name, ids, Keys(name).stop, protocol.encode("stop", order.to_dict()), connect, keys,
                         confirm_s, _took(order))


def add_parser(sub: argparse._SubParsersAction) -> None:
    for command, what in (("stop", "stop every robot of a running swarm now; they stay stopped until swarm resume"),
                          ("resume", "release the robots of a running swarm that swarm stop stopped")):
        p = sub.add_parser(command, help=what, description=f"{what[0].upper()}{what[1:]}. The order goes to every "
                           "agent and bridge; each agent that takes it says so in its telemetry, and this command "
                           "reports how many did (docs/operations.md, *Stopping every robot*).")
        p.add_argument("scenario", nargs="?", default=None, help="scenario TOML: the swarm's name, robots, router "
                                                                 "and keys (default: the paper's)")
        p.add_argument("--connect", default=None, help="zenoh router endpoint (default: the scenario's "
                                                       "network.router)")
        if command == "stop":
            p.add_argument("--reason", default="", help="why, for the agents' logs and the recorded log")
        p.add_argument("--confirm", type=float, default=CONFIRM_S, metavar="S",
                       help=f"how long to wait for the agents to confirm (default {CONFIRM_S:g} s)")
        add_keys_argument(p, "identity operator: the only one that may send it; default: the scenario's "
                             "security.keys")
        p.set_defaults(func=main, stop=command == "stop", reason="")


def main(args: argparse.Namespace) -> int:
    sc = load(Path(args.scenario) if args.scenario else None)
    if not args.confirm >= 0:
        raise ValueError("--confirm must be >= 0 s")
    keys = args.keys or sc.security.keys
    order = StopOrder(t=time.time(), seq=1, stop=args.stop, reason=args.reason)
    took = send_order(sc.name, sc.ids, order, args.connect or sc.network.router, keys, args.confirm)
    what = "stop" if args.stop else "resume"
    sent = f"{what}: sent to swarm {sc.name!r} (order of {order.t:.3f}, {COPIES} copies over {COPY_SPAN_S:g} s)"
    if took is None:
        print(f"{sent}; not confirmed: reading the agents needs the {READER}'s certificate in {keys}",
              file=sys.stderr)
        return 0
    missing = sorted(set(sc.ids) - set(took))
    print(f"{sent}; {len(took)} of {len(sc.ids)} agents confirmed"
          + (f", the last {max(took.values()):.2f} s after the first copy" if took else "")
          + (f"; robots {missing} did not within {args.confirm:g} s (not running, or not reachable)"
             if missing else ""), file=sys.stderr)
    return 1 if missing else 0
