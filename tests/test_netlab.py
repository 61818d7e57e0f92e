"""swarm netlab on the shipped three-host scenario: one swarm across namespaces, and faults below zenoh.

Two runs of scenarios/paper-3hosts.toml (hosts a, b, c of three robots each; a also runs the world and
the recorder; each agent simulates its own vehicle on its host), each with a fault schedule, at speed 1:

- *loss*: lossless until 12 s, 10 % loss on every link from 12 s, 30 % from 18 s, clean at 24 s; 30 s.
- *hosts*: host c killed (SIGKILL of every process) at 10 s,
  started again at 16 s, host b partitioned from the rest at 34 s and healed at 39 s, host b's router
  killed at 50 s (its supervisor starts it again); 63 s. The heal has 11 s before the next fault, so the 10 s
  its test allows can be measured.

Both runs are secured, as swarm netlab and swarm deploy are by default: an authority of the lab's, each
host's credentials in its folder, every router on TLS with the swarm's permissions. The routers link as the
shipped scenario says, ``tcp+udp``: TLS, and QUIC datagrams for the best-effort samples, each router dialled
once for both (docs/operations.md, *Router links*).

Every host's share is started by the command of its unit from swarm deploy, in its namespace. The
tests read faults.csv (deploy/netlab/faults.py says how each column is measured) and the recorder's series.
The bounds are stated per test; the times are those of a loaded 2-core machine, where starting a
host's Python processes alone takes several seconds.

Wall time: the two runs' 90 s of mission plus start, stop and analysis, and the Ctrl-C / SIGKILL test:
about 4 minutes on a loaded 2-core machine.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from swarmshape import pace
from swarmshape.deploy.netlab import namespaces
from swarmshape.deploy.netlab.faults import TOL_M
from swarmshape.deploy.netlab.run import WORKDIR, run_netlab
from swarmshape.deploy.recording.mcap_log import read_messages
from swarmshape.metrics import Series, invariant_per_tick
from swarmshape.scenario import dump_toml
from swarmshape.world.process import PACE_WINDOW_TICKS

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "scenarios" / "paper-3hosts.toml"

pytestmark = [pytest.mark.netns, pytest.mark.slow]


def require() -> None:
    reason = namespaces.unavailable_reason()
    if reason is not None:
        pytest.skip(reason)


def scenario(tmp: Path, name: str, duration: float, faults: list[dict]) -> Path:
    d = tomllib.loads(SHIPPED.read_text())
    d.update(duration_s=duration, faults=faults)
    d["metrics"] = {"window_start_s": 6.0}
    p = tmp / f"{name}.toml"
    p.write_text(dump_toml(d))
    return p


def rows(out: Path) -> list[dict]:
    with open(out / "faults.csv") as f:
        return list(csv.DictReader(f))


def num(row: dict, key: str) -> float | None:
    return float(row[key]) if row[key] != "" else None


def centre_error(s: Series) -> np.ndarray:
    a = s.true_shape()
    return np.hypot(a[:, 0] - s.zeta[:, 0], a[:, 1] - s.zeta[:, 1])


def window(s: Series, v: np.ndarray, t0: float, t1: float) -> np.ndarray:
    m = (s.t >= t0) & (s.t < t1) & np.isfinite(v if v.ndim == 1 else v.max(axis=1))
    return v[m]


def all_alive_at_the_end(s: Series) -> bool:
    """Every robot reported in the last 5 s (the last tick alone may miss one whose sample came late)."""
    return bool(s.alive[s.t >= s.t[-1] - 5.0].any(axis=0).all())


def _say(what: str, **numbers) -> None:
    print(f"\nMEASURED {what}: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
                                          for k, v in numbers.items()))


@pytest.fixture(scope="module")
def network_run(tmp_path_factory):
    require()
    tmp = tmp_path_factory.mktemp("netlab")
    path = scenario(tmp, "network", 30.0, [
        {"kind": "net_loss", "at": 12.0, "loss": 0.1}, {"kind": "net_loss", "at": 18.0, "loss": 0.3},
        {"kind": "net_loss", "at": 24.0, "loss": 0.0}])
    out = tmp / "network"
    res = run_netlab(str(path), out, quiet=True)
    return res, out


@pytest.fixture(scope="module")
def hosts_run(tmp_path_factory):
    require()
    tmp = tmp_path_factory.mktemp("netlab")
    path = scenario(tmp, "hosts", 63.0, [
        {"kind": "kill_host", "at": 10.0, "host": "c"}, {"kind": "restart_host", "at": 16.0, "host": "c"},
        {"kind": "partition", "at": 34.0, "hosts": ["b"]}, {"kind": "heal", "at": 39.0},
        {"kind": "restart_router", "at": 50.0, "host": "b"}])
    out = tmp / "hosts"
    res = run_netlab(str(path), out, quiet=True)
    return res, out


def test_the_units_commands_make_one_secured_swarm_across_three_namespaces(network_run):
    res, out = network_run
    assert res["exit_codes"] == {"host_a": 0, "host_b": 0, "host_c": 0}, res["exit_codes"]
    for h in "abc":  # what ran in each namespace is the ExecStart of that host's unit, in the host's folder
        unit = (out / "deploy" / h / f"swarmshape-paper3hosts-{h}.service").read_text()
        line = next(ln for ln in unit.splitlines() if ln.startswith("ExecStart="))[len("ExecStart="):]
        assert res["commands"][h] == line.replace(WORKDIR, str(out / "deploy" / h)).split()
        assert f"--host {h} " in line
    s = Series.load_npz(out / "series.npz")
    assert res["summary"]["secured"] and not (out / "deploy" / "a" / "keys" / "ca.key").exists()
    assert res["summary"]["never_moved"] == [] and all_alive_at_the_end(s)
    # before any fault the nine robots, on three hosts, are one swarm: over the last 2 s before it the centre is
    # within the tolerance of faults.csv (0.3 m; 2-10 cm measured; on an overloaded machine the swarm took until
    # 8-10 s to get there)
    err = window(s, centre_error(s), 10.0, 12.0)
    assert len(err) > 50 and err.max() < TOL_M, err.max()
    assert not [ns for ns in namespaces.list_namespaces() if ns.startswith(namespaces.PREFIX + f"-{os.getpid()}-")]


def test_loss_on_every_link_keeps_one_swarm_and_the_invariant_bounded(network_run):
    res, out = network_run
    s = Series.load_npz(out / "series.npz")
    err, inv = centre_error(s), invariant_per_tick(s)
    clean, l10, l30 = (window(s, err, *w) for w in ((8.0, 12.0), (13.0, 18.0), (19.0, 24.0)))
    inv_clean, inv10, inv30, inv_after = (window(s, inv, *w) for w in ((8.0, 12.0), (13.0, 18.0), (19.0, 24.0),
                                                                       (26.0, 30.0)))
    rms = [float(np.sqrt(np.mean(e**2))) for e in (clean, l10, l30)]
    r = {row["value"]: row for row in rows(out) if row["kind"] == "net_loss"}
    clean_end = r["0.0"]
    _say("netlab loss", whole_after_loss_s=clean_end["whole_s"] or "never",
         rms_clean_m=rms[0], rms_10pct_m=rms[1], rms_30pct_m=rms[2],
         ratio_10=rms[1] / rms[0], ratio_30=rms[2] / rms[0],
         inv_ticks=(len(inv_clean), len(inv10), len(inv30), len(inv_after)),
         **{f"inv_{w}_{what}": float(f(v.max(axis=1))) if len(v) else float("nan")
            for w, v in (("clean", inv_clean), ("10", inv10), ("30", inv30), ("after", inv_after))
            for what, f in (("median", np.median), ("max", np.max))},
         dropped_10=r["0.1"]["packets_dropped"], dropped_30=r["0.3"]["packets_dropped"])
    # the rules dropped about what they should: each direction of each pair crosses one 10 % / 30 % rule
    assert int(r["0.1"]["packets_dropped"]) > 100 and int(r["0.3"]["packets_dropped"]) > 3 * 100
    # the swarm tracks: its centre stays within the formation, its RMS error at 10 % and 30 % below the desired
    # formation's half-length sqrt(s1) (3.7 m). Measured with the routers as zenoh peers on a loaded machine:
    # 0.07-0.50 m at 10 % and 0.14-2.4 m at 30 % in twelve runs (above 2 m only at loads that slowed the world to
    # x0.33-0.5); 7.8 m as zenoh routers, where a host's routes were lost at the start.
    # The ratio to the lossless window is reported, not asserted: that window is a few centimetres, so the ratio
    # swings with it (docs/operations.md, *Peers, not zenoh routers*)
    half_length = float(np.sqrt(np.median(window(s, s.zeta[:, 4], 19.0, 24.0))))
    assert max(rms[1:]) < half_length, (rms, half_length)
    # and it is one swarm again soon after the loss ends: a pair of routers left deaf by the loss is found by its
    # probes and started afresh within about 2 s of its end (docs/operations.md, *The routers' beats*)
    assert num(clean_end, "whole_s") is not None and num(clean_end, "whole_s") < 5.0, clean_end
    # the invariant (the mean of gamma minus that of z, per tick its worst channel) does not drift. Loss leaves
    # a residue of a tick or two on an edge (core/edges.py), which goes once the edge's two ends agree again. So
    # at 10 % most ticks hold it to a few hundredths (median under 0.05: at most 0.003 in nine runs), and once the
    # loss is over it is back there (26-30 s, median under 0.05: at most 0.004). At 30 % an edge's two ends
    # disagree for a second at times on whether it is up, and the invariant is off by up to 0.66 meanwhile; it
    # can be judged only on the ticks where every robot's telemetry reached the recorder, 4-129 of the 250 in
    # those runs, which fell into such a second in three of them (median 0.16-0.45 over 7-30 ticks). The 30 %
    # window is reported, not judged
    for v in (inv10, inv_after):
        assert len(v) > 0, "no tick on which every robot reported"  # 63-211 of 200-250 in those runs
        per_tick = v.max(axis=1)
        assert float(np.median(per_tick)) < 0.05, per_tick


def test_partition_of_one_host_is_noticed_and_healed(hosts_run):
    res, out = hosts_run
    part = next(r for r in rows(out) if r["kind"] == "partition")
    heal = next(r for r in rows(out) if r["kind"] == "heal")
    # the rest drop b's robots once their messages stop: the neighbour timeout (0.5 s of mission time) plus a
    # tick or two; measured 0.5-2.3 s with agents skipping ticks on an overloaded machine: 3 s allowed
    assert num(part, "detect_s") is not None and num(part, "detect_s") < 3.0, part
    assert int(part["packets_dropped"]) > 0
    # after the heal the routers link again (each link dialled from one end, retried every second at most) and
    # every robot hears all its neighbours: whole within 10 s (1.0-4.5 s in five runs of six with the routers as
    # peers). Where a link comes back with zenoh's mapping of its keys off (the fifth), the hosts' route watch
    # restarts their routers 3-4 s after the heal: whole 7.2 s after it, by the observers. The centre's
    # re-convergence is reported: b's robots stood still while cut off from the world and the others drove on,
    # so the swarm gathers again at its gains
    assert num(heal, "detect_s") is not None and num(heal, "whole_s") is not None, heal
    assert num(heal, "whole_s") < 10.0, heal
    _say("netlab partition", detect_s=part["detect_s"], rejoin_s=heal["detect_s"], whole_s=heal["whole_s"],
         reconverge_s=heal["reconverge_s"], worst_m=part["worst_error_m"], worst_after_heal_m=heal["worst_error_m"])


def test_kill_and_restart_host(hosts_run):
    res, out = hosts_run
    by = {r["kind"]: r for r in rows(out)}
    kill, back = by["kill_host"], by["restart_host"]
    # a SIGKILLed host's TCP links close at once: the others drop its robots within the neighbour timeout (2 s
    # allowed), the six left are a whole swarm and re-converge within 8 s
    assert num(kill, "detect_s") is not None and num(kill, "detect_s") < 2.0, kill
    assert num(kill, "whole_s") is not None and num(kill, "whole_s") < 3.0, kill
    assert num(kill, "reconverge_s") is not None and num(kill, "reconverge_s") < 8.0, kill
    # started again, c's Python processes take seconds to come up (5-25 s measured, on a machine with a load of
    # 10-20); its robots are back in the swarm (every neighbour of theirs lists them) within 30 s, and the nine
    # are a whole swarm
    assert num(back, "detect_s") is not None and num(back, "detect_s") < 30.0, back
    assert num(back, "whole_s") is not None, back
    assert res["exit_codes"] == {"host_a": 0, "host_b": 0, "host_c_2": 0}, res["exit_codes"]
    _say("netlab hosts", kill_detect_s=kill["detect_s"], kill_reconverge_s=kill["reconverge_s"],
         restart_rejoin_s=back["detect_s"], restart_whole_s=back["whole_s"], restart_reconverge_s=back["reconverge_s"])


def test_restart_router(hosts_run):
    _, out = hosts_run
    router = {r["kind"]: r for r in rows(out)}["restart_router"]
    # b's router killed: the rest notice within 2 s; the supervisor starts it again, the agents reconnect
    # (retried every second at most) and the swarm is whole again within 10 s (1.1-2.3 s in six runs). On
    # tcp+udp links b was once back within the neighbour timeout (b's telemetry gap 0.52 s, one edge of the rest
    # dropped for 0.06 s): nobody noticed, which is a detection left blank and the swarm whole at once
    detect, whole = num(router, "detect_s"), num(router, "whole_s")
    assert whole is not None and whole < (10.0 if detect is not None else 2.0), router
    assert detect is None or detect < 2.0, router
    assert all_alive_at_the_end(Series.load_npz(out / "series.npz"))
    _say("netlab router", router_detect_s=router["detect_s"], router_whole_s=router["whole_s"],
         router_reconverge_s=router["reconverge_s"], worst_router_m=router["worst_error_m"])


def test_the_estimates_stay_true_through_every_fault(hosts_run):
    """After a host's robots rejoined 10-15 m behind the others, a partition and a router restart, every robot's
    estimate is still the swarm's shape: over the last 6 s before the last second (in which the processes stop, and
    a neighbour's stopping moves an estimate by metres), after the last fault re-converged, on the ticks where the
    agents kept up, 95 % of the robot-ticks within 1 m of the true centre and none beyond 5 m, and the spreads' sum
    within a factor of 2 of the true one. Kept up: outside the spans where the world's pace saw its worst agent skip
    more than a tenth of its ticks (kept_up). In a fresh-clone run the other test worker starved the agents near the
    end (the worst skipped 53 % of its ticks in the 2 s to 60.2 s), and every robot's estimate swung by 1-6 m at
    58-60 s; on the 5.7 s around that span where the agents kept up, the 95th percentile was 0.05 m and the worst
    0.16 m. Measured in
    nine runs with the routers as zenoh peers: the 95th percentile 0.04-0.59 m, the worst tick 0.14-2.2 m (one robot
    for a tick, an edge of its in transition), the spreads 1-27 % off at worst; with each agent simulating its own
    vehicle, in four: 0.009-0.038 m, at worst 0.09-0.19 m, the spreads 0.5-1.3 % off. In three runs where a route
    watch restarted a router again soon after the kill (twice host b's own, 0.06 s after its supervisor's restart:
    fixed since), the swarm was whole only 7.6-8.0 s after the kill, and the 95th percentile was 5.5-8.4 m, the
    worst 15-17 m. Before the formation frame held still where its nominal flow outran the vehicles (core/frame.py),
    the estimates ran away to spreads of 10^4 m^2 after the rejoin in two runs of four and the robots scattered over
    200 m."""
    _, out = hosts_run
    s = Series.load_npz(out / "series.npz")
    settled = max(num(r, "reconverged_t") or float(r["injected_t"]) for r in rows(out))
    judged = kept_up(s.t, out) & (s.t >= settled) & (s.t < s.t[-1] - 1.0)
    judged &= np.cumsum(judged[::-1])[::-1] * (s.t[1] - s.t[0]) <= 6.0  # the last 6 s of them
    span = judged.sum() * (s.t[1] - s.t[0])
    assert span >= 2.0, f"the agents kept up for only {span:.1f} s after the last fault re-converged ({settled} s)"
    a, m = s.true_shape(), judged
    est, alive = s.estimate[m], s.alive[m].astype(bool)
    centre_off = np.hypot(est[..., 0] - a[m, None, 0], est[..., 1] - a[m, None, 1])[alive]
    spread_off = (np.abs(est[..., 3] + est[..., 4] - (a[m, None, 3] + a[m, None, 4]))
                  / (a[m, None, 3] + a[m, None, 4]))[alive]
    assert len(centre_off) > 100
    centre_p95 = float(np.percentile(centre_off, 95))
    _say("netlab estimates, the last 6 s kept up", judged_s=round(float(span), 2), centre_p95_m=centre_p95,
         centre_max_m=float(centre_off.max()), spread_sum_max_rel=float(spread_off.max()))
    assert centre_p95 < 1.0 and centre_off.max() < 5.0 and spread_off.max() < 1.0


def kept_up(t: np.ndarray, out: Path) -> np.ndarray:
    """Ticks outside the spans where the agents could not keep up, from the world's pace events in the log: an event
    whose worst agent skipped more than ``pace.SLOW_ABOVE`` of its ticks ends the ``OVER_WINDOWS`` windows that
    slowed the clock; each such span and the second after it, while the estimates settle, are left out."""
    window_s = PACE_WINDOW_TICKS * (t[1] - t[0])  # the series has a sample per control tick
    ok = np.ones(len(t), dtype=bool)
    for log in sorted((out / "deploy").glob("*/run/swarm*.mcap")):
        for topic, _, m in read_messages(log):
            if topic.endswith("/world/events") and m.get("kind") == "pace" and \
                    m["detail"]["skipped_share"] > pace.SLOW_ABOVE:
                ok &= ~((t > m["t"] - pace.OVER_WINDOWS * window_s) & (t < m["t"] + 1.0))
    return ok


def test_ctrl_c_and_a_killed_run_leave_nothing_behind(tmp_path):
    """Ctrl-C: the lab is gone when swarm netlab exits. SIGKILL: its namespaces stay, and the next lab removes
    them (and what runs in them) on entry."""
    require()
    path = scenario(tmp_path, "short", 30.0, [])

    def start(out: Path) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "netlab", str(path), "--out", str(out)],
                             stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 90
        for line in p.stderr:
            if "hosts up" in line or time.monotonic() > deadline:
                break
        return p

    def mine(pid: int) -> list[str]:
        return [ns for ns in namespaces.list_namespaces() if ns.startswith(f"{namespaces.PREFIX}-{pid}-")]

    p = start(tmp_path / "int")
    assert len(mine(p.pid)) == 4  # three hosts and the bridge
    p.send_signal(signal.SIGINT)
    p.wait(60)
    assert mine(p.pid) == []
    k = start(tmp_path / "kill")
    left = mine(k.pid)
    assert len(left) == 4
    k.kill()
    k.wait()
    assert mine(k.pid) == left and any(namespaces.namespace_pids(ns) for ns in left)
    with namespaces.NetnsLab(["a", "b"]) as lab:
        assert set(left) <= set(lab.stale_removed)
    assert mine(k.pid) == []
