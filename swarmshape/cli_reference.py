"""The command-line reference (docs/cli.md), generated from the ``swarm`` parsers so that it cannot drift.

    python -m swarmshape.cli_reference > docs/cli.md

Every command's and subcommand's ``--help``, in the order ``swarm --help`` lists them, at a fixed width (not the
terminal's), under one heading each; tests/test_cli_reference.py keeps the committed page equal to this output.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator

from swarmshape.cli import build_parser

WIDTH = 100  # columns of the help text, whatever the terminal

HEADER = """# Command-line reference

Every `swarm` command's `--help`, generated from the argument parsers by
`python -m swarmshape.cli_reference > docs/cli.md` (a test keeps this page equal to that output).
The commands by task are in the [tutorial](tutorial.md); the scenario file they read is in
[scenario.md](scenario.md).
"""


def _fixed_width(prog: str) -> argparse.HelpFormatter:
    return argparse.HelpFormatter(prog, width=WIDTH)


def parsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """``parser`` and every parser under it, depth first, in the order they were added (aliases once)."""
    yield parser
    seen: set[int] = set()
    for action in parser._actions:  # argparse keeps its subparsers there and nowhere public
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                if id(sub) not in seen:
                    seen.add(id(sub))
                    yield from parsers(sub)


def reference() -> str:
    """The page: a heading and the help text of every parser."""
    out = [HEADER]
    for p in parsers(build_parser()):
        p.formatter_class = _fixed_width
        out += [f"## {p.prog}", "", "```text", p.format_help().rstrip(), "```", ""]
    return "\n".join(out)


if __name__ == "__main__":
    print(reference(), end="")
