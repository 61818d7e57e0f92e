"""The network faults of a scenario, executed on a :class:`~swarmshape.deploy.netlab.namespaces.NetnsLab`, and
faults.csv.

:func:`apply` turns one :class:`~swarmshape.hosts.NetFault` into nftables rules, a delayer, or a
process action through a :class:`HostControl` (kill a host's processes, start its share again, kill its
router). :func:`analyse` reads what every host's observer saw (deploy/netlab/observe.py) and gives one row
per fault:

- ``injected_t``: mission time it was applied; ``apply_s``: how long that took (each host's rules in turn, a
  host's processes started), on a loaded machine up to seconds.
- ``detected_t``: when the rest noticed. For a fault on hosts (partition, kill_host, restart_router):
  the last of the other hosts' robots with a graph neighbour there has dropped every such neighbour from
  its telemetry (blank if one never did: a router restarted within the neighbour timeout); for
  restart_host and heal: the last of them lists all of them again; for loss and delay,
  which nobody is meant to notice: the first tick any robot missed an edge (blank if none did).
- ``whole_t``: the first time, from detection on (from injection where nothing is detected), from which
  for ``HOLD_S`` the swarm is whole: every robot expected after the fault reports, each with all its graph
  neighbours among them.
- ``reconverged_t``: the first time from which, for ``HOLD_S``, the swarm is whole and its centre is
  within ``tol_m`` (:data:`TOL_M`) of the desired one.
- ``worst_error_m``: the largest centre error |mean of the robots' points - desired centre| between
  injection and re-convergence (or the next fault).
- ``packets_dropped``: what the lab's rules dropped while this fault was the latest.

The centre is the shape component the swarm restores within seconds; the spreads take tens of seconds
at the paper's gains, so they are in the summary's tracking errors, not in this table.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from swarmshape.hosts import NetFault
from swarmshape.scenario import Scenario

from .namespaces import NetnsLab

GRID_S = 0.1  # the analysis' time step
HEARD_S = 0.5  # a robot counts as there if its telemetry (every tick) came this recently: the neighbour timeout
HOLD_S = 1.0  # re-converged means: whole and within tolerance for this long
TOL_M = 0.3  # ... the tolerance: the centre within 0.3 m of the desired one (the robots are 2 m apart)
HOST_FAULTS = ("partition", "kill_host", "restart_router")  # the rest should notice these


class HostControl(Protocol):
    def kill(self, host: str) -> None: ...
    def start(self, host: str) -> None: ...
    def kill_router(self, host: str) -> None: ...


@dataclass
class Injected:
    fault: NetFault
    t: float  # mission time it was applied (from then on)
    apply_s: float  # how long applying it took (rules on several hosts, a process started)
    dropped: int = 0  # packets dropped by the lab's rules while it was the latest fault


def apply(lab: NetnsLab, sc: Scenario, f: NetFault, ctl: HostControl) -> None:
    names = [h.name for h in sc.hosts]
    if f.kind == "net_loss":
        pct = round(100 * f.loss)
        if f.link is not None:
            lab.set_loss(f.link[0], pct, peers=[f.link[1]])
        elif f.hosts:
            lab.set_loss(f.hosts[0], pct)
        else:  # every link at this loss: each pair's rules on one end only, so no packet is drawn twice
            for i, a in enumerate(names[:-1]):
                lab.set_loss(a, pct, peers=names[i + 1:])
    elif f.kind == "net_delay":
        for h in f.hosts or names:
            lab.set_delay(h, f.delay_s, f.jitter_s)
    elif f.kind == "partition":
        rest = [n for n in names if n not in f.hosts]
        for h in f.hosts:
            lab.partition(h, peers=rest)
    elif f.kind == "heal":
        for h in names:
            lab.heal(h)
    elif f.kind == "kill_host":
        ctl.kill(f.hosts[0])
    elif f.kind == "restart_host":
        ctl.kill(f.hosts[0])
        ctl.start(f.hosts[0])
    elif f.kind == "restart_router":
        ctl.kill_router(f.hosts[0])
    else:
        raise ValueError(f"unknown network fault {f.kind!r}")


# ----------------------------------------------------------------------------- faults.csv
@dataclass
class Timeline:
    """Telemetry of every robot from every host's observer, deduplicated, on the mission clock."""

    tel: dict[int, list[dict]] = field(default_factory=dict)  # robot -> samples in time order

    @classmethod
    def from_observers(cls, records: list[list[dict]]) -> Timeline:
        seen, tel = set(), {}
        for rec in records:
            for d in rec:
                if "r" in d and (d["r"], d["s"], d["t"]) not in seen:
                    seen.add((d["r"], d["s"], d["t"]))
                    tel.setdefault(d["r"], []).append(d)
        for v in tel.values():
            v.sort(key=lambda d: d["t"])
        return cls(tel)

    def grid(self, sc: Scenario, t0: float, t1: float):
        """Per step in [t0, t1): (time, robots heard, robots with all graph neighbours among those heard,
        centre error in m)."""
        times = np.arange(t0, t1, GRID_S)
        idx = {r: 0 for r in self.tel}
        out = []
        for g in times:
            last = {}
            for r, v in self.tel.items():
                i = idx[r]
                while i < len(v) and v[i]["t"] <= g:
                    i += 1
                idx[r] = i
                if i and v[i - 1]["t"] > g - HEARD_S - 1e-9:
                    last[r] = v[i - 1]
            heard = set(last)
            whole = {r for r, d in last.items() if set(d["n"]) == set(sc.neighbours(r)) & heard}
            err = float("nan")
            if len(last) >= 2:
                q = np.array([d["q"] for d in last.values()])
                z = np.median(np.array([d["z"] for d in last.values()]), axis=0)
                err = float(np.hypot(*(q.mean(axis=0) - z[:2])))
            out.append((float(g), heard, whole, err))
        return out

    def heard(self, t0: float, t1: float) -> set[int]:
        return {r for r, v in self.tel.items() if any(t0 <= d["t"] < t1 for d in v)}

    def first(self, robots: set[int], t0: float, t1: float, cond) -> float | None:
        """The last, over ``robots`` that have samples, of each one's first sample in [t0, t1) meeting ``cond``."""
        worst = None
        for r in robots:
            hit = next((d["t"] for d in self.tel.get(r, []) if t0 <= d["t"] < t1 and cond(d)), None)
            if hit is None:
                return None
            worst = hit if worst is None else max(worst, hit)
        return worst


def robots_of(sc: Scenario, hosts: tuple[str, ...]) -> set[int]:
    return {r for h in sc.hosts if h.name in hosts for r in h.robots}


def analyse(sc: Scenario, injected: list[Injected], records: list[list[dict]], end_t: float) -> list[dict]:
    tl = Timeline.from_observers(records)
    if not injected:
        return []
    tol = TOL_M
    rows = []
    everyone = set(sc.ids)
    expected = set(everyone)
    for n, inj in enumerate(injected):
        f, t_i = inj.fault, inj.t
        t_next = injected[n + 1].t if n + 1 < len(injected) else end_t
        hit = robots_of(sc, f.hosts) if f.kind in (*HOST_FAULTS, "restart_host") else set()
        if f.kind == "kill_host":
            expected -= hit
        elif f.kind == "restart_host":
            expected |= hit
        there = tl.heard(t_i - HEARD_S, t_i)  # the robots that can notice: those running at the time
        watchers = {r for r in (expected - hit) & there if set(sc.neighbours(r)) & hit}
        if f.kind in HOST_FAULTS:
            detected = tl.first(watchers, t_i, t_next, lambda d, h=hit: not set(d["n"]) & h)
        elif f.kind in ("restart_host", "heal"):
            back = hit or everyone
            watchers = {r for r in expected & there if set(sc.neighbours(r)) & back} - hit
            detected = tl.first(watchers, t_i, t_next,
                                lambda d, b=back: set(sc.neighbours(d["r"])) & b <= set(d["n"]))
        else:
            cells = tl.grid(sc, t_i, t_next)
            detected = next((g for g, heard, whole, _ in cells if heard == expected and whole != heard), None)
        cells = tl.grid(sc, t_i, t_next)
        worst = max([e for _, heard, _, e in cells if heard == expected and np.isfinite(e)], default=0.0)
        is_whole = [heard == expected and whole == heard for _, heard, whole, _ in cells]
        after = detected if detected is not None and f.kind in (*HOST_FAULTS, "restart_host", "heal") else t_i
        whole_t = _held(cells, [w and g >= after for (g, *_), w in zip(cells, is_whole, strict=True)])
        reconv = _held(cells, [w and np.isfinite(e) and e <= tol
                               for (_, _, _, e), w in zip(cells, is_whole, strict=True)])
        target = ",".join(f.hosts) if f.hosts else ("-".join(f.link) if f.link else "all")
        value = f.loss if f.kind == "net_loss" else (f"{f.delay_s}+-{f.jitter_s}" if f.kind == "net_delay" else "")
        rows.append({"kind": f.kind, "target": target, "value": value, "injected_t": round(t_i, 2),
                     "detected_t": None if detected is None else round(detected, 2),
                     "detect_s": None if detected is None else round(detected - t_i, 2),
                     "whole_t": None if whole_t is None else round(whole_t, 2),
                     "whole_s": None if whole_t is None else round(whole_t - t_i, 2),
                     "reconverged_t": None if reconv is None else round(reconv, 2),
                     "reconverge_s": None if reconv is None else round(reconv - t_i, 2),
                     "worst_error_m": round(worst, 3), "tol_m": round(tol, 3), "packets_dropped": inj.dropped,
                     "apply_s": round(inj.apply_s, 2)})
    return rows


def _held(cells: list, ok: list[bool]) -> float | None:
    """The start of the first run of ``ok`` cells that lasts HOLD_S."""
    start = None
    for (g, *_), good in zip(cells, ok, strict=True):
        if not good:
            start = None
            continue
        start = g if start is None else start
        if g - start >= HOLD_S - 1e-9:
            return start
    return None


def write_csv(rows: list[dict], path: Path) -> None:
    cols = ["kind", "target", "value", "injected_t", "detected_t", "detect_s", "whole_t", "whole_s",
            "reconverged_t", "reconverge_s",
            "worst_error_m", "tol_m", "packets_dropped", "apply_s"]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r[k] is None else r[k] for k in cols})
