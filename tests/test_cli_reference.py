"""The command-line reference cannot drift: docs/cli.md is what the parsers print."""

from pathlib import Path

from swarmshape.cli import SUBCOMMANDS
from swarmshape.cli_reference import reference

REPO = Path(__file__).resolve().parents[1]


def test_committed_cli_reference_is_the_generated_one():
    page = (REPO / "docs" / "cli.md").read_text()
    assert page == reference(), "docs/cli.md is stale: python -m swarmshape.cli_reference > docs/cli.md"
    assert all(f"\n## swarm {command}\n" in page for command in SUBCOMMANDS)
