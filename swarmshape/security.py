"""Who may join a swarm and what each identity may say: certificates by role, zenoh TLS and access control.

A secured swarm (a scenario's ``[security] keys = "DIR"``) has one certificate
authority and one certificate per identity, named by its role: ``agent-I``,
``bridge-I``, ``world``, ``recorder``, ``operator``, ``router-HOST``
(``swarm keys``, deploy/launch/keys.py, makes them). Every router listens on TLS only
(and, with the ``tcp+udp`` router link, on QUIC datagrams under the same TLS) and
requires a client certificate from that authority (mutual TLS); a process
without one cannot open a session, and plain TCP has no listener to reach.

The router then knows each session's identity (its certificate's common name)
and applies the swarm's access control, generated here from the scenario with a
default of deny: :func:`grants` says, per role, which keys it may publish and
subscribe to and which liveliness tokens it may hold and watch; everything else
is dropped by the first router the message reaches, so it goes no further.
Routers trust each other fully (each checked the sessions it serves), so every
router of a swarm carries the same rules.

The key of a message carries its sender (``robot/<id>/...``) and the rules bind
each key to one identity, so ``protocol.decode``'s check of the id in the
message against the key is a check against the authenticated sender.

This module builds configuration only (no cryptography here, so the agents do
not import it): :func:`session_config` for a process and :func:`router_config`
for a router are zenoh JSON5 inserts, :func:`secure` applies one to
:class:`~swarmshape.transport.ZenohOptions`. docs/security.md has the threat
model.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from swarmshape.protocol import Keys
from swarmshape.transport import ZenohOptions

if TYPE_CHECKING:  # a router or tool that only checks its credentials need not import the scenario's numpy
    from swarmshape.hosts import HostSpec
    from swarmshape.scenario import Scenario

LOCAL_ROUTER = "router-local"  # the router of a swarm that runs on one host (`swarm run`)
_ROLE_RE = re.compile(r"^(?:(agent|bridge)-(\d{1,9})|(world|recorder|operator)"
                      r"|router-([A-Za-z0-9][A-Za-z0-9-]{0,62}))$")
ROLES_HELP = "agent-I, bridge-I, world, recorder, operator or router-HOST"


class SecurityError(ValueError):
    """A missing or unusable credential, or a secured setup that would not be secure."""


def check_role(role: str) -> str:
    """``role`` if it names an identity (``agent-3``, ``router-gs``, ...); raises SecurityError otherwise."""
    if not isinstance(role, str) or not _ROLE_RE.match(role):
        raise SecurityError(f"identity {role!r} must be one of {ROLES_HELP} (I a robot id, HOST a host name)")
    return role


def is_router(role: str) -> bool:
    return check_role(role).startswith("router-")


# ----------------------------------------------------------------------------- credentials on disk
@dataclass(frozen=True)
class Credentials:
    """One identity's files in a keys folder: the authority's certificate, its own certificate and key."""

    dir: Path
    role: str

    def __post_init__(self) -> None:
        check_role(self.role)
        object.__setattr__(self, "dir", Path(self.dir).absolute())

    @property
    def ca(self) -> Path:
        return ca_cert_path(self.dir)

    @property
    def cert(self) -> Path:
        return self.dir / f"{self.role}.crt"

    @property
    def key(self) -> Path:
        return self.dir / f"{self.role}.key"

    def check(self) -> Credentials:
        """Raise SecurityError naming the first missing file and the command that makes it."""
        if not self.ca.is_file():
            raise SecurityError(f"no certificate authority in {self.dir} (create it: swarm keys init {self.dir})")
        for p in (self.cert, self.key):
            if not p.is_file():
                raise SecurityError(f"no {p.name} in {self.dir} for identity {self.role} "
                                    f"(issue it: swarm keys issue {self.dir} {self.role})")
        return self


def ca_cert_path(keys_dir: Path) -> Path:
    return Path(keys_dir) / "ca.crt"


# ----------------------------------------------------------------------------- permissions
@dataclass(frozen=True)
class Grants:
    """What one identity may do, as key expressions: everything else is denied."""

    put: tuple[str, ...] = ()  # publish
    sub: tuple[str, ...] = ()  # subscribe to (and be sent)
    token: tuple[str, ...] = ()  # declare a liveliness token
    watch: tuple[str, ...] = ()  # subscribe to liveliness tokens (and be told of them)


def identities(sc: Scenario, routers: Sequence[str] = (LOCAL_ROUTER,)) -> list[str]:
    """Every identity a deployment of ``sc`` needs: its agents, the bridges of its MAVLink robots, the world (if any
    robot is simulated), the recorder, the operator and the given routers."""
    out = [f"agent-{r.id}" for r in sc.robots] + [f"bridge-{r.id}" for r in sc.robots if r.mavlink is not None]
    if sc.simulated:
        out.append("world")
    return out + ["recorder", "operator", *(check_role(r) for r in routers)]


def host_identities(sc: Scenario, host: HostSpec) -> list[str]:
    """The certificates one host's share (``swarm run --host``) needs: its router's, its agents' and bridges', the
    world's where it runs there, and the recorder's (the recorder itself, and every supervisor's read-only
    session)."""
    mine = [r for r in sc.robots if r.id in host.robots]
    return [*(f"agent-{r.id}" for r in mine), *(f"bridge-{r.id}" for r in mine if r.mavlink is not None),
            *(["world"] if host.world else []), "recorder", f"router-{host.name}"]


def grants(sc: Scenario, role: str) -> Grants:
    """The permissions of ``role`` in swarm ``sc`` (the design's data flow, docs/operations.md's key table).

    The recorder's are also those of every read-only observer (``swarm run``'s supervisor, ``swarm view``)."""
    k = Keys(sc.name)
    m = _ROLE_RE.match(check_role(role))
    assert m is not None
    kind, rid = m.group(1) or m.group(3) or "router", m.group(2)
    if rid is not None and int(rid) not in sc.ids:
        raise SecurityError(f"identity {role}: scenario {sc.name!r} has robots {sc.ids}")
    if kind == "agent":
        i = int(rid)
        nb = sc.neighbours(i)
        copies = sc.network.consensus_copies > 1  # their key is granted only where they are sent
        own = sc.simulates_onboard(i)  # it integrates its vehicle and sends the state, instead of hearing it
        return Grants(put=(k.cmd(i), k.consensus(i), k.near_any_cell(i), *((k.consensus_copy(i),) if copies else ()),
                           k.telemetry(i), *((k.state(i),) if own else ())),
                      sub=(*(() if own else (k.state(i), k.vehicle_status(i))), k.step(i), k.mission, k.clock, k.radio,
                           k.stop, k.clear, k.near_all,
                           *(k.consensus(j) for j in nb), *(k.consensus_copy(j) for j in nb if copies)),
                      token=(k.alive(i),), watch=tuple(k.alive(j) for j in nb))
    if kind == "bridge":
        i = int(rid)
        # what the bridge reads and writes (bridge/mavlink_bridge.py): the mission clock its commands are checked
        # against, its agent's commands and liveliness (a lost agent is a stop), the operator's stop
        return Grants(put=(k.state(i), k.vehicle_status(i)), sub=(k.cmd(i), k.stop, k.clock), watch=(k.alive(i),))
    if kind == "world":
        sim = sc.world_vehicles
        return Grants(put=(*(k.state(i) for i in sim), *(k.step(i) for i in sim), k.clock, k.radio, k.events),
                      sub=(*(k.cmd(i) for i in sim), *(k.telemetry(i) for i in sc.simulated), k.stop),
                      watch=(f"{k.prefix}/alive/*",))
    if kind == "operator":
        return Grants(put=(k.mission, k.stop, k.clear))
    if kind == "recorder":
        return Grants(sub=(k.all,), watch=(f"{k.prefix}/alive/*",))
    raise SecurityError(f"identity {role}: a router's rights are all of them (access_control), not grants")


# zenoh's message kinds (access_control "messages") for each grant, on the way in from the identity (ingress) and
# out to it (egress).
_IN = {"put": ["put"], "sub": ["declare_subscriber"], "token": ["liveliness_token"],
       "watch": ["declare_liveliness_subscriber"]}
_OUT = {"sub": ["put"], "watch": ["liveliness_token"]}


def access_control(sc: Scenario, routers: Sequence[str] = (LOCAL_ROUTER,)) -> dict:
    """zenoh's ``access_control`` section for every router of the swarm: default deny, the grants of every identity
    of ``sc`` matched on its certificate's common name, and all rights between the swarm's ``routers``."""
    rules, subjects, policies = [], [], []
    for role in identities(sc, routers):
        subjects.append({"id": role, "cert_common_names": [role]})
        if is_router(role):
            continue
        g, ids = grants(sc, role), []
        allowed = [(flow, what, messages, getattr(g, what))
                   for flow, table in (("ingress", _IN), ("egress", _OUT)) for what, messages in table.items()]
        if g.put:
            # a client's publisher sends nothing while it knows no matching subscriber, and the recorder's and the
            # supervisor's are wildcards (swarm/NAME/**): a publisher is told of every subscription of the swarm
            # (key expressions only, which the scenario file every process reads names anyway)
            allowed.append(("egress", "subscriptions", ["declare_subscriber"], (Keys(sc.name).all,)))
        for flow, what, messages, keys in allowed:
            if keys:
                ids.append(f"{role}/{what}/{flow}")
                rules.append({"id": ids[-1], "messages": messages, "flows": [flow], "permission": "allow",
                              "key_exprs": list(keys)})
        if ids:
            policies.append({"id": role, "rules": ids, "subjects": [role]})
    rules.append({"id": "routers", "permission": "allow", "flows": ["ingress", "egress"], "key_exprs": ["**"],
                  "messages": ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                               "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]})
    policies.append({"id": "routers", "rules": ["routers"], "subjects": [check_role(r) for r in routers]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ----------------------------------------------------------------------------- zenoh configuration
def _tls(creds: Credentials, sides: Sequence[str]) -> dict[str, str]:
    creds.check()
    out = {"transport/link/tls/root_ca_certificate": json.dumps(str(creds.ca)),
           "transport/link/tls/enable_mtls": "true",
           # the router's certificate names its host's addresses (swarm keys issue --address): a certificate of
           # the swarm's authority for another name does not pass for this router
           "transport/link/tls/verify_name_on_connect": "true"}
    for side in sides:
        out[f"transport/link/tls/{side}_certificate"] = json.dumps(str(creds.cert))
        out[f"transport/link/tls/{side}_private_key"] = json.dumps(str(creds.key))
    return out


def session_config(creds: Credentials) -> dict[str, str]:
    """The JSON5 inserts that make a process's session present ``creds`` and trust only the swarm's routers."""
    if is_router(creds.role):
        raise SecurityError(f"{creds.role} is a router's identity; a process has its own (agent-I, world, ...)")
    return _tls(creds, ["connect"])


def router_config(sc: Scenario, creds: Credentials, routers: Sequence[str] = (LOCAL_ROUTER,)) -> dict[str, str]:
    """The JSON5 inserts of router ``creds.role`` of swarm ``sc``: TLS with client certificates on its listeners and
    links to other routers, and the swarm's access control (``routers``: every router identity of the swarm)."""
    if not is_router(creds.role):
        raise SecurityError(f"{creds.role} is not a router's identity (router-HOST)")
    if creds.role not in routers:
        raise SecurityError(f"{creds.role} is not one of the swarm's routers {list(routers)}")
    return {**_tls(creds, ["listen", "connect"]), "access_control": json.dumps(access_control(sc, routers))}


def host_configs(sc: Scenario, keys_dir: Path, router: str, roles: Sequence[str],
                 routers: Sequence[str]) -> dict[str, dict[str, str]]:
    """The zenoh settings of one host of a secured swarm, by identity: its ``router``'s (``routers``: every router
    of the swarm) and those of the processes it runs (``roles``), each to be applied with :func:`secure`."""
    out = {router: router_config(sc, Credentials(keys_dir, router), routers)}
    return out | {r: session_config(Credentials(keys_dir, r)) for r in roles}


def secure(opts: ZenohOptions, inserts: dict[str, str]) -> ZenohOptions:
    """``opts`` with a secured configuration added; every endpoint must be TLS (plain TCP would bypass it all). A
    router's ``tcp+udp`` link twins each one with QUIC datagrams, under the same TLS (swarmshape/transport.py)."""
    plain = [e for e in [*opts.connect, *opts.listen] if not e.startswith("tls/")]
    if plain:
        raise SecurityError(f"a secured swarm talks TLS only: endpoint(s) {plain} must be tls/HOST:PORT")
    return replace(opts, extra_json5={**opts.extra_json5, **inserts})


def tls_endpoint(endpoint: str) -> str:
    """The same address over TLS (``tcp/H:P`` -> ``tls/H:P``)."""
    return "tls/" + endpoint.split("/", 1)[1]


def secured(opts: ZenohOptions, keys_dir: Path | None, role: str) -> ZenohOptions:
    """A process's options as identity ``role`` when the swarm has keys (``keys_dir``), unchanged when it is open."""
    return opts if keys_dir is None else secure(opts, session_config(Credentials(keys_dir, role)))


def add_keys_argument(p, what: str = "") -> None:
    """``--keys DIR`` on a command that joins a swarm."""
    p.add_argument("--keys", type=Path, default=None, metavar="DIR",
                   help="the swarm's keys folder (swarm keys): join over TLS with this process's certificate"
                        + (f" ({what})" if what else ""))


def open_notice(endpoint: str) -> str:
    """What an unsecured swarm says about itself when it starts."""
    return (f"OPEN: no [security] keys, so anyone who reaches {endpoint} may join this swarm, read all of it and "
            "command every robot (docs/security.md)")
