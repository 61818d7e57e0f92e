"""docs/scenario.md documents every key the scenario parser accepts, and the parser accepts every documented key.

The parser's keys are read from the parser itself: every known-keys table it checks a scenario table against
(``scenario._check_keys``, recorded while it loads the paper's scenario, every shipped scenario and a variant for
each branch they leave out), the hosts' table (``hosts.HOST_KEYS``) and the trajectories' dataclass fields. A check
that none of the inputs reaches fails the test by its line, so a new table needs no edit here, only documenting
(and, if no shipped scenario uses it, an input below: the test says so). The documented keys are the key lines of
the page's TOML blocks, commented out or not, under the table header above them.
"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

from swarmshape import scenario
from swarmshape.hosts import HOST_KEYS
from swarmshape.trajectory import TRAJECTORIES

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "scenario.md"
TOP = ""  # the top level of a scenario, as a table name
_HEADER = re.compile(r"^#?\s*\[\[?\s*([A-Za-z0-9_.]+)\s*\]\]?")
_KEY = re.compile(r"^#?\s*([a-z_][a-z0-9_]*)\s*=")
_INLINE = re.compile(r"([a-z_][a-z0-9_]*)\s*=\s*\[?\s*\{([^}]*)\}")  # links = [{ link = [1, 2], loss = 0.5 }]
_INDEX = re.compile(r"\[\d+\]")


def _table_name(name: str) -> str:
    """A table as the parser names it, without list indices and host names: robots[2].vehicle -> robots.vehicle,
    hosts.a -> hosts, scenario (the top level) -> TOP."""
    name = _INDEX.sub("", name)
    if name == "scenario":
        return TOP
    return "hosts" if name.split(".")[0] == "hosts" else name


def documented() -> set[tuple[str, str]]:
    """(table, key) of every key line in the page's TOML blocks; a table header is a key of its parent table."""
    out = set()
    for block in re.findall(r"```toml\n(.*?)```", DOC.read_text(), re.S):
        table = TOP
        for line in block.splitlines():
            if m := _HEADER.match(line):
                table = _table_name(m[1])
                parent, _, name = table.rpartition(".")
                out.add((parent, name))
            elif m := _KEY.match(line):
                out.add((table, m[1]))
                for inner in _INLINE.finditer(line):
                    out |= {(f"{table}.{inner[1]}", k) for k in re.findall(r"([a-z_][a-z0-9_]*)\s*=", inner[2])}
    return out


def inputs() -> Iterator[dict]:
    """The paper's scenario, every shipped one, and the paper's with what no shipped one has."""
    paper = tomllib.loads(scenario.PAPER_TOML)
    yield paper
    for path in sorted((REPO / "scenarios").glob("*.toml")):
        yield tomllib.loads(path.read_text())
    yield {**paper, "graph": {"kind": "ring"}}
    yield {**paper, "radio": {"links": [{"link": paper["graph"]["edges"][0], "loss": 0.5}]}}
    yield {**paper, "obstacles": [{"kind": "circle", "centre": [34.0, -2.8], "radius_m": 0.5},
                                  {"kind": "polygon", "vertices": [[10.0, 5.0], [12.0, 5.0], [11.0, 7.0]]}]}


def _check_sites() -> set[int]:
    tree = ast.parse(Path(scenario.__file__).read_text())
    return {n.lineno for n in ast.walk(tree)
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "_check_keys"}


def accepted(monkeypatch: pytest.MonkeyPatch) -> tuple[set[tuple[str, str]], list[int]]:
    """(table, key) of every key the parser takes, and the lines of the table checks no input reached."""
    seen: dict[int, set[tuple[str, str]]] = {}
    check = scenario._check_keys

    def recording(d: dict, known: set[str], where: str) -> None:
        seen.setdefault(sys._getframe(1).f_lineno, set()).update((_table_name(where), k) for k in known)
        check(d, known, where)

    monkeypatch.setattr(scenario, "_check_keys", recording)
    for table in inputs():
        scenario.from_dict(table, base_dir=REPO / "scenarios")
    out = set().union(*seen.values())
    out |= {("hosts", k) for k in HOST_KEYS}
    out |= {("trajectory", f) for cls in TRAJECTORIES.values() for f in cls.__dataclass_fields__} | {
        ("trajectory", "kind")}
    return out, sorted(_check_sites() - set(seen))


def test_every_key_the_parser_accepts_is_documented_and_every_documented_key_is_accepted(monkeypatch):
    (parser, missed), doc = accepted(monkeypatch), documented()
    name = {TOP: "the top level"}

    def listing(keys: set[tuple[str, str]]) -> str:
        return ", ".join(f"{name.get(t, f'[{t}]')} {k}" for t, k in sorted(keys))

    problems = [*([f"accepted but not in docs/scenario.md: {listing(parser - doc)}"] if parser - doc else []),
                *([f"in docs/scenario.md but not accepted: {listing(doc - parser)}"] if doc - parser else []),
                *([f"swarmshape/scenario.py line(s) {missed}: a table check no input reaches (its keys are unknown "
                   "here); a scenario that uses that table, in scenarios/ or in inputs() here, makes it read"]
                  if missed else [])]
    assert not problems, "\n".join(problems)


def test_the_documented_keys_are_read_as_a_reader_reads_them():
    doc = documented()
    assert {("", "name"), ("", "robots"), ("robots", "vehicle"), ("robots.vehicle", "wheelbase_m"),
            ("radio.links", "loss"), ("radio.burst", "mean_length"), ("hosts", "world")} <= doc
    assert ("", "x0") not in doc and ("graph", "kind") in doc
