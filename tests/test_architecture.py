"""The folders and the imports between them: each folder imports only the folders its row of :data:`RULES` allows,
and docs/architecture.md draws the same table. Read from the source with ``ast``; nothing is imported."""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# folder -> the other folders its modules may import, directly or inside a function (a folder may always import
# itself). Nothing may import bench/ or tools/; the tests import anything.
RULES: dict[str, set[str]] = {
    "swarmshape/core": set(),
    "swarmshape": {"swarmshape/core"},
    "agent": {"swarmshape/core", "swarmshape"},
    "world": {"swarmshape/core", "swarmshape"},
    "bridge": {"swarmshape"},
    "deploy": set(),
    "deploy/viewing": {"swarmshape/core", "swarmshape"},
    "deploy/recording": {"swarmshape/core", "swarmshape", "deploy/viewing"},
    "deploy/routing": {"swarmshape"},
    "deploy/operator": {"swarmshape"},
    "deploy/launch": {"swarmshape", "world", "deploy/recording", "deploy/routing"},
    "deploy/netlab": {"swarmshape", "deploy/launch"},
    "tools": {"swarmshape", "bridge"},
    "bench": {"swarmshape/core", "swarmshape", "agent", "world", "bridge", "deploy/launch", "deploy/recording"},
}


def packages() -> dict[str, str]:
    """Package name -> its folder, as pyproject.toml installs them."""
    setup = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = setup["package-dir"]
    out = {}
    for name in setup["packages"]:
        parent, _, leaf = name.rpartition(".")
        out[name] = dirs.get(name) or f"{dirs.get(parent) or out[parent]}/{leaf}"
    return out


def folder_of(module: str, pkgs: dict[str, str]) -> str:
    """The folder of the longest package that holds ``module`` (a module, or a name inside one)."""
    best = max((p for p in pkgs if module == p or module.startswith(p + ".")), key=len)
    return pkgs[best]


def imports(path: Path, package: str) -> list[tuple[int, str]]:
    """Every project name ``path`` imports, absolute, with its line: ``from X import Y`` as ``X.Y``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            out += [(node.lineno, f"{base}.{a.name}") for a in node.names]
    return [(line, name) for line, name in out if name == "swarmshape" or name.startswith("swarmshape.")]


def modules(pkgs: dict[str, str]) -> list[tuple[Path, str]]:
    """Each source file and the package it is in."""
    return [(path, name) for name, folder in pkgs.items() for path in sorted((REPO / folder).glob("*.py"))]


def test_every_folder_with_code_is_a_package_and_has_a_row() -> None:
    pkgs = packages()
    roots = {folder.split("/")[0] for folder in pkgs.values()}
    with_code = {str(p.parent.relative_to(REPO)) for root in roots for p in (REPO / root).rglob("*.py")}
    assert with_code == set(pkgs.values()), "pyproject.toml's packages must list every folder with code"
    assert set(RULES) == with_code, "every folder needs its row in RULES (and in docs/architecture.md)"


def test_each_folder_imports_only_what_its_row_allows() -> None:
    pkgs = packages()
    wrong = {}
    for path, package in modules(pkgs):
        here = folder_of(package, pkgs)
        for line, name in imports(path, package):
            there = folder_of(name, pkgs)
            if there != here and there not in RULES[here]:
                wrong.setdefault(f"{path.relative_to(REPO)}:{line}: {here}/ may not import {there}/", name)
    assert not wrong, "\n".join(f"{where} ({name})" for where, name in wrong.items())


def test_the_rules_have_no_cycle() -> None:
    done: set[str] = set()

    def visit(folder: str, path: tuple[str, ...]) -> None:
        assert folder not in path, " -> ".join((*path, folder))
        if folder not in done:
            for other in RULES[folder]:
                visit(other, (*path, folder))
            done.add(folder)

    for folder in RULES:
        visit(folder, ())


def test_the_docs_draw_the_same_rules() -> None:
    text = (REPO / "docs" / "architecture.md").read_text()
    drawn = {}
    for row in re.findall(r"^\| `([\w/]+)/` \| ([^|]*) \|", text, re.MULTILINE):
        drawn[row[0]] = set(re.findall(r"`([\w/]+)/`", row[1]))
    assert drawn == RULES
