"""``swarm safety``: the hostile scenarios the safety filter must hold in, run in-process (or as real processes).

Each case is a scenario table built from the paper's or from a random layout: every one of the nine robots failing
in turn (a failed robot stops where it is, and the formation's motion carries the others through its place), the
same over a radio of 100 +- 20 ms and 20 % loss, a robot failing far ahead of the others where none of them hears
it by cells, random starts of 9 to 49 robots, a shape squeezed below what the
robots can take, a robot joining on the formation's path, a mission that turns the formation back on itself, a
fence across the road and an obstacle on it. A case passes when no two robots came closer than
min_separation_m less 2 cm, the world counted no collision, fence violation or obstacle hit, and no robot was held
back for more than 10 s at a stretch (docs/safety.md).
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from swarmshape.cli import UsageError
from swarmshape.metrics import summarize
from swarmshape.scenario import dump_toml, from_dict, load_table, safety_warnings

from .sim import SimOptions, simulate

TOLERANCE_M = 0.02  # below the separation: the filter works on a tick's straight motion, the car drives an arc
MOST_BLOCKED_S = 10.0  # the longest a robot may be held back at a stretch (a stall, not a detour)
LOSSY_RADIO = {"delay_s": 0.1, "jitter_s": 0.02, "loss": 0.2}


def _paper(**changes: Any) -> dict[str, Any]:
    t = load_table(None)
    t.update({"duration_s": 40.0, "metrics": {"window_start_s": 30.0}, "faults": []})
    t.update(changes)
    t["safety"] = {"enabled": True, **t.get("safety", {})}
    return t


def _random(seed: int) -> dict[str, Any]:
    """``9 + 40 (seed - 1) / 19`` robots (9 to 49 over seeds 1 to 20) at random on a square of about 2 m per robot,
    a random geometric graph, a slow line and one robot failing."""
    n = 9 + round(40 * (seed - 1) / 19)
    side = 2.0 * np.sqrt(n)
    spread = side**2 / 12  # the variance of a uniform layout along each axis
    return {"name": f"random-{seed}", "duration_s": 20.0, "metrics": {"window_start_s": 10.0},
            "layout": {"kind": "random", "count": n, "seed": seed, "area": side},
            "graph": {"kind": "random_geometric", "radius": 4.0},
            "trajectory": {"kind": "line", "origin": [side / 2, side / 2], "heading": 0.3 * seed, "speed": 0.5,
                           "s1": spread, "s2": spread},
            "faults": [{"kind": "disable", "at": 8.0, "robot": 1 + seed % n}], "safety": {"enabled": True}}


def cases() -> dict[str, dict[str, Any]]:
    """Every case of the suite, by name: its scenario table."""
    out: dict[str, dict[str, Any]] = {}
    for r in range(1, 10):
        out[f"fail-{r}"] = _paper(faults=[{"kind": "disable", "at": 20.0, "robot": r}])
        out[f"fail-{r}-lossy"] = _paper(faults=[{"kind": "disable", "at": 20.0, "robot": r}], radio=LOSSY_RADIO)
    for seed in range(1, 21):
        out[f"random-{seed}"] = _random(seed)
    out["failed-on-path"] = _paper(duration_s=15.0, metrics={"window_start_s": 10.0},  # robots a cell away from it
                                   faults=[{"kind": "disable", "at": 5.0, "robot": 9}])
    robots = [dict(r) for r in load_table(None)["robots"]]
    robots[-1] = {**robots[-1], "state": [20.0, 1.0, 1.2, 0.0]}  # on the road 11 m ahead: beyond every robot's cells
    out["fail-unheard"] = _paper(robots=robots, duration_s=20.0, metrics={"window_start_s": 15.0},
                                 faults=[{"kind": "disable", "at": 1.0, "robot": 9}])
    out["squeezed"] = _paper(trajectory={"kind": "winding_road", "s1": 0.15, "s2": 0.15})
    robots = [dict(r) for r in load_table(None)["robots"]]
    robots[-1] = {**robots[-1], "state": [36.0, 1.0, 1.2, 0.0], "join_at": 25.0}  # on the road, ahead of the swarm
    out["join-on-path"] = _paper(robots=robots)
    out["reverse"] = _paper(duration_s=60.0, metrics={"window_start_s": 50.0},
                            trajectory={"kind": "waypoints", "points": [[4.0, 0.0], [30.0, 0.0], [4.0, 0.0]],
                                        "speed": 1.0, "s1": 9.0, "s2": 4.0})
    out["fence-across-road"] = _paper(duration_s=50.0, safety={"fence": [[-5.0, -14.0], [70.0, -14.0],
                                                                         [70.0, 12.0], [-5.0, 12.0]]})
    out["obstacle-on-road"] = _paper(obstacles=[{"kind": "circle", "centre": [34.0, -2.79], "radius_m": 0.5}])
    for name, t in out.items():
        t["name"] = name
    return out


# the cases the test suite runs in-process (a few of each kind: the full suite is `swarm safety`)
QUICK = ("fail-4", "fail-7", "fail-8", "fail-7-lossy", "failed-on-path", "fail-unheard", "random-1", "random-20",
         "squeezed", "join-on-path", "reverse", "fence-across-road", "obstacle-on-road")

COLUMNS = ("case", "robots", "how", "min_separation_m", "collisions", "fence_violations", "obstacle_hits",
           "blocked_longest_s", "blocked_robot_s", "tracking_rms_mu", "passed", "warnings")


def judge(name: str, table: dict[str, Any], summary: dict[str, Any], how: str) -> dict[str, Any]:
    """The suite's row of one run: the contact facts, and whether they meet what the filter promises."""
    sc = from_dict(table)
    ok = (summary["min_separation_m"] is not None
          and summary["min_separation_m"] >= sc.safety.min_separation - TOLERANCE_M
          and summary["collisions"] == 0 and summary["fence_violations"] == 0 and summary["obstacle_hits"] == 0
          and summary["blocked_longest_s"] <= MOST_BLOCKED_S)
    rms = summary["tracking_rms"]
    return {"case": name, "robots": summary["robots"], "how": how,
            **{k: summary[k] for k in COLUMNS[3:9]},
            "tracking_rms_mu": float(np.hypot(*(np.nan if rms[k] is None else rms[k] for k in ("mu_x", "mu_y")))),
            "passed": bool(ok), "warnings": " | ".join(safety_warnings(sc))}


def run_in_process(name: str, table: dict[str, Any]) -> dict[str, Any]:
    """One case in the simulator at the agents' rate (``swarm sim --mode rate``)."""
    sc = from_dict(table)
    res = simulate(sc, SimOptions(mode="rate"))
    summary = summarize(res.series, scenario=sc.name, duration_s=sc.duration_s, rate_hz=res.rate_hz,
                        wall_s=res.wall_s, metric_start_s=sc.metric_start_s, safety=(sc.safety, sc.radii))
    return judge(name, table, summary, "in-process")


def run_as_processes(name: str, table: dict[str, Any], out: Path, extra: list[str] = ()) -> dict[str, Any]:
    """One case as real processes (``swarm run``: a router, the world, the recorder and one agent per robot)."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "scenario.toml"
    path.write_text(dump_toml(table))
    cmd = [sys.executable, "-m", "swarmshape.cli", "run", str(path), "--out", str(out), "--no-figures", "--quiet",
           *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0 or not (out / "summary.json").exists():
        raise RuntimeError(f"{name}: swarm run exited {proc.returncode}: {proc.stderr[-2000:]}")
    return judge(name, table, json.loads((out / "summary.json").read_text()), "processes")


def _one(item: tuple[str, dict[str, Any]]) -> dict[str, Any]:
    name, table = item
    return _row_of(name, "in-process", run_in_process, name, table)


def _row_of(name: str, how: str, run_case: Any, *args: Any) -> dict[str, Any]:
    """``run_case(*args)``'s row; a case that fails to run is a failed row, not a lost suite."""
    try:
        return run_case(*args)
    except Exception as exc:  # noqa: BLE001 - whatever stopped the run is that row's error
        return {"case": name, "robots": None, "how": how, "passed": False, "warnings": f"{type(exc).__name__}: {exc}"}


def write_table(rows: list[dict[str, Any]], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "safety.csv", "w", newline="") as f:
        w = csv.DictWriter(f, COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def format_row(r: dict[str, Any]) -> str:
    if r.get("min_separation_m") is None:
        return f"{r['case']:>18}  {r['how']:>10}  FAILED TO RUN: {r['warnings']}"
    return (f"{r['case']:>18}  {r['how']:>10}  {r['robots']:>3} robots  closest {r['min_separation_m']:6.3f} m  "
            f"contacts {r['collisions']}/{r['fence_violations']}/{r['obstacle_hits']}  "
            f"held back longest {r['blocked_longest_s']:5.2f} s ({r['blocked_robot_s']:6.2f} robot-s)  "
            f"centre RMS {r['tracking_rms_mu']:.4f} m  {'ok' if r['passed'] else 'FAILED'}")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("safety", help="run the hostile scenarios of the safety filter",
                       description=__doc__.split("\n\n")[1].replace("\n", " "))
    p.add_argument("--out", type=Path, required=True, help="folder for safety.csv (and the process runs)")
    p.add_argument("--cases", default="", help="comma-separated case names (default: all; --list shows them)")
    p.add_argument("--list", action="store_true", help="list the cases and exit")
    p.add_argument("--processes", default="",
                   help="comma-separated cases to run again as real processes (swarm run), one after another")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="in-process cases at a time")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall second of the process runs (swarm run --speed): below 1 for "
                        "swarms of more agents than the machine ticks in real time")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    every = cases()
    if args.list:
        print("\n".join(every))
        return 0
    names = [c for c in args.cases.split(",") if c] or list(every)
    procs = [c for c in args.processes.split(",") if c]
    unknown = sorted(set(names + procs) - set(every))
    if unknown:
        raise UsageError(f"unknown case(s) {unknown}; swarm safety --out DIR --list shows them")
    if args.jobs < 1:
        raise UsageError("--jobs must be >= 1")
    if not 0 < args.speed <= 100:
        raise UsageError(f"--speed {args.speed:g}: expected a pace in (0, 100]")
    extra = [] if args.speed == 1.0 else ["--speed", f"{args.speed:g}"]
    t0 = time.monotonic()
    rows: list[dict[str, Any]] = []
    with mp.get_context("spawn").Pool(min(args.jobs, len(names))) as pool:
        for row in pool.imap(_one, [(n, every[n]) for n in names]):
            rows.append(row)
            print(f"[{len(rows)}/{len(names) + len(procs)}, {time.monotonic() - t0:5.0f} s] {format_row(row)}",
                  flush=True)
    for name in procs:
        rows.append(_row_of(name, "processes", run_as_processes, name, every[name], args.out / "runs" / name,
                            extra))
        print(f"[{len(rows)}/{len(names) + len(procs)}, {time.monotonic() - t0:5.0f} s] {format_row(rows[-1])}",
              flush=True)
    write_table(rows, args.out)
    failed = [r["case"] + " (" + r["how"] + ")" for r in rows if not r["passed"]]
    print(f"safety: {len(rows) - len(failed)} of {len(rows)} runs held; wrote {args.out / 'safety.csv'}"
          + (f"; FAILED: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0

