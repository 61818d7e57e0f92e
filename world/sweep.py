"""``swarm sweep``: the in-process simulator over a grid of scenario values, in parallel, on one machine or a
Dask cluster.

Each ``--set KEY=V1,V2,...`` names a scenario key in dotted form (``radio.delay_s``, ``estimator.beta``,
``faults.0.at``) and its values, each parsed as a TOML value. The cases are the Cartesian product of the
values; each case runs once per seed (``--seeds N`` or ``--set seed=...``: a run's seed is its ``radio.seed``
and ``layout.seed``). Every case table goes through the scenario's own validation
(:func:`swarmshape.scenario.from_dict`) before any case runs, so this module knows no list of keys: a key
the scenario format gains is sweepable as soon as it validates.

The runs go to a local pool, one process per run (at most ``--jobs`` at a time), so that one run that raises
or dies is one error row and Ctrl-C can stop the running ones at once; or, with ``--scheduler``, to a Dask
distributed cluster (:mod:`dask.distributed`, an optional extra imported only then). Both paths share the
run itself (:func:`simulate_case`), the rows and the resume: a run is identified by its case's values and its
seed, and a sweep started again into its folder runs only the runs that ``sweep.csv`` does not hold yet.
Results: ``DIR/sweep.csv`` (one row per run), ``DIR/summary.csv`` (per case: median, 5th/95th percentiles and
the diverged share with its Wilson interval), ``DIR/cases/<n>/`` (summary.json and the run's scenario.toml,
runnable with ``swarm sim``), ``DIR/sweep.json`` (what was swept) and heat maps (:func:`plot_sweep`).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import hashlib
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
from collections.abc import Iterator
from dataclasses import dataclass, field
from multiprocessing import forkserver
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

import numpy as np

from swarmshape.cli import UsageError
from swarmshape.metrics import summarize, write_summary
from swarmshape.scenario import ScenarioError, dump_toml, from_dict, load_table, override_table

from .sim import MODES, SimOptions, simulate
from .sim_cli import summary_extra

# A run has diverged when one of these summary numbers is above its bound, or any tracking or estimator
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
    "A run has diverged (the CSV's diverged column) when any tracking or estimator number (tracking_rms.*, "
    "estimator_max_error.*, invariant_*) is not finite or one of these is above its bound: "
    + ", ".join(f"{k} > {v:g} {unit}" for k, (v, unit) in DIVERGED_ABOVE.items())
    + ". The diverged_by column names what a run crossed.", width=100)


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
    """One run: a point of the grid (a case, ``texts``) with one seed."""

    n: int  # 1-based, the folder cases/<n> and the row's case column
    texts: dict[str, str]  # key -> value as typed
    table: dict  # the run's scenario, its seed written in
    seed: int | None  # the run's seed: radio.seed in rate mode, and layout.seed; None in reference mode without one

    @property
    def key(self) -> tuple[tuple[str, str], ...]:
        """What identifies the run across a restart (:func:`run_key`)."""
        return run_key(self.texts, self.seed)


def run_key(texts: dict[str, Any], seed: Any) -> tuple[tuple[str, str], ...]:
    """A run's identity: its case's values as typed and its seed, all as text, as a row of sweep.csv holds them."""
    return (*((k, str(v)) for k, v in texts.items()), ("seed", "" if seed is None else str(seed)))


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


SEED_KEY = "seed"  # the seed axis in --set: not a scenario key, it sets radio.seed and layout.seed
SEEDED_KEYS = (("radio", "seed"), ("layout", "seed"))


def parse_seeds(axis: Axis) -> list[int]:
    """The values of ``--set seed=...``: whole numbers >= 0."""
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in axis.values):
        raise UsageError(f"--set seed={','.join(axis.texts)}: seeds are whole numbers >= 0")
    return list(axis.values)


def seeded_paths(table: dict, keys: list[str], mode: str) -> list[tuple[str, ...]]:
    """The scenario keys a run's seed sets: ``radio.seed`` (rate mode) and ``layout.seed`` (when the scenario
    places its robots with a [layout]), each unless a ``--set`` gives it its own values."""
    return [path for path in SEEDED_KEYS if ".".join(path) not in keys
            and (path[0] == "layout" and "layout" in table or path[0] == "radio" and mode == "rate")]


def build_cases(base: dict, axes: list[Axis], seeds: list[int] | None, mode: str) -> list[Case]:
    """Every run of the grid, each case validated; raises :class:`ScenarioError` naming the key before any runs.

    ``seeds`` None: one run per case, with the scenario's own seeds. Only a case's table is validated here,
    not each seed's: a seed that fails (a random layout whose graph is not connected) is that run's error row.
    """
    keys = [a.key for a in axes]
    if len(set(keys)) != len(keys):
        raise UsageError(f"--set: a key is given twice: {sorted({k for k in keys if keys.count(k) > 1})}")
    if mode == "reference":
        radio = [k for k in keys if k == "radio" or k.startswith("radio.")]
        if radio:
            raise UsageError("--mode reference simulates a perfect network: radio keys and --seeds have no effect "
                             f"there ({', '.join(radio)}); use --mode rate")
    if seeds is not None and not seeded_paths(base, keys, mode):
        raise UsageError("the seeds have no effect: a run's seed sets radio.seed (in --mode rate) and layout.seed "
                         "(with a [layout]), and here " + ("both are --set" if mode == "rate" and "layout" in base
                                                           else "the scenario has no [layout]"))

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
    cases: list[Case] = []
    for combo in itertools.product(*(range(len(a.values)) for a in axes)):
        pairs = list(zip(axes, combo, strict=True))
        table = _with(base, pairs)
        texts = {a.key: a.texts[k] for a, k in pairs}
        try:
            sc = from_dict(table)
        except ScenarioError as exc:
            raise ScenarioError(f"the case {', '.join(f'{k}={v}' for k, v in texts.items())}: {exc}") from None
        if seeds is None:
            cases.append(Case(len(cases) + 1, texts, table, sc.radio.seed if mode == "rate" else None))
            continue
        paths = seeded_paths(table, keys, mode)
        for seed in seeds:
            run = copy.deepcopy(table)
            for path in paths:
                set_path(run, path, seed)
            cases.append(Case(len(cases) + 1, texts, run, seed))
    return cases


# ----------------------------------------------------------------------------- one run, anywhere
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
    """Why a run counts as diverged (empty: it did not); see :data:`DIVERGED_ABOVE`."""
    why = [f"{k} not finite" for k, v in flat.items()
           if k.startswith(FINITE_PREFIXES) and isinstance(v, (int, float)) and not math.isfinite(v)]
    why += [f"{k}={flat[k]:.3g}>{bound:g}" for k, (bound, _) in DIVERGED_ABOVE.items()
            if isinstance(flat.get(k), (int, float)) and flat[k] > bound]
    return why


def simulate_case(table: dict, mode: str, seed: int | None) -> tuple[str, Any]:
    """One run: ``("ok", summary)`` or ``("error", text)``. It writes nothing, so that it runs the same in a pool
    process and on a Dask worker of another machine, which need not see the sweep's folder."""
    try:
        sc = from_dict(table)
        res = simulate(sc, SimOptions(mode=mode))
        return "ok", summarize(res.series, scenario=sc.name, duration_s=sc.duration_s, rate_hz=res.rate_hz,
                               wall_s=res.wall_s, metric_start_s=sc.metric_start_s,
                               extra={**summary_extra(mode, res), "seed": seed}, safety=(sc.safety, sc.radii))
    except Exception as exc:  # noqa: BLE001 - any failure of a run is that run's error row
        return "error", f"{type(exc).__name__}: {exc}"


Outcome = tuple[Case, str, Any]  # a finished run, its status ("ok" or "error") and its summary or error text


# ----------------------------------------------------------------------------- the local pool
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _stop(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt  # SIGTERM stops a sweep as Ctrl-C does


class StopRequests:
    """Ctrl-C and SIGTERM noted while the pool runs, and acted on only where the pool can stop cleanly.

    A handler that raised would raise wherever the main thread happens to be: between a connect and a send to the
    forkserver (which then prints a traceback), or in a finalizer (where the interrupt is printed and dropped).
    Masking the signals in the main thread is not enough: the kernel gives a process's signal to any thread that
    does not mask it, numpy's BLAS threads among them, and Python then runs the handler in the main thread anyway.
    So the handler does nothing, and the signal's byte on the wake-up pipe both wakes the pool's wait and says
    that a stop was asked for."""

    def __init__(self) -> None:
        self.read_fd, self._write_fd = os.pipe()
        os.set_blocking(self.read_fd, False)
        os.set_blocking(self._write_fd, False)
        self._previous_fd = signal.set_wakeup_fd(self._write_fd)
        self._previous = {sig: signal.signal(sig, lambda signum, frame: None) for sig in STOP_SIGNALS}
        self.asked = False

    def check(self) -> None:
        """Raise KeyboardInterrupt if Ctrl-C or SIGTERM came since the pool started."""
        with contextlib.suppress(BlockingIOError):
            self.asked |= any(b in STOP_SIGNALS for b in os.read(self.read_fd, 1024))
        if self.asked:
            raise KeyboardInterrupt

    def close(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        signal.set_wakeup_fd(self._previous_fd)
        os.close(self.read_fd)
        os.close(self._write_fd)


def _start_forkserver_deaf_to_stops() -> None:
    """Start the forkserver with Ctrl-C and SIGTERM ignored, so that it and every process it forks ignore them
    from their first instruction. A terminal's Ctrl-C goes to the whole foreground group, and so does a
    ``kill -- -PGID``: a case process that took Ctrl-C while it was still importing would print a traceback, and a
    forkserver killed by SIGTERM would fail the start of the next case. Stopping the cases is the sweep's job: it
    kills them."""
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in STOP_SIGNALS}
    try:
        forkserver.ensure_running()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _pool_child(conn: Connection, table: dict, mode: str, seed: int | None) -> None:
    """A pool process: one run, its outcome sent back."""
    result = simulate_case(table, mode, seed)
    with contextlib.suppress(BrokenPipeError):  # the sweep has gone: nobody to tell
        conn.send(result)
    conn.close()


@dataclass
class Running:
    case: Case
    proc: Any  # multiprocessing Process
    conn: Connection
    result: tuple[str, Any] | None = None


def pool_results(cases: list[Case], mode: str, jobs: int) -> Iterator[Outcome]:
    """Simulate each run in its own process, at most ``jobs`` at once, and yield each as it finishes. Closing the
    generator (or Ctrl-C or SIGTERM, which raise KeyboardInterrupt here) kills the running ones."""
    ctx = mp.get_context("forkserver")
    # the heavy imports, once; not this module, whose import of swarmshape.cli would make runpy warn in every
    # case under `python -m swarmshape.cli` (multiprocessing re-runs the main module in each child)
    ctx.set_forkserver_preload(["swarmshape.world.sim", "swarmshape.scenario", "swarmshape.metrics"])
    stops = StopRequests()
    todo, running = list(cases), []
    try:
        _start_forkserver_deaf_to_stops()
        while todo or running:
            stops.check()
            while todo and len(running) < jobs:
                case = todo.pop(0)
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_pool_child, args=(send, case.table, mode, case.seed),
                                   name=f"sweep-case-{case.n}", daemon=True)
                proc.start()
                send.close()
                running.append(Running(case, proc, recv))
            wait([r.conn for r in running] + [r.proc.sentinel for r in running] + [stops.read_fd], timeout=1.0)
            stops.check()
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
                exitcode = r.proc.exitcode
                r.proc.close()
                r.conn.close()
                running.remove(r)
                yield r.case, *(r.result or ("error", f"the case process died (exit code {exitcode})"))
    finally:
        for r in running:
            r.proc.kill()  # they ignore SIGTERM (above)
        for r in running:
            r.proc.join()
            r.conn.close()
        stops.close()


# ----------------------------------------------------------------------------- a Dask cluster
# A worker that dies is the scheduler's to handle: it gives the worker's tasks to the others (up to
# distributed.scheduler.allowed-failures deaths per task). The retries are for a task that fails on a worker
# outside the run's own error handling (a worker that cannot unpickle it): it is tried again elsewhere.
DASK_RETRIES = 2
CONNECT_TIMEOUT_S = 10.0
CLUSTER_EXTRA = "pip install swarmshape[cluster]"


def _distributed() -> Any:
    """The ``distributed`` package, imported only on the --scheduler path: the pool's start-up does not pay for it."""
    try:
        import distributed
    except ImportError:
        raise UsageError(f"--scheduler sends the runs to a Dask cluster, and Dask is not installed: "
                         f"{CLUSTER_EXTRA}") from None
    return distributed


def parse_scheduler(text: str) -> str | int:
    """``local:N`` (a local cluster of N worker processes: N) or a scheduler's address (``tcp://HOST:8786``)."""
    _distributed()  # the message to install it before any about the address
    kind, colon, count = text.partition(":")
    if kind == "local" and colon:
        if not count.isdigit() or int(count) < 1:
            raise UsageError(f"--scheduler {text}: expected local:N with N >= 1 worker processes")
        return int(count)
    from distributed.comm.addressing import parse_address, parse_host_port

    try:
        _, where = parse_address(text, strict=True)
        parse_host_port(where)
    except ValueError:
        raise UsageError(f"--scheduler {text!r}: expected a Dask scheduler's address (tcp://HOST:8786) or local:N "
                         "(a cluster of N worker processes on this machine)") from None
    return text


def dask_results(cases: list[Case], mode: str, scheduler: str | int, quiet: bool) -> Iterator[Outcome]:
    """Send every run to a Dask scheduler (``int``: a local cluster of that many worker processes, on loopback)
    and yield each as it finishes. Closing the generator cancels the rest."""
    distributed = _distributed()
    with contextlib.ExitStack() as stack:
        address: Any = scheduler
        if isinstance(scheduler, int):
            address = stack.enter_context(distributed.LocalCluster(
                n_workers=scheduler, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address="127.0.0.1:0"))
        try:
            client = stack.enter_context(distributed.Client(address, timeout=CONNECT_TIMEOUT_S))
        except OSError as exc:
            raise TimeoutError(f"--scheduler {scheduler}: no Dask scheduler answered within "
                               f"{CONNECT_TIMEOUT_S:g} s ({exc})") from None
        if not quiet:
            print(f"sweep: Dask scheduler {client.scheduler.address}, {len(client.nthreads())} workers, "
                  f"dashboard {client.dashboard_link}", file=sys.stderr, flush=True)
        futures = client.map(simulate_case, [c.table for c in cases], [mode] * len(cases), [c.seed for c in cases],
                             retries=DASK_RETRIES, pure=False)
        by_future = dict(zip(futures, cases, strict=True))
        for future in distributed.as_completed(futures):
            case = by_future.pop(future)
            if future.status == "finished":
                yield case, *future.result()
            else:
                exc = future.exception()
                yield case, "error", f"the cluster could not run it: {type(exc).__name__}: {exc}"
            future.release()


# ----------------------------------------------------------------------------- rows, sweep.csv, resume
CHECKPOINT_S = 5.0  # sweep.csv is rewritten at most this often while a sweep runs: what a hard kill can lose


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


def record(case: Case, status: str, payload: Any, out: Path) -> dict[str, Any]:
    """The run's folder ``cases/<n>/`` (its scenario.toml, and summary.json when it ran) and its row; a folder that
    cannot be written makes the row an error row."""
    folder = out / "cases" / str(case.n)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "scenario.toml").write_text(dump_toml(case.table))
        if status == "ok":
            write_summary(payload, folder / "summary.json")
    except OSError as exc:
        status, payload = "error", f"{type(exc).__name__}: {exc}"
    return make_row(case, status, payload)


def _text(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def write_csv(rows: list[dict[str, Any]], keys: list[str], path: Path) -> None:
    """``sweep.csv``: case, the swept keys, seed, the summary's numbers, diverged, diverged_by, error. Written
    beside and renamed, so that a sweep killed while writing leaves the previous complete file."""
    head = ["case", *keys] + (["seed"] if any("seed" in r for r in rows) else [])
    tail = ["diverged", "diverged_by", "error"]
    middle = list(dict.fromkeys(k for r in rows for k in r if k not in head and k not in tail))
    cols = head + middle + tail

    part = path.with_name(path.name + ".part")
    with open(part, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([_text(r.get(c, "")) for c in cols])
    os.replace(part, path)


def read_rows(path: Path, keys: list[str]) -> list[dict[str, Any]]:
    """The rows of an earlier ``sweep.csv``, their numbers as numbers again (the swept values and the seed stay
    text, as typed); no file: no rows."""
    if not path.exists():
        return []
    text_cols = {"case", "seed", "diverged", "diverged_by", "error", *keys}
    rows = []
    with open(path, newline="") as f:
        for raw in csv.DictReader(f):
            row: dict[str, Any] = {}
            for k, v in raw.items():
                if k in text_cols or v == "":
                    row[k] = v
                    continue
                for number in (int, float):  # an int stays exact: it is written back as it was read
                    with contextlib.suppress(ValueError):
                        row[k] = number(v)
                        break
                else:
                    row[k] = v
            rows.append(row)
    return rows


@dataclass
class Progress:
    """One line per finished run: how far, the time left, and what the run gave."""

    keys: list[str]
    total: int
    done: int  # already in sweep.csv when the sweep started
    quiet: bool
    t0: float = field(default_factory=time.monotonic)
    ran: int = 0

    def finished(self, row: dict[str, Any]) -> None:
        self.done += 1
        self.ran += 1
        if self.quiet:
            return
        eta = (time.monotonic() - self.t0) / self.ran * (self.total - self.done)
        what = " ".join([f"{k}={row[k]}" for k in self.keys] + ([f"seed={row['seed']}"] if "seed" in row else []))
        outcome = (f"error: {row['error']}" if row["error"] else
                   f"diverged: {row['diverged_by']}" if row["diverged"] == "true" else "ok")
        print(f"sweep: {self.done}/{self.total} done, eta {eta:.0f} s: case {row['case']} ({what}) {outcome}",
              file=sys.stderr, flush=True)


def collect(results: Iterator[Outcome], rows: dict[int, dict[str, Any]], keys: list[str], out: Path,
            progress: Progress) -> None:
    """Record each run as it finishes into ``rows`` (by case number), its folder and, every few seconds,
    sweep.csv; the same for the pool and the cluster. Leaving early closes ``results``: the running runs stop."""
    last = time.monotonic()
    with contextlib.closing(results):
        for case, status, payload in results:
            rows[case.n] = record(case, status, payload, out)
            progress.finished(rows[case.n])
            if time.monotonic() - last >= CHECKPOINT_S:
                write_csv(in_order(rows), keys, out / "sweep.csv")
                last = time.monotonic()


def in_order(rows: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    return [rows[n] for n in sorted(rows)]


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


# ----------------------------------------------------------------------------- the summary over seeds
PERCENTILES = {"median": 50, "p5": 5, "p95": 95}
CONFIDENCE = 0.95  # of the Wilson score interval on the share of runs that diverged
STATS = ("worst", *PERCENTILES, "diverged")  # what a heat map cell can show (--stat)


def metric_stats(values: list[float]) -> dict[str, float]:
    """The worst, median, 5th and 95th percentile (numpy's linear interpolation) of the finite values."""
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return dict.fromkeys(("worst", *PERCENTILES), math.nan)
    return {"worst": max(finite), **{name: float(np.percentile(finite, q)) for name, q in PERCENTILES.items()}}


def diverged_share(rows: list[dict[str, Any]]) -> tuple[int, int, float, float, float]:
    """Of the runs that ran (no error): how many diverged, how many ran, the share and its Wilson score interval
    (:data:`CONFIDENCE`), which stays inside [0, 1] and keeps its coverage for a share near 0 or 1 and few runs."""
    from scipy.stats import binomtest  # here, not at the top: the pool's processes import this module

    ran = [r for r in rows if not r["error"]]
    k = sum(r["diverged"] == "true" for r in ran)
    if not ran:
        return 0, 0, math.nan, math.nan, math.nan
    ci = binomtest(k, len(ran)).proportion_ci(confidence_level=CONFIDENCE, method="wilson")
    return k, len(ran), k / len(ran), float(ci.low), float(ci.high)


def summarize_cases(rows: list[dict[str, Any]], keys: list[str]) -> list[dict[str, Any]]:
    """One row per case (the swept values, over its seeds): runs, failed, diverged with its share and interval,
    and the median, 5th and 95th percentile of each main metric (:data:`METRICS`) over the runs that ran."""
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(str(r[k]) for k in keys), []).append(r)
    out = []
    for texts, runs in groups.items():
        k, ran, share, low, high = diverged_share(runs)
        row: dict[str, Any] = {**dict(zip(keys, texts, strict=True)), "runs": len(runs), "failed": len(runs) - ran,
                               "diverged": k, "diverged_share": share, "diverged_ci_low": low,
                               "diverged_ci_high": high}
        for stem, _, cols in METRICS:
            stats = metric_stats([_metric(r, cols) for r in runs if not r["error"]])
            row.update({f"{stem}.{name}": stats[name] for name in PERCENTILES})
        out.append(row)
    return out


def write_case_summary(summary: list[dict[str, Any]], path: Path) -> None:
    """``summary.csv``: the rows of :func:`summarize_cases`."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(summary[0]))
        for r in summary:
            w.writerow([_text(v) for v in r.values()])


def print_case_summary(summary: list[dict[str, Any]], keys: list[str]) -> None:
    """The summary as a table on stdout: per case the diverged share with its interval, and the median
    [5th, 95th percentile] of the centre's tracking and the estimator's error."""
    shown = [(stem, label.split(",")[0]) for stem, label, _ in METRICS if stem in ("tracking_mu", "estimator_mu")]
    head = [*keys, "runs", f"diverged [{CONFIDENCE:.0%} Wilson]", *(f"{stem} median [p5, p95]" for stem, _ in shown)]
    lines = [head]
    for r in summary:
        share = (f"{r['diverged']}/{r['runs'] - r['failed']} = {r['diverged_share']:.0%} "
                 f"[{r['diverged_ci_low']:.0%}, {r['diverged_ci_high']:.0%}]" if r["runs"] > r["failed"] else "-")
        lines.append([*(r[k] for k in keys), str(r["runs"]) + (f" ({r['failed']} failed)" if r["failed"] else ""),
                      share, *(f"{r[f'{stem}.median']:.3g} [{r[f'{stem}.p5']:.3g}, {r[f'{stem}.p95']:.3g}]"
                               for stem, _ in shown)])
    widths = [max(len(str(line[i])) for line in lines) for i in range(len(head))]
    for line in lines:
        print("  ".join(str(v).ljust(w) for v, w in zip(line, widths, strict=True)).rstrip())


# ----------------------------------------------------------------------------- heat maps
DIVERGED_MAP = (("diverged", "share of the runs that diverged", ()),)  # the one map of --stat diverged


def _cell(rows: list[dict[str, Any]], cols: tuple[str, ...], stat: str) -> tuple[float, bool, bool]:
    """The statistic over the rows of one cell (seeds, further keys), any diverged or failed, all failed."""
    ran = [r for r in rows if not r["error"]]
    value = (diverged_share(rows)[2] if stat == "diverged"
             else metric_stats([_metric(r, cols) for r in ran])[stat])
    bad = any(r["error"] or r["diverged"] == "true" for r in rows)
    return value, bad, not ran


STAT_WORDS = {"worst": "worst", "median": "median", "p5": "5th percentile", "p95": "95th percentile",
              "diverged": "share diverged"}


def plot_sweep(rows: list[dict[str, Any]], axes: list[Axis], out: Path, title: str = "",
               stat: str = "worst") -> list[Path]:
    """One PNG per metric over the swept keys with more than one value: a line plot for one key, a heat map
    (first key across, second up) for two, one panel per value of the third for three; further keys, and
    seeds, are folded into each cell as ``stat`` (:data:`STATS`) over its runs; ``stat="diverged"`` draws one map,
    the share of the runs that diverged. Cells where a run diverged or failed are hatched."""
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
    note = f", {STAT_WORDS[stat]} over {', '.join(folded)}" if folded else ""
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r[a.key] for a in dims[:3]), []).append(r)
    paths = []
    for stem, label, cols in DIVERGED_MAP if stat == "diverged" else METRICS:
        x = dims[0]
        if len(dims) == 1:
            fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
            cells = [_cell(groups.get((t,), []), cols, stat) for t in x.texts]
            numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in x.values)
            xs = list(x.values) if numeric else list(range(len(x.texts)))
            if folded and stat != "diverged":  # every run behind a point, the line is their statistic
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
            if stat != "diverged" and finite and max(finite) / min(finite) > 50:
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
                    g.append([_cell(groups.get((tx, ty, p) if len(dims) > 2 else (tx, ty), []), cols, stat)
                              for tx in x.texts])
                grids.append(g)
            vals = [c[0] for g in grids for line in g for c in line if math.isfinite(c[0])]
            pos = [v for v in vals if v > 0]
            if stat == "diverged":
                norm: Normalize = Normalize(vmin=0.0, vmax=1.0)
            elif pos and max(pos) / min(pos) > 50:
                norm = LogNorm(vmin=min(pos), vmax=max(pos))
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
# what sweep.json must agree on for a sweep started again into its folder to resume it
DEFINITION = ("scenario_sha256", "mode", "duration", "seeds", "set", "diverged_above")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="run the in-process simulator over a grid of scenario values and seeds, in parallel",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.fill(
            "Run `swarm sim` over the Cartesian product of the --set values, each case once per seed (--seeds), "
            "each run in its own process, --jobs at a time, or on a Dask cluster (--scheduler). Every case is "
            "validated as a scenario before any runs. Writes DIR/sweep.csv (one row per run: the values set, the "
            "seed, the numbers of its summary.json with dotted names, diverged, diverged_by, error), "
            "DIR/summary.csv (per case: runs, the diverged share with its 95 % Wilson score interval, the median "
            "and 5th/95th percentiles of the main metrics; also printed), DIR/cases/<n>/ (summary.json; "
            "scenario.toml, runnable with swarm sim), DIR/sweep.json and DIR/sweep_*.png: the main metrics over "
            "the keys with more than one value (a line for one key, a heat map for two, one panel per value of "
            "the third for three, further keys and seeds folded in as --stat; cells with a diverged or failed run "
            "hatched). The same command again into the same DIR resumes the sweep: the runs already in its "
            "sweep.csv (by their values and seed) are kept, the others run; a failed run runs again.",
            width=100) + "\n\n" + DIVERGED_HELP,
        epilog="examples:\n"
               "  swarm sweep --set radio.delay_s=0,0.05,0.1 --set radio.loss=0,0.2,0.4 --out runs/sweep\n"
               "  swarm sweep --set radio.delay_s=0.15 --set radio.loss=0.25 --seeds 500 --scheduler local:8 "
               "--out runs/mc")
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML (default, or 'paper': the paper's)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="a dotted scenario key and its values, each a TOML value: radio.delay_s=0,0.1, "
                        "gains.kbar=[2.5,2.5,3,0.06,0.08],[5,5,6,0.06,0.08], faults.0.at=10,20 (repeatable; "
                        "a key with one value is a fixed override); seed=1,2,3: the seeds of every case")
    p.add_argument("--out", type=Path, required=True, help="output folder (an earlier sweep there is resumed)")
    p.add_argument("--mode", choices=MODES, default="rate",
                   help="rate (default: the agents' protocol at control_hz with the radio model) or reference "
                        "(the continuous-time reference on a perfect network; ignores radio.*)")
    p.add_argument("--seeds", type=int, default=None, metavar="N",
                   help="run each case with seeds 1..N (the same as --set seed=1,...,N): a run's seed is its "
                        "radio.seed (rate mode) and, with a [layout], its layout.seed, unless --set gives those. "
                        "Default: each case once, with the scenario's own seeds")
    p.add_argument("--jobs", type=int, default=None,
                   help="runs at once in the local pool (default: the CPU count)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask cluster instead of the local pool: a scheduler's address "
                        "(tcp://HOST:8786; its workers have swarmshape installed) or local:N (a cluster of N "
                        f"worker processes on this machine). Needs Dask: {CLUSTER_EXTRA}")
    p.add_argument("--duration", type=float, default=None,
                   help="override duration_s (metrics.window_start_s must stay below it: --set it)")
    p.add_argument("--stat", choices=STATS, default="worst",
                   help="what a heat map cell shows of its runs: worst (default), median, p5, p95 (percentiles), "
                        "or diverged (one map: the share of the runs that diverged)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG heat maps")
    p.add_argument("--quiet", action="store_true", help="no progress output and no printed summary")
    p.set_defaults(func=run)


def sweep_seeds(args: argparse.Namespace, seed_axes: list[Axis]) -> list[int] | None:
    """The seeds of every case, from --seeds or --set seed=...; None: the scenario's own."""
    if args.seeds is not None and seed_axes:
        raise UsageError("--seeds N and --set seed=... both give the seeds: use one")
    if args.seeds is not None:
        if args.seeds < 1:
            raise UsageError("--seeds must be >= 1")
        return list(range(1, args.seeds + 1))
    return parse_seeds(seed_axes[0]) if seed_axes else None


def resumed_rows(out: Path, meta: dict[str, Any], cases: list[Case], keys: list[str]) -> dict[int, dict[str, Any]]:
    """The runs of an earlier start of the same sweep in ``out`` that are in its sweep.csv without an error, by
    case number; none for a new folder. A folder with another sweep is refused rather than mixed."""
    if not (out / "sweep.json").exists():
        return {}
    earlier = json.loads((out / "sweep.json").read_text())
    differs = [k for k in DEFINITION if earlier.get(k) != meta[k]]
    if differs:
        raise UsageError(f"{out} already holds a sweep with another {', '.join(differs)} (sweep.json); choose "
                         "another --out or remove it (the same arguments resume it)")
    done = {run_key({k: r[k] for k in keys}, r.get("seed", "")): r
            for r in read_rows(out / "sweep.csv", keys) if not r["error"]}
    rows = {}
    for case in cases:
        if case.key in done:
            rows[case.n] = {**done[case.key], "case": case.n}
    return rows


def run(args: argparse.Namespace) -> int:
    if args.jobs is not None and args.jobs < 1:
        raise UsageError("--jobs must be >= 1")
    scheduler = parse_scheduler(args.scheduler) if args.scheduler is not None else None
    if scheduler is not None and args.jobs is not None:
        raise UsageError("--jobs sets the local pool; a Dask cluster runs as many at once as its workers have "
                         "threads")
    axes = [parse_set(s) for s in args.sets]
    seeds = sweep_seeds(args, [a for a in axes if a.key == SEED_KEY])
    axes = [a for a in axes if a.key != SEED_KEY]
    if not axes and seeds is None:
        raise UsageError("nothing to sweep: give --set KEY=V1,V2,... or --seeds N")
    base = override_table(load_table(args.scenario), args.duration)
    cases = build_cases(base, axes, seeds, args.mode)
    keys = [a.key for a in axes]
    out: Path = args.out
    meta = {
        "scenario": args.scenario or "paper",
        "scenario_sha256": hashlib.sha256(json.dumps(base, sort_keys=True, default=str).encode()).hexdigest(),
        "mode": args.mode, "duration": args.duration, "seeds": seeds,
        "set": {a.key: list(a.texts) for a in axes}, "cases": math.prod(len(a.values) for a in axes),
        "runs": len(cases),
        "diverged_above": {k: v for k, (v, _) in DIVERGED_ABOVE.items()},
    }
    rows = resumed_rows(out, meta, cases, keys)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(meta, indent=2) + "\n")
    todo = [c for c in cases if c.n not in rows]
    jobs = min(args.jobs or os.cpu_count() or 1, max(len(todo), 1))
    if not args.quiet:
        grid = " x ".join(str(len(a.values)) for a in axes) or "1"
        print(f"sweep: {len(cases)} runs ({grid} cases{f' x {len(seeds)} seeds' if seeds else ''})"
              + (f", {len(rows)} already in {out}/sweep.csv" if rows else "")
              + (f", {len(todo)} to run" + (f" on the Dask cluster {args.scheduler}" if scheduler is not None
                                           else f", {jobs} at a time") if todo else ""),
              file=sys.stderr, flush=True)
    progress = Progress(keys, len(cases), len(rows), args.quiet)
    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        if todo:
            results = (dask_results(todo, args.mode, scheduler, args.quiet) if scheduler is not None
                       else pool_results(todo, args.mode, jobs))
            collect(results, rows, keys, out, progress)
    except KeyboardInterrupt:
        write_csv(in_order(rows), keys, out / "sweep.csv")
        print(f"sweep: stopped after {len(rows)}/{len(cases)} runs; wrote those to {out}/sweep.csv (the same "
              "command resumes the sweep)", file=sys.stderr, flush=True)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    elapsed = time.monotonic() - progress.t0
    done = in_order(rows)
    write_csv(done, keys, out / "sweep.csv")
    summary = summarize_cases(done, keys)
    write_case_summary(summary, out / "summary.csv")
    pngs = [] if args.no_figures else plot_sweep(done, axes, out, title=f"{args.scenario or 'paper'} ({args.mode})",
                                                 stat=args.stat)
    failed = sum(bool(r["error"]) for r in done)
    diverged = sum(r["diverged"] == "true" for r in done)
    if not args.quiet:
        print_case_summary(summary, keys)
        pace = f"; ran {progress.ran} in {elapsed:.1f} s ({progress.ran / elapsed:.2f} runs/s)" if progress.ran else ""
        print(f"sweep: {len(done)} runs, {diverged} diverged, {failed} failed{pace}; wrote {out}/sweep.csv, summary.csv"
              + (f", {len(pngs)} PNGs" if pngs else ""), file=sys.stderr)
    for r in done:
        if r["error"]:
            print(f"sweep: case {r['case']} failed: {r['error']}", file=sys.stderr)
    return 1 if failed else 0
