"""The wheel installs one name, and ``swarm`` runs from it in a fresh virtualenv outside the checkout.

The wheel is built from a copy of the tracked files (so nothing untracked can make it work), by pip with
its usual build isolation (setuptools from pip's configured index). The fresh virtualenv gets the wheel with
``--no-deps`` and finds the already-installed dependencies through a ``.pth`` line naming this venv's
site-packages: a plain path, not a site directory, so this checkout's editable install (a ``.pth``
hook there) is not processed and ``swarmshape`` can come only from the wheel.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def run(argv: list[str], cwd: Path, timeout: float = 120) -> str:
    p = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{argv} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
    return p.stdout + p.stderr


@pytest.mark.slow
def test_wheel_in_a_fresh_virtualenv(tmp_path: Path) -> None:
    src = tmp_path / "src"
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    for name in filter(None, tracked.decode().split("\0")):
        if (REPO / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, src / name)
    wheels = tmp_path / "wheels"
    run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", ".", "-w", str(wheels)],
        src)
    (wheel,) = wheels.glob("swarmshape-*.whl")
    with zipfile.ZipFile(wheel) as z:
        tops = {n.split("/", 1)[0] for n in z.namelist()}
    assert tops == {"swarmshape", wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1] + ".dist-info"}, tops

    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path)
    vpy = venv / "bin" / "python"
    site = Path(run([str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path).strip())
    (site / "_swarmshape_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    before = set(p.name for p in site.iterdir())
    run([sys.executable, "-m", "pip", "--python", str(vpy), "install", "--no-deps", "--no-index", "-q", str(wheel)],
        tmp_path)
    added = set(p.name for p in site.iterdir()) - before
    assert {n for n in added if not n.endswith(".dist-info")} == {"swarmshape"}, added
    for generic in ("agent", "world", "bridge", "deploy", "bench", "tools"):
        assert not (site / generic).exists()

    work = tmp_path / "elsewhere"
    work.mkdir()
    swarm = venv / "bin" / "swarm"
    where = run([str(vpy), "-c", "import swarmshape.deploy.viewing.scene as m; print(m.__file__)"], work).strip()
    assert Path(where).is_relative_to(site), where  # the wheel's copy, not the checkout's
    assert run([str(swarm), "--version"], work).strip() == f"swarmshape {_version()}"
    out = run([str(swarm), "sim", "--mode", "rate", "--duration", "31", "--out", "sim", "--no-figures", "--quiet"],
              work)
    assert (work / "sim" / "summary.json").exists(), out  # 31 s: the paper scenario's metric window starts at 30 s


def _version() -> str:
    import tomllib

    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
