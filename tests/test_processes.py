"""The swarm as real OS processes over real zenoh sessions: convergence, faults, joins, garbage, the log.

Each run here is a real deployment (router, recorder, world and one agent
process per robot on loopback, ports picked free). A module-scoped run carries
several faults at once, so the suite pays for process start-up only a few times.
"""

import re
import threading
import time

import msgpack
import numpy as np
import pytest

from swarmshape import protocol
from swarmshape.agent.process import Agent
from swarmshape.clock import SimClock
from swarmshape.core.shape import abstract_shape, shape_error
from swarmshape.deploy.launch.run import free_port, run_deployment
from swarmshape.deploy.operator.mission import publish_mission
from swarmshape.deploy.recording.log_series import series_from_log
from swarmshape.deploy.recording.mcap_log import load_log
from swarmshape.deploy.recording.record import INVALID_PER_S
from swarmshape.metrics import invariant_per_tick, summarize
from swarmshape.pace import CORROBORATION
from swarmshape.protocol import Keys
from swarmshape.scenario import dump_toml, load
from swarmshape.trajectory import from_dict as trajectory_from_dict
from swarmshape.transport import ZenohOptions
from swarmshape.world.process import PACE_WINDOW_TICKS
from swarmshape.world.sim import SimOptions, simulate

pytestmark = pytest.mark.slow


def small_scenario(tmp_path, name, **over):
    """Six robots on a 2 x 3 grid, a ring-plus-diagonals graph, a slow straight line."""
    d = {
        "name": name,
        "duration_s": over.pop("duration_s", 16.0),
        "metrics": {"window_start_s": over.pop("window_start_s", 10.0)},
        "rates": {"control_hz": 50.0, "warmup_s": 2.0},
        "gains": {"kbar": [2.5, 2.5, 3.0, 0.5, 0.5], "kchk": 0.0008},
        "trajectory": {"kind": "line", "origin": [2.25, 0.75], "heading": 0.0, "speed": 0.4, "s2": 0.7, "s1": 2.0},
        "graph": {"edges": [[1, 2], [2, 3], [3, 6], [6, 5], [5, 4], [4, 1], [2, 5], [1, 5], [3, 5]]},
        "robots": [{"id": i + 1, "state": [1.5 * (i % 3), 1.5 * (i // 3), 0.0, 0.0]} for i in range(6)],
        **({"radio": over.pop("radio")} if "radio" in over else {}),
        "network": {"neighbour_timeout_s": 0.5},
    }
    for rid, at in over.pop("join", {}).items():
        d["robots"][rid - 1]["join_at"] = at
    d.update(over)
    path = tmp_path / f"{name}.toml"
    path.write_text(dump_toml(d))
    return load(path), str(path)


def wait_sim_time(dep, t, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if dep.progress.t is not None and dep.progress.t >= t:
            return True
        time.sleep(0.02)
    raise TimeoutError(f"simulation did not reach t = {t}")


def shape_errors_at(series, t0, t1):
    """Max |centre error| of the true shape vs zeta and of every alive estimate vs the truth, in [t0, t1]."""
    a = series.true_shape()
    w = (series.t >= t0) & (series.t <= t1)
    track = np.abs(shape_error(series.zeta[w], a[w]))
    est = np.abs(shape_error(series.estimate[w], a[w][:, None, :]))
    est = np.where(series.alive[w][..., None], est, np.nan)
    return np.nanmax(track, axis=0), np.nanmax(est.reshape(-1, 5), axis=0)


# ----------------------------------------------------------------------------- the big run
V = protocol.SCHEMA_VERSION
GARBAGE = [
    ("consensus", 2, b"\xc1\xc1 not msgpack"),
    ("consensus", 2, msgpack.packb({"v": V, "id": 5, "t": 0.0, "seq": 1})),  # id does not match the key
    ("consensus", 4, msgpack.packb({"v": 99, "id": 4})),  # unknown schema version
    ("state", 1, msgpack.packb({"v": V, "id": 1, "t": 0.0, "seq": 1, "x": float("nan"), "y": 0.0,
                                "heading": 0.0, "steering": 0.0})),
    ("mission", None, msgpack.packb({"v": V, "t": 0.0, "seq": 1, "trajectory": {"kind": "teleport"}})),
    ("consensus", 2, b"\x00" * (protocol.MAX_PAYLOAD_BYTES + 10)),
]


# from t = 11 s: turn by 0.5 rad, starting where the first line is then
NEW_MISSION = {"kind": "line", "start": 11.0, "origin": [2.25 + 0.4 * 11.0, 0.75], "heading": 0.5, "speed": 0.4,
               "s2": 0.7, "s1": 2.0}


@pytest.fixture(scope="module")
def faulty_run(tmp_path_factory):
    """Robot 6 joins at t = 4 s; garbage on the swarm's keys from t = 1 to 3 s; agent 3 SIGKILLed at t = 9 s;
    a new mission sent just after, to start at t = 11 s."""
    tmp = tmp_path_factory.mktemp("faulty")
    sc, path = small_scenario(tmp, "faulty", duration_s=16.0, window_start_s=12.0, join={6: 4.0})
    assert sc.robot(6).join_at == 4.0
    facts = {}

    def during(dep):
        keys = Keys(sc.name)
        with ZenohOptions(connect=[dep.endpoint]).open() as session:
            wait_sim_time(dep, 1.0)
            for _ in range(20):
                for kind, rid, payload in GARBAGE:
                    key = keys.mission if rid is None else getattr(keys, kind)(rid)
                    session.put(key, payload)
                time.sleep(0.05)
            facts["garbage_sent"] = 20 * len(GARBAGE)
        wait_sim_time(dep, 9.0)
        victim = next(p for p in dep.procs if p.name == "agent3")
        victim.popen.kill()
        facts["killed_at"] = dep.progress.t
        publish_mission(sc.name, NEW_MISSION, ZenohOptions(connect=[dep.endpoint]))
        facts["mission_sent_at"] = dep.progress.t

    summary = run_deployment(sc, path, tmp / "out", speed=1.0, figures=False, quiet=True, during=during)
    series, _ = series_from_log(tmp / "out" / "swarm.mcap", sc)
    return {"sc": sc, "summary": summary, "series": series, "facts": facts, "out": tmp / "out",
            "log": load_log(tmp / "out" / "swarm.mcap")}


def test_swarm_of_processes_converges_and_tracks(faulty_run):
    s = faulty_run["series"]
    track, est = shape_errors_at(s, 6.0, 8.5)  # settled, robot 6 in, before the kill
    assert track[0] < 0.15 and track[1] < 0.15, f"centre tracking error {track[:2]}"
    assert est[0] < 0.25 and est[1] < 0.25, f"estimate centre error {est[:2]}"


def test_late_agent_joins_and_the_swarm_converges_including_it(faulty_run):
    s, log = faulty_run["series"], faulty_run["log"]
    keys = Keys(faulty_run["sc"].name)
    tel6 = log.messages[keys.telemetry(6)]
    assert min(m["mission_t"] for m in tel6) >= 4.0 - 1e-6, "robot 6 must not act before it joins"
    # its neighbours take it in, and it is part of the shape the swarm tracks
    tel5 = [m for m in log.messages[keys.telemetry(5)] if 6.0 <= m["mission_t"] <= 8.5]
    assert tel5 and all(6 in m["neighbours"] for m in tel5)
    r6 = s.ids.index(6)
    w = (s.t >= 6.0) & (s.t <= 8.5)
    assert s.alive[w, r6].all()
    est6 = s.estimate[w, r6]
    truth = s.true_shape()[w]
    assert np.max(np.abs(est6[:, :2] - truth[:, :2])) < 0.25


def test_killed_agent_is_dropped_by_its_neighbours_and_the_rest_reconverge(faulty_run):
    log, s = faulty_run["log"], faulty_run["series"]
    keys = Keys(faulty_run["sc"].name)
    killed_at = faulty_run["facts"]["killed_at"]
    for j in (2, 5, 6):  # robot 3's neighbours
        after = [m for m in log.messages[keys.telemetry(j)] if m["mission_t"] > killed_at + 1.0]
        assert after and all(3 not in m["neighbours"] for m in after), f"robot {j} kept its edge to 3"
    assert "agent3 exited with code -9" in faulty_run["summary"]["failures"]
    # the shape of the five that remain, against their own estimates, at the end of the run
    r3 = s.ids.index(3)
    assert not s.running[-1, r3]
    q_end = s.q[-1][s.alive[-1]]
    truth = abstract_shape(q_end)
    est_end = s.estimate[-1][s.alive[-1]]
    assert np.max(np.abs(est_end[:, :2] - truth[:2])) < 0.3
    track, _ = shape_errors_at(s, 14.0, 16.0)
    assert track[0] < 0.3 and track[1] < 0.3


def test_every_agent_switches_to_a_new_mission_at_its_start_time(faulty_run):
    log, sc = faulty_run["log"], faulty_run["sc"]
    keys = Keys(sc.name)
    assert faulty_run["facts"]["mission_sent_at"] < NEW_MISSION["start"]
    new, old = trajectory_from_dict(NEW_MISSION), sc.trajectory
    for rid in (1, 2, 4, 5, 6):
        for m in log.messages[keys.telemetry(rid)]:
            t = m["mission_t"]
            want = (new if t >= NEW_MISSION["start"] - 1e-9 else old).evaluate(max(t, 0.0))[0]
            np.testing.assert_allclose(m["zeta"], want, atol=1e-9, err_msg=f"robot {rid} at t = {t}")
    s = faulty_run["series"]
    late = s.t >= 14.0
    heading = np.arctan2(np.diff(s.true_shape()[late, 1]), np.diff(s.true_shape()[late, 0]))
    assert abs(np.median(heading) - 0.5) < 0.1, "the swarm did not turn onto the new line"


def test_malformed_messages_are_counted_and_dropped(faulty_run):
    log = faulty_run["log"]
    keys = Keys(faulty_run["sc"].name)
    last = {j: log.messages[keys.telemetry(j)][-1]["stats"] for j in (1, 2, 4, 5)}
    # agents 1 and 5 listen to 2's and 4's consensus keys and 1 to its own state: they saw the garbage
    assert last[1]["dropped"] >= 20 * 3, last[1]
    assert last[5]["dropped"] >= 20 * 3, last[5]
    # every agent survived it (only the one we killed is reported), and the recorder counted it as invalid, noting
    # at most INVALID_PER_S of it a second in the log (a flood of garbage must not grow the log at its own rate)
    assert faulty_run["summary"]["failures"] == ["agent3 exited with code -9"]
    sent = faulty_run["facts"]["garbage_sent"]
    assert int(log.metadata["swarmshape.recorder"]["invalid"]) >= sent // 2
    assert len(log.messages.get("recorder/invalid", [])) >= min(sent // 2, INVALID_PER_S)


def test_mcap_log_holds_every_channel_and_decodes(faulty_run):
    log, sc = faulty_run["log"], faulty_run["sc"]
    keys = Keys(sc.name)
    assert log.complete
    for rid in sc.ids:
        for key in (keys.state(rid), keys.cmd(rid), keys.consensus(rid), keys.telemetry(rid)):
            assert log.messages.get(key), f"no messages on {key}"
    for key in (keys.clock, keys.radio, keys.events, f"{keys.prefix}/alive/*"):
        assert log.messages.get(key), f"no messages on {key}"
    tel = log.messages[keys.telemetry(1)][-1]
    assert set(protocol.SCHEMAS["telemetry"]) - {"disagreement"} <= set(tel)


def test_agent_subscribes_only_to_its_neighbours(tmp_path):
    """An agent's declared keys name no robot it is not linked to, and a non-neighbour's traffic never reaches it."""
    sc, _ = small_scenario(tmp_path, "subs")
    from swarmshape.transport import router_options

    ep = f"tcp/127.0.0.1:{free_port()}"
    with router_options(ep).open():
        agent = Agent(sc, 4, ZenohOptions(connect=[ep]), SimClock())
        stop = threading.Event()
        th = threading.Thread(target=agent.run, args=(stop,), daemon=True)
        th.start()
        try:
            deadline = time.monotonic() + 10
            while len(agent.declared_keys) < 5 and time.monotonic() < deadline:
                time.sleep(0.02)
            keys = Keys(sc.name)
            robots_named = {keys.robot_id(k) for k in agent.declared_keys if "/robot/" in k or "/alive/" in k}
            assert robots_named == {4, *sc.neighbours(4)} == {1, 4, 5}
            with ZenohOptions(connect=[ep]).open() as s:
                s.put(keys.consensus(3), b"garbage from a robot 4 is not linked to")
                s.put(keys.consensus(5), b"garbage from a neighbour")
                deadline = time.monotonic() + 5
                n = 0
                while agent.stats.ticks < 5 and time.monotonic() < deadline:  # drive its clock: it drains per tick
                    n += 1
                    s.put(keys.clock, protocol.encode("clock", {"t": -1.0 + 0.02 * n, "seq": n, "speed": 1.0}))
                    time.sleep(0.02)
            assert agent.counter.dropped.get("consensus.undecodable") == 1  # only the neighbour's reached it
        finally:
            stop.set()
            th.join(10)
        assert not th.is_alive()


def test_a_state_sent_before_the_clock_is_there_when_the_clock_releases_the_tick(tmp_path):
    """The world sends each tick's vehicle states, then the clock sample that releases the tick. The agent handles
    its subscriptions' samples in the order they come (transport.direct): on each of 150 ticks the state of that
    tick is in hand when the tick runs, and no tick is computed from the state of the tick before, carried on.
    (With a Python thread per subscription, the clock's thread often released the tick before the state's thread
    had put the state in its ring: one tick in six of the paper's run.)"""
    sc, _ = small_scenario(tmp_path, "order")
    from swarmshape.transport import latest_value_qos, router_options
    from swarmshape.vehicle_sim import state_body

    ep = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(sc.name)
    with router_options(ep).open():
        agent = Agent(sc, 4, ZenohOptions(connect=[ep]), SimClock())  # no holdover: only a sample releases a tick
        stop = threading.Event()
        th = threading.Thread(target=agent.run, args=(stop,), daemon=True)
        th.start()
        try:
            with ZenohOptions(connect=[ep]).open() as s:
                pub_state = s.declare_publisher(keys.state(4), **latest_value_qos(False))
                pub_clock = s.declare_publisher(keys.clock, **latest_value_qos(False))
                deadline = time.monotonic() + 10
                while len(agent.declared_keys) < 5 and time.monotonic() < deadline:
                    time.sleep(0.02)
                time.sleep(0.5)  # the declarations reach the router
                x = np.array(sc.robot(4).state, dtype=float)
                for n in range(1, 200):
                    t = -1.0 + 0.02 * n
                    pub_state.put(protocol.encode("state", {"id": 4, "t": t, "seq": 2 * n,
                                                            **state_body(x, 0.0, "world")}))
                    pub_clock.put(protocol.encode("clock", {"t": t, "seq": 2 * n + 1, "speed": 1.0}))
                    time.sleep(0.02)
        finally:
            stop.set()
            th.join(10)
        assert not th.is_alive()
    assert agent.stats.ticks >= 150
    assert agent.stats.states_carried == 0
    assert agent.counter.accepted["state"] >= agent.stats.ticks


# ----------------------------------------------------------------------------- loss and speed
FAST_SPEED = 6.0
LOSSY_S = 16.0  # mission seconds of each of these runs
@pytest.fixture(scope="module")
def lossy_runs(tmp_path_factory):
    """The same six-robot scenario at speed 1 with 20 % loss and with 100 ms of radio delay, and lossless asked for
    FAST_SPEED."""
    tmp = tmp_path_factory.mktemp("lossy")
    out = {}
    for label, radio, speed in (("lossy", {"loss": 0.2}, 1.0), ("fast", {}, FAST_SPEED),
                                ("delayed", {"delay_s": 0.1}, 1.0)):
        sc, path = small_scenario(tmp, label, duration_s=LOSSY_S, window_start_s=8.0, radio={**radio, "seed": 3})
        summary = run_deployment(sc, path, tmp / label, speed=speed, figures=False, quiet=True)
        series, _ = series_from_log(tmp / label / "swarm.mcap", sc)
        out[label] = {"summary": summary, "series": series, "scenario": sc, "out": tmp / label}
    return out


def invariant_by_tick(s):
    """The invariant's largest channel per tick (NaN where a running robot did not report)."""
    return invariant_per_tick(s).max(axis=1)


def test_twenty_percent_loss_still_tracks_and_the_invariant_stays_bounded(lossy_runs):
    run = lossy_runs["lossy"]
    summary, s = run["summary"], run["series"]
    assert summary["tracking_rms"]["mu_x"] < 0.15 and summary["tracking_rms"]["mu_y"] < 0.15
    inv = invariant_by_tick(s)
    assert max(summary["invariant_max_abs"].values()) < 0.5
    first, second = inv[(s.t > 1) & (s.t <= 8)], inv[s.t > 8]
    # a lost message delays one mirror by a tick; it never accumulates: the second half is no worse. Compared
    # by the 95th percentile: an agent starved for some ticks on a loaded machine loses a burst of messages and
    # makes one spike (0.065 once, against a first-half maximum of 0.002), a drift would raise them all
    p95 = [float(np.nanpercentile(v, 95)) for v in (first, second)]
    assert p95[1] < 2.0 * p95[0] + 0.02, p95


def skipped_between(telemetry: list[dict], t0: float, t1: float) -> int:
    """Ticks a robot skipped in [t0, t1] of mission time, from its telemetry's running count (a sample without
    the count, such as a forged one, is passed over)."""
    tel = [(m["mission_t"], m["stats"]["skipped"]) for m in telemetry if "skipped" in m.get("stats", {})]
    before = max((n for t, n in tel if t < t0), default=0)
    return max((n for t, n in tel if t <= t1), default=before) - before


def skip_shares(run, t0: float, t1: float) -> dict[int, float]:
    """Each robot's share of its ticks skipped in [t0, t1] of mission time."""
    log, sc = load_log(run["out"] / "swarm.mcap"), run["scenario"]
    return {rid: skipped_between(log.messages[Keys(sc.name).telemetry(rid)], t0, t1) / ((t1 - t0) * sc.rate_hz)
            for rid in sc.ids}


def test_a_speed_the_machine_cannot_hold_is_paced_to_what_the_agents_sustain(lossy_runs):
    """Asked for FAST_SPEED (x6: six agents then need about three of the two cores), the world slows its clock to
    what the agents sustain (swarmshape/pace.py), says so, and the swarm tracks; at speed 1 the clock keeps its
    speed. A machine that holds x6 keeps it, and then its agents skip next to nothing."""
    # at speed 1 the clock keeps its speed, unless a loaded machine made the agents skip: then it is paced too
    for slow in (lossy_runs["lossy"], lossy_runs["delayed"]):
        held, achieved_slow = slow["summary"]["slowest_clock_speed"], slow["summary"]["achieved_speed"]
        assert 0 < held <= 1.0 and achieved_slow < 1.1
        if held == 1.0:
            assert achieved_slow > 0.85, achieved_slow
    fast = lossy_runs["fast"]
    summary = fast["summary"]
    slowest, achieved = summary["slowest_clock_speed"], summary["achieved_speed"]
    print(f"MEASURED asked x{FAST_SPEED:g}: slowest clock x{slowest:.3g}, achieved x{achieved:.3g}")
    assert 0 < slowest <= FAST_SPEED and achieved < 1.1 * FAST_SPEED
    world_log = (fast["out"] / "logs" / "world.log").read_text()
    if slowest < FAST_SPEED:
        assert "clock slowed to" in world_log
    else:  # held: nothing to pace
        assert max(skip_shares(fast, 0.0, LOSSY_S).values()) < 0.1
    # paced, the swarm does not fall behind for long: the rule cuts the speed whenever the share it paces on (the
    # worst agent's, as far as the second-worst bears it out) is over 10 % of a window's ticks two windows in a
    # row, so over the last 8 s of the run (four windows) that share stays under a fifth (unpaced at x6: most of
    # the ticks, 611 of 850 for one agent, and the swarm 2.5 m off). One agent alone may skip more: one robot's
    # report alone does not move the clock (issue 33), and a CI run had one agent at 26 % beside the others' 5 %
    late = sorted(skip_shares(fast, LOSSY_S - 8.0, LOSSY_S).values())
    assert min(late[-1], CORROBORATION * late[-2]) < 0.2, late
    assert not summary["never_moved"] and summary["failures"] == []
    # paced, it tracks once the rule has stopped cutting: within the lossy loopback run's 0.15 m (at x2 without
    # pacing 2.8-51 mm was measured, at x4 the paper's swarm flew apart). Not from the metrics window's start at
    # 8 s: until the rule has cut the speed (once per 2 s window, at most by half each, so three cuts from x6 to
    # x1) an overloaded machine's swarm lags, 2.7 m where the agents skipped 92.5 % of their ticks at x6 (cuts at
    # 6.5, 8.5 and 10.5 s, to x1.27; 0.08 m from 10 s on). The descent is the cuts one window apart from the
    # first; a later cut is the machine's load changing (one fresh-clone run cut at 1.7, 3.4, 5.5, 7.5 and then
    # 15.5 s), and a slower clock never hurts tracking, so the window keeps it. The descent ends with 3 s left
    cuts = [float(t) for t in re.findall(r"t = +([0-9.]+) s: .* clock slowed to", world_log)]
    descent_end = cuts[0] if cuts else 0.0
    for cut in cuts[1:]:
        if cut - descent_end > 1.5 * PACE_WINDOW_TICKS / fast["scenario"].rate_hz:
            break
        descent_end = cut
    settled = max(8.0, descent_end)  # and not before the metrics window: until then the swarm gathers
    assert settled <= LOSSY_S - 3.0, cuts
    s = fast["series"]
    after = (s.t >= settled) & np.all(np.isfinite(s.true_shape()), axis=1)
    rms = np.sqrt(np.mean(shape_error(s.zeta[after], s.true_shape()[after]) ** 2, axis=0))
    print(f"MEASURED paced x{FAST_SPEED:g}, from {settled:g} s (cuts {cuts}): centre RMS {rms[0]:.3g}, "
          f"{rms[1]:.3g} m, theta {rms[2]:.3g}; from 8 s: {summary['tracking_rms']}")
    assert max(rms[:3]) < 0.15, rms


def test_real_processes_under_radio_delay_track_as_the_in_process_simulator(lossy_runs):
    """100 ms of one-way delay on every link, as each receiver's radio model applies it: the processes track
    within twice what ``swarm sim --mode rate`` gives for the same scenario (plus 2 mm, the lossless process run's
    own error on this machine: measured <= 0.8 mm)."""
    run = lossy_runs["delayed"]
    sim = simulate(run["scenario"], SimOptions(mode="rate"))
    expected = summarize(sim.series, scenario="delayed", duration_s=LOSSY_S, rate_hz=sim.rate_hz, wall_s=sim.wall_s,
                         metric_start_s=8.0)
    assert not run["summary"]["never_moved"]
    for k in ("mu_x", "mu_y", "theta"):
        got, want = run["summary"]["tracking_rms"][k], expected["tracking_rms"][k]
        print(f"MEASURED delayed processes {k}: {got:.4g} against sim {want:.4g}")
        assert got < 2.0 * want + 0.002, (k, got, want)


def test_agents_that_simulate_their_own_vehicles_make_the_same_swarm(tmp_path):
    """[vehicle] simulated_by = "agent": the world integrates no vehicle and every state comes from its robot's
    agent; the swarm converges and tracks as with the world's vehicles (the first test's bounds), and a robot the
    world disables stands where it stopped."""
    sc, path = small_scenario(tmp_path, "onboard", duration_s=11.0, window_start_s=8.0,
                              vehicle={"simulated_by": "agent"}, faults=[{"kind": "disable", "at": 9.0, "robot": 4}])
    summary = run_deployment(sc, path, tmp_path / "out", speed=1.0, figures=False, quiet=True)
    s, _ = series_from_log(tmp_path / "out" / "swarm.mcap", sc)
    log = load_log(tmp_path / "out" / "swarm.mcap")
    sources = {m.get("source") for topic, ms in log.messages.items() if topic.endswith("/state") for m in ms}
    assert sources == {"agent"}, sources
    assert "world: 6 vehicles simulated by their agents" in (tmp_path / "out" / "logs" / "world.log").read_text()
    track, est = shape_errors_at(s, 6.0, 8.5)
    assert track[0] < 0.15 and track[1] < 0.15, f"centre tracking error {track[:2]}"
    assert est[0] < 0.15 and est[1] < 0.15, f"centre estimate error {est[:2]}"
    after = (s.t > 9.1) & np.isfinite(s.x[:, 3, 0])  # robot 4, from a tick after it was disabled
    assert after.sum() > 50 and np.ptp(s.x[after, 3, :2], axis=0).max() == 0.0
    assert summary["never_moved"] == []


def test_agent_on_the_wall_clock_ticks_at_its_rate_without_drift(tmp_path):
    """The real-vehicle clock: tick k at epoch + k dt, counted, late ticks skipped not bunched."""
    sc, _ = small_scenario(tmp_path, "wall")
    ep = f"tcp/127.0.0.1:{free_port()}"
    from swarmshape.clock import WallClock
    from swarmshape.transport import router_options

    with router_options(ep).open():
        epoch = time.time() + 0.5
        agent = Agent(sc, 2, ZenohOptions(connect=[ep]), WallClock(epoch))
        stop = threading.Event()
        ticks = []
        th = threading.Thread(target=agent.run, args=(stop,), kwargs={"on_tick": lambda k, out: ticks.append(k)})
        th.start()
        try:
            deadline = time.time() + 10
            while (not ticks or ticks[-1] < 100) and time.time() < deadline:
                time.sleep(0.05)
        finally:
            stop.set()
            th.join(10)
    assert not th.is_alive()
    assert ticks[-1] >= 100
    # every tick index appears once, in order; the skipped ones are counted
    assert ticks == sorted(set(ticks))
    assert len(ticks) + agent.stats.skipped >= ticks[-1] - ticks[0] + 1
    stats = agent.stats.window()
    assert stats["jitter_p50_ms"] < 10.0  # median lateness against the deadline, a loaded 2-core machine


def test_ctrl_c_stops_the_run_cleanly_and_still_writes_the_summary(tmp_path):
    import json
    import os
    import signal
    import subprocess
    import sys

    _, path = small_scenario(tmp_path, "ctrlc", duration_s=60.0)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    proc = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "run", path, "--out", str(out), "--no-figures"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if "run: t =" in line and float(line.split("t =")[1].split("/")[0]) >= 2.0:
                break
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True
    assert summary["failures"] == []
    assert all(code is not None for code in summary["processes"].values())
    assert summary["duration_s"] == 60.0 and summary["robots"] == 6
    # stopped at t = 2 s, before its metric window (t >= 10 s): it says so instead of printing NaN figures, and
    # exits 1 (issue 34: NaN and exit 0)
    last = rest.strip().splitlines()[-1]
    assert proc.returncode == 1 and "nan" not in rest, "".join(lines) + rest
    assert last.startswith("swarm run: error: the run was interrupted at t = ") and "(t >= 10 s): no figures" in last
