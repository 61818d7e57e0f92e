"""The docs stand alone: nothing in the repository points at a path outside it, and the links resolve."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# a sibling folder of the checkout, or an absolute path of a development machine
OUTSIDE = re.compile(r"\.\./shared|(?<![\w.])/(?:work|home|root|tmp|opt|mnt|Users)/"
                     r"|\b(?:SPEC|DESIGN|ZENOH-NOTES|ARDUPILOT-ROVER)\.md\b")  # notes a clone does not have


def tracked_text_files() -> list[Path]:
    names = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    return [REPO / n for n in names if n.endswith((".md", ".py", ".toml", ".sh", ".json", ".txt", ".cfg"))]


def test_no_path_outside_the_repository() -> None:
    hits = [f"{p.relative_to(REPO)}:{i}: {line.strip()}" for p in tracked_text_files() if p.name != "test_docs.py"
            for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1) if OUTSIDE.search(line)]
    assert not hits, "\n".join(hits)


def test_relative_links_in_the_docs_resolve() -> None:
    missing = []
    for page in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target:
                continue
            if not (page.parent / target).exists():
                missing.append(f"{page.relative_to(REPO)} -> {target}")
    assert not missing, missing
