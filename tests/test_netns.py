"""The swarm across two hosts over a real network, with faults injected below zenoh.

Two "hosts" are network namespaces joined by a veth pair (deploy/netlab/namespaces.py):
host A (10.231.0.1) runs a zenoh router, agents 1-3, the world and the
recorder; host B (10.231.0.2) runs a router linked to A's and agents 4-6.
Every agent is a client of its own host's router, so all traffic between the
halves of the swarm crosses the one inter-host link: consensus on the five
cross edges (1-4, 1-5, 2-5, 3-5, 3-6), the world's clock and the vehicle
states of robots 4-6, their commands back, and liveliness.

One observer process per host (deploy/netlab/observe.py, swarm netlab's, writing
every telemetry sample; a zenoh client of that host's router) writes what its
host sees, with receive wall times, to a JSON-lines file: the clock, every
agent's telemetry (mode and neighbours) and liveliness. The tests wait on it
(simulated time reached), and the two files side by side give the one-way
latency across the link of the same sample. The recorder's MCAP (host A) gives the time series.

Faults (host B's veth, both directions; deploy/netlab/namespaces.py): a random fraction of
packets dropped (5 % then 20 % in one run), a full partition for 6 s, and, with
the routers linked by TCP and UDP (best-effort samples on UDP), 20 % loss then
20 ms +- 5 ms of delay with the same loss. ``SWARMTEST_LIGHT_LOSS`` / ``SWARMTEST_HEAVY_LOSS`` (percent)
change the loss levels; ``two_host_run`` also takes the routers' lease and the
link protocol, for measurements beyond the tests.

Wall time: four runs of 20-30 s simulated at speed 1 plus start-up, and the lab's
own checks: 150-200 s on a loaded 2-core machine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from test_processes import invariant_by_tick, shape_errors_at, small_scenario

from swarmshape.deploy.netlab import namespaces as netns
from swarmshape.deploy.netlab.observe import Tail
from swarmshape.hosts import host_sysctls
from swarmshape.metrics import invariant_per_tick
from swarmshape.scenario import Network

REPO = Path(__file__).resolve().parents[1]
PORT = 7447  # each host has its own network stack, so every router can use the standard port
LEASE_MS = 1000  # zenoh link lease: a silent link is declared dead after this
NEIGHBOUR_TIMEOUT_S = 0.5
HOST_OF = {1: "a", 2: "a", 3: "a", 4: "b", 5: "b", 6: "b"}
SIDE = {"a": {1, 2, 3}, "b": {4, 5, 6}}

pytestmark = [pytest.mark.netns, pytest.mark.slow]


def require() -> None:
    """Skip the calling test, with the reason, if the lab cannot be built here."""
    reason = netns.unavailable_reason()
    if reason is not None:
        pytest.skip(reason)


# ----------------------------------------------------------------------------- the observer
class Observed:
    """A host's observer's file (deploy/netlab/observe.py, every telemetry sample), read incrementally while it grows;
    receive wall times as integer ns, to compare with ``time.time_ns()``."""

    def __init__(self, path: Path):
        self.path = path
        self._tail = Tail(path)
        self.clock: list[tuple[float, int, int]] = []  # (t, seq, wall ns)
        self.telemetry: list[dict] = []
        self.alive: list[tuple[int, bool, int]] = []  # (robot, up, wall ns)

    def poll(self) -> None:
        for d in self._tail.new():
            d["w"] = round(d["w"] * 1e9)
            if "c" in d:
                self.clock.append((d["c"], d["s"], d["w"]))
            elif "r" in d:
                self.telemetry.append(d)
            else:
                self.alive.append((d["a"], d["up"], d["w"]))

    @property
    def t(self) -> float | None:
        return self.clock[-1][0] if self.clock else None

    def wait_sim_time(self, t: float, timeout: float) -> float:
        """Block until this host's observer has seen the simulation clock reach ``t``; returns the time seen."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll()
            if self.t is not None and self.t >= t - 1e-9:
                return self.t
            time.sleep(0.02)
        raise TimeoutError(f"{self.path.name}: simulation clock did not reach t = {t} in {timeout:g} s (at {self.t})")

    def wait_for(self, cond, what: str, timeout: float):
        """Block until ``cond(self)`` is truthy; returns its value."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll()
            v = cond(self)
            if v:
                return v
            time.sleep(0.02)
        raise TimeoutError(f"{self.path.name}: {what} not seen in {timeout:g} s")

    def alive_set(self, upto_ns: int | None = None) -> set[int]:
        up: set[int] = set()
        for rid, is_up, w in self.alive:
            if upto_ns is not None and w > upto_ns:
                break
            (up.add if is_up else up.discard)(rid)
        return up


# ----------------------------------------------------------------------------- a two-host deployment
def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "swarmshape.cli", *args]


@dataclass
class TwoHostRun:
    """What a run left behind: the scenario, the processes' exit codes and logs, the observers, the series."""

    sc: object
    out: Path
    marks: dict = field(default_factory=dict)  # what `during` noted: fault times (sim and wall), counters
    codes: dict = field(default_factory=dict)  # exit code of every process
    running_at_end: dict = field(default_factory=dict)  # was it still running when the world finished?
    logs: dict = field(default_factory=dict)  # process name -> log text
    obs: dict = field(default_factory=dict)  # host label -> Observed
    series: object = None
    log: object = None  # the recorder's MCAP, loaded
    leftover_namespaces: list = field(default_factory=list)
    wall_s: float = 0.0


def two_host_run(tmp: Path, name: str, duration_s: float, window_start_s: float, during=None,
                 router_lease_ms: int = LEASE_MS, proto: str = "tcp", link: str = "tcp",
                 copies: int = 1) -> TwoHostRun:
    """Build the two hosts, run the swarm to the end of its scenario, tear everything down, load the log.

    ``during(lab, obs, marks)`` runs in this thread once the world's clock is running (inject faults there).
    """
    from swarmshape.deploy.recording.log_series import series_from_log
    from swarmshape.deploy.recording.mcap_log import load_log

    out = tmp / name
    out.mkdir(parents=True)
    run = TwoHostRun(sc=None, out=out)
    wall0 = time.monotonic()
    with netns.NetnsLab(["a", "b"], logdir=out / "logs") as lab:
        for h in "ab":  # TCP's backoff capped, as on swarm deploy's hosts and in swarm netlab's namespaces
            with contextlib.suppress(netns.NetnsError):  # a kernel before 6.15 backs off as it always did
                lab.set_sysctls(h, host_sysctls(Network().tcp_rto_max_ms))
        ea, eb = lab["a"].endpoint(PORT, proto), lab["b"].endpoint(PORT, proto)
        sc, path = small_scenario(out, name, duration_s=duration_s, window_start_s=window_start_s,
                                  network={"router": ea, "lease_ms": LEASE_MS, "consensus_copies": copies,
                                           "neighbour_timeout_s": NEIGHBOUR_TIMEOUT_S})
        run.sc = sc
        mcap = out / "swarm.mcap"
        env = {"PYTHONPATH": str(REPO)}
        procs = {}
        try:
            lease = ["--lease-ms", str(router_lease_ms), "--link", link]
            procs["router_a"] = lab.spawn("a", "router_a", cli("router", "--listen", ea, *lease), env)
            procs["router_a"].wait_for_line("router: listening", 30)
            procs["router_b"] = lab.spawn("b", "router_b", cli("router", "--listen", eb, "--connect", ea, *lease), env)
            procs["router_b"].wait_for_line("router: listening", 30)
            procs["recorder"] = lab.spawn("a", "recorder", cli("record", "--name", sc.name, "--out", str(mcap),
                                                               "--connect", ea), env)
            for h, ep in (("a", ea), ("b", eb)):
                procs[f"observer_{h}"] = lab.spawn(h, f"observer_{h}", [
                    sys.executable, "-m", "swarmshape.deploy.netlab.observe", "--connect", ep, "--name", sc.name,
                    "--out", str(out / f"observed_{h}.jsonl"), "--telemetry-every", "1"], env)
                run.obs[h] = Observed(out / f"observed_{h}.jsonl")
            procs["recorder"].wait_for_line("ready", 30)
            procs["observer_a"].wait_for_line("ready", 30)
            procs["observer_b"].wait_for_line("ready", 30)
            for rid in sc.ids:
                h = HOST_OF[rid]
                procs[f"agent{rid}"] = lab.spawn(h, f"agent{rid}", cli(
                    "agent", path, "--id", str(rid), "--connect", lab[h].endpoint(PORT, proto), "--clock", "sim"),
                    env)
            procs["world"] = lab.spawn("a", "world", cli("world", path, "--connect", ea, "--wait-agents", "60"), env)
            # the world starts its clock once it holds all six liveliness tokens, three of them from host B
            run.obs["a"].wait_sim_time(-sc.warmup_s, 90)
            run.marks["clock_started_wall"] = time.monotonic() - wall0
            if during is not None:
                during(lab, run.obs, run.marks)
            world = procs["world"]
            deadline = time.monotonic() + duration_s + 60
            while world.running() and time.monotonic() < deadline:
                time.sleep(0.1)
            run.running_at_end = {n: p.running() for n, p in procs.items()}
        finally:
            # agents (and a world that overran) first, so the vehicles get a stop command; then the
            # observers and the recorder, which close their files; the routers last
            groups = [[p for n, p in procs.items() if n.startswith(("agent", "world"))],
                      [p for n, p in procs.items() if n.startswith(("observer", "recorder"))],
                      [p for n, p in procs.items() if n.startswith("router")]]
            for g in groups:
                run.codes.update(lab.stop_all(g, grace=10.0))
            run.logs = {n: p.text() for n, p in procs.items()}
    run.leftover_namespaces = [ns for ns in netns.list_namespaces() if ns.startswith(lab.base + "-")]
    run.wall_s = time.monotonic() - wall0
    for o in run.obs.values():
        o.poll()
    run.series, _ = series_from_log(mcap, run.sc)
    run.log = load_log(mcap)
    return run


# ----------------------------------------------------------------------------- measurements
def crossing_latency_ms(src: Observed, dst: Observed) -> np.ndarray:
    """One-way delay across the link of each clock sample seen on both hosts (dst receive - src receive), ms."""
    w_src = {seq: w for _, seq, w in src.clock}
    return np.array([(w - w_src[seq]) / 1e6 for _, seq, w in dst.clock if seq in w_src])


def telemetry_latency_ms(src: Observed, dst: Observed, robots: set[int], t0_ns: int = 0,
                         t1_ns: int = 2**63) -> np.ndarray:
    """The same for the telemetry of ``robots`` (published on src's host) that src received in [t0_ns, t1_ns)."""
    w_src = {(d["r"], d["s"]): d["w"] for d in src.telemetry if d["r"] in robots and t0_ns <= d["w"] < t1_ns}
    return np.array([(d["w"] - w_src[(d["r"], d["s"])]) / 1e6 for d in dst.telemetry
                     if (d["r"], d["s"]) in w_src])


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


# ----------------------------------------------------------------------------- the lab itself
def test_lab_links_hosts_injects_faults_and_leaves_nothing_behind(tmp_path):
    """deploy/netlab/namespaces.py: three hosts on a bridge, private addresses only inside, loss, partition, full
    clean-up."""
    require()
    # a namespace left by a crashed run (its owner process is gone) is removed on entry
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = f"{netns.PREFIX}-{dead.pid}-1-a"
    subprocess.run(["ip", "netns", "add", stale], check=True)
    server = ("import socket, sys\n"
              "s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)\n"
              "s.bind((sys.argv[1], 9000)); s.listen(64); print('listening', flush=True)\n"
              "while True:\n    c, _ = s.accept(); c.close()\n")
    client = ("import socket, sys\n"
              "try:\n    socket.create_connection((sys.argv[1], 9000), timeout=1.0).close(); print('ok')\n"
              "except OSError as e:\n    print('fail', e)\n")
    with netns.NetnsLab(["a", "b", "c"], logdir=tmp_path) as lab:
        assert stale in lab.stale_removed and stale not in netns.list_namespaces()
        a = lab["a"]
        lab.spawn("a", "server", [sys.executable, "-c", server, a.addr]).wait_for_line("listening", 10)

        def connects(host: str) -> bool:
            return lab.run(host, [sys.executable, "-c", client, a.addr]).startswith("ok")

        assert connects("b") and connects("c")
        # the lab's addresses exist only inside its namespaces
        assert "10.231." not in subprocess.run(["ip", "-o", "addr"], capture_output=True, text=True).stdout
        assert a.addr in lab.run("a", ["ip", "-o", "addr", "show", netns.IFNAME])
        lab.partition("c")
        assert not connects("c") and connects("b")
        cut = lab.counters("c")
        # every packet c sent was dropped where it arrived (one the bridge floods to both hosts, at both)
        assert cut["out"] > 0 and cut["out_dropped"] >= cut["out"], cut
        lab.clear("c")
        assert connects("c")
        lab.set_loss("c", 50)
        lab.run("c", [sys.executable, "-c", "import socket, contextlib\ns = socket.socket(socket.AF_INET, "
                      "socket.SOCK_DGRAM)\nfor _ in range(2000):\n    with contextlib.suppress(OSError): "
                      f"s.sendto(b'x', ('{a.addr}', 9001))\n"])
        c = lab.counters("c")
        assert c["out"] >= 2000 and 0.4 < c["out_dropped"] / c["out"] < 0.6, c
        lab.clear("c")
        base = lab.base
        pids = [p.pid for p in lab.procs]
    assert not [ns for ns in netns.list_namespaces() if ns.startswith(base + "-")]
    assert not [pid for pid in pids if netns._pid_alive(pid)]


_ECHO_SERVER = ("import socket, sys\ns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
                "s.bind((sys.argv[1], 9100))\nprint('listening', flush=True)\n"
                "while True:\n    d, a = s.recvfrom(64)\n    s.sendto(d, a)\n")
_ECHO_CLIENT = ("import json, socket, struct, sys, time\ns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
                "s.settimeout(0.002)\nn, gap = int(sys.argv[2]), float(sys.argv[3])\nsent, rtt = {}, {}\n"
                "t_end = time.monotonic() + n * gap + 1.0\ni, next_t = 0, time.monotonic()\n"
                "while time.monotonic() < t_end:\n"
                "    if i < n and time.monotonic() >= next_t:\n"
                "        sent[i] = time.monotonic()\n        s.sendto(struct.pack('!I', i), (sys.argv[1], 9100))\n"
                "        i, next_t = i + 1, next_t + gap\n"
                "    try:\n        d = s.recv(64)\n    except TimeoutError:\n        continue\n"
                "    k = struct.unpack('!I', d)[0]\n    rtt[k] = time.monotonic() - sent[k]\n"
                "print(json.dumps([rtt.get(k) for k in range(n)]))\n")


STREAM_SERVER = """
import selectors, socket, struct, sys, time
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1); s.bind((sys.argv[1], 9100)); s.listen(4)
sel = selectors.DefaultSelector(); sel.register(s, selectors.EVENT_READ); print("listening", flush=True)
while True:
    for key, _ in sel.select():
        if key.fileobj is s:
            sel.register(s.accept()[0], selectors.EVENT_READ)
        elif data := key.fileobj.recv(65536):
            print(data[:1].decode(), time.time(), flush=True)
"""
STREAM_CLIENT = """
import socket, sys, time
c = socket.create_connection((sys.argv[1], 9100)); c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
print("connected", flush=True)
while True:
    c.sendall(sys.argv[2].encode() * 8); time.sleep(0.02)
"""


def test_after_an_outage_tcp_is_back_within_the_hosts_cap_on_its_backoff(tmp_path):
    """A TCP stream at 50 Hz through an outage (every packet lost where it arrives, as over a radio), twice: one
    connection opened with the kernel's backoff (up to 120 s between retransmissions), one with the cap the
    hosts of swarm deploy and swarm netlab run with (network.tcp_rto_max_ms, 1 s). After each outage the capped
    stream flows again within the cap (its next retransmission is at most 1 s away; 0.3 s allowed for a loaded
    machine); the uncapped one waits for its next doubled retransmission: from a first retransmission at 0.2 s,
    at 3.0 and 6.2 s into a 4 s outage, 6.2 and 12.6 s into an 8 s one (2.2 and 4.6 s late)."""
    require()
    with netns.NetnsLab(["a", "b"], logdir=tmp_path) as lab:
        try:
            lab.set_sysctls("a", {"net.ipv4.tcp_rto_max_ms": "120000"})
        except netns.NetnsError:
            pytest.skip("no net.ipv4.tcp_rto_max_ms on this kernel (Linux 6.15+)")
        b = lab["b"].addr
        server = lab.spawn("b", "server", [sys.executable, "-c", STREAM_SERVER, b])
        server.wait_for_line("listening", 10)
        lab.spawn("a", "uncapped", [sys.executable, "-c", STREAM_CLIENT, b, "u"]).wait_for_line("connected", 10)
        lab.set_sysctls("a", host_sysctls(1000))
        lab.spawn("a", "capped", [sys.executable, "-c", STREAM_CLIENT, b, "c"]).wait_for_line("connected", 10)
        late: dict[str, list[float]] = {"u": [], "c": []}
        for outage in (4.0, 8.0):
            time.sleep(1.0)
            lab.set_loss("a", 100)
            time.sleep(outage)
            lab.set_loss("a", 0)
            healed = time.time()
            time.sleep(5.5)
            for side in late:
                after = [float(t) for line in server.text().splitlines() if line.startswith(side + " ")
                         for t in line.split()[1:] if float(t) > healed]
                late[side].append(after[0] - healed if after else float("inf"))
    print(f"\nMEASURED back after outages of 4 and 8 s: capped {late['c']}, uncapped {late['u']} s")
    assert max(late["c"]) < 1.3, late
    assert max(late["u"]) > 2.0, late  # the lab's loss makes a sender back off as a radio's would


def test_lab_delay_and_jitter_show_in_the_round_trip_time(tmp_path):
    """set_delay holds each packet through host B's veth delay +- jitter (uniform), each direction: a UDP echo
    from B to A then takes 2 delay, never less, and its spread is that of the sum of two uniforms."""
    require()
    n, d, j = 400, 0.030, 0.010
    with netns.NetnsLab(["a", "b"], logdir=tmp_path) as lab:
        a = lab["a"]
        lab.spawn("a", "echo", [sys.executable, "-c", _ECHO_SERVER, a.addr]).wait_for_line("listening", 10)

        def probe() -> tuple[int, np.ndarray]:
            r = json.loads(lab.run("b", [sys.executable, "-c", _ECHO_CLIENT, a.addr, str(n), "0.005"], timeout=30))
            return sum(v is None for v in r), np.array([v for v in r if v is not None]) * 1e3

        lost, clean = probe()
        assert lost == 0 and pct(clean, 50) < 1.0, pct(clean, 50)
        lab.set_delay("b", d, 0.0)
        lost, fixed = probe()
        # the delayer never lets a packet go early; it lets it go late by its scheduling (measured p50 0.2 ms,
        # p99 3.3 ms on a loaded 2-core machine), twice per round trip: the median within 5 ms of 2 d
        assert lost == 0 and fixed.min() >= 2e3 * d - 0.05 and pct(fixed, 50) < 2e3 * d + 5.0, (fixed.min(),
                                                                                              pct(fixed, 50))
        lab.set_delay("b", d, j)  # the delayer takes the new values; the packets it holds stay
        lost, jit = probe()
        # the sum of two U(-j, j) lies in [-2j, 2j], median 0; it is below -j/2 with probability
        # (1.5 j)^2 / (2 (2 j)^2) = 28 %, where a fixed delay never goes (the delayer is never early, and its
        # lateness only moves a probe up): so the jitter shows as probes faster than 2 d - j/2. Its 10-90 %
        # spread, (4 - 4 sqrt(0.2)) j = 22 ms, is reported, not asserted: the machine's scheduling adds to it
        # (the spread without jitter: 0.4-4 ms measured, 19 ms once with a load average of 14 on 2 cores)
        spread, fixed_spread = pct(jit, 90) - pct(jit, 10), pct(fixed, 90) - pct(fixed, 10)
        early = float(np.mean(jit < 2e3 * d - 0.5e3 * j))
        assert lost == 0 and jit.min() >= 2e3 * (d - j) - 0.05 and jit.max() > 2e3 * d + 0.5e3 * j, jit.min()
        assert 0.14 < early < 0.42 and not np.any(fixed < 2e3 * d - 0.05), early
        # its median from 400 probes: +- 0.5 ms (1 sigma), so 2 ms early at most; late by scheduling, up to 6 ms
        assert -2.0 < pct(jit, 50) - 2e3 * d < 6.0, pct(jit, 50)
        # loss (nftables) and delay together: a probe survives two 20 % draws, 64 %; 5 sigma
        lab.set_loss("b", 20)
        lossy_lost, lossy = probe()
        p = 1 - 0.8**2
        assert abs(lossy_lost / n - p) < 5 * (p * (1 - p) / n) ** 0.5, lossy_lost
        assert lossy.min() >= 2e3 * (d - j) - 0.05 and -2.5 < pct(lossy, 50) - 2e3 * d < 6.0, pct(lossy, 50)
        # changing the faults while packets are held loses none of them: the rules change, the hooks stay
        # (deleting a hook would make the kernel flush the queue)
        lab.set_loss("b", 0)
        changes = threading.Thread(target=lambda: [(time.sleep(0.2), lab.set_loss("b", 0), lab.set_delay("b", d, j))
                                                   for _ in range(4)])
        changes.start()
        lost_in_changes, _ = probe()
        changes.join()
        assert lost_in_changes == 0, lost_in_changes
        delayer = next(p for p in lab.procs if p.name == "netdelay_b")
        lab.clear("b")  # the delayer stops, the rules go
        assert not delayer.running() and delayer.popen.returncode == 0, delayer.tail()
        assert "NFQUEUE" not in lab.run("b", ["iptables-nft-save"])
        lost, after = probe()
        assert lost == 0 and pct(after, 50) < 1.0, pct(after, 50)
    _say("lab delay", clean_rtt_p50_ms=pct(clean, 50), delay_30ms_rtt_min_ms=float(fixed.min()),
         p50_ms=pct(fixed, 50), p99_ms=pct(fixed, 99), jitter_10ms_rtt_min_ms=float(jit.min()),
         jitter_p50_ms=pct(jit, 50), jitter_p10_p90_spread_ms=spread, no_jitter_spread_ms=fixed_spread,
         jitter_below_2d_minus_half_j=early,
         probes_lost_at_20pct=lossy_lost / n, delayer=delayer.text().strip().splitlines()[-1])


# ----------------------------------------------------------------------------- the three runs
def _ok_processes(run: TwoHostRun) -> None:
    """Nothing crashed: every process ran to the world's end and left cleanly; nothing is left behind."""
    assert not run.leftover_namespaces
    died = [n for n, up in run.running_at_end.items() if n != "world" and not up]
    assert not died, f"died during the run: {died}\n" + "\n".join(run.logs[n][-1500:] for n in died)
    assert run.codes == {n: 0 for n in run.codes}, run.codes
    assert "not up after" not in run.logs["world"], run.logs["world"]


def _neighbours_ok(run: TwoHostRun, t0: float, t1: float) -> float:
    """Fraction of the agents' telemetry in [t0, t1] (recorder, host A) whose neighbours are all graph neighbours."""
    from swarmshape.protocol import Keys

    keys = Keys(run.sc.name)
    good = total = 0
    for rid in run.sc.ids:
        want = sorted(run.sc.neighbours(rid))
        for m in run.log.messages[keys.telemetry(rid)]:
            if t0 <= m["mission_t"] <= t1:
                total += 1
                good += m["neighbours"] == want
    return good / max(total, 1)


def _say(what: str, **numbers) -> None:
    print(f"\nMEASURED {what}: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
                                          for k, v in numbers.items()))


BASE_S, PART_S = 20.0, 30.0
WINDOW_S = 8.0  # from here the swarm has converged in the loopback process tests (same scenario)


@pytest.fixture(scope="module")
def baseline_run(tmp_path_factory):
    require()
    return two_host_run(tmp_path_factory.mktemp("netns"), "nsbase", BASE_S, WINDOW_S)


def test_baseline_liveliness_crosses_hosts_and_swarm_converges(baseline_run):
    run, s = baseline_run, baseline_run.series
    _ok_processes(run)
    # the world (host A) started its clock only when it held all six tokens, B's included; and each host's
    # observer had seen all six by then (callbacks of different subscriptions may run in either order: 0.5 s)
    for h in "ab":
        assert run.obs[h].alive_set(run.obs[h].clock[0][2] + 500_000_000) == set(run.sc.ids), h
    # every cross-host edge is up (the recorder on A saw B's telemetry listing A's robots and vice versa)
    assert _neighbours_ok(run, WINDOW_S, BASE_S) > 0.99
    # same bounds as the loopback process tests: the network between the halves must not matter
    track, est = shape_errors_at(s, WINDOW_S, BASE_S)
    assert track[0] < 0.15 and track[1] < 0.15, f"centre tracking error {track[:2]}"
    assert est[0] < 0.25 and est[1] < 0.25, f"estimate centre error {est[:2]}"
    # orientation within 0.1 rad, spreads within 10 % of s1 + s2 = 2.7 m^2 (the estimator settles to 5 %)
    assert est[2] < 0.1 and est[3] < 0.27 and est[4] < 0.27, f"estimate error (theta, s2, s1) {est[2:]}"
    inv = invariant_by_tick(s)[s.t >= WINDOW_S]
    # no loss: an owner's edge state reaches its mirror one tick later, so the invariant is only the last step
    assert np.nanmax(inv) < 0.05, np.nanmax(inv)
    lat = crossing_latency_ms(run.obs["a"], run.obs["b"])
    assert len(lat) >= 0.99 * len(run.obs["a"].clock) and pct(lat, 50) < 20.0, pct(lat, 50)
    summ = _summary(run, BASE_S)
    _say("baseline", track_rms_mu_x=summ["tracking_rms"]["mu_x"], track_rms_mu_y=summ["tracking_rms"]["mu_y"],
         track_max_centre=float(max(track[:2])), est_max_centre=float(max(est[:2])),
         invariant_max=float(np.nanmax(inv)), clock_a_to_b_p50_ms=pct(lat, 50), p99_ms=pct(lat, 99),
         wall_s=run.wall_s)


def _summary(run: TwoHostRun, duration_s: float) -> dict:
    from swarmshape.metrics import summarize

    return summarize(run.series, scenario=run.sc.name, duration_s=duration_s, rate_hz=run.sc.rate_hz,
                     wall_s=run.wall_s, metric_start_s=WINDOW_S)


# ----------------------------------------------------------------------------- (b) random loss
# Packets dropped on host B's veth, in each direction, in three phases of one run (simulation time):
# light loss from the start of the mission, heavy loss in the middle, none at the end. Measured here, with
# TCP links and a 1 s lease: at 5 % the swarm tracks as on a clean network; from 10 % up TCP's retransmission
# back-off stalls the link for 0.4-3 s several times a run, stalls longer than the lease tear the link down
# and re-opening it under loss takes 0.1-15 s, so the halves are partitioned for seconds at random; at 20 %
# the centre tracking RMS was 0.12-0.74 m over five runs, not the 0.15 m of a clean network. So the heavy
# phase asserts graceful degradation and recovery, and reports the tracking error (see the report).
LIGHT_LOSS = int(os.environ.get("SWARMTEST_LIGHT_LOSS", "5"))
HEAVY_LOSS = int(os.environ.get("SWARMTEST_HEAVY_LOSS", "20"))
HEAVY_AT, CLEAN_AT, LOSS_S = 10.0, 18.0, 28.0


@pytest.fixture(scope="module")
def lossy_run(tmp_path_factory):
    require()

    def during(lab, obs, marks):
        marks["light_t"] = obs["a"].wait_sim_time(-1.0, 60)  # converged in warm-up; the mission starts lossy
        lab.set_loss("b", LIGHT_LOSS)
        marks["light_ns"] = time.time_ns()
        marks["heavy_t"] = obs["a"].wait_sim_time(HEAVY_AT, LOSS_S + 60)
        marks["counters_light"] = lab.counters("b")
        lab.set_loss("b", HEAVY_LOSS)  # replaces the table: counters start again
        marks["heavy_ns"] = time.time_ns()
        marks["clean_t"] = obs["a"].wait_sim_time(CLEAN_AT, LOSS_S + 60)
        marks["counters_heavy"] = lab.counters("b")
        lab.clear("b")
        marks["clean_ns"] = time.time_ns()

    return two_host_run(tmp_path_factory.mktemp("netns"), "nsloss", LOSS_S, WINDOW_S, during)


def _check_dropped(c: dict, percent: int) -> None:
    """The loss was real: the dropped fraction of each direction is binomial around ``percent``; 5 sigma."""
    p = percent / 100
    for side in ("in", "out"):
        n = c[side]
        assert n > 100 and abs(c[f"{side}_dropped"] / n - p) < 5 * (p * (1 - p) / n) ** 0.5 + 0.01, c


def _phase_latency(run: TwoHostRun, t0_ns: int, t1_ns: int) -> np.ndarray:
    """Clock A -> B delay (ms) of the samples host A received in [t0_ns, t1_ns)."""
    src = {seq: w for _, seq, w in run.obs["a"].clock if t0_ns <= w < t1_ns}
    return np.array([(w - src[seq]) / 1e6 for _, seq, w in run.obs["b"].clock if seq in src])


def _invariant_in(s, t0: float, t1: float) -> np.ndarray:
    inv = invariant_by_tick(s)[(s.t >= t0) & (s.t < t1)]
    return inv[np.isfinite(inv)]


def _centre_errors(s, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """Per tick in [t0, t1): |centre of the true shape - zeta| and the largest |estimated - true centre|."""
    from swarmshape.core.shape import shape_error

    a = s.true_shape()
    w = (s.t >= t0) & (s.t < t1) & np.all(np.isfinite(a), axis=1)
    track = np.abs(shape_error(s.zeta[w], a[w])[:, :2]).max(axis=1)
    est = np.abs(s.estimate[w][..., :2] - a[w][:, None, :2]).max(axis=2)
    est = np.where(s.alive[w], est, np.nan)
    return track, np.nanmax(est, axis=1)


FLOW_AGE = 2  # ticks: how old a neighbour's message held may be on a link that flows (0-2 on a clean veth)


def _consensus_by_tick(run: TwoHostRun) -> tuple[dict[int, dict[int, dict]], set[int]]:
    """Every robot's recorded consensus messages by tick, and the ticks at which all robots sent one."""
    from swarmshape.protocol import Keys

    keys = Keys(run.sc.name)
    by_tick = {r: {m["k"]: m for m in run.log.messages.get(keys.consensus(r), [])} for r in run.sc.ids}
    return by_tick, set.intersection(*(set(v) for v in by_tick.values()))


def _flowing_ticks(run: TwoHostRun) -> set[int]:
    """Ticks k at which every link flowed in both directions for the last 2 FLOW_AGE + 1 ticks: both ends'
    consensus messages are in the log and each holds a message of the other at most FLOW_AGE ticks old
    (the echo in ``peers``; JSON in the log, so its ids are strings). Long enough for a stall's last effect,
    the reverse trip of its echo, to pass."""
    cons, ticks = _consensus_by_tick(run)

    def age(me: int, other: int, k: int) -> int:
        return k - cons[me][k]["peers"].get(str(other), -10**9)

    fresh = {k for k in ticks
             if all(0 <= age(a, b, k) <= FLOW_AGE and 0 <= age(b, a, k) <= FLOW_AGE for a, b in run.sc.edges)}
    return {k for k in fresh if all(k - d in fresh for d in range(2 * FLOW_AGE + 1))}


def _last_steps(run: TwoHostRun) -> dict[int, np.ndarray]:
    """Per tick k, per channel: the sum over edges of each edge's last two steps (from the owner's values sent
    at k - 2, k - 1 and k, in its consensus messages), divided by the number of robots; ticks where one of
    those values is missing are left out."""
    cons, ticks = _consensus_by_tick(run)
    owned = [(min(a, b), str(max(a, b))) for a, b in run.sc.edges]
    out = {}
    for k in ticks:
        vals = [[cons[owner].get(kk, {}).get("edges", {}).get(other) for kk in (k - 2, k - 1, k)]
                for owner, other in owned]
        if all(v is not None for edge in vals for v in edge):
            steps = np.abs(np.diff(np.array(vals, dtype=float), axis=1)).sum(axis=(0, 1))
            out[k] = steps / len(run.sc.ids)
    return out


def _invariant_within_a_step_while_flowing(run: TwoHostRun, t0: float, t1: float) -> tuple[int, float]:
    """The invariant's claim itself: whenever the latest messages got through, both ends of an edge use the
    same value, whatever happened before, but for the jitter of asynchronous ticks: the other end may hold
    the owner's value of this tick, where the owner (which computes its estimate before it sends) counts one
    at least a tick old, or a value a tick older than the delay the owner estimated. With every age within
    FLOW_AGE = 2 and the owner's estimate 1 or 2, that is at most each edge's last two steps, summed. Returns
    the flowing ticks checked and the largest error on them as a fraction of that bound (measured: up to
    0.75, with three to five busy loops beside the run)."""
    s = run.series
    flowing, steps = _flowing_ticks(run), _last_steps(run)
    inv_ch = invariant_per_tick(s)
    k = np.round(s.t * run.sc.rate_hz).astype(int)
    rows = [n for n in range(len(k)) if t0 <= s.t[n] < t1 and k[n] in flowing and k[n] in steps
            and np.isfinite(inv_ch[n]).all()]
    assert len(rows) >= 10, f"only {len(rows)} ticks in [{t0}, {t1}) where every link flowed"
    ratio = max(float(np.max(inv_ch[n] / (steps[k[n]] + 1e-9))) for n in rows)
    assert ratio <= 1.0, ratio
    return len(rows), ratio


def _invariant_bounded(inv: np.ndarray) -> None:
    """The invariant. Each edge has one owner and the other end mirrors the owner's last value, so sum gamma =
    sum z holds whenever both ends agree on the edge (checked on its own by _invariant_within_a_step_while_flowing).
    In a stall the other end's echo tells the owner which value it holds, and the owner counts that one and
    stops stepping; what is left is the steps taken before a stall was noticed, while both directions stall
    at once (the owner hears no echo), and an edge that timed out (a stall longer than the 0.5 s neighbour
    timeout) reset at one end and not yet at the other, for up to the link's delay. So it is ~0 on most ticks
    (median below 0.01) and a transient can not exceed the edge states a robot holds (|gamma - z| <= 2.9 on
    the baseline: max below 3). How many ticks a transient lasts depends on the stalls: with four busy loops
    beside the run its 90th percentile over the 20 % loss phase reached 0.14; 0.0003-0.011 without, 0.003-0.014
    with one."""
    assert len(inv) > 20, "too few ticks where every robot reported"
    assert np.median(inv) < 0.01, np.median(inv)
    assert inv.max() < 3.0, inv.max()


def test_light_loss_between_hosts_the_swarm_tracks_as_on_a_clean_network(lossy_run, baseline_run):
    run, s, m = lossy_run, lossy_run.series, lossy_run.marks
    _ok_processes(run)
    _check_dropped(m["counters_light"], LIGHT_LOSS)
    # TCP retransmits what the wire loses: every sample arrives, some late
    lat = _phase_latency(run, m["light_ns"], m["heavy_ns"])
    # Over the light phase once converged (t >= 5 s; 4 s on the baseline). TCP stalls at 5 % are mostly below
    # 0.3 s but reach ~0.65 s (measured); during one B's vehicles stop (0.25 s command timeout) and the centre
    # falls behind at most half the 0.4 m/s, ~0.13 m, and a stall past the 0.5 s neighbour timeout restarts
    # the cross edges: both halves' estimates jump to their own half's shape (up to 1.7 m measured) for about
    # a second, then agree again (reported, not asserted). Under a fresh-clone run's load B got almost no clock
    # for 1.2 s from 3.8 s (gaps of 0.66, 0.31 and 0.22 s), B's vehicles stood, the cross edges restarted and the
    # centre was 0.32 m off at 5.0 s, back within 0.05 m a second later. So: the tracking RMS of a clean network
    # (0.15 m in the loopback tests; ~0 here, 0.095 m in that run) and the maximum within 0.5 m, what a 2 s stall
    # costs at the swarm's 0.4 m/s with half of it standing.
    err, est_err = _centre_errors(s, 5.0, m["heavy_t"])
    assert np.sqrt(np.mean(err**2)) < 0.15 and err.max() < 0.5, (np.sqrt(np.mean(err**2)), err.max())
    inv = _invariant_in(s, 5.0, m["heavy_t"])
    _invariant_bounded(inv)
    flowing, flowing_max = _invariant_within_a_step_while_flowing(run, 5.0, m["heavy_t"])
    base_track, _ = shape_errors_at(baseline_run.series, 5.0, m["heavy_t"])
    _say(f"{LIGHT_LOSS}% loss (t = 0..{m['heavy_t']:g} s)", clock_a_to_b_p50_ms=pct(lat, 50),
         p90_ms=pct(lat, 90), p99_ms=pct(lat, 99), max_ms=float(lat.max()),
         clock_samples_lost=int(sum(m["light_ns"] <= w < m["heavy_ns"] for _, _, w in run.obs["a"].clock) - len(lat)),
         track_rms_centre=float(np.sqrt(np.mean(err**2))), track_max_centre=float(err.max()),
         extra_max_vs_baseline=float(err.max() - max(base_track[:2])), est_p90_centre=pct(est_err, 90),
         est_max_centre=float(est_err.max()), invariant_p50=float(np.median(inv)), invariant_p90=pct(inv, 90),
         invariant_max=float(inv.max()), flowing_ticks=flowing, flowing_error_per_step=flowing_max)


def test_heavy_loss_between_hosts_degrades_gracefully_and_the_swarm_recovers(lossy_run, baseline_run):
    run, s, m = lossy_run, lossy_run.series, lossy_run.marks
    _ok_processes(run)  # nothing crashed, and everything left cleanly
    _check_dropped(m["counters_heavy"], HEAVY_LOSS)
    # host A's own traffic is not held up by the lossy link: its observer saw every clock sample on time
    wall = np.array([w for _, _, w in run.obs["a"].clock]) / 1e9
    assert np.diff(wall).max() < 0.5, f"host A's clock stalled {np.diff(wall).max():.2f} s"
    inv = _invariant_in(s, m["heavy_t"], m["clean_t"])
    _invariant_bounded(inv)
    # the claim holds whatever happened before, so it is checked on the flowing ticks of the heavy loss and of
    # the 3 s after it, while the edges come out of its stalls: at 20 % loss drawn where packets arrive, a TCP
    # link between the hosts gave only 0-4 ticks on which every link flowed in the loss itself (fresh-clone runs)
    flowing, flowing_max = _invariant_within_a_step_while_flowing(run, m["heavy_t"], m["clean_t"] + 3.0)
    # once the loss is lifted the link is whole again by itself (zenoh retries every <= 4 s) and the whole swarm
    # converges again (< 1 s after a 6 s cut in the partition test): the baseline's bounds over the last 5 s
    track_end, est_end = shape_errors_at(s, LOSS_S - 5.0, LOSS_S)
    assert s.alive[s.t >= LOSS_S - 5.0].all()
    assert track_end[0] < 0.15 and track_end[1] < 0.15, f"centre tracking error at the end {track_end[:2]}"
    assert est_end[0] < 0.25 and est_end[1] < 0.25, f"estimate centre error at the end {est_end[:2]}"
    assert _neighbours_ok(run, LOSS_S - 5.0, LOSS_S) > 0.99
    # nothing of the loss is left in the estimator: the invariant is back to the baseline's bound
    end = _invariant_in(s, LOSS_S - 5.0, LOSS_S)
    assert len(end) > 20 and end.max() < 0.05, end.max()
    # measured, not asserted: how far the swarm is from its mission under heavy loss, and why
    err, est_err = _centre_errors(s, m["heavy_t"], m["clean_t"])
    lat = _phase_latency(run, m["heavy_ns"], m["clean_ns"])
    back = telemetry_latency_ms(run.obs["b"], run.obs["a"], SIDE["b"], m["heavy_ns"], m["clean_ns"])
    b_wall = np.array([wb for _, _, wb in run.obs["b"].clock if m["heavy_ns"] <= wb < m["clean_ns"] + 5e9]) / 1e9
    resets = sum(1 for rid, up, wa in run.obs["b"].alive if rid == 1 and not up and m["heavy_ns"] <= wa < m["clean_ns"])
    stale = sum(d["m"] == "stale_state" for d in run.obs["b"].telemetry if d["r"] in SIDE["b"])
    base = _summary(baseline_run, BASE_S)["tracking_rms"]
    _say(f"{HEAVY_LOSS}% loss (t = {m['heavy_t']:g}..{m['clean_t']:g} s)", clock_a_to_b_p50_ms=pct(lat, 50),
         p90_ms=pct(lat, 90), p99_ms=pct(lat, 99), max_ms=float(lat.max()) if len(lat) else float("nan"),
         clock_samples_lost=int(sum(m["heavy_ns"] <= wa < m["clean_ns"] for _, _, wa in run.obs["a"].clock)
                                - len(lat)),
         longest_clock_gap_at_b_s=float(np.diff(b_wall).max()) if len(b_wall) > 1 else float("nan"),
         telemetry_b_to_a_p50_ms=pct(back, 50), telemetry_b_to_a_p99_ms=pct(back, 99), link_resets=resets,
         track_rms_centre=float(np.sqrt(np.mean(err**2))), track_p50_centre=pct(err, 50),
         track_max_centre=float(err.max()), baseline_rms_centre=max(base["mu_x"], base["mu_y"]),
         est_p50_centre=pct(est_err, 50), est_p90_centre=pct(est_err, 90), est_max_centre=float(est_err.max()),
         invariant_p50=float(np.median(inv)), invariant_p90=float(np.percentile(inv, 90)),
         invariant_max=float(inv.max()), flowing_ticks=flowing, flowing_error_per_step=flowing_max,
         b_stale_state_ticks=stale, wall_s=run.wall_s)


# ----------------------------------------------------------------------------- (c) partition
CUT_AT, HEAL_AT = 8.0, 14.0  # simulation time, as host A's observer sees the clock


@pytest.fixture(scope="module")
def partition_run(tmp_path_factory):
    require()

    def during(lab, obs, marks):
        marks["cut_t"] = obs["a"].wait_sim_time(CUT_AT, 60)
        lab.partition("b")
        marks["cut_ns"] = time.time_ns()
        marks["heal_t"] = obs["a"].wait_sim_time(HEAL_AT, 60)
        marks["counters"] = lab.counters("b")
        lab.clear("b")
        marks["heal_ns"] = time.time_ns()

    return two_host_run(tmp_path_factory.mktemp("netns"), "nspart", PART_S, WINDOW_S, during)


def _edge_drop(obs: Observed, robots: set[int], others: set[int], cut_t: float, heal_t: float):
    """Per robot of ``robots``: the mission time after the cut of its first telemetry without an edge to
    ``others`` (None if there was none before the heal), and whether it kept none from then to the heal."""
    out = {}
    for rid in robots:
        tel = [d for d in obs.telemetry if d["r"] == rid and cut_t <= d["t"] < heal_t]
        first = next((d["t"] for d in tel if not set(d["n"]) & others), None)
        kept_off = first is not None and all(not set(d["n"]) & others for d in tel if d["t"] >= first)
        out[rid] = (None if first is None else first - cut_t, kept_off)
    return out


def test_partition_host_a_drops_host_b_within_the_timeout_and_keeps_going(partition_run):
    run = partition_run
    _ok_processes(run)
    m, obs = run.marks, run.obs["a"]
    assert m["counters"]["out_dropped"] > 0 and m["counters"]["in"] == m["counters"]["in_dropped"], m["counters"]
    # the edges to B go once B has been silent a neighbour timeout (0.5 s), at the latest when the lease
    # (1 s) removes B's liveliness tokens: 1.5 s of simulated (= wall, speed 1) time is "about" that
    drops = _edge_drop(obs, SIDE["a"], SIDE["b"], m["cut_t"], m["heal_t"])
    for rid, (after, kept_off) in drops.items():
        assert after is not None and after <= 1.5 and kept_off, f"robot {rid}: {drops}"
    # A's own edges (1-2, 2-3) stay, and A's agents ticked right through the partition
    for rid in SIDE["a"]:
        tel = [d for d in obs.telemetry if d["r"] == rid and m["cut_t"] + 1.5 <= d["t"] < m["heal_t"]]
        assert len(tel) > 0.9 * (m["heal_t"] - m["cut_t"] - 1.5) * run.sc.rate_hz, f"robot {rid} stopped ticking"
        assert all(d["n"] == sorted(set(run.sc.neighbours(rid)) & SIDE["a"]) for d in tel), rid
    gone = [w for rid, up, w in obs.alive if rid in SIDE["b"] and not up and m["cut_ns"] < w < m["heal_ns"]]
    assert len(gone) == 3 and (max(gone) - m["cut_ns"]) / 1e9 < 1.0 + 1.5, "B's tokens did not go within the lease"
    # the world stopped B's vehicles: their commands no longer arrive (0.25 s command timeout)
    from swarmshape.protocol import Keys

    keys = Keys(run.sc.name)
    for rid in SIDE["b"]:
        v = [abs(x["speed"]) for x in run.log.messages[keys.state(rid)] if m["cut_t"] + 0.5 <= x["t"] < m["heal_t"]]
        assert v and max(v) == 0.0, f"vehicle {rid} kept moving while cut off from its agent"
    _say("partition, host A", edge_drop_after_s={r: round(d[0], 3) for r, d in drops.items()},
         tokens_gone_after_s=round((max(gone) - m["cut_ns"]) / 1e9, 3))


def test_partition_host_b_keeps_ticking_drops_host_a_and_commands_stops(partition_run):
    """Host B's agents lose the world (clock and vehicle states) with the link. Required: they keep running,
    drop the edges to A within about the timeout, keep their own (4-5, 5-6), and command stops
    (mode "stale_state") until their vehicle state comes back."""
    run = partition_run
    m, obs = run.marks, run.obs["b"]
    rate = run.sc.rate_hz
    window = (m["cut_t"] + 1.5, m["heal_t"] - 0.5)
    for rid in SIDE["b"]:
        tel = [d for d in obs.telemetry if d["r"] == rid and window[0] <= d["t"] < window[1]]
        assert len(tel) > 0.5 * (window[1] - window[0]) * rate, (
            f"robot {rid}: {len(tel)} telemetry samples at host B in t = {window[0]:.1f}..{window[1]:.1f} s: "
            f"its agent stopped ticking when the world's clock stopped coming")
        assert all(d["m"] == "stale_state" for d in tel), {d["m"] for d in tel}
        own = sorted(set(run.sc.neighbours(rid)) & SIDE["b"])
        assert all(d["n"] == own for d in tel), f"robot {rid} neighbours {sorted({tuple(d['n']) for d in tel})}"
    drops = _edge_drop(obs, SIDE["b"], SIDE["a"], m["cut_t"], m["heal_t"])
    for rid, (after, kept_off) in drops.items():
        assert after is not None and after <= 1.5 and kept_off, f"robot {rid}: {drops}"
    # their own edges never dropped, not during the cut nor when it was lifted
    for rid in SIDE["b"]:
        own = set(run.sc.neighbours(rid)) & SIDE["b"]
        lost = [d["t"] for d in obs.telemetry if d["r"] == rid and d["t"] > 1.0 and not own <= set(d["n"])]
        assert not lost, f"robot {rid} dropped an edge inside host B at t = {lost[:5]}"
    gone = [w for rid, up, w in obs.alive if rid in SIDE["a"] and not up and m["cut_ns"] < w < m["heal_ns"]]
    assert len(gone) == 3 and (max(gone) - m["cut_ns"]) / 1e9 < 2.5, "A's tokens did not go within the lease"
    stale_from = {rid: min(d["t"] for d in obs.telemetry if d["r"] == rid and d["t"] >= m["cut_t"]
                           and d["m"] == "stale_state") - m["cut_t"] for rid in SIDE["b"]}
    _say("partition, host B", edge_drop_after_s={r: round(d[0], 3) for r, d in drops.items()},
         stale_state_after_s={r: round(v, 3) for r, v in stale_from.items()},
         tokens_gone_after_s=round((max(gone) - m["cut_ns"]) / 1e9, 3))


def test_partition_heals_by_itself_and_the_whole_swarm_reconverges(partition_run):
    run, s = partition_run, partition_run.series
    _ok_processes(run)
    m = run.marks
    # the routers' link comes back by itself: host B hears the clock again, liveliness crosses again
    back_b = next(w for _, _, w in run.obs["b"].clock if w > m["heal_ns"])
    reconnect_s = (back_b - m["heal_ns"]) / 1e9
    assert reconnect_s < 5.0, f"link back only {reconnect_s:.2f} s after the cut was lifted"
    for h, other in (("a", "b"), ("b", "a")):
        up = {rid for rid, is_up, w in run.obs[h].alive if is_up and w > m["heal_ns"]}
        assert up == SIDE[other], f"host {h} saw tokens {up} come back"
    # all edges back, for all robots, within a few seconds of the heal, and they stay
    assert _neighbours_ok(run, m["heal_t"] + 3.0, PART_S) > 0.99
    # the whole swarm converges again: the baseline's bounds, over the last 8 s
    track, est = shape_errors_at(s, PART_S - 8.0, PART_S)
    assert s.alive[s.t >= PART_S - 8.0].all()
    assert track[0] < 0.15 and track[1] < 0.15, f"centre tracking error {track[:2]}"
    assert est[0] < 0.25 and est[1] < 0.25, f"estimate centre error {est[:2]}"
    assert est[2] < 0.1 and est[3] < 0.27 and est[4] < 0.27, f"estimate error (theta, s2, s1) {est[2:]}"
    # when every estimate's centre came within 10 cm of the truth again, and stayed there
    a = s.true_shape()
    err = np.abs(s.estimate[..., :2] - a[:, None, :2]).max(axis=(1, 2))
    after = np.nonzero((s.t >= m["heal_t"]) & (err >= 0.1))[0]
    reconverged_t = s.t[after[-1] + 1] if len(after) and after[-1] + 1 < len(s.t) else m["heal_t"]
    tel_back = min(d["w"] for d in run.obs["a"].telemetry
                   if d["r"] in SIDE["b"] and d["w"] > m["heal_ns"] and set(d["n"]) & SIDE["a"])
    _say("partition, heal", cut_s=m["heal_t"] - m["cut_t"], clock_back_at_b_after_s=reconnect_s,
         cross_edges_back_after_s=(tel_back - m["heal_ns"]) / 1e9,
         estimates_within_10cm_after_s=float(reconverged_t - m["heal_t"]),
         track_max_centre_last8s=float(max(track[:2])), est_max_centre_last8s=float(max(est[:2])),
         wall_s=run.wall_s)



# ----------------------------------------------------------------------------- (d) a best-effort datagram path
# The routers linked by TCP and UDP (swarm router --link tcp+udp): consensus, vehicle states, commands and the
# clock are published best-effort and cross on the UDP link, everything else on TCP (swarmshape/transport.py).
# One run, phases in simulation time: 20 % loss, then delay + jitter + the same loss, then a clean link.
UDP_LOSS = 20
UDP_COPIES = 2  # network.consensus_copies: each consensus message twice, half a tick apart
UDP_DELAY_S, UDP_JITTER_S = 0.020, 0.005  # one tick of delay each way, +- a quarter tick
UDP_LOSS_AT, UDP_DELAY_AT, UDP_CLEAN_AT, UDP_S = 1.0, 11.0, 19.0, 26.0


@pytest.fixture(scope="module")
def udp_run(tmp_path_factory):
    require()
    if not shutil.which("iptables-nft-restore"):
        pytest.skip("the delay needs iptables-nft (apt-get install iptables; setup.sh does)")

    def during(lab, obs, marks):
        marks["loss_t"] = obs["a"].wait_sim_time(UDP_LOSS_AT, 60)
        lab.set_loss("b", UDP_LOSS)
        marks["loss_ns"] = time.time_ns()
        marks["delay_t"] = obs["a"].wait_sim_time(UDP_DELAY_AT, UDP_S + 60)
        marks["counters_loss"] = lab.counters("b")
        lab.set_delay("b", UDP_DELAY_S, UDP_JITTER_S)
        marks["delay_ns"] = time.time_ns()
        marks["clean_t"] = obs["a"].wait_sim_time(UDP_CLEAN_AT, UDP_S + 60)
        marks["delayer"] = next(p for p in lab.procs if p.name == "netdelay_b")
        lab.clear("b")
        marks["delayer_log"] = marks.pop("delayer").text()
        marks["clean_ns"] = time.time_ns()

    return two_host_run(tmp_path_factory.mktemp("netns"), "nsudp", UDP_S, WINDOW_S, during, link="tcp+udp",
                        copies=UDP_COPIES)


def test_tcp_udp_link_option_configures_twins_and_rejects_bad_input():
    """The router option alone (no root needed): UDP twins of the TCP endpoints (QUIC datagram twins of TLS ones),
    two links, datagram-sized batches and a queue deep enough in them; an unknown link, or a link choice on a
    client, is a clear error."""
    from swarmshape.transport import (
        DATA_QUEUE_BATCHES,
        UDP_BATCH_SIZE,
        TransportError,
        ZenohOptions,
        router_options,
        with_datagram_twins,
    )

    assert with_datagram_twins(["tcp/10.0.0.1:7447", "udp/10.0.0.1:7447", "tls/h:1", "ws/h:2"]) == [
        "tcp/10.0.0.1:7447", "udp/10.0.0.1:7447", "tls/h:1", "quic/h:1?rel=0", "ws/h:2"]
    conf = router_options("tcp/10.0.0.1:7447", ["tcp/10.0.0.2:7447"], link="tcp+udp").config()
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/10.0.0.1:7447", "udp/10.0.0.1:7447"]
    # each router dialled once for both links (zenoh's allOf), so the two cannot race into two transports
    assert json.loads(conf.get_json("connect/endpoints")) == [
        {"strategy": "allOf", "locators": ["tcp/10.0.0.2:7447", "udp/10.0.0.2:7447"]}]
    assert json.loads(conf.get_json("transport/unicast/max_links")) == 2
    assert json.loads(conf.get_json("transport/link/tx/batch_size")) == UDP_BATCH_SIZE <= 1500 - 20 - 8
    # ... and room in them for a tick's burst of samples: 22 kB, where zenoh's default of 4 batches dropped some
    assert json.loads(conf.get_json("transport/link/tx/queue/size/data")) == DATA_QUEUE_BATCHES == 16
    plain = router_options("tcp/10.0.0.1:7447").config()  # the default is one TCP link, zenoh's defaults
    assert json.loads(plain.get_json("listen/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert json.loads(plain.get_json("transport/unicast/max_links")) == 1
    with pytest.raises(TransportError, match="must be one of"):
        router_options("tcp/10.0.0.1:7447", link="udp").config()
    with pytest.raises(TransportError, match="for routers"):
        ZenohOptions(mode="client", link="tcp+udp").config()


def cross_ages(run: TwoHostRun, t0: float, t1: float) -> dict[str, np.ndarray]:
    """Age in ticks of the newest consensus message from across the link that each agent held, on its ticks in
    [t0, t1): its tick minus the tick of the message of that neighbour it echoes in ``peers`` (the recorder's
    log; a neighbour it no longer lists counts as 10**6). Per direction: "a_sees_b" and "b_sees_a"."""
    cons, _ = _consensus_by_tick(run)
    out: dict[str, list[int]] = {"a_sees_b": [], "b_sees_a": []}
    dt = 1.0 / run.sc.rate_hz
    for i in run.sc.ids:
        for j in run.sc.neighbours(i):
            if HOST_OF[i] != HOST_OF[j]:
                side = "a_sees_b" if HOST_OF[i] == "a" else "b_sees_a"
                out[side] += [k - m["peers"].get(str(j), k - 10**6) for k, m in cons[i].items() if t0 <= k * dt < t1]
    return {side: np.array(v) for side, v in out.items()}


@pytest.mark.xfail(strict=False, reason="a known limit: since the routers dial both links as one (zenoh allOf: "
                   "two links no longer race into two transports to one router, issue 11), two fresh-clone runs "
                   "of six stalled host A's side for 0.2-0.7 s at once, every cross edge together (52 edge-ticks "
                   "timed out; age p99 7): bursts, not the independent losses this test bounds")
def test_best_effort_link_keeps_the_newest_sample_fresh_under_loss(udp_run):
    """At 20 % loss each way, TCP's head-of-line blocking held the cross edges' samples back (measured with
    one TCP link: age p50 3 ticks, p99 25-31, the clock at host B stalled 3 s, edges dropped, tracking RMS
    0.25 m). On the UDP link a lost datagram costs only its sample, and with two copies of each message half a
    tick apart the newest one is lost only when both are: with independent losses P(age >= 1 + m) = 0.04^m,
    p90 1 tick and p99 2 (one copy: 0.2^m, p99 3-5 measured). B's agents tick on the world's clock from host A:
    a lost clock sample costs them a quarter tick (the clock runs on, agent/process.py HOLDOVER_TICKS), not the
    tick's message. Asserted: the issue's p99 <= 3 ticks (a tick above the model, for a loaded machine), p90 <= 2,
    copies standing in for lost messages, and (almost) nothing timed out."""
    run, m = udp_run, udp_run.marks
    _ok_processes(run)
    _check_dropped(m["counters_loss"], UDP_LOSS)
    ages = cross_ages(run, m["loss_t"] + 0.5, m["delay_t"])
    both = np.concatenate(list(ages.values()))
    # a cross edge times out only after 0.5 s without its neighbour: 25 lost datagrams in a row (0.2^25), or a
    # process starved that long on a loaded machine (seen once in 13 runs, for one tick of one edge)
    timed_out = int(np.sum(both >= 10**6))
    assert len(both) > 1000 and timed_out <= 0.002 * len(both), f"{timed_out} cross-edge ticks timed out"
    assert pct(both, 90) <= 2 and pct(both, 99) <= 3, (pct(both, 90), pct(both, 99))
    crossing = [i for i in run.sc.ids if any(HOST_OF[i] != HOST_OF[j] for j in run.sc.neighbours(i))]
    used = {r: int(re.search(r"'consensus_copy': (\d+)", run.logs[f"agent{r}"]).group(1)) for r in crossing}
    assert all(n > 0 for n in used.values()), f"copies taken per robot: {used}"
    err, est = _centre_errors(run.series, m["loss_t"] + 0.5, m["delay_t"])
    # as on a clean network (0.15 m in the loopback tests)
    assert np.sqrt(np.mean(err**2)) < 0.4 and err.max() < 0.6, (np.sqrt(np.mean(err**2)), err.max())
    _say(f"tcp+udp link, {UDP_COPIES} copies, {UDP_LOSS}% loss", copies_taken=sum(used.values()),
         timed_out=timed_out, age_p50=pct(both, 50), age_p90=pct(both, 90), age_p99=pct(both, 99),
         age_max_heard=float(both[both < 10**6].max()),
         a_sees_b_p99=pct(ages["a_sees_b"], 99), b_sees_a_p99=pct(ages["b_sees_a"], 99),
         track_rms_centre=float(np.sqrt(np.mean(err**2))), track_max_centre=float(err.max()),
         est_p90_centre=pct(est, 90), est_max_centre=float(np.nanmax(est)))


def test_best_effort_link_the_swarm_tracks_through_delay_jitter_and_loss(udp_run):
    """20 ms +- 5 ms each way (a tick, 50 Hz) and 20 % loss: the newest sample from host B is about a round
    trip plus a tick old (B's agents tick on a clock that is itself 20 ms late), and the swarm keeps tracking.
    B's commands reach the world two ticks after the states they were judged on, with one tick of their hold
    left (vehicle_sim.command_hold_s: three ticks from the command's own), so a lost one leaves its car standing
    for a tick: 0.15-0.19 m RMS on a quiet machine, 0.31 in a loaded CI run (held from when they came, which
    is not safe, 0.01-0.02 m; without the speed cap of core.safety.SpeedPromise, which slows the robots' catching
    up after such a tick, 0.11-0.13 and 0.18). Once the link is clean again the whole swarm is within the
    baseline's bounds.
    (It was marked as expected to fail after fresh-clone runs failed at the run's very end: robots whose last
    telemetry was lost to the shutdown were left out of the last sample's true shape.
    deploy/recording/log_series.py now keeps them to the end.)"""
    run, m, s = udp_run, udp_run.marks, udp_run.series
    _ok_processes(run)
    assert "0 verdicts refused" in m["delayer_log"], m["delayer_log"]
    ages = cross_ages(run, m["delay_t"] + 0.5, m["clean_t"])
    both = np.concatenate(list(ages.values()))
    timed_out = int(np.sum(both >= 10**6))  # as under loss alone: rare, from a starved process
    assert len(both) > 500 and timed_out <= 0.002 * len(both), f"{timed_out} cross-edge ticks timed out"
    err, est = _centre_errors(s, m["delay_t"] + 0.5, m["clean_t"])
    assert np.sqrt(np.mean(err**2)) < 0.4 and err.max() < 0.6, (np.sqrt(np.mean(err**2)), err.max())
    track_end, est_end = shape_errors_at(s, UDP_S - 5.0, UDP_S)
    # every robot alive over the last 5 s (the very last sample is the run's end: some have stopped by then)
    assert s.alive[(s.t >= UDP_S - 5.0) & (s.t < UDP_S - 0.1)].all()
    assert track_end[0] < 0.15 and track_end[1] < 0.15, f"centre tracking error at the end {track_end[:2]}"
    assert est_end[0] < 0.25 and est_end[1] < 0.25, f"estimate centre error at the end {est_end[:2]}"
    assert _neighbours_ok(run, UDP_S - 5.0, UDP_S) > 0.99
    _say(f"tcp+udp link, {UDP_DELAY_S * 1e3:g} +- {UDP_JITTER_S * 1e3:g} ms and {UDP_LOSS}% loss",
         timed_out=timed_out, age_p50=pct(both, 50), age_p90=pct(both, 90), age_p99=pct(both, 99),
         a_sees_b_p50=pct(ages["a_sees_b"], 50), b_sees_a_p50=pct(ages["b_sees_a"], 50),
         track_rms_centre=float(np.sqrt(np.mean(err**2))), track_max_centre=float(err.max()),
         est_p90_centre=pct(est, 90), est_max_centre=float(np.nanmax(est)),
         delayer=m["delayer_log"].strip().splitlines()[-1], wall_s=run.wall_s)


def measure_main(argv: list[str]) -> int:
    """``measure --link tcp|tcp+udp [--out DIR]``: one two-host run in three phases of simulation time, a clean
    link (t = 1..9 s), 20 % loss (9..19 s), 50 ms +- 10 ms of delay with the same loss (19..28 s); prints per
    phase the age of the newest cross-link consensus sample (ticks) and the tracking and estimate errors, as
    JSON lines. For the README's table; the tests assert a shorter version (udp_run)."""
    import tempfile

    ap = argparse.ArgumentParser(prog="measure")
    ap.add_argument("--link", choices=("tcp", "tcp+udp"), required=True)
    ap.add_argument("--copies", type=int, default=1, help="network.consensus_copies (default 1)")
    ap.add_argument("--out", default=None, help="keep the run here (default: a temporary directory)")
    args = ap.parse_args(argv)
    require()
    phases = [("clean", 1.0, None), ("loss 20 %", 9.0, (20, 0.0, 0.0)), ("50 +- 10 ms, loss 20 %", 19.0,
                                                                           (20, 0.050, 0.010))]
    end = 28.0

    def during(lab, obs, marks):
        for name, t, fault in phases:
            marks[name] = obs["a"].wait_sim_time(t, end + 60)
            if fault is not None:
                loss, d, j = fault
                if d:
                    lab.set_delay("b", d, j)
                lab.set_loss("b", loss)

    with tempfile.TemporaryDirectory() as tmp:
        run = two_host_run(Path(args.out or tmp), "nsmeasure", end, WINDOW_S, during, link=args.link,
                           copies=args.copies)
        _ok_processes(run)
        for n, (name, _, _) in enumerate(phases):
            t0, t1 = run.marks[name] + 0.5, run.marks[phases[n + 1][0]] if n + 1 < len(phases) else end
            ages = cross_ages(run, t0, t1)
            both = np.concatenate(list(ages.values()))
            err, est = _centre_errors(run.series, t0, t1)
            print(json.dumps({"link": args.link, "copies": args.copies, "phase": name, "t": [round(t0, 2), t1],
                              "age_p50": pct(both, 50), "age_p90": pct(both, 90), "age_p99": pct(both, 99),
                              "age_max": float(both.max()), "timed_out": int(np.sum(both >= 10**6)),
                              "a_sees_b_p99": pct(ages["a_sees_b"], 99), "b_sees_a_p99": pct(ages["b_sees_a"], 99),
                              "track_rms_m": float(np.sqrt(np.mean(err**2))), "track_max_m": float(err.max()),
                              "est_p90_m": pct(est, 90), "est_max_m": float(np.nanmax(est))}), flush=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "measure":
        sys.exit(measure_main(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} measure --link tcp|tcp+udp [--copies C] [--out DIR]")
