"""Docs that run: every ``sh`` block of the tutorial and the how-to pages, as written, in order, and what each
promises to show.

The blocks of a page run one after another in one scratch folder (as a reader runs them from theirs), each with
``bash -euo pipefail``, with this checkout's ``swarm`` first on PATH. The folder links the repository's
``scenarios`` and ``docs``, as the repository's folder (where the how-to pages run) has them. The ``text`` block
right after a ``sh`` block is what it promises: each of its lines must be a line of the block's output (stdout
and stderr), in that order, where ``...`` stands for anything and a number with a decimal point or an exponent
for any such number (wall times and errors vary; counts and ids do not). The one change to a command (and to
what it promises) is its fixed ports: the router's 7447, the rover emulator's 5760 and the live view's 8765 each
become a free one, so that the test's swarm meets no other. ``console`` blocks (a clone, an interactive
terminal, root, an ArduPilot build, several machines) are shown only.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from swarmshape.deploy.launch.run import free_port

REPO = Path(__file__).resolve().parents[1]
PAGES = ["tutorial.md", *sorted(p.name for p in (REPO / "docs").glob("how-to-*.md"))]
PORTS = ("7447", "5760", "8765")  # fixed ports of the pages, each replaced by a free one
BLOCK = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
DECIMAL = re.compile(r"-?\d+(?:\.\d+(?:e[-+]?\d+)?|e[-+]?\d+)")
BLOCK_TIMEOUT_S = 180

pytestmark = pytest.mark.slow


def steps(page: str) -> list[tuple[str, list[str]]]:
    """Each ``sh`` block of ``page`` with the lines of the ``text`` block that follows it (none: [])."""
    blocks = BLOCK.findall((REPO / "docs" / page).read_text())
    out = []
    for n, (lang, body) in enumerate(blocks):
        if lang == "sh":
            follows = blocks[n + 1] if n + 1 < len(blocks) else ("", "")
            out.append((body, [ln for ln in follows[1].splitlines() if ln.strip()] if follows[0] == "text" else []))
    return out


def promise(line: str) -> re.Pattern:
    """A promised line as a pattern: ``...`` is anything, a decimal number any decimal number."""
    pieces = []
    for piece in line.rstrip().split("..."):
        at, parts = 0, []
        for m in DECIMAL.finditer(piece):
            parts += [re.escape(piece[at:m.start()]), DECIMAL.pattern]
            at = m.end()
        pieces.append("".join(parts) + re.escape(piece[at:]))
    return re.compile(".*".join(pieces))


def unkept(promised: list[str], output: str) -> list[str]:
    """The promised lines the output does not show in order (matched to whole lines, each after the last)."""
    lines, at, missing = output.splitlines(), 0, []
    for p in promised:
        pattern = promise(p)
        hit = next((i for i in range(at, len(lines)) if pattern.fullmatch(lines[i].rstrip())), None)
        if hit is None:
            missing.append(p)
        else:
            at = hit + 1
    return missing


def test_promises_are_matched_as_written():
    out = "scenario x: 4 robots, 12 s, wall 1.7 s; alive at end: [1, 2]\n  tracking RMS: a=1e-05\nwrote f"
    assert not unkept(["scenario x: 4 robots, 12 s, wall 9.9 s; alive at end: [1, 2]", "  tracking RMS: ...",
                       "wrote f"], out)
    assert unkept(["scenario x: 4 robots, 12 s, wall 9.9 s; alive at end: [1, 3]"], out)  # ids are exact
    assert unkept(["wrote f", "  tracking RMS: ..."], out)  # in order


@pytest.mark.parametrize("page", PAGES)
def test_every_command_of_the_page_runs_and_shows_what_it_promises(page, tmp_path):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    for folder in ("scenarios", "docs"):
        (tmp_path / folder).symlink_to(REPO / folder)
    free: dict[str, str] = {}
    while len(set(free.values())) < len(PORTS):
        free = {p: str(free_port()) for p in PORTS}
    ports = re.compile(r"\b(" + "|".join(PORTS) + r")\b")

    def local(text: str) -> str:
        return ports.sub(lambda m: free[m.group(1)], text)

    ran = steps(page)
    assert ran, f"docs/{page} has no sh blocks"
    for body, promised in ran:
        done = subprocess.run(["bash", "-euo", "pipefail", "-c", local(body)], cwd=tmp_path, env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=BLOCK_TIMEOUT_S)
        assert done.returncode == 0, f"docs/{page}: this block failed ({done.returncode}):\n{body}\n{done.stdout}"
        missing = unkept([local(line) for line in promised], done.stdout)
        assert not missing, f"docs/{page}: the output of\n{body}\ndoes not show {missing}:\n{done.stdout}"
