"""Hosts in a scenario: which machine runs which processes, and the network faults of ``swarm netlab``.

``[hosts.NAME]`` tables split one scenario over several machines (docs/scenario.md): each host has a
router listening on ``listen``, runs the agents (and, for MAVLink robots, the bridges) of its
``robots``, maybe the ``world`` and the ``recorder``, and links its router to the routers of the hosts in
``connect`` (default: every host listed before it; each link is dialled from one end; every pair of hosts
linked, since a router forwards one hop only).
:func:`parse_hosts` validates the tables against the robots;
:func:`parse_net_faults` the ``[[faults]]`` entries that act on hosts and links rather than on robots.
Both raise ``ValueError`` subclasses naming the key (scenario.py turns them into ScenarioError).

One place builds a host's zenoh endpoints (:func:`router_endpoints`), so that whatever configures a
router (TLS, ACLs) has one function to extend.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

HOST_NAME_RE = re.compile(r"^[a-z][a-z0-9]{0,9}$")  # a netns label and a systemd unit name, as is
HOST_KEYS = {"listen", "robots", "world", "recorder", "connect"}
# [[faults]] kinds that act below zenoh, on hosts and links (swarm netlab); the rest act on robots (the world)
NET_FAULT_KINDS = ("net_loss", "net_delay", "partition", "heal", "kill_host", "restart_host", "restart_router")
_ENDPOINT_RE = re.compile(r"^tcp/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")


class HostsError(ValueError):
    pass


@dataclass(frozen=True)
class HostSpec:
    name: str
    listen: str  # the endpoint its router listens on, tcp/ADDRESS:PORT, reachable from the other hosts
    robots: tuple[int, ...] = ()
    world: bool = False
    recorder: bool = False
    connect: tuple[str, ...] = ()  # names of the hosts whose routers this one's router dials

    @property
    def address(self) -> str:
        return split_endpoint(self.listen)[0]

    @property
    def port(self) -> int:
        return split_endpoint(self.listen)[1]


@dataclass(frozen=True)
class NetFault:
    kind: str  # one of NET_FAULT_KINDS
    at: float
    hosts: tuple[str, ...] = ()  # the host(s) it acts on; net_loss / net_delay without: every host
    link: tuple[str, str] | None = None  # net_loss / net_delay on one host-to-host link instead
    loss: float | None = None
    delay_s: float | None = None
    jitter_s: float | None = None


def split_endpoint(endpoint: str) -> tuple[str, int]:
    m = _ENDPOINT_RE.match(endpoint)
    if not m or not 0 < int(m.group(2)) <= 65535:
        raise HostsError(f"{endpoint!r} must be a zenoh TCP endpoint like tcp/10.0.0.2:7447")
    return m.group(1).strip("[]"), int(m.group(2))


def _bool(t: dict, key: str, where: str) -> bool:
    v = t.get(key, False)
    if not isinstance(v, bool):
        raise HostsError(f"{where}.{key}: expected true or false, got {v!r}")
    return v


def _names(v, where: str, known: set[str]) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise HostsError(f"{where}: expected a list of host names, got {v!r}")
    for x in v:
        if x not in known:
            raise HostsError(f"{where}: unknown host {x!r}; hosts are {sorted(known)}")
    if len(set(v)) != len(v):
        raise HostsError(f"{where}: a host is listed twice: {v!r}")
    return tuple(v)


def parse_hosts(raw, robot_ids: list[int]) -> tuple[HostSpec, ...]:
    """The ``[hosts.NAME]`` tables, checked: every robot on exactly one host, one world, at most one recorder,
    distinct listen endpoints, known host names. An absent or empty table: no hosts (everything local)."""
    if raw is None or raw == {}:
        return ()
    if not isinstance(raw, dict) or not all(isinstance(v, dict) for v in raw.values()):
        raise HostsError("hosts: expected [hosts.NAME] tables")
    names = set(raw)
    out, where_robot, given = [], {}, {}  # given: the hosts whose connect the scenario names
    for name, t in raw.items():
        where = f"hosts.{name}"
        if not HOST_NAME_RE.match(name):
            raise HostsError(f"{where}: a host name is a lower-case letter then up to 9 letters or digits")
        unknown = sorted(set(t) - HOST_KEYS)
        if unknown:
            raise HostsError(f"{where}: unknown key(s) {unknown}; known: {sorted(HOST_KEYS)}")
        if "listen" not in t:
            raise HostsError(f"{where}.listen: missing (the endpoint its router listens on, tcp/ADDRESS:PORT)")
        listen = t["listen"]
        if not isinstance(listen, str):
            raise HostsError(f"{where}.listen: expected a string like tcp/10.0.0.2:7447")
        try:
            split_endpoint(listen)
        except HostsError as exc:
            raise HostsError(f"{where}.listen: {exc}") from None
        robots = t.get("robots", [])
        if not isinstance(robots, list) or not all(isinstance(r, int) and not isinstance(r, bool) for r in robots):
            raise HostsError(f"{where}.robots: expected a list of robot ids, got {robots!r}")
        for r in robots:
            if r not in robot_ids:
                raise HostsError(f"{where}.robots: robot {r} is not in [[robots]]")
            if r in where_robot:
                raise HostsError(f"{where}.robots: robot {r} is also on host {where_robot[r]!r}")
            where_robot[r] = name
        if "connect" in t:
            given[name] = _names(t["connect"], f"{where}.connect", names)
            if name in given[name]:
                raise HostsError(f"{where}.connect: a host does not connect to itself")
        out.append(HostSpec(name, listen, tuple(robots), _bool(t, "world", where), _bool(t, "recorder", where),
                            given.get(name, ())))
    out = _one_dialer_per_link(out, given)
    missing = [r for r in robot_ids if r not in where_robot]
    if missing:
        raise HostsError(f"hosts: robot(s) {missing} are on no host (list each robot in one hosts.NAME.robots)")
    worlds = [h.name for h in out if h.world]
    if len(worlds) != 1:
        raise HostsError(f"hosts: exactly one host runs the world (world = true); got {worlds or 'none'}")
    recorders = [h.name for h in out if h.recorder]
    if len(recorders) > 1:
        raise HostsError(f"hosts: at most one host runs the recorder (recorder = true); got {recorders}")
    listens = [h.listen for h in out]
    dup = sorted({e for e in listens if listens.count(e) > 1})
    if dup:
        raise HostsError(f"hosts: two hosts listen on {dup[0]}")
    _require_full_mesh(out)
    return tuple(out)


def _one_dialer_per_link(hosts: list[HostSpec], given: dict[str, tuple[str, ...]]) -> list[HostSpec]:
    """Each link between two routers dialled from one end only. Two routers that dial each other share one
    transport of two links, and when a partition ends their leases the two ends close it at different times:
    zenoh 1.10 can then add the reconnect to the end's stale transport, which never declares its routes again,
    and the link stays split until a router restarts (eclipse-zenoh/zenoh issue 2806; the netlab's heal lost
    routes that way in two runs of three). A host without ``connect`` dials every host listed before it that does
    not dial it; hosts whose ``connect`` lists name each other are refused."""
    for a, targets in given.items():
        for b in sorted(targets):
            if a in given.get(b, ()) and a < b:
                raise HostsError(f"hosts.{a}.connect and hosts.{b}.connect name each other: name the link on one "
                                 f"side only (routers that dial each other can stay split after a partition heals)")
    out = []
    for i, h in enumerate(hosts):
        if h.name not in given:
            h = replace(h, connect=tuple(e.name for e in hosts[:i] if h.name not in given.get(e.name, ())))
        out.append(h)
    return out


def _require_full_mesh(hosts: list[HostSpec]) -> None:
    """Every pair of routers linked (either direction of a link counts): a host's router forwards only to the
    routers it links to, one hop (zenoh peers, swarmshape/transport.py), so a pair without a link never hears
    each other's robots."""
    linked = {frozenset((h.name, c)) for h in hosts for c in h.connect}
    missing = [(a.name, b.name) for i, a in enumerate(hosts) for b in hosts[i + 1:]
               if frozenset((a.name, b.name)) not in linked]
    if missing:
        a, b = missing[0]
        raise HostsError(f"hosts: no link between hosts {a!r} and {b!r} (and {len(missing) - 1} more pair(s)): each "
                         f"router forwards only to the routers it links to, so every pair of hosts needs a link; name "
                         f"it in one of the two connect lists, or leave connect out (default: every host listed "
                         f"before it)")


def host_of(hosts: tuple[HostSpec, ...], name: str) -> HostSpec:
    for h in hosts:
        if h.name == name:
            return h
    raise HostsError(f"no host {name!r} in the scenario; hosts are {[h.name for h in hosts] or 'none'}")


def router_endpoints(hosts: tuple[HostSpec, ...], name: str) -> tuple[str, list[str]]:
    """(listen, connect) of host ``name``'s router: where it listens and the routers it links to."""
    h = host_of(hosts, name)
    return h.listen, [host_of(hosts, c).listen for c in h.connect]


def local_endpoint(host: HostSpec) -> str:
    """Where the host's own processes reach its router: loopback on the router's port when it listens on
    every address, otherwise its listen address."""
    addr, port = host.address, host.port
    return f"tcp/127.0.0.1:{port}" if addr in ("0.0.0.0", "::") else host.listen


# ----------------------------------------------------------------------------- network faults
def _number(f: dict, key: str, where: str, lo: float, hi: float) -> float:
    v = f.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise HostsError(f"{where}.{key}: expected a number in [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


def parse_net_fault(f: dict, where: str, at: float, hosts: tuple[HostSpec, ...]) -> NetFault:
    """One ``[[faults]]`` entry whose kind is in NET_FAULT_KINDS (its ``kind`` and ``at`` already read)."""
    kind = f["kind"]
    if not hosts:
        raise HostsError(f"{where}.kind = {kind!r}: network faults need [hosts.NAME] tables (swarm netlab)")
    known = {h.name for h in hosts}
    allowed = {"kind", "at", "host", "hosts", "link", "loss", "delay_s", "jitter_s"}
    unknown = sorted(set(f) - allowed)
    if unknown:
        raise HostsError(f"{where}: unknown key(s) {unknown}; known: {sorted(allowed)}")

    def one_host() -> tuple[str, ...]:
        h = f.get("host")
        if not isinstance(h, str) or h not in known:
            raise HostsError(f"{where}.host: expected one of the hosts {sorted(known)}, got {h!r}")
        return (h,)

    if kind in ("kill_host", "restart_host", "restart_router"):
        return NetFault(kind, at, hosts=one_host())
    if kind == "partition":
        cut = _names(f.get("hosts"), f"{where}.hosts", known)
        if not cut or len(cut) == len(known):
            raise HostsError(f"{where}.hosts: a partition cuts some hosts, not none or all, from the rest")
        return NetFault(kind, at, hosts=cut)
    if kind == "heal":
        return NetFault(kind, at)
    # net_loss / net_delay: one host's links, one link, or (neither given) every host
    if "host" in f and "link" in f:
        raise HostsError(f"{where}: give host or link, not both")
    sel_hosts, link = (), None
    if "host" in f:
        sel_hosts = one_host()
    elif "link" in f:
        pair = _names(f["link"], f"{where}.link", known)
        if len(pair) != 2:
            raise HostsError(f"{where}.link: expected two host names")
        link = (pair[0], pair[1])
    if kind == "net_delay" and link is not None:
        raise HostsError(f"{where}.link: net_delay acts on a host's links (host) or every host's, not on one link")
    if kind == "net_loss":
        return NetFault(kind, at, hosts=sel_hosts, link=link, loss=_number(f, "loss", where, 0.0, 1.0))
    delay = _number(f, "delay_s", where, 0.0, 5.0)
    jitter = _number(f, "jitter_s", where, 0.0, 5.0) if "jitter_s" in f else 0.0
    if jitter > delay:
        raise HostsError(f"{where}.jitter_s: must be <= delay_s ({delay:g})")
    return NetFault(kind, at, hosts=sel_hosts, link=link, delay_s=delay, jitter_s=jitter)


TCP_RTO_MAX = "net.ipv4.tcp_rto_max_ms"  # Linux 6.15+: the longest wait between TCP retransmissions


def host_sysctls(tcp_rto_max_ms: int) -> dict[str, str]:
    """The kernel settings a host of a multi-host swarm runs with (swarm deploy writes them, swarm netlab sets
    them in each namespace). TCP backs off exponentially while its segments are lost, up to 120 s by default:
    after a radio outage a router link then stays silent for as long as the backoff has grown (a TCP stream
    between two of the netlab's namespaces was back 1.0, 2.5 and 5.1 s after outages of 2, 4 and 8 s). Capped at
    1 s it is back within about a second of the outage's end (0.47-0.63 s)."""
    return {TCP_RTO_MAX: str(tcp_rto_max_ms)}


def sysctl_conf(name: str, tcp_rto_max_ms: int) -> str:
    """The /etc/sysctl.d/ drop-in of a deployment's hosts."""
    lines = [f"# swarmshape swarm {name}: kernel settings of its hosts (generated by swarm deploy).",
             "# Cap TCP's retransmission backoff, so that the routers' links recover within a second of a radio",
             "# outage (Linux 6.15 or later; older kernels do not have the key and keep backing off up to 120 s)."]
    return "\n".join(lines + [f"{k} = {v}" for k, v in host_sysctls(tcp_rto_max_ms).items()]) + "\n"


def sysctls_unlike(want: dict[str, str], proc_sys: str = "/proc/sys") -> list[str]:
    """What of ``want`` this machine (its network namespace) has otherwise, each as a sentence."""
    out = []
    for key, value in want.items():
        try:
            have = Path(proc_sys, *key.split(".")).read_text().strip()
        except OSError:
            out.append(f"{key} is not on this kernel (Linux 6.15+)")
            continue
        if have != value:
            out.append(f"{key} is {have}, not {value}")
    return out
