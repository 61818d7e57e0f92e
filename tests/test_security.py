"""Only the swarm gets in: certificates from `swarm keys`, TLS-only routers, per-identity permissions.

Everything live here runs over real zenoh sessions with real certificates made
by the `swarm keys` command line: a two-router lab (each router its own
`swarm router` process, linked over TLS) on which every attack is tried from a
client without a certificate, with another authority's and with robot 3's, and
a secured six-robot `swarm run` that is attacked while it runs and still tracks.
Refusals are read in the first router's own access-control log: the message went
no further.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import os
import shutil
import stat
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hostile import issue_33_attacks
from test_processes import NEW_MISSION, shape_errors_at, small_scenario, wait_sim_time

from swarmshape import protocol
from swarmshape.cli import main as swarm
from swarmshape.deploy.launch.keys import check_usable, entries
from swarmshape.deploy.launch.run import free_port, run_deployment, wait_for_line
from swarmshape.deploy.operator.mission import publish_mission
from swarmshape.deploy.recording.log_series import series_from_log
from swarmshape.deploy.recording.mcap_log import load_log
from swarmshape.deploy.routing.beats import BEAT_KEY
from swarmshape.protocol import Keys, Order, ProtocolError
from swarmshape.scenario import ScenarioError, dump_toml, load
from swarmshape.security import (
    Credentials,
    SecurityError,
    access_control,
    grants,
    host_configs,
    router_config,
    secure,
    secured,
    session_config,
)
from swarmshape.trajectory import from_dict as trajectory_from_dict
from swarmshape.transport import ZenohOptions, router_options
from swarmshape.world.process import World

ACL_TRACE = "warn,zenoh::net::routing::interceptor::access_control=trace"  # a router's refusals, one line each


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    """The swarm's keys for the six-robot scenario with robot 5 behind a MAVLink bridge, and two routers; a second
    authority with its own agent-3; all made by the command line."""
    tmp = tmp_path_factory.mktemp("keys")
    sc, path = small_scenario(tmp, "lab", robots=[{"id": i + 1, "state": [1.5 * (i % 3), 1.5 * (i // 3), 0.0, 0.0],
                                                   **({"mavlink": "tcp:127.0.0.1:5760"} if i == 4 else {})}
                                                  for i in range(6)])
    d, other = tmp / "keys", tmp / "other"
    assert swarm(["keys", "init", str(d)]) == 0
    assert swarm(["keys", "issue", str(d), "--scenario", path]) == 0
    assert swarm(["keys", "issue", str(d), "router-a", "router-b"]) == 0
    assert swarm(["keys", "init", str(other)]) == 0
    assert swarm(["keys", "issue", str(other), "agent-3"]) == 0
    return {"dir": d, "other": other, "sc": sc, "path": path, "tmp": tmp}


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


# ----------------------------------------------------------------------------- swarm keys

def opened(opts: ZenohOptions) -> bool:
    """Whether a session with these options opens (within 1.5 s) at all: a refused one raises."""
    opts.extra_json5["connect/timeout_ms"] = "1500"
    try:
        opts.open().close()
    except zenoh.ZError:
        return False
    return True

def test_keys_are_private_listed_with_expiry_and_rotated_only_on_request(keys, capsys):
    d = keys["dir"]
    assert _mode(d) == 0o700
    roles = ["agent-1", "agent-2", "agent-3", "agent-4", "agent-5", "agent-6", "bridge-5", "world", "recorder",
             "operator", "router-local", "router-a", "router-b"]
    for role in ["ca", *roles]:
        assert _mode(d / f"{role}.key") == 0o600, role
    capsys.readouterr()
    assert swarm(["keys", "list", str(d)]) == 0
    listed = {ln.split()[0]: ln for ln in capsys.readouterr().out.splitlines()[1:]}
    assert set(listed) == {"ca", *roles}
    now = dt.datetime.now(dt.UTC)
    found = {e.role: e for e in entries(d)}
    assert all(not e.problem for e in found.values())
    assert abs((found["agent-3"].not_after - now).days - 365) <= 1
    assert abs((found["ca"].not_after - now).days - 3650) <= 1
    # a year and a month on, every identity has expired, and a run that would outlast them refuses to start
    later = {e.role: e.problem for e in entries(d, now + dt.timedelta(days=400))}
    assert later["agent-3"] == "EXPIRED" and later["ca"] == ""
    with pytest.raises(SecurityError, match="agent-3: expires .* before the run would end"):
        check_usable(d, ["agent-3"], until=now + dt.timedelta(days=400))
    # issuing over an existing identity needs --force, which rotates its key
    old = (d / "operator.key").read_bytes()
    assert swarm(["keys", "issue", str(d), "operator"]) == 1
    assert (d / "operator.key").read_bytes() == old
    assert swarm(["keys", "issue", str(d), "operator", "--force"]) == 0
    assert (d / "operator.key").read_bytes() != old and _mode(d / "operator.key") == 0o600
    assert not entries(d)[0].problem


def test_keys_list_flags_a_foreign_certificate_and_a_key_others_can_read(keys, tmp_path, capsys):
    d = tmp_path / "k"
    shutil.copytree(keys["dir"], d)
    for ext in ("crt", "key"):
        shutil.copy(keys["other"] / f"agent-3.{ext}", d / f"agent-3.{ext}")
    os.chmod(d / "agent-4.key", 0o644)
    capsys.readouterr()
    assert swarm(["keys", "list", str(d)]) == 1
    out = {ln.split()[0]: ln for ln in capsys.readouterr().out.splitlines()[1:]}
    assert "not signed by this authority" in out["agent-3"]
    assert "key readable by others" in out["agent-4"]
    assert out["agent-5"].endswith("ok")
    assert swarm(["keys", "issue", str(d), "agent-x"]) == 1  # not an identity
    assert swarm(["keys", "issue", str(tmp_path / "none"), "agent-1"]) == 1  # no authority there


def test_scenario_security_table_is_validated_and_relative_to_the_scenario(tmp_path):
    base = {"name": "v", "robots": [{"id": 1, "state": [0.0, 0.0, 0.0, 0.0]}, {"id": 2, "state": [1, 0, 0, 0]}],
            "graph": {"edges": [[1, 2]]}}
    p = tmp_path / "s.toml"
    for bad, match in (({"keys": 3}, "security.keys"), ({"key": "k"}, r"security: unknown key\(s\) \['key'\]")):
        p.write_text(dump_toml({**base, "security": bad}))
        with pytest.raises(ScenarioError, match=match):
            load(p)
    p.write_text(dump_toml({**base, "security": {"keys": "keys"}}))
    assert load(p).security.keys == tmp_path / "keys"
    assert load(None).security.keys is None  # the built-in paper scenario is open


def test_a_secured_session_refuses_plain_endpoints_and_twins_tls_with_quic_datagrams(keys):
    creds = Credentials(keys["dir"], "agent-1")
    with pytest.raises(SecurityError, match="tls/HOST:PORT"):
        secure(ZenohOptions(connect=["tcp/127.0.0.1:7447"]), session_config(creds))
    # a secured router's tcp+udp link: TLS beside QUIC's datagrams, both under the swarm's TLS, never clear UDP
    conf = secure(router_options("tls/127.0.0.1:7447", ["tls/10.0.0.2:7447"], link="tcp+udp"),
                  router_config(keys["sc"], Credentials(keys["dir"], "router-local"))).config()
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447", "quic/127.0.0.1:7447?rel=0"]
    assert json.loads(conf.get_json("connect/endpoints")) == [
        {"strategy": "allOf", "locators": ["tls/10.0.0.2:7447", "quic/10.0.0.2:7447?rel=0"]}]
    with pytest.raises(SecurityError, match="swarm keys init"):
        session_config(Credentials(keys["tmp"], "agent-1"))  # no keys there: the message says how to make them
    with pytest.raises(SecurityError, match="swarm keys issue .* agent-9"):
        session_config(Credentials(keys["dir"], "agent-9"))


def test_permissions_follow_the_design_and_deny_everything_else(keys):
    sc = keys["sc"]
    k = Keys(sc.name)
    acl = access_control(sc)
    assert acl["default_permission"] == "deny"
    g = grants(sc, "agent-3")
    assert set(g.put) == {k.cmd(3), k.consensus(3), k.telemetry(3), k.near_any_cell(3)} and g.token == (k.alive(3),)
    assert set(g.sub) == {k.state(3), k.step(3), k.vehicle_status(3), k.mission, k.clock, k.radio, k.stop, k.clear,
                          k.near_all,
                          *(k.consensus(j) for j in sc.neighbours(3))}
    put_by = {}
    for rule in acl["rules"]:
        if rule["flows"] == ["ingress"] and "put" in rule["messages"]:
            for key in rule["key_exprs"]:
                put_by.setdefault(key, set()).add(rule["id"].split("/")[0])
    assert put_by[k.mission] == put_by[k.stop] == put_by[k.clear] == {"operator"}
    assert put_by[k.clock] == {"world"} and put_by[k.consensus(5)] == {"agent-5"}
    assert put_by[k.state(5)] == {"bridge-5"} and put_by[k.state(2)] == {"world"}  # robot 5 is bridged
    assert put_by[k.step(2)] == {"world"} and k.step(5) not in put_by
    assert k.consensus_copy(5) not in put_by  # no copies in this scenario: their keys are nobody's
    copying = grants(dataclasses.replace(sc, network=dataclasses.replace(sc.network, consensus_copies=2)), "agent-3")
    assert set(copying.put) - set(g.put) == {k.consensus_copy(3)}
    assert set(copying.sub) - set(g.sub) == {k.consensus_copy(j) for j in sc.neighbours(3)}
    assert not grants(sc, "recorder").put and grants(sc, "recorder").sub == (k.all,)
    # a bridge hears the clock its commands are checked against and its agent's liveliness (issue 34: it heard
    # neither, and dropped every command while its agent counted the robot as tracking)
    b = grants(sc, "bridge-5")
    assert set(b.put) == {k.state(5), k.vehicle_status(5)} and set(b.sub) == {k.cmd(5), k.stop, k.clock}
    assert b.watch == (k.alive(5),) and not b.token
    # one host's share of a multi-host deployment: its router's settings and its processes'
    conf = host_configs(sc, keys["dir"], "router-a", ["agent-1", "agent-2"], ["router-a", "router-b"])
    assert set(conf) == {"router-a", "agent-1", "agent-2"}
    assert json.loads(conf["router-a"]["access_control"])["policies"][-1]["subjects"] == ["router-a", "router-b"]
    assert json.loads(conf["agent-2"]["transport/link/tls/connect_certificate"]) == str(keys["dir"] / "agent-2.crt")


def test_replayed_or_overtaken_messages_are_dropped_by_sender_order():
    o = Order(patience=3)
    o.check("w", {"t": 1.0, "seq": 5})
    for m in ({"t": 1.0, "seq": 5}, {"t": 0.5, "seq": 9}, {"t": 1.0, "seq": 4}):  # duplicate, overtaken, replayed
        with pytest.raises(ProtocolError, match="not_newer"):
            o.check("w", m)
    o.check("v", {"t": 0.0, "seq": 1})  # per sender
    o.check("w", {"t": 0.9, "seq": 1})  # after `patience` refusals in a row: the newest was the odd one out
    o.check("w", {"t": 1.0, "seq": 2})


def test_world_drops_a_replayed_command_and_counts_it(keys):
    """Over a real session: the world keeps the newest command of a robot whatever order its copies arrive in."""
    sc = keys["sc"]
    ep = f"tcp/127.0.0.1:{free_port()}"
    with router_options(ep).open():
        world = World(sc, ZenohOptions(connect=[ep]))
        stop = threading.Event()
        th = threading.Thread(target=world.run, args=(stop, 60.0), daemon=True)  # waits for agents: no clock
        th.start()
        try:
            with ZenohOptions(connect=[ep]).open() as s:
                pub = s.declare_publisher(Keys(sc.name).cmd(2))
                deadline = time.monotonic() + 10
                while not pub.matching_status.matching and time.monotonic() < deadline:
                    time.sleep(0.02)
                for t, seq, speed in ((1.0, 10, 0.3), (0.5, 11, 9.0), (1.0, 10, 9.0)):
                    pub.put(protocol.encode("cmd", {"id": 2, "t": t, "seq": seq, "speed": speed, "steer_rate": 0.0,
                                                    "stop": False}))
                deadline = time.monotonic() + 5
                while world.counter.dropped["cmd.not_newer"] < 2 and time.monotonic() < deadline:
                    time.sleep(0.02)
        finally:
            stop.set()
            th.join(10)
    assert world.counter.dropped["cmd.not_newer"] == 2 and world.counter.accepted["cmd"] == 1
    assert world._cmd[2][0]["speed"] == 0.3


# ----------------------------------------------------------------------------- the lab: two routers, attacks
def _session(ep: str, keys_dir: Path | None, role: str | None, timeout_ms: int = 1500) -> zenoh.Session:
    opts = ZenohOptions(connect=[ep], extra_json5={"connect/timeout_ms": str(timeout_ms)})
    return (opts if role is None else secured(opts, keys_dir, role)).open()


@pytest.fixture(scope="module")
def lab(keys):
    """Routers A and B, `swarm router --keys` processes linked over TLS and QUIC datagrams (``--link tcp+udp``),
    each logging its refusals."""
    tmp, d = keys["tmp"], keys["dir"]
    pa, pb = free_port(), free_port()
    a, b = f"tls/127.0.0.1:{pa}", f"tls/127.0.0.1:{pb}"
    env = {**os.environ, "RUST_LOG": ACL_TRACE}
    procs, logs = [], {}
    for name, listen, other, connect in (("a", a, "b", []), ("b", b, "a", ["--connect", a])):
        logs[name] = tmp / f"router-{name}.log"
        with open(logs[name], "w") as f:
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "swarmshape.cli", "router", "--listen", listen, *connect, "--link", "tcp+udp",
                 "--keys", str(d),
                 "--scenario", keys["path"], "--identity", f"router-{name}", "--trust-router", f"router-{other}"],
                stdout=f, stderr=subprocess.STDOUT, env=env))
        assert wait_for_line(logs[name], "router: listening", 20, procs[-1]), logs[name].read_text()[-2000:]
    try:
        yield {"a": a, "b": b, "logs": logs, "keys": d, "other": keys["other"], "sc": keys["sc"]}
    finally:
        for p in procs:
            p.terminate()
            p.wait(10)


def test_no_certificate_or_another_authoritys_cannot_connect(lab):
    d, other = lab["keys"], lab["other"]
    quic = "quic/" + lab["a"][4:] + "?rel=0"  # router A's QUIC datagram twin of its TLS listener
    foreign = secure(ZenohOptions(connect=[lab["a"]]), {**session_config(Credentials(other, "agent-3")),
                                                         "transport/link/tls/root_ca_certificate": f'"{d / "ca.crt"}"'})

    def over_quic(opts: ZenohOptions) -> ZenohOptions:
        return dataclasses.replace(opts, connect=[quic], extra_json5=dict(opts.extra_json5))

    attempts = {
        "plain TCP to the TLS port": ZenohOptions(connect=["tcp/" + lab["a"][4:]]),
        "TLS without a certificate": ZenohOptions(connect=[lab["a"]], extra_json5={
            "transport/link/tls/root_ca_certificate": f'"{d / "ca.crt"}"'}),
        # robot 3's name, signed by another authority: the router does not know it (and it does not know the router)
        "another authority's agent-3": secured(ZenohOptions(connect=[lab["a"]]), other, "agent-3"),
        "another authority's agent-3, trusting ours": foreign,
        "plain UDP to the QUIC port": ZenohOptions(connect=["udp/" + lab["a"][4:]]),
        "QUIC datagrams without a certificate": ZenohOptions(connect=[quic], extra_json5={
            "transport/link/tls/root_ca_certificate": f'"{d / "ca.crt"}"'}),
        "another authority's agent-3 over QUIC datagrams, trusting ours": over_quic(foreign),
        # the control: the swarm's own agent-3 opens a session on the QUIC datagrams alone, so the refusals above
        # are the certificates' doing
        "our agent-3 over QUIC datagrams": over_quic(secured(ZenohOptions(connect=[lab["a"]]), d, "agent-3")),
    }
    with ThreadPoolExecutor(len(attempts)) as pool:  # each waits out its connect timeout: together
        results = dict(zip(attempts, pool.map(opened, attempts.values()), strict=True))
    assert [k for k, ok in results.items() if ok] == ["our agent-3 over QUIC datagrams"], results
    # so a passive reader without a certificate receives nothing, and no attack of issue 7 can even be sent


class Inbox:
    """Everything one session receives on a key expression, by key (data and liveliness)."""

    def __init__(self, session: zenoh.Session, key: str, liveliness: bool = False):
        self.got: list[tuple[str, bytes]] = []
        if liveliness:
            self.sub = session.liveliness().declare_subscriber(key, self._on, history=True)
        else:
            self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        self.got.append((str(s.key_expr), s.payload.to_bytes()))

    def seen(self) -> set[str]:
        return {k for k, _ in self.got}


def _wait(pred, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_each_attack_with_robot_3s_certificate_is_refused_at_the_first_router(lab):
    """Robot 3's identity on router A tries every attack of issue 7; robot 5, the world, the recorder and an agent
    listening on router B never see any of it, while what the identities may do crosses both routers."""
    d, sc = lab["keys"], lab["sc"]
    k = Keys(sc.name)
    sessions = []

    def session(ep, role):
        sessions.append(_session(ep, d, role))
        return sessions[-1]

    try:
        rec = session(lab["b"], "recorder")
        everything, tokens = Inbox(rec, k.all), Inbox(rec, f"{k.prefix}/alive/*", liveliness=True)
        a2 = session(lab["b"], "agent-2")  # robot 5's neighbour (and 3's), as its agent subscribes
        nb = {key: Inbox(a2, key) for key in (k.consensus(5), k.consensus(3), k.mission, k.clock, k.state(2))}
        world = session(lab["b"], "world")
        cmd5 = Inbox(world, k.cmd(5))
        a5 = session(lab["b"], "agent-5")
        a5.liveliness().declare_token(k.alive(5))
        state5 = Inbox(a5, k.state(5))
        attacker = session(lab["a"], "agent-3")
        passive = session(lab["a"], "agent-3")
        read = Inbox(passive, f"{k.prefix}/**")
        read_tokens = Inbox(passive, f"{k.prefix}/alive/*", liveliness=True)
        operator, recorder_a = session(lab["a"], "operator"), session(lab["a"], "recorder")
        bridge5, world_a = session(lab["a"], "bridge-5"), session(lab["a"], "world")
        assert _wait(lambda: k.alive(5) in tokens.seen())

        def allowed(tag: bytes) -> None:
            """What each identity may do, from both routers, until it has crossed: the routes are up."""
            sent = {(attacker, k.consensus(3)): nb[k.consensus(3)], (a5, k.consensus(5)): nb[k.consensus(5)],
                    (operator, k.mission): nb[k.mission], (world_a, k.clock): nb[k.clock],
                    (bridge5, k.state(5)): state5}
            deadline = time.monotonic() + 10
            while not all((key, tag) in box.got for (_, key), box in sent.items()) and time.monotonic() < deadline:
                for (sender, key), box in sent.items():
                    if (key, tag) not in box.got:
                        sender.put(key, tag)
                time.sleep(0.1)
            assert all((key, tag) in box.got for (_, key), box in sent.items()), tag

        allowed(b"before")
        forged = b"forged"
        attacks = {  # what robot 3's key tries, and the key it lands on
            "consensus as robot 5 (isolating)": k.consensus(5), "robot 5's command": k.cmd(5),
            "the world's clock": k.clock, "a mission": k.mission, "robot 2's state": k.state(2),
            "a router's beat (which could make a router start afresh)": BEAT_KEY,
        }
        for key in attacks.values():
            attacker.put(key, forged)
        attacker.liveliness().declare_token(k.alive(4))  # a robot that is not there
        listing = [r.ok for r in attacker.liveliness().get(f"{k.prefix}/alive/*", timeout=1.0) if r.ok]
        recorder_a.put(k.mission, forged)  # the recorder publishes nothing
        recorder_a.put(k.cmd(1), forged)
        bridge5.put(k.cmd(5), forged)  # a bridge reads its robot's commands
        world_a.put(k.state(5), forged)  # robot 5's state is its bridge's
        # sent after the forged ones on the same sessions: once these are across, so would they be
        allowed(b"after")
        time.sleep(0.2)
        assert not [g for g in everything.got if g[1] == forged], everything.got
        assert all(p != forged for box in [*nb.values(), cmd5, state5] for _, p in box.got)
        assert tokens.seen() == {k.alive(5)}, "the forged token reached the recorder"
        assert listing == [] and read.got == [] and read_tokens.got == [], "robot 3's key read the swarm"
    finally:
        for s in sessions:
            s.close()
    # refused by router A: router B, which trusts A fully, would have passed them on to its clients above
    log_a = lab["logs"]["a"].read_text().splitlines()

    def refused(who: str, what: str) -> bool:
        """Router A's log has refused ``what`` (e.g. "Put (ingress) on KEY") to identity ``who``."""
        return any(f"CertCommonName({who})+" in ln and ln.endswith(f"is unauthorized to {what}") for ln in log_a)

    for what, key in attacks.items():
        assert refused("agent-3", f"Put (ingress) on {key}"), what
    assert refused("agent-3", f"Declare Subscriber (ingress) on {k.prefix}/**")  # passive read
    assert refused("agent-3", f"Declare Liveliness Subscriber (ingress) on {k.prefix}/alive/*")
    assert refused("agent-3", f"Liveliness Query (ingress) on {k.prefix}/alive/*")  # listing
    assert refused("agent-3", f"Declare/Undeclare Liveliness Token (ingress) on {k.alive(4)}")
    assert refused("recorder", f"Put (ingress) on {k.mission}") and refused("recorder", f"Put (ingress) on {k.cmd(1)}")
    assert refused("bridge-5", f"Put (ingress) on {k.cmd(5)}") and refused("world", f"Put (ingress) on {k.state(5)}")
    # the routers' own beats cross between them, and neither started afresh
    for name in ("a", "b"):
        text = lab["logs"][name].read_text()
        assert "router: beats from router" in text and "starting afresh" not in text, name


# ----------------------------------------------------------------------------- a secured swarm, attacked
@pytest.fixture(scope="module")
def secured_run(keys):
    """The six-robot swarm with [security] keys, attacked as it runs by robot 3's key and the recorder's; the
    operator sends a new mission (from t = 11 s) on the way."""
    tmp = keys["tmp"]
    sc, path = small_scenario(tmp, "sec", duration_s=16.0, window_start_s=6.0, security={"keys": str(keys["dir"])})
    assert sc.security.keys == keys["dir"]
    k = Keys(sc.name)
    facts = {}

    def during(dep):
        assert dep.endpoint.startswith("tls/")
        with _session(dep.endpoint, keys["dir"], "agent-3") as attacker, \
                _session(dep.endpoint, keys["dir"], "agent-3") as passive, \
                _session(dep.endpoint, keys["dir"], "recorder") as rec:
            read = Inbox(passive, f"{k.prefix}/robot/1/**")
            wait_sim_time(dep, 0.5)
            forged_cons = protocol.encode("consensus", {"id": 5, "t": 3.0, "seq": 1, "k": 2**40, "gamma": [0.0] * 6,
                                                        "degree": 1, "edges": {}, "peers": {}})
            forged_clock = protocol.encode("clock", {"t": 1003.0, "seq": 10**9, "speed": 1.0})
            turn = {"kind": "line", "start": 4.0, "origin": [0.0, 0.0], "heading": 3.0, "speed": 0.4,
                    "s2": 0.7, "s1": 2.0}
            forged_mission = protocol.encode("mission", {"t": time.time(), "seq": 10**9, "trajectory": turn})
            forged_state = protocol.encode("state", {"id": 5, "t": 3.0, "seq": 10**9, "x": 20.0, "y": 0.0,
                                                     "heading": 0.0, "steering": 0.0})
            for _ in range(10):
                attacker.put(k.consensus(5), forged_cons)
                attacker.put(k.clock, forged_clock)
                attacker.put(k.mission, forged_mission)
                attacker.put(k.state(5), forged_state)
                rec.put(k.mission, forged_mission)
                time.sleep(0.05)
            # issue 33's, with robot 3's key: of them only robot 3's own telemetry passes the router
            token = attacker.liveliness().declare_token(f"{k.prefix}/alive/03")
            facts["issue_33"] = issue_33_attacks(attacker.put, k, [3], lambda: dep.progress.t)
            token.undeclare()
            facts["issue_33_end"] = dep.progress.t
            wait_sim_time(dep, 6.0)
            facts["passive_read"] = len(read.got)
        publish_mission(sc.name, NEW_MISSION, secured(ZenohOptions(connect=[dep.endpoint]), keys["dir"], "operator"))
        facts["mission_sent_at"] = dep.progress.t

    summary = run_deployment(sc, path, tmp / "run", figures=False, quiet=True, during=during)
    return {"sc": sc, "summary": summary, "facts": facts, "out": tmp / "run",
            "series": series_from_log(tmp / "run" / "swarm.mcap", sc)[0], "log": load_log(tmp / "run" / "swarm.mcap")}


def test_a_secured_swarm_tracks_and_nothing_forged_gets_in(secured_run):
    sc, s, log = secured_run["sc"], secured_run["series"], secured_run["log"]
    k = Keys(sc.name)
    assert secured_run["summary"]["secured"] and not secured_run["summary"]["failures"]
    # settled, before the new mission: the bounds test_processes.py holds the same swarm to when it is open
    # from 2 s after the attacks' end (robot 3's key may report what it likes as robot 3's estimate meanwhile)
    track, est = shape_errors_at(s, max(6.0, secured_run["facts"]["issue_33_end"] + 2.0), 10.5)
    print(f"MEASURED secured swarm: max centre tracking error {track[:2]}, estimate {est[:2]}")
    assert track[0] < 0.15 and track[1] < 0.15, f"centre tracking error {track[:2]}"
    assert est[0] < 0.25 and est[1] < 0.25, f"estimate centre error {est[:2]}"
    # nothing forged reached the recorder, which may read everything: not the mission, clock, state or consensus
    assert all(m["seq"] < 10**9 for key in (k.mission, k.clock, k.state(5)) for m in log.messages.get(key, []))
    assert all(m["k"] < 2**40 for m in log.messages[k.consensus(5)])
    assert len(log.messages[k.mission]) == 3  # the operator's three copies
    assert secured_run["facts"]["passive_read"] == 0
    # nor robot 5's neighbours: its forged consensus would have been counted as an implausible tick, a forged
    # sender as an id mismatch, a replay as not newer (a loaded machine's backlog may show as a flood: not forged)
    for j in sc.neighbours(5):
        last = (secured_run["out"] / "logs" / f"agent{j}.log").read_text().splitlines()[-1]
        dropped = last.split("dropped ", 1)[1].split("}", 1)[0]
        assert not any(r in dropped for r in ("implausible", "id_mismatch", "not_newer")), last


def test_issue_33s_attacks_with_robot_3s_key_leave_the_pace_and_the_summary_alone(secured_run):
    """Robot 3's key may publish robot 3's telemetry, and nothing else of the attacks: 1200 of it claiming every tick
    skipped do not pace the clock (one robot's report alone), its telemetry for past ticks is not in the series,
    and the swarm tracks at baseline from 2 s after the attacks' end."""
    sc, log, f = secured_run["sc"], secured_run["log"], secured_run["facts"]
    assert f["issue_33"]["telemetry_skips"] == 1200 and f["issue_33_end"] + 2.0 < 10.0, f
    track, est = shape_errors_at(secured_run["series"], f["issue_33_end"] + 2.0, 10.5)
    assert track[0] < 0.15 and track[1] < 0.15 and est[0] < 0.25 and est[1] < 0.25, (track, est)
    paced = [m["detail"] for m in log.messages[Keys(sc.name).events] if m["kind"] == "pace"]
    assert all(p["skipped_share"] < 0.99 for p in paced), paced
    assert np.nanmax(np.abs(secured_run["series"].gamma)) < 50.0
    ignored = secured_run["summary"]["ignored"]
    assert ignored.get("telemetry.not_newer", 0) + ignored.get("telemetry.ahead_of_time", 0) >= 3, ignored


def test_the_operator_changes_a_secured_swarms_mission(secured_run):
    sc, log = secured_run["sc"], secured_run["log"]
    assert secured_run["facts"]["mission_sent_at"] < NEW_MISSION["start"]
    new, old = trajectory_from_dict(NEW_MISSION), sc.trajectory
    for rid in sc.ids:
        for m in log.messages[Keys(sc.name).telemetry(rid)]:
            if m["stats"].get("skipped", 0) >= 10**6 or m["gamma"][0] == 99.0:  # robot 3's key's, issue 33
                continue
            t = m["mission_t"]
            want = (new if t >= NEW_MISSION["start"] - 1e-9 else old).evaluate(max(t, 0.0))[0]
            np.testing.assert_allclose(m["zeta"], want, atol=1e-9, err_msg=f"robot {rid} at t = {t}")


# ----------------------------------------------------------------------------- the quick start, secured by default
def test_swarm_run_is_secured_by_default_and_a_client_without_a_certificate_cannot_join(tmp_path):
    """`swarm run` without keys makes an authority of its own for the run (OUT/keys): its router listens on TLS only,
    a plain zenoh client, or one without a certificate, cannot open a session; one with the run's recorder
    certificate can (the control)."""
    _, path = small_scenario(tmp_path, "quick", duration_s=6.0, window_start_s=2.0)
    port, out = free_port(), tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "run", path, "--out", str(out), "--port",
                             str(port), "--no-figures"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert wait_for_line(out / "logs" / "router.log", "router: listening", 60, proc)
        ca = {"transport/link/tls/root_ca_certificate": json.dumps(str(out / "keys" / "ca.crt"))}
        attempts = {
            "plain TCP": ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"]),
            "TLS without a certificate": ZenohOptions(connect=[f"tls/127.0.0.1:{port}"], extra_json5=dict(ca)),
            "the run's recorder": secured(ZenohOptions(connect=[f"tls/127.0.0.1:{port}"]), out / "keys", "recorder"),
        }

        with ThreadPoolExecutor(len(attempts)) as pool:
            results = dict(zip(attempts, pool.map(opened, attempts.values()), strict=True))
        said, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert [k for k, ok in results.items() if ok] == ["the run's recorder"], results
    assert proc.returncode == 0, said[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["secured"] is True and summary["failures"] == []
    assert "OPEN" not in said and _mode(out / "keys") == 0o700
