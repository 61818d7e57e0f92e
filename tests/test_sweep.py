"""``swarm sweep``: a real grid of in-process simulations, one process per case, and its CSV, folders and PNGs."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from swarmshape.cli import UsageError
from swarmshape.cli import main as swarm_main
from swarmshape.metrics import summarize
from swarmshape.scenario import ScenarioError, from_dict, load_table
from swarmshape.world.sim import SimOptions, simulate
from swarmshape.world.sweep import build_cases, divergence, flatten, parse_set, set_path, split_values

REPO = Path(__file__).resolve().parents[1]
SHORT = ["--duration", "3", "--set", "metrics.window_start_s=1.5"]  # 3 s of the paper's scenario, 2 s warm-up


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_values_are_toml_split_at_top_level_commas():
    assert split_values('0,0.1, 2') == ["0", "0.1", "2"]
    assert split_values('[2.5,2.5,3,0.06,0.08],[5,5,6,0.06,0.08]') == ["[2.5,2.5,3,0.06,0.08]", "[5,5,6,0.06,0.08]"]
    assert split_values('"a,b",{kind="hold", start=1}') == ['"a,b"', '{kind="hold", start=1}']
    axis = parse_set('gains.kbar=[2.5,2.5,3,0.06,0.08],[5,5,6,0.06,0.08]')
    assert axis.values == ([2.5, 2.5, 3, 0.06, 0.08], [5, 5, 6, 0.06, 0.08])
    assert parse_set("layout.kind=grid,\"random\"").values == ("grid", "random")  # bare words are strings
    assert parse_set("radio.loss=0,1e-1,true").values == (0, 0.1, True)
    for bad in ("radio.loss", "radio.loss=", "radio..loss=1", "=1", "radio.loss=0,,1", "radio.loss=1,1"):
        with pytest.raises(UsageError):
            parse_set(bad)


def test_the_sweep_imports_no_dask_until_a_scheduler_is_asked_for():
    code = "import sys, swarmshape.world.sweep; print(sorted(m for m in sys.modules if m.split('.')[0] in " \
           "('dask', 'distributed')))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == "[]\n"


def test_set_path_creates_tables_indexes_lists_and_refuses_to_descend_into_a_value():
    d = load_table(None)
    set_path(d, ("radio", "delay_s"), 0.1)  # the paper's table has no [radio]
    set_path(d, ("faults", "0", "at"), 12.0)
    sc = from_dict(d)
    assert sc.radio.delay_s == 0.1 and sc.faults[0].at == 12.0
    with pytest.raises(ScenarioError, match="faults.1: faults is a list of 1"):
        set_path(d, ("faults", "1", "at"), 1.0)
    with pytest.raises(ScenarioError, match="duration_s is a value, not a table"):
        set_path(d, ("duration_s", "x"), 1.0)


def test_two_by_two_sweep_writes_one_row_per_case_folders_and_heat_maps(tmp_path, capsys):
    out = tmp_path / "sw"
    rc = swarm_main(["sweep", *SHORT, "--set", "radio.delay_s=0,0.2", "--set", "radio.loss=0,0.5",
                     "--jobs", "2", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    # one line per finished run: its values and seed, and whether it diverged
    assert re.search(r"sweep: 4/4 done, eta 0 s: case \d \(metrics.window_start_s=1.5 radio.delay_s=\S+ "
                     r"radio.loss=\S+ seed=1\) (ok|diverged: )", err)
    rows = read_csv(out / "sweep.csv")
    cols = list(rows[0])
    assert cols[:5] == ["case", "metrics.window_start_s", "radio.delay_s", "radio.loss", "seed"]
    assert cols[-3:] == ["diverged", "diverged_by", "error"]
    for c in ("tracking_rms.mu_x", "tracking_rms.theta", "estimator_max_error.mu_y", "invariant_max_abs.q_x",
              "invariant_p99", "saturated_ticks", "wall_s"):
        assert c in cols
    assert [(r["case"], r["radio.delay_s"], r["radio.loss"]) for r in rows] == [
        ("1", "0", "0"), ("2", "0", "0.5"), ("3", "0.2", "0"), ("4", "0.2", "0.5")]
    for r in rows:
        assert r["error"] == ""
        summary = json.loads((out / "cases" / r["case"] / "summary.json").read_text())
        flat = flatten(summary)
        for k in ("tracking_rms.mu_x", "tracking_rms.s1", "estimator_max_error.theta", "invariant_p99"):
            assert float(r[k]) == pytest.approx(flat[k], rel=1e-5, abs=1e-300)
        assert r["diverged"] == ("true" if divergence(flat) else "false")  # the one rule, applied to the summary
        case_sc = tomllib.loads((out / "cases" / r["case"] / "scenario.toml").read_text())
        assert case_sc["radio"]["delay_s"] == float(r["radio.delay_s"])
        assert case_sc["radio"]["loss"] == float(r["radio.loss"])
        assert case_sc["duration_s"] == 3.0
    # the healthy corner tracks (measured 0.018 m, 0.0014 rad over t in [1.5, 3] s); the settings reach the runs
    assert rows[0]["diverged"] == "false" and float(rows[0]["tracking_rms.mu_x"]) < 0.1
    assert len({r["tracking_rms.mu_x"] for r in rows}) > 1
    # case 1 is exactly what the simulator gives for that scenario run directly
    d = tomllib.loads((out / "cases" / "1" / "scenario.toml").read_text())
    sc = from_dict(d)
    res = simulate(sc, SimOptions(mode="rate"))
    direct = summarize(res.series, scenario=sc.name, duration_s=sc.duration_s, rate_hz=res.rate_hz,
                       wall_s=res.wall_s, metric_start_s=sc.metric_start_s)
    assert float(rows[0]["tracking_rms.mu_x"]) == pytest.approx(direct["tracking_rms"]["mu_x"], rel=1e-5)
    for stem in ("tracking_mu", "tracking_theta", "estimator_mu", "invariant"):
        png = out / f"sweep_{stem}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["cases"] == 4 and meta["set"]["radio.loss"] == ["0", "0.5"]
    # a second sweep into the same folder is refused instead of mixing old and new cases
    assert swarm_main(["sweep", *SHORT, "--set", "radio.loss=0", "--out", str(out)]) == 2
    assert "already holds a sweep" in capsys.readouterr().err


@pytest.mark.parametrize("argv, code, message", [
    ([*SHORT, "--set", "radio.jiter_s=0,0.1"], 1, "--set radio.jiter_s=0: radio: unknown key(s) ['jiter_s']"),
    ([*SHORT, "--set", "radio.loss=0,1.5"], 1, "--set radio.loss=1.5: radio.loss: must be <= 1.0"),
    ([*SHORT, "--set", "estimator.beta=0.5,fast"], 1,
     "--set estimator.beta=fast: estimator.beta: expected a finite number"),
    ([*SHORT, "--set", "gains.kbar=[1,2,3]"], 1, "gains.kbar: expected a list of 5 finite numbers"),
    ([*SHORT, "--set", "faults.4.at=1"], 1, "faults.4: faults is a list of 1"),
    # each value is valid on its own, one combination is not
    (["--duration", "4", "--set", "duration_s=4,2", "--set", "metrics.window_start_s=1.5,3"], 1,
     "the case duration_s=2, metrics.window_start_s=3: metrics.window_start_s = 3.0 must be below duration_s"),
    ([*SHORT, "--set", "radio.loss"], 2, "expected KEY=V1,V2"),
    ([*SHORT, "--set", "radio.loss=0,0.1", "--mode", "reference"], 2, "radio keys and --seeds have no effect"),
    ([*SHORT, "--set", "radio.loss=0", "--jobs", "0"], 2, "--jobs must be >= 1"),
    ([*SHORT, "--set", "metrics.window_start_s=2"], 2, "a key is given twice"),
    ([*SHORT, "--seeds", "0"], 2, "--seeds must be >= 1"),
    ([*SHORT, "--set", "seed=1,x"], 2, "--set seed=1,x: seeds are whole numbers >= 0"),
    ([*SHORT, "--set", "seed=1,-2"], 2, "seeds are whole numbers >= 0"),
    ([*SHORT, "--seeds", "2", "--set", "seed=1,2"], 2, "--seeds N and --set seed=... both give the seeds"),
    ([*SHORT, "--seeds", "2", "--mode", "reference"], 2, "the seeds have no effect"),
    ([*SHORT, "--seeds", "2", "--set", "radio.seed=4"], 2, "the seeds have no effect"),
    (["--duration", "3"], 2, "nothing to sweep: give --set KEY=V1,V2,... or --seeds N"),
])
def test_a_bad_set_is_refused_before_any_case_runs(tmp_path, capsys, argv, code, message):
    out = tmp_path / "sw"
    assert swarm_main(["sweep", *argv, "--out", str(out)]) == code
    assert message in capsys.readouterr().err
    assert not out.exists()


def random_layout_table() -> dict:
    """The paper's scenario with four robots placed at random on a ring."""
    d = {k: v for k, v in load_table(None).items() if k not in ("robots", "graph")}
    return {**d, "layout": {"kind": "random", "count": 4, "area": 4.0, "seed": 7}, "graph": {"kind": "ring"}}


def test_a_runs_seed_is_its_radio_and_layout_seed_unless_a_set_gives_them():
    base = random_layout_table()
    runs = build_cases(base, [], [1, 2, 3], "rate")
    assert [(c.seed, c.table["radio"]["seed"], c.table["layout"]["seed"]) for c in runs] == [(1, 1, 1), (2, 2, 2),
                                                                                             (3, 3, 3)]
    starts = {tuple(r.state for r in from_dict(c.table).robots) for c in runs}
    assert len(starts) == 3  # three layouts
    # a key given with --set is the user's: the seed sets only the other one
    runs = build_cases(base, [parse_set("radio.seed=5")], [1, 2], "rate")
    assert [(c.table["radio"]["seed"], c.table["layout"]["seed"]) for c in runs] == [(5, 1), (5, 2)]
    # a perfect network has no radio seed: the seeds are layouts
    runs = build_cases(base, [], [1, 2], "reference")
    assert [("radio" in c.table, c.table["layout"]["seed"]) for c in runs] == [(False, 1), (False, 2)]
    # no seeds: the scenario's own, untouched
    (run,) = build_cases(base, [], None, "rate")
    assert run.table == base and run.seed == 1


def test_a_case_that_fails_is_an_error_row_and_the_others_run(tmp_path, capsys):
    out = tmp_path / "sw"
    (out / "cases").mkdir(parents=True)
    (out / "cases" / "2").write_text("in the way: case 2 cannot make its folder\n")
    rc = swarm_main(["sweep", *SHORT, "--set", "estimator.beta=0.5,0.7,1.0", "--no-figures", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1  # the sweep finished, but not every case ran
    rows = read_csv(out / "sweep.csv")
    assert [r["estimator.beta"] for r in rows] == ["0.5", "0.7", "1.0"]
    assert rows[1]["error"].startswith(("FileExistsError", "NotADirectoryError")) and rows[1]["diverged"] == ""
    assert rows[1]["tracking_rms.mu_x"] == ""
    assert "case 2 failed" in err
    for r in (rows[0], rows[2]):
        assert r["error"] == "" and math.isfinite(float(r["tracking_rms.mu_x"]))
        assert (out / "cases" / r["case"] / "summary.json").is_file()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def test_ctrl_c_stops_the_running_cases_and_keeps_the_finished_rows(tmp_path):
    out = tmp_path / "sw"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmshape.cli", "sweep", "--duration", "30", "--set", "metrics.window_start_s=15",
         "--set", "estimator.beta=0.3,0.4,0.5,0.6,0.7,0.8", "--jobs", "2", "--no-figures", "--out", str(out)],
        cwd=REPO, env=env, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        for line in proc.stderr:
            if re.match(r"sweep: [1-5]/6 done", line):  # a case is in; the next ones are running
                break
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole foreground group
        rest = proc.stderr.read()
        assert proc.wait(timeout=20) == 130, rest
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "stopped after" in rest and "Traceback" not in rest and "Warning" not in rest
    rows = read_csv(out / "sweep.csv")
    assert 1 <= len(rows) < 6
    assert all(r["error"] == "" for r in rows)
    deadline = time.monotonic() + 5.0  # the forkserver leaves when its parent has gone
    while _group_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _group_alive(proc.pid), "a case process outlived the sweep"
