"""``swarm bench --largest RATES``: the largest swarm of real processes this machine holds at each rate.

A trial runs N robots on a grid graph, following a line at 0.5 m/s. This is the scale scenario of
docs/network.md (``scenarios/grid49-line.toml`` with ``layout.count = N``), run as processes by
bench/processes.py with the clock held at the rate asked, for a short mission. A size holds when no agent
skipped :data:`HOLD_SKIPPED_PCT` of its ticks or more over the second half of the mission: the rate is what a
started swarm sustains (the start, every agent's first ticks at once, stalled a 16-robot run at 20 Hz for one
300-450 ms tick: 5-9 skipped ticks of 280 each, reported apart). N doubles from :data:`START` while it holds; then the
interval between the last size that held and the first that did not is halved, down to ``resolution`` robots.
Each size is tried once. On a shared machine, read the result as that run's, with the load it ran under.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from swarmshape.scenario import dump_toml, from_dict

from .processes import bench_processes

HOLD_SKIPPED_PCT = 1.0  # a size holds when its worst agent skipped less than this share of its ticks
START = 4


def largest_holding(holds: Callable[[int], bool], start: int = START, cap: int = 64,
                    resolution: int = 2) -> int | None:
    """The largest ``n`` in ``[start, cap]`` with ``holds(n)``, to within ``resolution``. ``holds`` is taken as
    monotone (a machine that holds n robots holds fewer). Doubling, then bisection; None if ``start`` fails."""
    if not holds(start):
        return None
    lo, hi = start, None
    while hi is None:
        n = min(2 * lo, cap)
        if n == lo:
            return lo
        if holds(n):
            lo = n
        else:
            hi = n
    while hi - lo > resolution:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if holds(mid) else (lo, mid)
    return lo


def grid_table(n: int, rate_hz: float, duration_s: float) -> dict[str, Any]:
    """The scale scenario with ``n`` robots at ``rate_hz``: the line starts at the grid's own shape."""
    table = {
        "name": f"grid{n}", "duration_s": duration_s, "metrics": {"window_start_s": duration_s / 2},
        "rates": {"control_hz": rate_hz},
        "layout": {"kind": "grid", "count": n, "spacing": 2.0},
        "graph": {"kind": "grid"},
        "trajectory": {"kind": "line", "speed": 0.5},
    }
    shape = from_dict(table).initial_shape()
    table["trajectory"] |= {"origin": [float(shape[0]), float(shape[1])], "heading": 0.0,
                            "s2": max(float(shape[3]), 1.0), "s1": max(float(shape[4]), 1.0)}
    return table


def bench_largest(rate_hz: float, duration_s: float = 12.0, cap: int = 64, resolution: int = 2,
                  out: Path | None = None, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Search the largest grid swarm that holds ``rate_hz``; one row with every trial's numbers."""
    out = Path(out or tempfile.mkdtemp(prefix="swarm-largest-"))
    trials: list[dict[str, Any]] = []

    def holds(n: int) -> bool:
        folder = out / f"{rate_hz:g}hz-{n}"
        folder.mkdir(parents=True, exist_ok=True)
        src = folder / "grid.toml"
        src.write_text(dump_toml(grid_table(n, rate_hz, duration_s)))
        r = bench_processes(str(src), duration_s, folder / "run")
        steady = r["skipped_pct_max_steady"]
        ok = steady is not None and steady < HOLD_SKIPPED_PCT and not r["failures"]
        trials.append({"robots": n, "skipped_pct_max_steady": steady, "skipped_pct_max": r["skipped_pct_max"],
                       "load_avg": r["load_avg"], "all_processes_cores": r["all_processes_cores"], "holds": ok})
        say(f"largest: {n} agents at {rate_hz:g} Hz: worst agent skipped {steady} % of its ticks over the second "
            f"half ({r['skipped_pct_max']} % over the run), {r['all_processes_cores']} cores, load {r['load_avg']}: "
            f"{'holds' if ok else 'does not hold'}")
        return ok

    n = largest_holding(holds, cap=cap, resolution=resolution)
    return {"case": f"largest:{rate_hz:g}Hz", "rate_hz": rate_hz, "largest": n, "cap": cap,
            "resolution": resolution, "sim_s": duration_s, "hold_skipped_pct": HOLD_SKIPPED_PCT, "trials": trials}
