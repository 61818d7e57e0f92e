"""``swarm mission``: send a running swarm a new desired trajectory; every agent switches at its start time."""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path

from swarmshape import protocol
from swarmshape.protocol import Keys
from swarmshape.security import add_keys_argument
from swarmshape.trajectory import TRAJECTORIES, from_dict
from swarmshape.transport import ZenohOptions

from .session import open_session, operator_options, publish_copies


def parse_params(items: list[str]) -> dict:
    """``key=value`` pairs; values are JSON (numbers, lists) or plain strings."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--param {item!r}: expected key=value, e.g. speed=1.5 or points=[[0,0],[10,5]]")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def publish_mission(name: str, trajectory: dict, options: ZenohOptions, repeat: int = 3) -> int:
    """Validate and publish; returns how many times it was sent (deploy/operator/session.py says why copies)."""
    traj = from_dict(trajectory, where="mission")
    with open_session(options) as session:
        publish_copies(session, Keys(name).mission, [
            protocol.encode("mission", {"t": time.time(), "seq": seq, "trajectory": traj.to_dict()})
            for seq in range(1, repeat + 1)])
    return repeat


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mission", help="publish a new desired trajectory to a running swarm",
                       description="Every agent switches to the new trajectory at its mission start time. Give the "
                                   "trajectory as --kind with --param key=value pairs, or as a TOML file with a "
                                   f"[trajectory] table. Kinds: {', '.join(sorted(TRAJECTORIES))}.")
    p.add_argument("--name", required=True, help="swarm name (the scenario's name)")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="zenoh router endpoint")
    p.add_argument("--kind", choices=sorted(TRAJECTORIES), help="trajectory kind")
    p.add_argument("--start", type=float, default=None, help="mission time (s) at which the swarm switches")
    p.add_argument("--param", action="append", default=[], help="trajectory parameter key=value (repeatable)")
    p.add_argument("--file", type=Path, help="TOML file with a [trajectory] table")
    add_keys_argument(p, "identity operator: the only one that may send a mission")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    if (args.kind is None) == (args.file is None):
        raise ValueError("give exactly one of --kind or --file")
    if args.file:
        d = tomllib.loads(args.file.read_text()).get("trajectory")
        if not isinstance(d, dict):
            raise ValueError(f"{args.file}: no [trajectory] table")
    else:
        d = {"kind": args.kind, **parse_params(args.param)}
    if args.start is not None:
        d["start"] = args.start
    n = publish_mission(args.name, d, operator_options(args.connect, args.keys))
    print(f"mission: sent {d.get('kind')} starting at t = {d.get('start', 0.0)} s to swarm {args.name!r} "
          f"({n} copies)", file=sys.stderr)
    return 0
