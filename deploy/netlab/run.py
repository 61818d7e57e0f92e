"""``swarm netlab``: a multi-host scenario deployed on this machine, one network namespace per host, with faults.

It does what an operator does with ``swarm deploy``, on one machine: the scenario's hosts become
namespaces of a :class:`~swarmshape.deploy.netlab.namespaces.NetnsLab` (a bridge, one address each; the
scenario's ``listen`` addresses are replaced by the lab's, ports kept, in ``DIR/scenario.toml``),
``swarm deploy`` writes ``DIR/deploy/<host>/`` (the "copy" to each host), and each host's unit
command (``ExecStart``, the unit's directory being that folder) runs in its namespace. An observer per
host (deploy/netlab/observe.py) reads the clock; each network fault of the scenario is applied when the
clock reaches its time (deploy/netlab/faults.py). At the end it copies the recorder host's summary and
figures to ``DIR`` and writes ``DIR/faults.csv``.

Every exit, an error or Ctrl-C included, leaves the lab: its processes are stopped and its namespaces
with their links and rules deleted; a run killed with SIGKILL leaves namespaces that the next run
removes on entry. Needs root.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

from swarmshape.deploy.launch import keys
from swarmshape.deploy.launch.systemd import default_swarm, exec_start, provide_keys, unit_name, write_deployment
from swarmshape.hosts import host_sysctls
from swarmshape.protocol import printable
from swarmshape.scenario import Scenario, dump_toml, load, load_table, override_table
from swarmshape.security import tls_endpoint

from . import faults, observe
from .namespaces import NetnsError, NetnsLab, NsProc, namespace_pids, unavailable_reason

STARTUP_S = 180.0  # how long the hosts may take to come up and the world's clock to start
WORKDIR = "/srv/swarmshape/netlab"  # the units' directory, which each host's folder under DIR/deploy stands for


class NetlabError(RuntimeError):
    pass


class Hosts:
    """The hosts' shares in the lab: start one, kill one (every process in its namespace but the lab's
    instruments), kill one's router. Implements faults.HostControl."""

    def __init__(self, lab: NetnsLab, sc: Scenario, deploy: Path):
        self.lab, self.sc, self.deploy = lab, sc, deploy
        self.procs: dict[str, NsProc] = {}
        self.instruments: set[int] = set()  # pids of observers and delayers: not part of any host
        self.starts: dict[str, int] = {}
        self.argv: dict[str, list[str]] = {}

    def command(self, host: str) -> list[str]:
        """The host's unit command, its directory being DIR/deploy/<host> (the folder copied to the host)."""
        folder = str(self.deploy / host)
        return [a.replace(WORKDIR, folder) for a in exec_start(self.deploy / host / unit_name(self.sc, host))]

    def start(self, host: str) -> None:
        n = self.starts[host] = self.starts.get(host, 0) + 1
        self.argv[host] = self.command(host)
        self.procs[host] = self.lab.spawn(host, f"host_{host}" + (f"_{n}" if n > 1 else ""), self.argv[host],
                                          cwd=self.deploy / host)

    def kill(self, host: str) -> None:
        keep = self.instruments | {p.pid for p in self.lab.procs if p.name.startswith("netdelay_")}
        for pid in namespace_pids(self.lab[host].ns):
            if pid not in keep:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        p = self.procs.get(host)
        if p is not None:
            p.popen.wait(10)

    def kill_router(self, host: str) -> None:
        for pid in namespace_pids(self.lab[host].ns):
            with contextlib.suppress(OSError):
                argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                if b"router" in argv and b"--listen" in argv:
                    os.kill(pid, signal.SIGKILL)
                    return
        raise NetlabError(f"host {host}: no router process to kill")


def _check(sc: Scenario) -> None:
    if not sc.hosts:
        raise ValueError("swarm netlab needs a scenario with [hosts.NAME] tables (docs/scenario.md)")
    if len(sc.hosts) < 2:
        raise ValueError("swarm netlab needs at least two hosts")
    keep = {h.name for h in sc.hosts if h.world or h.recorder}
    for f in sc.net_faults:
        if f.kind in ("kill_host", "restart_host") and f.hosts[0] in keep:
            raise ValueError(f"faults: {f.kind} of host {f.hosts[0]!r}, which runs the world or the recorder: the "
                             "mission or its log would end there; kill a host of robots only")


def lab_scenario(table: dict, sc: Scenario, lab: NetnsLab) -> dict:
    """The scenario's table with each host's listen address replaced by its lab address (port kept), and without
    its ``[security]``: the field's keys are not the lab's (:func:`lab_keys`)."""
    hosts = {name: dict(t) for name, t in table["hosts"].items()}
    for h in sc.hosts:
        hosts[h.name]["listen"] = f"tcp/{lab[h.name].addr}:{h.port}"
    return {**{k: v for k, v in table.items() if k != "security"}, "hosts": hosts}


def lab_keys(sc: Scenario, keys_dir: Path) -> Path:
    """A new authority for this lab run, every identity of the deployment issued (its routers for the lab's
    addresses): the lab is secured as ``swarm deploy`` secures the field, without the field's keys."""
    shutil.rmtree(keys_dir, ignore_errors=True)
    keys.init(keys_dir, name=f"{sc.name} netlab")
    provide_keys(sc, keys_dir)
    return keys_dir


def run_netlab(scenario: str, out: Path, *, duration: float | None = None, stop: threading.Event | None = None,
               quiet: bool = False, swarm: list[str] | None = None, open_swarm: bool = False) -> dict:
    """Deploy (secured, as ``swarm deploy`` is by default, unless ``open_swarm``), run, inject, tear down; returns
    {"summary", "faults", "commands", "exit_codes"}."""
    sc = load(scenario, duration)
    _check(sc)
    reason = unavailable_reason()
    if reason is not None:
        raise PermissionError(f"swarm netlab builds network namespaces: {reason}")
    stop = stop or threading.Event()
    say = (lambda m: None) if quiet else (lambda m: print(f"netlab: {m}", file=sys.stderr, flush=True))
    out.mkdir(parents=True, exist_ok=True)
    result: dict = {}
    with NetnsLab([h.name for h in sc.hosts], logdir=out / "lab") as lab:
        path = out / "scenario.toml"
        path.write_text(dump_toml(lab_scenario(override_table(load_table(scenario), duration), sc, lab)))
        sc = load(path)
        keys_dir = None if open_swarm else lab_keys(sc, out / "authority")
        deploy = out / "deploy"
        write_deployment(sc, path, deploy, WORKDIR, swarm or default_swarm(), keys_dir=keys_dir)
        sysctls = host_sysctls(sc.network.tcp_rto_max_ms)  # each namespace's kernel as the deployment's hosts'
        try:
            for h in sc.hosts:
                lab.set_sysctls(h.name, sysctls)
        except NetnsError as exc:
            say(f"warning: the hosts run without {sysctls} ({printable(str(exc).splitlines()[-1])}); after an outage "
                "their TCP links recover only as TCP's backoff allows (docs/operations.md, *The hosts' TCP*)")
        hosts = Hosts(lab, sc, deploy)
        for h in sc.hosts:
            hosts.start(h.name)
        obs = {}
        for h in sc.hosts:
            p = lab.spawn(h.name, f"observer_{h.name}", [
                sys.executable, "-m", "swarmshape.deploy.netlab.observe", "--name", sc.name,
                "--connect", tls_endpoint(h.listen) if keys_dir else h.listen,
                "--out", str(out / "lab" / f"observed_{h.name}.jsonl"),
                *(["--keys", str(keys_dir)] if keys_dir else [])])
            hosts.instruments.add(p.pid)
            obs[h.name] = p
        for p in obs.values():
            p.wait_for_line("netobserve: ready", 60)
        say(f"{len(sc.hosts)} hosts up ({', '.join(f'{h.name} {lab[h.name].addr}' for h in sc.hosts)}); "
            f"logs in {out / 'lab'}, {deploy}/<host>/run/logs")
        world_host = next(h.name for h in sc.hosts if h.world)
        clock = _Clock(out / "lab" / f"observed_{world_host}.jsonl")
        injected: list[faults.Injected] = []
        # the mission, a start-up of STARTUP_S (the world waits for every agent) and the end: beyond, give up
        deadline = time.monotonic() + STARTUP_S + sc.warmup_s + sc.duration_s + 60.0
        try:
            for f in sc.net_faults:
                while not stop.is_set() and (clock.t() is None or clock.t() < f.at) and \
                        hosts.procs[world_host].running():
                    if time.monotonic() > deadline:
                        raise NetlabError(f"the mission clock did not reach t = {f.at:g} s in time (at {clock.t()}); "
                                          f"see {out / 'lab'} and {deploy}/<host>/run/logs")
                    time.sleep(0.02)
                if stop.is_set() or not hosts.procs[world_host].running():
                    break
                t0 = clock.t()
                if injected:
                    injected[-1].dropped += lab.dropped()
                faults.apply(lab, sc, f, hosts)
                injected.append(faults.Injected(f, t0, clock.t() - t0, -lab.dropped()))
                say(f"t = {t0:.2f} s: {f.kind} {','.join(f.hosts) or (f.link and '-'.join(f.link)) or ''} "
                    f"(in place {injected[-1].apply_s:.2f} s later)")
            while not stop.is_set() and hosts.procs[world_host].running() and time.monotonic() < deadline:
                time.sleep(0.1)
            if injected:
                injected[-1].dropped += lab.dropped()
        finally:
            # the world's host has finished (or we stop): the others end on the clock's end; SIGTERM the rest
            others = [p for n, p in hosts.procs.items() if n != world_host]
            codes = lab.stop_all([hosts.procs[world_host]], grace=60.0)
            codes.update(lab.stop_all(others, grace=30.0))
            lab.stop_all(list(obs.values()), grace=10.0)
        records = [observe.read(out / "lab" / f"observed_{h.name}.jsonl") for h in sc.hosts]
        result["commands"] = dict(hosts.argv)
        result["exit_codes"] = codes
    rows = faults.analyse(sc, injected, records, sc.duration_s)
    faults.write_csv(rows, out / "faults.csv")
    result["faults"] = rows
    rec = next((h.name for h in sc.hosts if h.recorder), None)
    if rec is not None and (deploy / rec / "run" / "summary.json").exists():
        for f in (deploy / rec / "run").iterdir():
            if f.suffix in (".json", ".png", ".csv", ".npz"):
                shutil.copyfile(f, out / f.name)
        summary = json.loads((out / "summary.json").read_text())
        summary["netlab"] = {"faults": rows, "exit_codes": codes, "interrupted": stop.is_set()}
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        result["summary"] = summary
    return result


class _Clock:
    """The simulation clock as the world's host's observer last wrote it."""

    def __init__(self, path: Path):
        self._tail, self.last = observe.Tail(path), None

    def t(self) -> float | None:
        for d in self._tail.new():
            if "c" in d:
                self.last = d["c"]
        return self.last


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("netlab", help="run a multi-host scenario on this machine in network namespaces, with faults",
                       description="One network namespace per [hosts.NAME], joined by a bridge; each host's share "
                                   "started by its swarm deploy unit command; the scenario's network faults "
                                   "(net_loss, net_delay, partition, heal, kill_host, restart_host, restart_router) "
                                   "applied below zenoh at their mission times. Writes the summary, figures and "
                                   "faults.csv. Needs root.")
    p.add_argument("scenario", help="scenario TOML with [hosts.NAME] tables")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--duration", type=float, default=None, help="override duration_s")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--open", action="store_true",
                   help="an open lab swarm (no TLS); by default the lab makes its own authority in OUT/authority "
                        "and runs secured, as swarm deploy does")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    stop = threading.Event()
    from swarmshape.transport import install_stop_handlers

    install_stop_handlers(stop)
    res = run_netlab(args.scenario, args.out, duration=args.duration, stop=stop, quiet=args.quiet,
                     open_swarm=args.open)
    for r in res["faults"]:
        print(", ".join(f"{k} {v}" for k, v in r.items() if v not in (None, "")))
    bad = {n: c for n, c in res["exit_codes"].items() if c != 0}
    print(f"wrote {args.out}/faults.csv" + (", summary.json, figures" if "summary" in res else
                                             " (no summary: see the recorder host's logs)"))
    if bad:
        print(f"hosts that did not end cleanly: {bad}", file=sys.stderr)
    return 1 if bad or "summary" not in res else 0
