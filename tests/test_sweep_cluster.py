"""``swarm sweep --scheduler``: the runs on a real local Dask cluster (a scheduler and two worker processes, on
loopback), against the same sweep in the local pool; a worker killed mid-sweep; a sweep stopped and resumed."""

from __future__ import annotations

import csv
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import distributed  # the test extra's: a missing install fails here instead of skipping
import pytest

from swarmshape.cli import main as swarm_main
from swarmshape.scenario import dump_toml, load_table
from swarmshape.world import sweep

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
# 2 x 2 cases x 3 seeds of 2 s of the paper's scenario, 1 s warm-up: about 0.2 s of CPU a run
GRID = ["--duration", "2", "--set", "metrics.window_start_s=1", "--set", "radio.loss=0,0.3",
        "--set", "radio.delay_s=0,0.1", "--seeds", "3", "--no-figures"]
RUNS = 12
# the 95 % Wilson score interval of k diverged runs out of 3
WILSON_OF_3 = {0: (0.0, 0.5615), 1: (0.0615, 0.7923), 2: (0.2077, 0.9385), 3: (0.4385, 1.0)}
TIMED = "wall_s"  # the one column that measures the machine, not the run


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def untimed(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k != TIMED} for r in rows]


@pytest.fixture(scope="module")
def cluster():
    """A scheduler and two single-threaded worker processes, on 127.0.0.1, and a client to watch them."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as lc, distributed.Client(lc) as client:
        yield lc.scheduler_address, client


@pytest.fixture(scope="module")
def in_process(tmp_path_factory) -> Path:
    """The sweep in the local pool: what the cluster must reproduce."""
    out = tmp_path_factory.mktemp("pool") / "sw"
    assert swarm_main(["sweep", *GRID, "--jobs", "2", "--quiet", "--out", str(out)]) == 0
    return out


def test_seeds_give_one_row_per_run_and_a_summary_per_case(in_process):
    rows = read_csv(in_process / "sweep.csv")
    assert len(rows) == RUNS and all(r["error"] == "" for r in rows)
    assert [r["seed"] for r in rows] == ["1", "2", "3"] * 4
    summary = read_csv(in_process / "summary.csv")
    assert [(s["radio.loss"], s["radio.delay_s"], s["runs"]) for s in summary] == [
        ("0", "0", "3"), ("0", "0.1", "3"), ("0.3", "0", "3"), ("0.3", "0.1", "3")]
    lossy = [r for r in rows if r["radio.loss"] == "0.3" and r["radio.delay_s"] == "0"]
    mu = sorted(max(float(r["tracking_rms.mu_x"]), float(r["tracking_rms.mu_y"])) for r in lossy)
    assert len(set(mu)) == 3  # the seeds reach the radio: three different runs
    assert float(summary[2]["tracking_mu.median"]) == pytest.approx(mu[1], rel=1e-5)
    assert mu[0] <= float(summary[2]["tracking_mu.p5"]) <= mu[1] <= float(summary[2]["tracking_mu.p95"]) <= mu[2]
    for s in summary:
        k = sum(r["diverged"] == "true" for r in rows if (r["radio.loss"], r["radio.delay_s"])
                == (s["radio.loss"], s["radio.delay_s"]))
        assert int(s["diverged"]) == k and float(s["diverged_share"]) == pytest.approx(k / 3)
        assert (float(s["diverged_ci_low"]), float(s["diverged_ci_high"])) == pytest.approx(WILSON_OF_3[k], abs=1e-4)


def test_a_finished_sweep_run_again_runs_nothing_and_redraws_its_maps(in_process, tmp_path, capsys):
    out = tmp_path / "sw"
    shutil.copytree(in_process, out)
    argv = [a for a in GRID if a != "--no-figures"]
    assert swarm_main(["sweep", *argv, "--stat", "diverged", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"{RUNS} already in" in err and "done" not in err
    assert (out / "sweep.csv").read_text() == (in_process / "sweep.csv").read_text()  # read back, written the same
    assert (out / "sweep_diverged.png").read_bytes()[:4] == b"\x89PNG"
    assert not list(out.glob("sweep_tracking_*.png"))  # --stat diverged: the one map of the diverged share
    assert swarm_main(["sweep", *argv, "--stat", "p95", "--quiet", "--out", str(out)]) == 0
    assert {p.name for p in out.glob("sweep_*.png")} == {"sweep_diverged.png", "sweep_tracking_mu.png",
                                                          "sweep_tracking_theta.png", "sweep_estimator_mu.png",
                                                          "sweep_invariant.png"}


def test_the_cluster_gives_the_rows_of_the_local_pool(cluster, in_process, tmp_path, capsys):
    address, _ = cluster
    out = tmp_path / "sw"
    assert swarm_main(["sweep", *GRID, "--scheduler", address, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"Dask scheduler {address}, 2 workers" in err
    assert len(re.findall(r"^sweep: \d+/12 done", err, re.M)) == RUNS  # streamed back one by one
    assert untimed(read_csv(out / "sweep.csv")) == untimed(read_csv(in_process / "sweep.csv"))
    assert read_csv(out / "summary.csv") == read_csv(in_process / "summary.csv")


def test_a_run_that_fails_on_the_cluster_is_a_row_with_its_error(cluster, tmp_path, capsys):
    """Four robots at random: layout seed 3 leaves robot 2 out of radio range, seed 4 connects them all."""
    address, _ = cluster
    d = {k: v for k, v in load_table(None).items() if k not in ("robots", "graph")}
    scenario = tmp_path / "random4.toml"
    scenario.write_text(dump_toml({**d, "layout": {"kind": "random", "count": 4, "area": 6.0, "seed": 4},
                                   "graph": {"kind": "random_geometric", "radius": 3.0}}))
    out = tmp_path / "sw"
    assert swarm_main(["sweep", str(scenario), "--duration", "2", "--set", "metrics.window_start_s=1",
                       "--set", "radio.loss=0,0.2", "--set", "seed=3,4", "--no-figures", "--scheduler", address,
                       "--out", str(out)]) == 1  # the sweep finished, not every run ran
    assert "case 3 failed: ScenarioError: graph: not connected" in capsys.readouterr().err
    rows = read_csv(out / "sweep.csv")
    assert [(r["radio.loss"], r["seed"], r["error"].split(":")[0]) for r in rows] == [
        ("0", "3", "ScenarioError"), ("0", "4", ""), ("0.2", "3", "ScenarioError"), ("0.2", "4", "")]
    assert all(float(r["tracking_rms.mu_x"]) < 0.5 for r in rows if not r["error"])
    assert [s["failed"] for s in read_csv(out / "summary.csv")] == ["1", "1"]


def _kill_a_busy_worker(client: distributed.Client, killed: list[dict]) -> None:
    """SIGKILL a worker while it holds a run, and wait for the scheduler's record of what it lost; again if the
    kill landed between two runs (the record says it held none)."""
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and not killed:
        busy = [w for w, keys in client.processing().items() if keys]
        if not busy:
            time.sleep(0.01)
            continue
        pid = client.run(os.getpid, workers=busy[:1])[busy[0]]
        os.kill(pid, signal.SIGKILL)
        while time.monotonic() < deadline:
            events = [e for _, e in client.get_events(busy[0]) if e.get("action") == "remove-worker"]
            if events:
                if events[0]["processing-tasks"]:
                    killed.append(events[0])
                break
            time.sleep(0.05)


def test_a_worker_killed_mid_sweep_costs_only_its_run(cluster, in_process, tmp_path):
    address, client = cluster
    out = tmp_path / "sw"
    killed: list[dict] = []
    killer = threading.Thread(target=_kill_a_busy_worker, args=(client, killed), daemon=True)
    killer.start()
    assert swarm_main(["sweep", *GRID, "--scheduler", address, "--quiet", "--out", str(out)]) == 0
    killer.join(timeout=60)
    assert killed, "no worker was killed while it held a run"
    assert untimed(read_csv(out / "sweep.csv")) == untimed(read_csv(in_process / "sweep.csv"))
    client.wait_for_workers(2, timeout=30)  # the nanny restarted it, for the tests after this one


@pytest.mark.parametrize("where", ["pool", "cluster"])
def test_a_stopped_sweep_resumes_without_rerunning_what_it_finished(cluster, in_process, tmp_path, capsys, where):
    address, _ = cluster
    out = tmp_path / "sw"
    argv = ["sweep", *GRID, *(["--scheduler", address] if where == "cluster" else ["--jobs", "2"]), "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", *argv], cwd=REPO, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        for line in proc.stderr:
            if line.startswith("sweep: 4/12 done"):
                break
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C
        rest = proc.stderr.read()
        assert proc.wait(timeout=30) == 130, rest
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "stopped after" in rest and "Traceback" not in rest
    first = read_csv(out / "sweep.csv")
    assert 4 <= len(first) < RUNS and not [r["error"] for r in first if r["error"]]
    written = {r["case"]: (out / "cases" / r["case"] / "summary.json").stat().st_mtime_ns for r in first}

    rc = swarm_main(argv)  # the same command again
    err = capsys.readouterr().err
    assert rc == 0, err
    assert f"{RUNS} runs (1 x 2 x 2 cases x 3 seeds), {len(first)} already in" in err
    ran = re.findall(r"^sweep: (\d+)/12 done", err, re.M)
    assert [int(n) for n in ran] == list(range(len(first) + 1, RUNS + 1))  # only the runs that were missing
    rows = read_csv(out / "sweep.csv")
    assert untimed(rows) == untimed(read_csv(in_process / "sweep.csv"))
    by_case = {r["case"]: r for r in rows}
    for r in first:  # the finished runs were kept, not run again: same row, time and folder
        assert by_case[r["case"]] == r
        assert (out / "cases" / r["case"] / "summary.json").stat().st_mtime_ns == written[r["case"]]


def test_a_bad_scheduler_is_refused_with_what_to_do(tmp_path, capsys, monkeypatch):
    out = tmp_path / "sw"
    for bad, message in [("localhost:8786", "expected a Dask scheduler's address (tcp://HOST:8786)"),
                         ("tcp://127.0.0.1", "expected a Dask scheduler's address"),
                         ("local:0", "expected local:N with N >= 1"), ("local:two", "expected local:N")]:
        assert swarm_main(["sweep", *GRID, "--scheduler", bad, "--out", str(out)]) == 2
        assert message in capsys.readouterr().err
        assert not out.exists()
    assert swarm_main(["sweep", *GRID, "--scheduler", "local:2", "--jobs", "2", "--out", str(out)]) == 2
    assert "--jobs sets the local pool" in capsys.readouterr().err
    monkeypatch.setattr(sweep, "CONNECT_TIMEOUT_S", 1.0)  # nothing listens on port 9 of loopback
    assert swarm_main(["sweep", *GRID, "--scheduler", "tcp://127.0.0.1:9", "--out", str(out)]) == 1
    assert "--scheduler tcp://127.0.0.1:9: no Dask scheduler answered within 1 s" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "distributed", None)  # what an install without the cluster extra sees
    assert swarm_main(["sweep", *GRID, "--scheduler", "local:2", "--out", str(tmp_path / "sw2")]) == 2
    assert "pip install swarmshape[cluster]" in capsys.readouterr().err
