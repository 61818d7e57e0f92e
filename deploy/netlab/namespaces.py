"""Hosts on this machine for network fault injection (swarm netlab and the tests): namespaces, veth, nftables.

:class:`NetnsLab` is a context manager that builds ``N`` "hosts", each a network
namespace with loopback up and one interface ``veth0`` holding ``SUBNET.<i+1>/24``
(default ``10.231.0.0/24``). Two hosts get one point-to-point veth pair between
them; three or more are joined by a Linux bridge in a namespace of its own. The
veth ends are created directly inside the namespaces (``ip link add ... netns``),
so nothing of the lab ever exists in the machine's own namespace: the private
addresses exist only inside the lab and no traffic can leave it (the namespaces
have no route anywhere else). On exit, also after a failure, every process the
lab started gets SIGTERM, then SIGKILL, anything still inside a namespace is
killed, and the namespaces (with their links and nftables rules) are deleted.
On entry, namespaces left by a crashed earlier run (same prefix, owner process
gone) are removed the same way.

Why a bridge for three or more hosts, not a full mesh of veth pairs: each host then has one interface
and one address, as on a LAN or a Wi-Fi network, and a fault on a link is a rule that matches the peer's
address on one end, so per-host and per-link faults are the same mechanism.

Faults sit below every socket of a host, on its ``veth0``. They are nftables rules in one table,
``netdev swarmlab``, on the device's hooks (a drop in the IP output hook instead fails the sender's
``sendto`` with EPERM, which made zenoh close its UDP link). :meth:`NetnsLab.set_loss` drops a random
``P`` percent of the packets in and out of a host (``numgen random mod 100 < P drop``), each where it
arrives: on the receiver's ingress, matched by its source address, as a radio loses a packet after the
sender let it go (at the sender's egress its TCP would see the drop, and not back off as over a radio).
:meth:`NetnsLab.partition` drops all of them, the same way. Both take ``peers`` to act only on the
packets to and from those hosts' addresses (one link of the bridge).
:meth:`NetnsLab.set_delay` holds each IPv4 packet for ``delay +- jitter``
(uniform): an NFQUEUE rule hands it to a delayer process in the namespace
(deploy/netlab/delay.py), which lets it go when it is due. :meth:`NetnsLab.clear`
removes all of it (the link is whole again). Counters of what passed and what
was dropped are read back with :meth:`NetnsLab.counters`.

Needs root, ``ip`` with netns support and ``nft``; :func:`unavailable_reason` says why not when they are
missing (entering a lab then raises :class:`NetnsError` with it). The delay also needs
``iptables-nft-restore`` (package iptables).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

PREFIX = "swlab"  # namespaces are named PREFIX-<pid>-<lab number>-<host label>
IFNAME = "veth0"  # every host's interface towards the others
NFT_TABLE = "swarmlab"  # the nftables table (family netdev, on the host's veth) the drop rules live in
DELAY_QUEUE = 7  # the netfilter queue of a host's delayer (queues are per network namespace)
_NS_RE = re.compile(rf"^{PREFIX}-(\d+)-(\d+)-[a-z0-9]+$")
_lab_numbers = itertools.count(1)
_live_labs: set[int] = set()  # lab numbers of this process that are open
_unavailable: list[str | None] = []  # cached result of unavailable_reason()


class NetnsError(RuntimeError):
    """A command of the lab failed; the message has the command and its stderr."""


def _cmd(argv: Sequence[str], check: bool = True, timeout: float = 15.0, input: str | None = None) -> str:
    r = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout, input=input)
    if check and r.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: exit {r.returncode}: {r.stderr.strip() or r.stdout.strip()}")
    return r.stdout


def unavailable_reason() -> str | None:
    """Why network-namespace tests cannot run here, or None if they can (probed once per process)."""
    if _unavailable:
        return _unavailable[0]
    reason = None
    if os.geteuid() != 0:
        reason = "network namespace tests need root (ip netns, veth, nftables)"
    elif shutil.which("ip") is None:
        reason = "the 'ip' command (iproute2) is not installed"
    elif shutil.which("nft") is None:
        reason = "the 'nft' command is not installed (apt-get install nftables)"
    else:
        probe = f"{PREFIX}-{os.getpid()}-0-probe"
        try:
            _cmd(["ip", "netns", "add", probe])
            _cmd(["ip", "netns", "exec", probe, "nft", "-f", "-"], input=f"add table netdev {NFT_TABLE}\n")
        except (NetnsError, OSError, subprocess.TimeoutExpired) as exc:
            reason = f"ip netns / nftables do not work here: {exc}"
        finally:
            _cmd(["ip", "netns", "delete", probe], check=False)
    _unavailable.append(reason)
    return reason


def list_namespaces() -> list[str]:
    out = _cmd(["ip", "netns", "list"], check=False)
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def namespace_pids(ns: str) -> list[int]:
    """Processes whose network namespace is ``ns``."""
    out = _cmd(["ip", "netns", "pids", ns], check=False)
    return [int(p) for p in out.split() if p.isdigit()]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _kill_and_delete(ns: str) -> None:
    """SIGKILL whatever still runs in ``ns`` (only the lab's own processes can be there), then delete it."""
    for _ in range(50):
        pids = namespace_pids(ns)
        if not pids:
            break
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        time.sleep(0.05)
    _cmd(["ip", "netns", "delete", ns], check=False)


def cleanup_stale() -> list[str]:
    """Remove namespaces of crashed earlier runs: our prefix, and the owning process gone; returns their names."""
    removed = []
    for ns in list_namespaces():
        m = _NS_RE.match(ns)
        if not m:
            continue
        pid, lab = int(m.group(1)), int(m.group(2))
        mine = pid == os.getpid()
        if (mine and lab not in _live_labs) or (not mine and not _pid_alive(pid)):
            _kill_and_delete(ns)
            removed.append(ns)
    return removed


@dataclass
class Host:
    label: str  # "a", "b", ...
    ns: str  # the network namespace
    addr: str  # its address on IFNAME
    ifname: str = IFNAME

    def endpoint(self, port: int, proto: str = "tcp") -> str:
        return f"{proto}/{self.addr}:{port}"


@dataclass
class NsProc:
    """A process the lab started inside a host's namespace; stdout and stderr go to ``log``."""

    name: str
    host: Host
    argv: list[str]
    log: Path
    popen: subprocess.Popen
    started: float = field(default_factory=time.monotonic)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def running(self) -> bool:
        return self.popen.poll() is None

    def text(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, n: int = 12) -> str:
        return "\n".join(f"    {self.name} | {ln}" for ln in self.text().splitlines()[-n:])

    def wait_for_line(self, needle: str, timeout: float) -> None:
        """Block until ``needle`` appears in the log; raises TimeoutError (or NetnsError if the process died)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if needle in self.text():
                return
            if not self.running():
                raise NetnsError(f"{self.name} exited with {self.popen.returncode} before {needle!r}:\n{self.tail()}")
            time.sleep(0.05)
        raise TimeoutError(f"{self.name}: no {needle!r} in its log after {timeout:g} s:\n{self.tail()}")


class NetnsLab:
    """``with NetnsLab(["a", "b"], logdir) as lab:`` — see the module docstring."""

    def __init__(self, labels: Sequence[str] = ("a", "b"), logdir: str | os.PathLike[str] | None = None,
                 subnet: str = "10.231.0", bridge: bool | None = None):
        if len(labels) < 2 or len(set(labels)) != len(labels):
            raise ValueError("a lab needs at least two distinct host labels")
        if not all(re.fullmatch(r"[a-z0-9]+", lb) for lb in labels):
            raise ValueError("host labels must be lower-case letters and digits")
        if not re.fullmatch(r"10\.\d{1,3}\.\d{1,3}", subnet):
            raise ValueError("subnet must be the first three octets of a 10.x.y.0/24 private range")
        self.number = next(_lab_numbers)
        self.base = f"{PREFIX}-{os.getpid()}-{self.number}"
        self.hosts = [Host(lb, f"{self.base}-{lb}", f"{subnet}.{i + 1}") for i, lb in enumerate(labels)]
        self.bridge = len(labels) > 2 if bridge is None else bridge
        self.bridge_ns = f"{self.base}-br" if self.bridge else None
        self.logdir = Path(logdir) if logdir is not None else None
        self.procs: list[NsProc] = []
        self.namespaces: list[str] = []
        self.stale_removed: list[str] = []
        self._faults: dict[str, dict] = {}  # host label -> {cut, loss, delayer, generation}: its faults now

    def __getitem__(self, label: str) -> Host:
        return next(h for h in self.hosts if h.label == label)

    # ------------------------------------------------------------------ build and tear down
    def __enter__(self) -> NetnsLab:
        reason = unavailable_reason()
        if reason is not None:
            raise NetnsError(reason)
        self.stale_removed = cleanup_stale()
        _live_labs.add(self.number)
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _add_ns(self, ns: str) -> None:
        _cmd(["ip", "netns", "add", ns])
        self.namespaces.append(ns)
        _cmd(["ip", "-n", ns, "link", "set", "lo", "up"])

    def _build(self) -> None:
        for h in self.hosts:
            self._add_ns(h.ns)
        if self.bridge:
            br = self.bridge_ns
            self._add_ns(br)
            _cmd(["ip", "-n", br, "link", "add", "br0", "type", "bridge"])
            _cmd(["ip", "-n", br, "link", "set", "br0", "up"])
            for i, h in enumerate(self.hosts):
                port = f"p{i}"
                _cmd(["ip", "link", "add", "name", IFNAME, "netns", h.ns, "type", "veth",
                      "peer", "name", port, "netns", br])
                _cmd(["ip", "-n", br, "link", "set", port, "master", "br0"])
                _cmd(["ip", "-n", br, "link", "set", port, "up"])
        else:
            a, b = self.hosts
            _cmd(["ip", "link", "add", "name", IFNAME, "netns", a.ns, "type", "veth",
                  "peer", "name", IFNAME, "netns", b.ns])
        for h in self.hosts:
            _cmd(["ip", "-n", h.ns, "addr", "add", f"{h.addr}/24", "dev", IFNAME])
            _cmd(["ip", "-n", h.ns, "link", "set", IFNAME, "up"])
        for h in self.hosts:  # the link is usable once every end has carrier
            deadline = time.monotonic() + 10.0
            while "LOWER_UP" not in _cmd(["ip", "-n", h.ns, "link", "show", IFNAME]):
                if time.monotonic() > deadline:
                    raise NetnsError(f"{h.ns}: {IFNAME} did not come up")
                time.sleep(0.05)

    def stop(self, proc: NsProc, grace: float = 8.0) -> int:
        """SIGTERM the process (its process group), SIGKILL after ``grace`` s; returns its exit code."""
        return self.stop_all([proc], grace)[proc.name]

    def stop_all(self, procs: Sequence[NsProc] | None = None, grace: float = 8.0) -> dict[str, int]:
        """Stop ``procs`` (default: all the lab started) together: SIGTERM, wait, SIGKILL; returns exit codes."""
        procs = list(self.procs if procs is None else procs)
        for p in procs:
            if p.popen.poll() is None:  # not reaped yet, so the id is still this process's
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace
        for p in procs:
            try:
                p.popen.wait(max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.popen.wait()
        return {p.name: p.popen.returncode for p in procs}

    def close(self) -> None:
        """Stop every process, kill anything left in the namespaces, delete them; raises if one survives."""
        try:
            self.stop_all(grace=5.0)
        finally:
            for ns in reversed(self.namespaces):
                _kill_and_delete(ns)
            _live_labs.discard(self.number)
        left = [ns for ns in list_namespaces() if ns.startswith(self.base + "-")]
        self.namespaces = left
        if left:
            raise NetnsError(f"namespaces left behind: {left}")

    # ------------------------------------------------------------------ processes
    def spawn(self, host: Host | str, name: str, argv: Sequence[str], env: dict[str, str] | None = None,
              cwd: str | os.PathLike[str] | None = None) -> NsProc:
        """Start ``argv`` inside ``host``'s namespace, in its own session; output to ``logdir/name.log``."""
        host = self[host] if isinstance(host, str) else host
        if self.logdir is None:
            raise ValueError("NetnsLab(logdir=...) is needed to start processes")
        self.logdir.mkdir(parents=True, exist_ok=True)
        log = self.logdir / f"{name}.log"
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        with open(log, "w") as f:
            popen = subprocess.Popen(["ip", "netns", "exec", host.ns, *argv], stdout=f, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=full_env, start_new_session=True, cwd=cwd)
        proc = NsProc(name, host, list(argv), log, popen)
        self.procs.append(proc)
        return proc

    def run(self, host: Host | str, argv: Sequence[str], timeout: float = 15.0, check: bool = True,
            input: str | None = None) -> str:
        """Run a short command inside ``host``'s namespace and return its stdout."""
        host = self[host] if isinstance(host, str) else host
        return _cmd(["ip", "netns", "exec", host.ns, *argv], check=check, timeout=timeout, input=input)

    def set_sysctls(self, host: Host | str, settings: dict[str, str]) -> None:
        """Set kernel settings of ``host``'s namespace (the network ones are its own); NetnsError if refused."""
        self.run(host, ["sysctl", "-q", "-w", *(f"{k}={v}" for k, v in settings.items())])

    def pids(self, host: Host | str) -> list[int]:
        host = self[host] if isinstance(host, str) else host
        return namespace_pids(host.ns)

    # ------------------------------------------------------------------ faults (nftables)
    def _faults_of(self, host: Host) -> dict:
        # cut: addresses dropped entirely ("*": every packet); loss: address ("*": every packet) -> percent
        return self._faults.setdefault(host.label, {"cut": set(), "loss": {}, "delayer": None, "generation": 0})

    def _losses_into(self, host: Host) -> list[tuple[str, int]]:
        """(source address, percent) of each drop rule on ``host``'s ingress: its own losses and cuts from its
        peers, and the other hosts' towards it, each drawn where the packet arrives (a cut is a loss of 100 %). A
        radio loses a packet in the air, after the sender's stack let it go: dropped at the sender's device
        instead, the sender's TCP sees a local drop, retries every 0.5 s without backing off and gives the
        connection up after 15 retries, where over a radio it backs off exponentially (measured: back 0.03-0.09 s
        after an outage of 2-4 s with the drop at the sender, 1.0-2.5 s with the drop at the receiver)."""
        out = []
        for peer in self.hosts:
            if peer is host:
                continue
            for owner, towards in ((host, peer), (peer, host)):
                f = self._faults_of(owner)
                rules = {**f["loss"], **dict.fromkeys(f["cut"], 100)}
                out += [(peer.addr, p) for a, p in sorted(rules.items()) if a in ("*", towards.addr) and p > 0]
        return out

    def _apply(self, host: Host) -> None:
        """Write ``host``'s drop rules from the lab's state, in one nftables transaction. The chains stay and only
        their rules are replaced: unregistering a netfilter hook (deleting a chain or its table) makes the
        kernel flush every netfilter queue of the namespace, which would drop what the delayer holds. The
        counters count IPv4 packets, which are what the rules drop (ARP passes, as it does not matter here)."""
        t = f"netdev {NFT_TABLE}"
        lines = [f"add table {t}"]
        for hook in ("ingress", "egress"):
            lines += [f"add chain {t} {hook} {{ type filter hook {hook} device \"{host.ifname}\" priority 0; "
                      f"policy accept; }}", f"flush chain {t} {hook}", f"add rule {t} {hook} meta protocol ip counter"]
        lines += [f"add rule {t} ingress ip saddr {a} {f'numgen random mod 100 < {p} ' if p < 100 else ''}counter drop"
                  for a, p in self._losses_into(host)]
        self.run(host, ["nft", "-f", "-"], input="\n".join(lines) + "\n")

    def _apply_all(self) -> None:
        for h in self.hosts:  # each packet is drawn at the host it arrives at
            self._apply(h)

    def _host(self, host: Host | str) -> Host:
        return self[host] if isinstance(host, str) else host

    def set_loss(self, host: Host | str, percent: int, peers: Sequence[Host | str] | None = None) -> None:
        """Drop a random ``percent`` % of the packets in and out of ``host``'s veth (each direction); with
        ``peers``, of those to and from these hosts only (the links host-peer)."""
        if not (isinstance(percent, int) and 0 <= percent <= 100):
            raise ValueError("percent must be an integer in 0..100")
        host = self._host(host)
        loss = self._faults_of(host)["loss"]
        if peers is None:
            loss.clear()
        for a in ["*"] if peers is None else [self._host(p).addr for p in peers]:
            loss[a] = percent
        self._apply_all()

    def partition(self, host: Host | str, peers: Sequence[Host | str] | None = None) -> None:
        """Drop every packet to and from ``host``, where it arrives: it is cut off from the other hosts (with
        ``peers``: from these only), as a robot out of radio range."""
        host = self._host(host)
        cut = self._faults_of(host)["cut"]
        cut.update(["*"] if peers is None else [self._host(p).addr for p in peers])
        self._apply_all()

    def heal(self, host: Host | str) -> None:
        """Undo :meth:`partition` on ``host`` (its loss and delay stay)."""
        host = self._host(host)
        self._faults_of(host)["cut"].clear()
        self._apply_all()

    def set_delay(self, host: Host | str, delay_s: float, jitter_s: float = 0.0, seed: int = 0) -> None:
        """Hold every IPv4 packet in and out of ``host``'s veth for ``delay_s`` +- ``jitter_s`` (uniform, per
        packet) before it goes on, so a round trip through ``host`` takes ``2 delay_s`` on average. Loss and
        delay combine (the drop rules sit at the device, below the delay). A delayer (deploy/netlab/delay.py) in
        the host's namespace takes the packets from a netfilter queue; a later call hands it the new values
        (packets it holds keep theirs), so the rules, and with them the packets in flight, stay."""
        if not (delay_s >= 0 and jitter_s >= 0) or jitter_s > delay_s:
            raise ValueError("need delay_s >= 0 and 0 <= jitter_s <= delay_s")
        host = self._host(host)
        f = self._faults_of(host)
        f["generation"] += 1
        params = self.logdir / f"netdelay_{host.label}.params" if self.logdir else None
        if params is None:
            raise ValueError("NetnsLab(logdir=...) is needed to start the delayer")
        params.write_text(f"{f['generation']} {float(delay_s)!r} {float(jitter_s)!r}\n")
        d = f["delayer"]
        if d is None:
            d = self.spawn(host, f"netdelay_{host.label}", [
                sys.executable, "-m", "swarmshape.deploy.netlab.delay", "--queue", str(DELAY_QUEUE),
                "--params", str(params), "--seed", str(seed)])
            f["delayer"] = d
            d.wait_for_line(f"delay: {f['generation']} ready", 20)
            # this kernel's nftables has no native queue expression (no CONFIG_NFT_QUEUE) but the xtables
            # NFQUEUE target through nft_compat, which iptables-nft writes. --queue-bypass: while no delayer
            # listens (before it binds, after it stopped) packets pass; clear() checks that it did not die
            rules = "".join(f"-A {chain} -{flag} {host.ifname} -j NFQUEUE --queue-num {DELAY_QUEUE} --queue-bypass\n"
                            for chain, flag in (("INPUT", "i"), ("OUTPUT", "o")))
            self.run(host, ["iptables-nft-restore"], input=f"*mangle\n:INPUT ACCEPT [0:0]\n:OUTPUT ACCEPT [0:0]\n"
                                                            f"{rules}COMMIT\n")
        else:
            if not d.running():
                raise NetnsError(f"the delayer of host {host.label} died:\n{d.tail()}")
            os.kill(d.pid, signal.SIGHUP)
            d.wait_for_line(f"delay: {f['generation']} ready", 20)

    def clear(self, host: Host | str) -> None:
        """Remove the fault rules of ``host`` and stop its delayer (nothing dropped or delayed any more).
        Raises NetnsError if the delayer had died (its packets then passed undelayed)."""
        host = self._host(host)
        f = self._faults_of(host)
        d = f["delayer"]
        died = d is not None and not d.running()
        if d is not None:
            self.stop(d)  # it lets go of what it holds; from then on packets bypass the queue
            self.run(host, ["iptables-nft-restore"], input="*mangle\n:INPUT ACCEPT [0:0]\n:OUTPUT ACCEPT [0:0]\n"
                                                            "COMMIT\n")
        self.run(host, ["nft", "-f", "-"], input=f"add table netdev {NFT_TABLE}\ndelete table netdev {NFT_TABLE}\n")
        f.update(cut=set(), loss={}, delayer=None)
        self._apply_all()  # its losses were drawn at the others' ingress, theirs towards it at its own
        if died:
            raise NetnsError(f"the delayer of host {host.label} had died:\n{d.tail()}")

    def _rule_counts(self, host: Host) -> Iterator[tuple[str, str | None, bool, int]]:
        """(chain, source address matched or None, whether it drops, packets) of each rule on ``host``."""
        out = self.run(host, ["nft", "-j", "list", "table", "netdev", NFT_TABLE], check=False)
        for item in json.loads(out)["nftables"] if out.strip() else []:
            if rule := item.get("rule"):
                exprs = rule["expr"]
                saddr = next((e["match"]["right"] for e in exprs if "match" in e
                              and e["match"]["left"].get("payload", {}).get("field") == "saddr"), None)
                packets = next((e["counter"]["packets"] for e in exprs if "counter" in e), 0)
                yield rule["chain"], saddr, any("drop" in e for e in exprs), packets

    def counters(self, host: Host | str) -> dict[str, int]:
        """Packets seen and dropped in and out of ``host``'s veth since the rules went in: {in, in_dropped, out,
        out_dropped}; what it sent and the others' rules lost on arrival counts as ``out_dropped``."""
        host = self._host(host)
        res = {"in": 0, "in_dropped": 0, "out": 0, "out_dropped": 0}
        for chain, _, dropped, packets in self._rule_counts(host):
            res[f"in{'_dropped' if dropped else ''}" if chain == "ingress" else "out"] += packets
        for peer in self.hosts:
            if peer is not host:
                res["out_dropped"] += sum(n for chain, saddr, dropped, n in self._rule_counts(peer)
                                          if chain == "ingress" and dropped and saddr == host.addr)
        return res

    def dropped(self) -> int:
        """Every packet the lab's rules dropped since they went in, each once."""
        return sum(n for h in self.hosts for _, _, dropped, n in self._rule_counts(h) if dropped)

    @contextlib.contextmanager
    def lossy(self, host: Host | str, percent: int) -> Iterator[None]:
        self.set_loss(host, percent)
        try:
            yield
        finally:
            self.clear(host)

    @contextlib.contextmanager
    def partitioned(self, host: Host | str) -> Iterator[None]:
        self.partition(host)
        try:
            yield
        finally:
            self.clear(host)
