"""``swarm clear``: the operator tells every agent that a robot which fell silent is not where it was heard last.

An agent keeps a robot that fell silent as a standing body at its last word: its body is still on the road
(docs/safety.md). Once it has been carried off (or the operator knows it was never there), ``swarm clear`` lets the
others drive through its place: no word of it said before the order is a body any more, heard or passed on; a
word it says after (it is back) is taken as ever. Each agent says in its telemetry which robots it cleared and
which it still holds as bodies, and the command reports the agents that took the order.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from swarmshape import protocol
from swarmshape.protocol import Keys
from swarmshape.scenario import load
from swarmshape.security import add_keys_argument

from .session import CONFIRM_S, COPIES, READER, send_watching


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("clear", help="tell every agent that a silent robot's body is gone (its place is free)",
                       description="An agent holds a robot that fell silent as a standing body where it was last "
                                   "heard, until it is heard again or the operator clears it: after this command no "
                                   "agent counts a word of that robot said before it (docs/safety.md).")
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML: the swarm's name, robots, router "
                                                             "and keys (default: the paper's)")
    p.add_argument("--robot", type=int, required=True, help="the robot whose body is gone")
    p.add_argument("--connect", default=None, help="zenoh router endpoint (default: the scenario's network.router)")
    p.add_argument("--confirm", type=float, default=CONFIRM_S, metavar="S",
                   help=f"how long to wait for the agents to confirm (default {CONFIRM_S:g} s)")
    add_keys_argument(p, "identity operator: the only one that may send it; default: the scenario's security.keys")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    sc = load(Path(args.scenario) if args.scenario else None)
    if args.robot not in sc.ids:
        raise ValueError(f"--robot {args.robot}: swarm {sc.name!r} has robots {sc.ids}")
    if not sc.safety.enabled:
        raise ValueError(f"swarm {sc.name!r} runs without the safety filter ([safety] enabled = false): its agents "
                         "hold no bodies to clear")
    if not args.confirm >= 0:
        raise ValueError("--confirm must be >= 0 s")
    keys = args.keys or sc.security.keys
    others = [i for i in sc.ids if i != args.robot]

    def took(stats: dict[str, Any]) -> bool:
        return args.robot in (stats.get("cleared") or ()) and args.robot not in (stats.get("bodies") or ())

    payload = protocol.encode("clear", {"t": time.time(), "seq": 1, "robot": args.robot})
    said = send_watching(sc.name, others, Keys(sc.name).clear, payload, args.connect or sc.network.router, keys,
                         args.confirm, took)
    sent = f"clear: robot {args.robot}'s body, sent to swarm {sc.name!r} ({COPIES} copies)"
    if said is None:
        print(f"{sent}; not confirmed: reading the agents needs the {READER}'s certificate in {keys}",
              file=sys.stderr)
        return 0
    missing = sorted(set(others) - set(said))
    print(f"{sent}; {len(said)} of {len(others)} other agents confirmed"
          + (f"; robots {missing} did not within {args.confirm:g} s (not running, or not reachable)"
             if missing else ""), file=sys.stderr)
    return 1 if missing else 0
