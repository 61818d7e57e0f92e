"""[hosts.NAME] in the scenario, swarm deploy's units, swarm run --host's command line, the clock offset meter."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from swarmshape.agent.clock_offset import BUCKET_S, WINDOW_S, OffsetMeter
from swarmshape.deploy.launch.run import Deployment
from swarmshape.deploy.launch.systemd import exec_start, write_deployment
from swarmshape.deploy.netlab.run import _check, run_netlab
from swarmshape.hosts import host_sysctls, router_endpoints, sysctls_unlike
from swarmshape.scenario import ScenarioError, dump_toml, from_dict, load

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "scenarios" / "paper-3hosts.toml"


def table() -> dict:
    return tomllib.loads(SHIPPED.read_text())


def with_hosts(hosts: dict, faults: list | None = None) -> dict:
    d = table()
    d["hosts"] = hosts
    if faults is not None:
        d["faults"] = faults
    return d


def test_shipped_scenario_splits_the_paper_graph_with_edges_between_every_pair_of_hosts():
    sc = load(SHIPPED)
    on = {r: h.name for h in sc.hosts for r in h.robots}
    assert sorted(on) == sc.ids and [len(h.robots) for h in sc.hosts] == [3, 3, 3]
    pairs = {tuple(sorted((on[i], on[j]))) for i, j in sc.edges if on[i] != on[j]}
    assert pairs == {("a", "b"), ("a", "c"), ("b", "c")}
    for h in sc.hosts:  # without any one host the other two still form one connected swarm
        rest = [r for r in sc.ids if r not in h.robots]
        edges = [[i, j] for i, j in sc.edges if i in rest and j in rest]
        from_dict({**table(), "robots": [r for r in table()["robots"] if r["id"] in rest], "graph": {"edges": edges},
                   "hosts": {}})
    # each host dials the hosts listed before it: every pair linked, from one end only (hosts.py says why)
    assert router_endpoints(sc.hosts, "b") == ("tcp/10.0.0.2:7447", ["tcp/10.0.0.1:7447"])
    assert {h.name: h.connect for h in sc.hosts} == {"a": (), "b": ("a",), "c": ("a", "b")}
    assert [h.name for h in sc.hosts if h.world] == ["a"] and [h.name for h in sc.hosts if h.recorder] == ["a"]


@pytest.mark.parametrize("hosts, faults, message", [
    ({"a": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3, 4, 5, 6, 7, 8, 9], "world": True},
      "b": {"listen": "tcp/10.0.0.2:7447", "robots": [9]}}, None, "hosts.b.robots: robot 9 is also on host 'a'"),
    ({"a": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3, 4, 5, 6, 7, 8], "world": True}}, None,
     "robot(s) [9] are on no host"),
    ({"a": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3, 4], "world": True},
      "b": {"listen": "tcp/10.0.0.2:7447", "robots": [5, 6, 7, 8, 9], "world": True}}, None,
     "exactly one host runs the world"),
    ({"a": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3, 4], "world": True, "connect": ["z"]},
      "b": {"listen": "tcp/10.0.0.2:7447", "robots": [5, 6, 7, 8, 9]}}, None, "hosts.a.connect: unknown host 'z'"),
    ({"a": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3, 4, 5, 6, 7, 8, 9], "world": True, "gpu": 1}}, None,
     "hosts.a: unknown key(s) ['gpu']"),
    ({"a": {"listen": "10.0.0.1", "robots": [1, 2, 3, 4, 5, 6, 7, 8, 9], "world": True}}, None,
     "hosts.a.listen: '10.0.0.1' must be a zenoh TCP endpoint"),
    ({"a": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3, 4, 5, 6, 7, 8, 42], "world": True}}, None,
     "hosts.a.robots: robot 42 is not in [[robots]]"),
    ({"a": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3, 4], "world": True, "recorder": True},
      "b": {"listen": "tcp/10.0.0.1:7447", "robots": [5, 6, 7, 8, 9], "recorder": True}}, None,
     "at most one host runs the recorder"),
    ({"a": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3, 4], "world": True, "connect": []},
      "b": {"listen": "tcp/10.0.0.2:7447", "robots": [5, 6, 7, 8, 9], "connect": []}}, None,
     "no link between hosts 'a' and 'b'"),
    ({"a": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3], "world": True},
      "b": {"listen": "tcp/10.0.0.2:7447", "robots": [4, 5, 6]},
      "c": {"listen": "tcp/10.0.0.3:7447", "robots": [7, 8, 9], "connect": ["b"]}}, None,
     "no link between hosts 'a' and 'c' (and 0 more pair(s))"),
    ({"a": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3, 4], "world": True, "connect": ["b"]},
      "b": {"listen": "tcp/10.0.0.2:7447", "robots": [5, 6, 7, 8, 9], "connect": ["a"]}}, None,
     "hosts.a.connect and hosts.b.connect name each other"),
    ({"A": {"listen": "tcp/10.0.0.1:7447", "robots": [1, 2, 3, 4, 5, 6, 7, 8, 9], "world": True}}, None,
     "hosts.A: a host name is a lower-case letter"),
    (None, [{"kind": "kill_host", "at": 5.0, "host": "d"}], "faults[0].host: expected one of the hosts"),
    (None, [{"kind": "partition", "at": 5.0, "hosts": ["a", "b", "c"]}], "faults[0].hosts: a partition cuts some"),
    (None, [{"kind": "net_loss", "at": 5.0, "loss": 1.5}], "faults[0].loss: expected a number in [0, 1]"),
    (None, [{"kind": "net_delay", "at": 5.0, "delay_s": 0.01, "jitter_s": 0.02}], "faults[0].jitter_s: must be <="),
    (None, [{"kind": "net_loss", "at": 5.0, "loss": 0.1, "host": "a", "link": ["a", "b"]}], "give host or link"),
    ({}, [{"kind": "kill_host", "at": 5.0, "host": "a"}], "network faults need [hosts.NAME] tables"),
])
def test_bad_hosts_and_network_faults_name_the_key(hosts, faults, message):
    d = table() if hosts is None else with_hosts(hosts)
    if faults is not None:
        d["faults"] = faults
    with pytest.raises(ScenarioError) as exc:
        from_dict(d)
    assert message in str(exc.value)


def test_the_hosts_tcp_backoff_cap_is_a_network_key_in_the_kernels_range():
    assert from_dict(table()).network.tcp_rto_max_ms == 1000
    assert from_dict({**table(), "network": {"tcp_rto_max_ms": 120000}}).network.tcp_rto_max_ms == 120000
    for bad, message in ((999, "must be >= 1000"), (120001, "must be <= 120000"), ("1s", "expected an integer")):
        with pytest.raises(ScenarioError, match=f"network.tcp_rto_max_ms: {message}"):
            from_dict({**table(), "network": {"tcp_rto_max_ms": bad}})


def test_the_routers_lease_is_its_own_network_key_and_reaches_the_routers_command_line(tmp_path):
    """How long the routers' peers wait on a silent link from them is set apart from the agents' lease."""
    sc = from_dict(table())
    assert (sc.network.router_lease_ms, sc.network.lease_ms) == (1000, 1000)
    for bad, message in ((99, "must be >= 100"), (600001, "must be <= 600000"), (2.5, "expected an integer")):
        with pytest.raises(ScenarioError, match=f"network.router_lease_ms: {message}"):
            from_dict({**table(), "network": {"router_lease_ms": bad}})
    sc = from_dict({**table(), "network": {"router_lease_ms": 4000}})
    argv = Deployment(sc, None, tmp_path)._router_argv()
    assert argv[argv.index("--lease-ms") + 1] == "4000"


def test_a_host_says_which_kernel_settings_it_lacks(tmp_path):
    (tmp_path / "net" / "ipv4").mkdir(parents=True)
    want = host_sysctls(1000)
    assert sysctls_unlike(want, str(tmp_path)) == ["net.ipv4.tcp_rto_max_ms is not on this kernel (Linux 6.15+)"]
    (tmp_path / "net" / "ipv4" / "tcp_rto_max_ms").write_text("120000\n")
    assert sysctls_unlike(want, str(tmp_path)) == ["net.ipv4.tcp_rto_max_ms is 120000, not 1000"]
    (tmp_path / "net" / "ipv4" / "tcp_rto_max_ms").write_text("1000\n")
    assert sysctls_unlike(want, str(tmp_path)) == []


def test_network_faults_are_kept_apart_from_the_worlds_robot_faults():
    sc = from_dict({**table(), "faults": [{"kind": "restart_router", "at": 9.0, "host": "b"},
                                          {"kind": "disable", "at": 4.0, "robot": 2},
                                          {"kind": "net_loss", "at": 3.0, "loss": 0.1, "link": ["a", "c"]},
                                          {"kind": "partition", "at": 6.0, "hosts": ["b"]},
                                          {"kind": "heal", "at": 7.0}]})
    assert [f.kind for f in sc.faults] == ["disable"]
    assert [(f.kind, f.at) for f in sc.net_faults] == [("net_loss", 3.0), ("partition", 6.0), ("heal", 7.0),
                                                       ("restart_router", 9.0)]
    assert sc.net_faults[0].link == ("a", "c") and sc.net_faults[1].hosts == ("b",)
    with pytest.raises(ValueError, match="kill_host of host 'a', which runs the world"):
        _check(from_dict({**table(), "faults": [{"kind": "kill_host", "at": 1.0, "host": "a"}]}))


def _deploy(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarmshape.cli", "deploy", *args], capture_output=True, text=True,
                          timeout=60)


def test_deploy_writes_one_unit_per_host_that_runs_its_share(tmp_path):
    out = tmp_path / "deploy"
    r = _deploy(str(SHIPPED), "--out", str(out), "--dir", "/srv/swarm/paper3", "--swarm", "/usr/local/bin/swarm",
                "--open")
    assert r.returncode == 0, r.stderr
    assert "the deployment is OPEN" in r.stderr
    for h in "abc":
        unit = out / h / f"swarmshape-paper3hosts-{h}.service"
        assert (out / h / "scenario.toml").read_text() == SHIPPED.read_text()
        assert not (out / h / "keys").exists()
        assert exec_start(unit) == ["/usr/local/bin/swarm", "run", "/srv/swarm/paper3/scenario.toml", "--host", h,
                                    "--out", "/srv/swarm/paper3/run"]
        text = unit.read_text()
        assert "WorkingDirectory=/srv/swarm/paper3" in text and "KillMode=mixed" in text
        assert "Restart=on-failure" in text and "WantedBy=multi-user.target" in text
        conf = (out / h / "90-swarmshape-paper3hosts.conf").read_text()  # the hosts' kernel settings
        assert "\nnet.ipv4.tcp_rto_max_ms = 1000\n" in conf
    readme = (out / "README.md").read_text()
    assert "sudo cp /srv/swarm/paper3/90-swarmshape-paper3hosts.conf /etc/sysctl.d/ && sudo sysctl --system" in readme
    assert "| a | tcp/10.0.0.1:7447 | agents 1, 2, 4, world, recorder |" in readme
    assert "| c | tcp/10.0.0.3:7447 | agents 7, 8, 9 |" in readme
    assert "This deployment is open" in readme
    assert "and the UDP port of the same number" in readme and "as UDP datagrams" in readme  # link tcp+udp
    # a path systemd would split, and a scenario without hosts, are errors that say so
    bad = _deploy(str(SHIPPED), "--out", str(out), "--dir", "/srv/my swarm")
    assert bad.returncode == 1 and "no spaces" in bad.stderr
    none = _deploy("paper", "--out", str(out))
    assert none.returncode == 1 and "no [hosts.NAME] tables" in none.stderr


def test_deploy_is_secured_by_default_and_each_host_carries_only_its_credentials(tmp_path):
    """No [security] keys, no --open: a new authority in OUT/authority, every identity issued, and each host's
    folder has the authority's certificate and its own identities, never the authority's key."""
    import stat

    from swarmshape.deploy.launch.systemd import host_credentials
    from swarmshape.security import Credentials

    out = tmp_path / "deploy"
    r = _deploy(str(SHIPPED), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "made the swarm's certificate authority" in r.stderr and (out / "authority" / "ca.key").is_file()
    for h in "abc":
        d = out / h
        sc = load(d / "scenario.toml")
        assert sc.security.keys == d / "keys" and sc.hosts == load(SHIPPED).hosts
        host = next(x for x in sc.hosts if x.name == h)
        want = {"ca.crt", *(f"{role}.{ext}" for role in host_credentials(sc, host) for ext in ("crt", "key"))}
        assert {p.name for p in (d / "keys").iterdir()} == want  # no ca.key, nobody else's
        assert stat.S_IMODE((d / "keys").stat().st_mode) == 0o700
        assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in (d / "keys").glob("*.key"))
        for role in host_credentials(sc, host):
            Credentials(d / "keys", role).check()
        assert ("operator.key" in want) == host.recorder
    assert "agent-7.key" in {p.name for p in (out / "c" / "keys").iterdir()}
    assert "agent-7.key" not in {p.name for p in (out / "a" / "keys").iterdir()}
    readme = (out / "README.md").read_text()
    assert "never the authority's key" in readme and "as QUIC datagrams" in readme
    # a second deploy reuses the authority and issues nothing new
    again = _deploy(str(SHIPPED), "--out", str(out))
    assert again.returncode == 0 and "issued" not in again.stderr and "made the" not in again.stderr, again.stderr
    # the scenario's own keys without the authority's key and an identity missing: an error naming the command
    keys = tmp_path / "keys"
    shutil.copytree(out / "authority", keys)
    (keys / "ca.key").unlink()
    (keys / "agent-9.crt").unlink()
    sc_path = tmp_path / "mine.toml"
    sc_path.write_text(dump_toml({**table(), "security": {"keys": "keys"}}))
    missing = _deploy(str(sc_path), "--out", str(tmp_path / "d2"))
    assert missing.returncode == 1 and "agent-9: missing (swarm keys issue" in missing.stderr, missing.stderr


def test_systemd_accepts_the_generated_units(tmp_path):
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed (package systemd)")
    swarm = Path(sys.executable).with_name("swarm")
    units = write_deployment(load(SHIPPED), SHIPPED, tmp_path, str(tmp_path), [str(swarm)])
    r = subprocess.run(["systemd-analyze", "verify", *map(str, units)], capture_output=True, text=True, timeout=60)
    if "Failed to" in r.stderr and "bus" in r.stderr.lower():
        pytest.skip(f"systemd-analyze cannot run here: {r.stderr.strip()[:200]}")
    assert r.returncode == 0 and "swarmshape" not in r.stderr, r.stderr


def test_run_host_refuses_what_it_cannot_do(tmp_path):
    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "swarmshape.cli", "run", *args, "--out", str(tmp_path)],
                              capture_output=True, text=True, timeout=60)

    r = run(str(SHIPPED), "--host", "d")
    assert r.returncode == 1 and "no host 'd' in the scenario; hosts are ['a', 'b', 'c']" in r.stderr
    r = run("paper", "--host", "a")
    assert r.returncode == 1 and "the scenario has no [hosts.NAME] tables" in r.stderr
    r = run(str(SHIPPED), "--host", "a", "--port", "7000")
    assert r.returncode == 1 and "--port is for a single-host run" in r.stderr


def test_netlab_without_root_says_it_needs_root(tmp_path, monkeypatch):
    from swarmshape.deploy.netlab import namespaces

    monkeypatch.setattr(namespaces, "_unavailable", ["network namespace tests need root (ip netns, veth, nftables)"])
    with pytest.raises(PermissionError, match="swarm netlab builds network namespaces: .*need root"):
        run_netlab(str(SHIPPED), tmp_path)
    p = tmp_path / "nohosts.toml"
    p.write_text(dump_toml({k: v for k, v in table().items() if k != "hosts"}))
    with pytest.raises(ValueError, match="needs a scenario with"):
        run_netlab(str(p), tmp_path)


def test_offset_meter_keeps_the_minimum_age_over_its_window_and_warns_once():
    m = OffsetMeter(dt=0.02)
    # robot 4's clock is 30 ms behind ours, the path 2-8 ms; robot 5 shares our clock
    for n in range(200):
        t = n * 0.05
        m.offer(4, t - 0.030, t + 0.002 + 0.006 * ((n * 7) % 11) / 10)
        m.offer(5, t, t + 0.002 + 0.006 * ((n * 3) % 7) / 6)
        if t < WINDOW_S - BUCKET_S:  # reported from the start, but not warned of before the window is full
            assert m.warnings() == [] and "4" in m.offsets_ms()
    off = m.offsets_ms()
    assert math.isclose(off["4"], 32.0, abs_tol=0.01) and math.isclose(off["5"], 2.0, abs_tol=0.01)
    w = m.warnings()
    assert len(w) == 1 and "robot 4 arrive +32.0 ms" in w[0] and "half a tick (10 ms)" in w[0] and m.warnings() == []
    # the window forgets: once the clocks agree, 10 s later the minimum is the path's again
    for n in range(200, 500):
        t = n * 0.05
        m.offer(4, t, t + 0.003)
    assert math.isclose(m.offsets_ms()["4"], 3.0, abs_tol=0.01)
    assert [m.due(7) for _ in range(21)].count(True) == 3  # one arrival in ten is timed
    # a loaded start: robot 6's first 3 s arrive 60 ms late, then its true offset (its clock 40 ms ahead) shows;
    # the one warning, once the window is full, names the offset, not the start's lateness
    m, lines = OffsetMeter(dt=0.02), []
    for n in range(300):
        t = n * 0.05
        m.offer(6, t + 0.040, t + (0.100 if t < 3.0 else 0.001))
        lines += m.warnings()
    assert len(lines) == 1 and "robot 6 arrive -39.0 ms" in lines[0], lines


def test_agents_on_skewed_wall_clocks_measure_the_offset_report_it_and_warn(tmp_path):
    """Two agents on the wall clock, robot 2's epoch 40 ms earlier (its host's clock 40 ms fast): each reports
    the minimum age of the other's messages in telemetry, and half their difference is the skew."""
    import time

    from swarmshape import protocol
    from swarmshape.deploy.launch.run import free_port, wait_for_line, wait_for_port
    from swarmshape.protocol import Keys
    from swarmshape.transport import ZenohOptions

    d = {"name": "skew", "duration_s": 40.0, "metrics": {"window_start_s": 5.0},
         "rates": {"control_hz": 50.0, "warmup_s": 1.0},
         "trajectory": {"kind": "hold", "shape": [1.0, 0.0, 0.0, 0.5, 0.5]}, "graph": {"edges": [[1, 2]]},
         "robots": [{"id": 1, "state": [0.0, 0.0, 0.0, 0.0]}, {"id": 2, "state": [2.0, 0.0, 0.0, 0.0]}]}
    from_dict(d)
    path = tmp_path / "skew.toml"
    path.write_text(dump_toml(d))
    ep = f"tcp/127.0.0.1:{free_port()}"
    cli = [sys.executable, "-m", "swarmshape.cli"]
    procs, logs = [], {}

    def spawn(name: str, *args: str) -> subprocess.Popen:
        logs[name] = tmp_path / f"{name}.log"
        p = subprocess.Popen([*cli, *args], stdout=open(logs[name], "w"), stderr=subprocess.STDOUT)  # noqa: SIM115
        procs.append(p)
        return p

    epoch = time.time() + 3.0
    latest: dict[int, dict] = {}
    try:
        spawn("router", "router", "--listen", ep)
        assert wait_for_port(ep, 30)
        a1 = spawn("agent1", "agent", str(path), "--id", "1", "--connect", ep, "--clock", "wall", "--epoch", f"{epoch}")
        spawn("agent2", "agent", str(path), "--id", "2", "--connect", ep, "--clock", "wall", "--epoch",
              f"{epoch - 0.040}")
        spawn("world", "world", str(path), "--connect", ep, "--wait-agents", "60")
        keys = Keys("skew")
        with ZenohOptions(mode="client", connect=[ep]).open() as s:
            def on_tel(sample) -> None:
                rid = keys.robot_id(str(sample.key_expr))
                latest[rid] = protocol.decode("telemetry", sample.payload.to_bytes(), sender=rid)["stats"]
            sub = s.declare_subscriber(f"{keys.prefix}/robot/*/telemetry", on_tel)
            deadline = time.monotonic() + 90
            def both() -> bool:
                return "2" in latest.get(1, {}).get("clock_offset_ms", {}) and \
                    "1" in latest.get(2, {}).get("clock_offset_ms", {})

            while time.monotonic() < deadline and all(p.poll() is None for p in procs) and not both():
                time.sleep(0.1)
            time.sleep(3.0)  # a few more timed arrivals into the window
            got = {r: dict(latest[r]["clock_offset_ms"]) for r in (1, 2)}
            sub.undeclare()
        assert wait_for_line(logs["agent1"], "more than half a tick", 20, a1)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
    print(f"\nMEASURED clock offsets (ms, robot -> neighbour): {got}")
    o12, o21 = got[1]["2"], got[2]["1"]  # agent 1's view of 2 (2 is ahead: negative), and 2's of 1
    # each is the skew plus the fastest loopback path (well under a millisecond) and the sender's tick
    # lateness (its minimum over 10 s: about a millisecond); a loaded machine adds a few ms at most
    assert -40.0 <= o12 < -30.0 and 40.0 <= o21 < 50.0, got
    assert abs((o21 - o12) / 2 - 40.0) < 3.0, got
    text = logs["agent1"].read_text()
    assert text.count("more than half a tick") == 1 and "robot 2 arrive -" in text, text[-2000:]
