"""The ``swarm`` command line: one entry point, one subcommand per process or tool.

Each subcommand lives with its code and registers itself through an
``add_parser(subparsers)`` function that sets ``func(args) -> int``. Library
code raises; only this layer prints errors and picks exit codes.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

# subcommand -> module with its add_parser, in the order shown by --help. Only the module of the command
# being run is imported, so the nine agent processes of a run do not each import matplotlib and pymavlink.
SUBCOMMANDS = {
    "sim": "swarmshape.world.sim_cli",
    "run": "swarmshape.deploy.launch.run",
    "agent": "swarmshape.agent.process",
    "world": "swarmshape.world.process",
    "record": "swarmshape.deploy.recording.record",
    "view": "swarmshape.deploy.viewing.view",
    "status": "swarmshape.deploy.operator.status",
    "mission": "swarmshape.deploy.operator.mission",
    "stop": "swarmshape.deploy.operator.stop",
    "resume": "swarmshape.deploy.operator.stop",
    "clear": "swarmshape.deploy.operator.clear",
    "router": "swarmshape.deploy.routing.router",
    "deploy": "swarmshape.deploy.launch.systemd",
    "netlab": "swarmshape.deploy.netlab.run",
    "keys": "swarmshape.deploy.launch.keys",
    "bridge": "swarmshape.bridge.cli",
    "rover-emulator": "swarmshape.tools.rover_emulator",
    "plot": "swarmshape.deploy.recording.plot",
    "scene-plot": "swarmshape.deploy.recording.scene_plot",
    "bench": "swarmshape.bench.cli",
    "sweep": "swarmshape.world.sweep",
    "safety": "swarmshape.world.safety_suite",
}


def add_scenario_run_args(p: argparse.ArgumentParser, out_help: str) -> None:
    """The arguments every command that runs a scenario takes (``swarm sim`` and ``swarm run``)."""
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML (default: the paper's scenario)")
    p.add_argument("--out", type=Path, required=True, help=out_help)
    p.add_argument("--duration", type=float, default=None, help="override duration_s")
    p.add_argument("--loss", type=float, default=None, help="override radio.loss")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress output")


class _Version(argparse.Action):
    """``--version``: the version is looked up only when asked (swarmshape/__init__.py says why)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show the version and exit"):  # noqa: A002 - argparse's own name
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        import swarmshape

        parser.exit(message=f"swarmshape {swarmshape.__version__}\n")


class UsageError(Exception):
    """A mistake in what the user asked for: printed without a traceback, exit code 2."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``command`` given, only that subcommand's module is imported."""
    parser = argparse.ArgumentParser(
        prog="swarm",
        description="Leaderless swarm formation control (swarmshape).",
    )
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    modules = [SUBCOMMANDS[command]] if command in SUBCOMMANDS else list(dict.fromkeys(SUBCOMMANDS.values()))
    for mod in modules:
        importlib.import_module(mod).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv[0] if argv else None)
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
