"""``swarm sweep``: the in-process simulator over a grid of scenario values, in parallel.

Each ``--set KEY=V1,V2,...`` names a scenario key in dotted form (``radio.delay_s``, ``estimator.beta``,
``faults.0.at``) and its values, each parsed as a TOML value. The cases are the Cartesian product of the
values (times ``--seeds`` radio seeds). Every case table goes through the scenario's own validation
(:func:`swarmshape.scenario.from_dict`) before any case runs, so this module knows no list of keys: a key
the scenario format gains is sweepable as soon as it validates.

Each case runs in its own process (at most ``--jobs`` at a time) so that one case that raises or dies is
one error row, and Ctrl-C can stop the running ones at once. Results: ``DIR/sweep.csv`` (one row per
case), ``DIR/cases/<n>/`` (summary.json and the case's scenario.toml, runnable with ``swarm sim``),
``DIR/sweep.json`` (what was swept) and heat maps of the main metrics (:func:`plot_sweep`).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import itertools
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import textwrap
import time
import tomllib
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from swarmshape.cli import UsageError
from swarmshape.metrics import summarize, write_summary
from swarmshape.scenario import ScenarioError, dump_toml, from_dict, load_table, override_table

from .sim import MODES, SimOptions, simulate
from .sim_cli import summary_extra

# A case has diverged when one of these summary numbers is above its bound, or any tracking or estimator
# number (tracking_rms.*, estimator_max_error.*, invariant_*) is not finite. The paper's scenario at 50 Hz
# measures 0.008 m, 0.004 rad, 2 and 1 m^2 and an estimator error of 0.14 m (README, "Measured results").
# The spreads converge slowly (time constants 12-17 s): a healthy 3 s run of the paper's scenario still measures
# 7.6 and 9.3 m^2, so their bound is an error larger than the desired spreads themselves (10.5, 13.6 m^2).
DIVERGED_ABOVE: dict[str, tuple[float, str]] = {
    "tracking_rms.mu_x": (1.0, "m"),
    "tracking_rms.mu_y": (1.0, "m"),
    "tracking_rms.theta": (0.5, "rad"),
    "tracking_rms.s2": (20.0, "m^2"),
    "tracking_rms.s1": (20.0, "m^2"),
    "estimator_max_error.mu_x": (2.0, "m"),
    "estimator_max_error.mu_y": (2.0, "m"),
}
FINITE_PREFIXES = ("tracking_rms.", "estimator_max_error.", "invariant_")
DIVERGED_HELP = textwrap.fill(
    "A case has diverged (the CSV's diverged column) when any tracking or estimator number (tracking_rms.*, "
    "estimator_max_error.*, invariant_*) is not finite or one of these is above its bound: "
    + ", ".join(f"{k} > {v:g} {unit}" for k, (v, unit) in DIVERGED_ABOVE.items())
    + ". The diverged_by column names what a case crossed.", width=100)


# ----------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class Axis:
    """One ``--set``: a dotted key and its values (``texts`` as typed, ``values`` as parsed)."""

    key: str
    path: tuple[str, ...]
    texts: tuple[str, ...]
    values: tuple[Any, ...]


@dataclass
class Case:
    n: int  # 1-based, the folder cases/<n>
    texts: dict[str, str]  # key -> value as typed
    table: dict
    seed: int | None  # radio seed (rate mode), None in reference mode


def split_values(text: str) -> list[str]:
    """Split ``V1,V2,...`` at the commas outside brackets, braces and quotes (``[1,2],[3,4]`` is two values)."""
    out, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur.strip())
            cur = ""
            continue
        cur += ch
    out.append(cur.strip())
    return out


def parse_value(text: str) -> Any:
    """A TOML value (number, boolean, list, inline table, quoted string); other text is a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_set(spec: str) -> Axis:
    key, eq, rhs = spec.partition("=")
    key = key.strip()
    if not eq or not key:
        raise UsageError(f"--set {spec!r}: expected KEY=V1,V2,... (e.g. radio.delay_s=0,0.1,0.2)")
    path = tuple(key.split("."))
    if not all(path):
        raise UsageError(f"--set {spec!r}: {key!r} is not a dotted key like radio.delay_s")
    texts = split_values(rhs)
    if any(not t for t in texts):
        raise UsageError(f"--set {spec!r}: empty value (values are separated by commas)")
    if len(set(texts)) != len(texts):
        raise UsageError(f"--set {spec!r}: a value is given twice")
    return Axis(key, path, tuple(texts), tuple(parse_value(t) for t in texts))


def set_path(table: dict, path: tuple[str, ...], value: Any) -> None:
    """Set ``table[a][b]... = value``, creating missing tables; a list is indexed by a number (``faults.0.at``)."""
    node: Any = table
    for depth, part in enumerate(path):
        last = depth == len(path) - 1
        where = ".".join(path[:depth + 1])
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ScenarioError(f"{where}: {'.'.join(path[:depth])} is a list of {len(node)}; "
                                    f"expected an index 0..{len(node) - 1}")
            idx: Any = int(part)
        elif isinstance(node, dict):
            idx = part
            if not last and idx not in node:
                node[idx] = {}
        else:
            raise ScenarioError(f"{where}: {'.'.join(path[:depth])} is a value, not a table")
        if last:
            node[idx] = value
        else:
            node = node[idx]


def _with(base: dict, assignments: list[tuple[Axis, int]]) -> dict:
    d = copy.deepcopy(base)
    for axis, k in assignments:
        set_path(d, axis.path, copy.deepcopy(axis.values[k]))
    return d


def build_cases(base: dict, axes: list[Axis], seeds: int, mode: str) -> list[Case]:
    """Every case of the grid, each validated; raises :class:`ScenarioError` naming the key before any runs."""
    keys = [a.key for a in axes]
    if len(set(keys)) != len(keys):
        raise UsageError(f"--set: a key is given twice: {sorted({k for k in keys if keys.count(k) > 1})}")
    if mode == "reference":
        radio = [k for k in keys if k == "radio" or k.startswith("radio.")]
        if radio or seeds > 1:
            raise UsageError("--mode reference simulates a perfect network: radio keys and --seeds have no effect "
                             f"there ({', '.join(radio) or f'--seeds {seeds}'}); use --mode rate")

    def check(pairs: list[tuple[Axis, int]], what: str) -> None:
        try:
            from_dict(_with(base, pairs))
        except ScenarioError as exc:
            raise ScenarioError(f"{what}: {exc}") from None

    first = [(a, 0) for a in axes]
    try:
        from_dict(_with(base, first))
    except ScenarioError as exc:
        # name the one --set without which the first case would be valid, if there is one
        for i, axis in enumerate(axes):
            try:
                from_dict(_with(base, first[:i] + first[i + 1:]))
            except ScenarioError:
                continue
            raise ScenarioError(f"--set {axis.key}={axis.texts[0]}: {exc}") from None
        raise ScenarioError(("the case " + ", ".join(f"{a.key}={a.texts[0]}" for a in axes) if axes
                             else "the scenario") + f": {exc}") from None
    # each value with the others at their first, so that a bad value is reported with its own key
    for i, axis in enumerate(axes):
        for k, text in enumerate(axis.texts[1:], start=1):
            check(first[:i] + [(axis, k)] + first[i + 1:], f"--set {axis.key}={text}")
    cases = []
    for combo in itertools.product(*(range(len(a.values)) for a in axes)):
        pairs = list(zip(axes, combo, strict=True))
        table = _with(base, pairs)
        texts = {a.key: a.texts[k] for a, k in pairs}
        try:
            sc = from_dict(table)
        except ScenarioError as exc:
            raise ScenarioError(f"the case {', '.join(f'{k}={v}' for k, v in texts.items())}: {exc}") from None
        for s in range(seeds):
            cases.append(Case(len(cases) + 1, texts, table, sc.radio.seed + s if mode == "rate" else None))
    return cases


# ----------------------------------------------------------------------------- one case, in its own process
def flatten(summary: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """The numbers of a summary with dotted keys; a list of numbers is one cell (``"1 3 4"``); strings are left out."""
    out: dict[str, Any] = {}
    for k, v in summary.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        elif isinstance(v, bool):
            out[prefix + k] = str(v).lower()
        elif isinstance(v, (int, float)):
            out[prefix + k] = v
        elif v is None:
            out[prefix + k] = math.nan
        elif isinstance(v, list) and all(isinstance(x, (int, float)) or x is None for x in v):
            out[prefix + k] = " ".join("nan" if x is None else f"{x:g}" for x in v)
    return out


def divergence(flat: dict[str, Any]) -> list[str]:
    """Why a case counts as diverged (empty: it did not); see :data:`DIVERGED_ABOVE`."""
    why = [f"{k} not finite" for k, v in flat.items()
           if k.startswith(FINITE_PREFIXES) and isinstance(v, (int, float)) and not math.isfinite(v)]
    why += [f"{k}={flat[k]:.3g}>{bound:g}" for k, (bound, _) in DIVERGED_ABOVE.items()
            if isinstance(flat.get(k), (int, float)) and flat[k] > bound]
    return why


def run_case(conn: Connection, table: dict, mode: str, seed: int | None, out: Path) -> None:
    """Worker process: simulate one case, write its folder, send ``("ok", summary)`` or ``("error", text)``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it terminates us
    result: tuple[str, Any]
    try:
        sc = from_dict(table, source=str(out / "scenario.toml"))
        out.mkdir(parents=True, exist_ok=True)
        (out / "scenario.toml").write_text(dump_toml(table))
        res = simulate(sc, SimOptions(mode=mode, seed=seed))
        summary = summarize(res.series, scenario=sc.name, duration_s=sc.duration_s, rate_hz=res.rate_hz,
                            wall_s=res.wall_s, metric_start_s=sc.metric_start_s,
                            extra={**summary_extra(mode, res), "seed": seed}, safety=(sc.safety, sc.radii))
        write_summary(summary, out / "summary.json")
        result = ("ok", summary)
    except Exception as exc:  # noqa: BLE001 - any failure of a case is that case's error row
        result = ("error", f"{type(exc).__name__}: {exc}")
    with contextlib.suppress(BrokenPipeError):  # the sweep has gone: nobody to tell
        conn.send(result)
    conn.close()


# ----------------------------------------------------------------------------- the pool
STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _stop(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt  # SIGTERM stops a sweep as Ctrl-C does


@dataclass
class Running:
    case: Case
    proc: Any  # multiprocessing Process
    conn: Connection
    result: tuple[str, Any] | None = None


@dataclass
class Progress:
    total: int
    quiet: bool
    t0: float = field(default_factory=time.monotonic)
    last: float = field(default_factory=time.monotonic)

    def show(self, done: int, running: int, force: bool = False) -> None:
        now = time.monotonic()
        if self.quiet or not (force or now - self.last >= 5.0):
            return
        self.last = now
        eta = f"{(now - self.t0) / done * (self.total - done):.0f} s" if done else "?"
        print(f"sweep: {done}/{self.total} done, {running} running, eta {eta}", file=sys.stderr, flush=True)


def run_cases(cases: list[Case], mode: str, out: Path, jobs: int, quiet: bool = False) -> list[dict[str, Any]]:
    """Run every case, at most ``jobs`` at once; returns one row per finished case, in case order.

    On KeyboardInterrupt the running cases are terminated and the rows so far are attached to the exception
    (``exc.rows``) before it propagates.
    """
    ctx = mp.get_context("forkserver")
    # the heavy imports, once; not this module, whose import of swarmshape.cli would make runpy warn in every
    # case under `python -m swarmshape.cli` (multiprocessing re-runs the main module in each child)
    ctx.set_forkserver_preload(["swarmshape.world.sim", "swarmshape.scenario", "swarmshape.metrics"])
    todo, running, rows = list(cases), [], {}
    progress = Progress(len(cases), quiet)
    changed = False
    try:
        while todo or running:
            while todo and len(running) < jobs:
                # Ctrl-C waits until the new process is in `running`, so that it is terminated with the others
                signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
                try:
                    case = todo.pop(0)
                    recv, send = ctx.Pipe(duplex=False)
                    proc = ctx.Process(target=run_case, args=(send, case.table, mode, case.seed,
                                                              out / "cases" / str(case.n)),
                                       name=f"sweep-case-{case.n}", daemon=True)
                    proc.start()
                    send.close()
                    running.append(Running(case, proc, recv))
                finally:
                    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
            progress.show(len(rows), len(running), force=changed)
            changed = False
            wait([r.conn for r in running] + [r.proc.sentinel for r in running], timeout=1.0)
            for r in list(running):
                alive = r.proc.is_alive()  # before the poll: a case that sends and exits in between is not lost
                if r.result is None and r.conn.poll():
                    try:
                        r.result = r.conn.recv()
                    except EOFError:
                        r.result = ("error", "the case process ended without a result")
                if r.result is None and alive:
                    continue
                r.proc.join()
                if r.result is None:
                    r.result = ("error", f"the case process died (exit code {r.proc.exitcode})")
                r.conn.close()
                running.remove(r)
                rows[r.case.n] = make_row(r.case, *r.result)
                changed = True
        progress.show(len(rows), 0, force=True)
    except KeyboardInterrupt as exc:
        for r in running:
            r.proc.terminate()
        for r in running:
            r.proc.join()
            r.conn.close()
        exc.rows = [rows[n] for n in sorted(rows)]  # type: ignore[attr-defined]
        raise
    return [rows[n] for n in sorted(rows)]


def make_row(case: Case, status: str, payload: Any) -> dict[str, Any]:
    row: dict[str, Any] = {"case": case.n, **case.texts}
    if case.seed is not None:
        row["seed"] = case.seed
    if status == "ok":
        flat = flatten({k: v for k, v in payload.items() if k != "seed"})
        why = divergence(flat)
        row.update(flat)
        row.update(diverged="true" if why else "false", diverged_by="; ".join(why), error="")
    else:
        row.update(diverged="", diverged_by="", error=payload)
    return row


def write_csv(rows: list[dict[str, Any]], keys: list[str], path: Path) -> None:
    """``sweep.csv``: case, the swept keys, seed, the summary's numbers, diverged, diverged_by, error."""
    head = ["case", *keys] + (["seed"] if any("seed" in r for r in rows) else [])
    tail = ["diverged", "diverged_by", "error"]
    middle = list(dict.fromkeys(k for r in rows for k in r if k not in head and k not in tail))
    cols = head + middle + tail

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.6g}"
        return str(v)

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([cell(r.get(c, "")) for c in cols])


# ----------------------------------------------------------------------------- figures
METRICS = (  # file stem, label (units), row -> value
    ("tracking_mu", "tracking RMS of the centre mu, worse of x and y (m)",
     ("tracking_rms.mu_x", "tracking_rms.mu_y")),
    ("tracking_theta", "tracking RMS of the orientation theta (rad)", ("tracking_rms.theta",)),
    ("estimator_mu", "estimator max error of mu, worse of x and y (m)",
     ("estimator_max_error.mu_x", "estimator_max_error.mu_y")),
    ("invariant", "invariant |mean gamma - mean z|, max over ticks and channels",
     ("invariant_max_abs.q_x", "invariant_max_abs.q_y", "invariant_max_abs.2dxdy", "invariant_max_abs.dx2-dy2",
      "invariant_max_abs.px2", "invariant_max_abs.py2")),
)
UNIT_SUFFIXES = {"_s": "s", "_hz": "Hz", "_m": "m", "_mps": "m/s", "_rad": "rad", "_radps": "rad/s", "_ms": "ms"}


def axis_label(key: str) -> str:
    """The key with its unit, read from the scenario format's naming (``delay_s`` is in seconds)."""
    for suffix, unit in UNIT_SUFFIXES.items():
        if key.endswith(suffix):
            return f"{key} ({unit})"
    return key


def _metric(row: dict[str, Any], cols: tuple[str, ...]) -> float:
    vals = [row.get(c) for c in cols]
    vals = [float(v) for v in vals if isinstance(v, (int, float))]
    return max(vals) if vals else math.nan


def _cell(rows: list[dict[str, Any]], cols: tuple[str, ...]) -> tuple[float, bool, bool]:
    """Worst value over the rows of one cell (seeds, further keys), any diverged or failed, all failed."""
    ran = [r for r in rows if not r["error"]]
    vals = [v for v in (_metric(r, cols) for r in ran) if math.isfinite(v)]
    bad = any(r["error"] or r["diverged"] == "true" for r in rows)
    return (max(vals) if vals else math.nan), bad, not ran


def plot_sweep(rows: list[dict[str, Any]], axes: list[Axis], out: Path, title: str = "") -> list[Path]:
    """One PNG per metric over the swept keys with more than one value: a line plot for one key, a heat map
    (first key across, second up) for two, one panel per value of the third for three; further keys, and
    seeds, are folded into each cell as the worst value. Diverged or failed cells are hatched."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.patches import Rectangle

    dims = [a for a in axes if len(a.values) > 1]
    if not dims or not rows:
        return []
    folded = [a.key for a in dims[3:]]
    folded += ["seeds"] if len({r.get("seed") for r in rows}) > 1 else []
    note = f", worst over {', '.join(folded)}" if folded else ""
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r[a.key] for a in dims[:3]), []).append(r)
    paths = []
    for stem, label, cols in METRICS:
        x = dims[0]
        if len(dims) == 1:
            fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
            cells = [_cell(groups.get((t,), []), cols) for t in x.texts]
            numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in x.values)
            xs = list(x.values) if numeric else list(range(len(x.texts)))
            if folded:  # every case behind a point, the line is their worst
                for xv, t in zip(xs, x.texts, strict=True):
                    ys = [_metric(r, cols) for r in groups.get((t,), []) if not r["error"]]
                    ax.plot([xv] * len(ys), ys, ".", color="0.6", ms=5)
            ax.plot(xs, [c[0] for c in cells], "o-", color="tab:blue")
            bad = [(xv, c[0]) for xv, c in zip(xs, cells, strict=True) if c[1] and math.isfinite(c[0])]
            if bad:
                ax.plot(*zip(*bad, strict=True), "x", color="red", ms=12, mew=2, label="diverged or failed")
                ax.legend(fontsize=8)
            if not numeric:
                ax.set_xticks(xs, x.texts, rotation=30, ha="right", fontsize=8)
            finite = [c[0] for c in cells if math.isfinite(c[0]) and c[0] > 0]
            if finite and max(finite) / min(finite) > 50:
                ax.set_yscale("log")
            ax.set_xlabel(axis_label(x.key))
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            ax.set_title(f"{title}{note}", fontsize=9)
        else:
            y = dims[1]
            panels = dims[2].texts if len(dims) > 2 else ("",)
            grids = []
            for p in panels:
                g = []
                for ty in y.texts:
                    g.append([_cell(groups.get((tx, ty, p) if len(dims) > 2 else (tx, ty), []), cols)
                              for tx in x.texts])
                grids.append(g)
            vals = [c[0] for g in grids for line in g for c in line if math.isfinite(c[0])]
            pos = [v for v in vals if v > 0]
            if pos and max(pos) / min(pos) > 50:
                norm: Normalize = LogNorm(vmin=min(pos), vmax=max(pos))
            else:
                norm = Normalize(vmin=min(vals, default=0.0), vmax=max(vals, default=1.0))
            width = min(5.5 * len(panels), 22)
            fig, axs = plt.subplots(1, len(panels), figsize=(width, 4.8), squeeze=False, constrained_layout=True)
            for ax, p, g in zip(axs[0], panels, grids, strict=True):
                img = [[max(c[0], norm.vmin) if math.isfinite(c[0]) else math.nan for c in line] for line in g]
                im = ax.imshow(img, origin="lower", aspect="auto", cmap="viridis", norm=norm)
                for iy, line in enumerate(g):
                    for ix, (v, bad, failed) in enumerate(line):
                        if bad:
                            ax.add_patch(Rectangle((ix - 0.5, iy - 0.5), 1, 1, fill=False, hatch="x",
                                                   edgecolor="red", lw=0))
                        text = "error" if failed else (f"{v:.2g}" if math.isfinite(v) else "nan")
                        if len(x.texts) * len(y.texts) <= 150:
                            ax.text(ix, iy, text, ha="center", va="center", fontsize=8, color="white",
                                    bbox={"facecolor": "black", "alpha": 0.6, "lw": 0, "pad": 2})
                ax.set_xticks(range(len(x.texts)), x.texts, rotation=30 if len(x.texts) > 6 else 0, fontsize=8)
                ax.set_yticks(range(len(y.texts)), y.texts, fontsize=8)
                ax.set_xlabel(axis_label(x.key))
                ax.set_ylabel(axis_label(y.key))
                if p:
                    ax.set_title(f"{dims[2].key} = {p}", fontsize=9)
            fig.colorbar(im, ax=axs[0].tolist(), label=label, shrink=0.9)
            fig.suptitle(f"{title}{note}; hatched: diverged or failed", fontsize=9)
        paths.append(out / f"sweep_{stem}.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


# ----------------------------------------------------------------------------- command line
def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="run the in-process simulator over a grid of scenario values, in parallel",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.fill(
            "Run `swarm sim` over the Cartesian product of the --set values (times --seeds radio seeds), each case "
            "in its own process, --jobs at a time. Every case is validated as a scenario before any runs. Writes "
            "DIR/sweep.csv (one row per case: the values set, the numbers of its summary.json with dotted names, "
            "diverged, diverged_by, error), DIR/cases/<n>/ (summary.json; scenario.toml, runnable with swarm sim), "
            "DIR/sweep.json and DIR/sweep_*.png: the main metrics over the keys with more than one value (a line "
            "for one key, a heat map for two, one panel per value of the third for three, further keys and seeds "
            "folded in as the worst value; diverged or failed cells hatched).", width=100) + "\n\n" + DIVERGED_HELP,
        epilog="example: swarm sweep --set radio.delay_s=0,0.05,0.1 --set radio.loss=0,0.2,0.4 --out runs/sweep")
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML (default, or 'paper': the paper's)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=V1,V2,...", required=True,
                   help="a dotted scenario key and its values, each a TOML value: radio.delay_s=0,0.1, "
                        "gains.kbar=[2.5,2.5,3,0.06,0.08],[5,5,6,0.06,0.08], faults.0.at=10,20 (repeatable; "
                        "a key with one value is a fixed override)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--mode", choices=MODES, default="rate",
                   help="rate (default: the agents' protocol at control_hz with the radio model) or reference "
                        "(the continuous-time reference on a perfect network; ignores radio.*)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="cases at once (default: the CPU count)")
    p.add_argument("--duration", type=float, default=None,
                   help="override duration_s (metrics.window_start_s must stay below it: --set it)")
    p.add_argument("--seeds", type=int, default=1, help="radio seeds per case, from the scenario's radio.seed up")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG heat maps")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        raise UsageError("--jobs must be >= 1")
    if args.seeds < 1:
        raise UsageError("--seeds must be >= 1")
    axes = [parse_set(s) for s in args.sets]
    base = override_table(load_table(args.scenario), args.duration)
    cases = build_cases(base, axes, args.seeds, args.mode)
    keys = [a.key for a in axes]
    out: Path = args.out
    if (out / "sweep.json").exists():
        raise UsageError(f"{out} already holds a sweep (sweep.json); choose another --out or remove it")
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps({
        "scenario": args.scenario or "paper", "mode": args.mode, "duration": args.duration, "seeds": args.seeds,
        "set": {a.key: list(a.texts) for a in axes}, "cases": len(cases),
        "diverged_above": {k: v for k, (v, _) in DIVERGED_ABOVE.items()},
    }, indent=2) + "\n")
    if not args.quiet:
        print(f"sweep: {len(cases)} cases ({' x '.join(str(len(a.values)) for a in axes)}"
              f"{f' x {args.seeds} seeds' if args.seeds > 1 else ''}), {min(args.jobs, len(cases))} at a time",
              file=sys.stderr, flush=True)
    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        rows = run_cases(cases, args.mode, out, min(args.jobs, len(cases)), args.quiet)
    except KeyboardInterrupt as exc:
        rows = getattr(exc, "rows", [])
        write_csv(rows, keys, out / "sweep.csv")
        print(f"sweep: stopped after {len(rows)}/{len(cases)} cases; wrote those to {out}/sweep.csv",
              file=sys.stderr, flush=True)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    write_csv(rows, keys, out / "sweep.csv")
    pngs = [] if args.no_figures else plot_sweep(rows, axes, out, title=f"{args.scenario or 'paper'} ({args.mode})")
    failed = sum(bool(r["error"]) for r in rows)
    diverged = sum(r["diverged"] == "true" for r in rows)
    if not args.quiet:
        print(f"sweep: {len(rows)} cases, {diverged} diverged, {failed} failed; wrote {out}/sweep.csv"
              + (f", {len(pngs)} PNGs" if pngs else ""), file=sys.stderr)
    for r in rows:
        if r["error"]:
            print(f"sweep: case {r['case']} failed: {r['error']}", file=sys.stderr)
    return 1 if failed else 0
