"""``swarm stop`` and ``swarm resume``: the operator stops every robot of a running swarm, or releases them.

The order (swarmshape/operator_stop.py) goes out in COPIES copies over COPY_SPAN_S, all the same ``t`` and
``seq``, so a receiver takes it once. Then the command reads the agents' telemetry, where each says the newest
order it holds, and reports which agents took this one. In a secured swarm the operator may only publish; it
reads as the recorder (read-only) when the recorder's certificate is in the keys folder, and otherwise says that
it could not confirm.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import zenoh

from swarmshape import protocol
from swarmshape.operator_stop import StopOrder, order_problem
from swarmshape.protocol import Keys, ProtocolError
from swarmshape.scenario import load
from swarmshape.security import Credentials, add_keys_argument
from swarmshape.transport import ZenohOptions

from .session import open_session, operator_options, publish_copies

COPIES = 4
COPY_SPAN_S = 0.3
CONFIRM_S = 2.0  # default wait for the agents' word; an agent that took the order says so in its next tick
READER = "recorder"  # the read-only identity the confirmation reads telemetry as, in a secured swarm


def _reader(connect: str, keys: Path) -> ZenohOptions | None:
    """How to read the agents' telemetry in a secured swarm: as the recorder, if its certificate is in the keys
    folder (None: it is not)."""
    creds = Credentials(keys, READER)
    return operator_options(connect, keys, READER) if creds.cert.is_file() and creds.key.is_file() else None


def _held(sample: zenoh.Sample, keys: Keys) -> tuple[int, tuple[float, int, bool]] | None:
    """(robot, the rank of the order it holds) from one telemetry sample; None for a sample that says none."""
    try:
        rid = keys.robot_id(str(sample.key_expr))
        held = protocol.decode("telemetry", sample.payload.to_bytes(), sender=rid)["stats"].get("stop_order")
    except ProtocolError:
        return None
    if not (isinstance(held, list) and len(held) == 3) or order_problem(order := StopOrder(*held), math.inf):
        return None
    return rid, order.rank


def send_order(name: str, ids: list[int], order: StopOrder, connect: str, keys: Path | None,
               confirm_s: float = CONFIRM_S) -> dict[int, float] | None:
    """Publish ``order`` to swarm ``name`` through router ``connect`` and wait up to ``confirm_s`` for agents ``ids``
    to hold it (or a newer one). Returns, for each agent that did, how long after the first copy it said so (s);
    None when there is no way to read them."""
    k = Keys(name)
    took: dict[int, float] = {}  # written in zenoh's thread, read here: single dict operations

    def on_telemetry(sample: zenoh.Sample) -> None:
        got = _held(sample, k)
        if got is not None and got[0] in ids and got[0] not in took and got[1] >= order.rank:
            took[got[0]] = time.monotonic()

    with ExitStack() as stack:
        session = stack.enter_context(open_session(operator_options(connect, keys)))
        reader = session if keys is None else _reader(connect, keys)
        if isinstance(reader, ZenohOptions):
            reader = stack.enter_context(open_session(reader))
        tel = None if reader is None else reader.declare_subscriber(f"{k.prefix}/robot/*/telemetry", on_telemetry)
        t0 = publish_copies(session, k.stop, [protocol.encode("stop", order.to_dict())] * COPIES,
                            COPY_SPAN_S / (COPIES - 1))
        if tel is None:
            return None
        deadline = t0 + confirm_s
        while len(took) < len(set(ids)) and time.monotonic() < deadline:
            time.sleep(0.02)
        tel.undeclare()
    return {rid: at - t0 for rid, at in sorted(took.items())}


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
