"""The ``swarm`` command line: one entry point, one subcommand per process or tool.

Each subcommand lives with its code and registers itself through an
``add_parser(subparsers)`` function that sets ``func(args) -> int``. Library
code raises; only this layer prints errors and picks exit codes.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# module path of each subcommand's add_parser, in the order shown by --help
SUBCOMMANDS = [
    "world.sim_cli",
    "deploy.run",
    "agent.process",
    "world.process",
    "deploy.record",
    "deploy.mission",
    "deploy.router",
    "bridge.cli",
    "deploy.plot",
    "world.bench",
]


class UsageError(Exception):
    """A mistake in what the user asked for: printed without a traceback, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm",
        description="Leaderless swarm formation control (swarmshape).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for mod in SUBCOMMANDS:
        try:
            module = importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name and mod.startswith(exc.name):
                continue  # that part is not built yet
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except UsageError as exc:
        print(f"swarm {args.command}: {exc}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, PermissionError, TimeoutError) as exc:
        # library errors that name the problem (bad scenario key, bad endpoint, missing file, ...)
        print(f"swarm {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
