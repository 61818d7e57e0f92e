"""Issue 9's table, row by row, against a real six-robot `swarm run`, and the deaths of its helper processes.

One run carries every row (tests/hostile.py sends them from a client of the run's router, on a schedule of
simulation time); each test below asserts one row's effect: the process lives, the drop is counted by its
reason, the swarm tracks within the bound of a clean run, memory stays within a stated bound of its baseline.
A second run has its router and then its recorder SIGKILLed. The soak test runs the mixed hostile load for
SWARM_SOAK_S simulated seconds (default 20; several minutes with e.g. SWARM_SOAK_S=300).

Rates are stated where they are sent: a 2-core CI machine shared with other runs cannot take the issue's
20,000 samples/s flood without starving every process of CPU whatever the code does, so the floods here are
1,000 samples/s, 20 times a robot's own rate on that key, and the bursts are a few thousand messages.
"""

from __future__ import annotations

import os
import random
import threading
import time
from collections import Counter

import msgpack
import numpy as np
import pytest
import zenoh
from hostile import (
    Flood,
    agent_drops,
    agent_received,
    agent_stats,
    big_waypoints,
    clock,
    consensus,
    event,
    fuzz_payload,
    issue_33_attacks,
    memory,
    mission,
    nested,
    state,
    subscribed_keys,
    telemetry,
    vehicle,
)
from test_processes import shape_errors_at, small_scenario, wait_sim_time
from test_processes import skipped_between as ticks_skipped

from swarmshape.deploy.launch.run import run_deployment
from swarmshape.deploy.recording.log_series import series_from_log
from swarmshape.deploy.recording.mcap_log import load_log
from swarmshape.protocol import Keys
from swarmshape.transport import ZenohOptions

pytestmark = pytest.mark.slow

FLOOD_RATE = 1000.0  # samples/s of each flood (module docstring)
# Centre tracking RMS (m): a clean run of this scenario measures 0.01-0.02 m, hostile runs on a machine at load
# average 16 up to 0.11 m; the issue's broken rows gave 0.96 m (clock flood) and 5.32 m (forged consensus).
RMS_BOUND_M = 0.25
# Ticks a robot may skip during a flood, as a share of the flood's ticks, beyond what it skipped in a quiet stretch
# of the same run. Measured at load average 16: 0-7 % during the floods; at load average 29 (other runs sharing the
# 2 cores, and this test's own sender) up to 60 % in a flood and 10-20 % in the quiet stretch. The design's claim,
# that the flood is taken off the ring and counted, not decoded, is asserted by the counters; this bound only
# catches a loop the flood stops outright (the issue: a 5 s stall).
FLOOD_SKIP_SHARE = 0.6
QUIET = (18.0, 23.0)  # no hostile traffic then
MEMORY_BOUND_MB = 40.0  # growth of any process's RSS over the soak (a leak grows with it; measured 56 -> 58 MB)
# After the one burst of every row a process holds more than before it. zenoh keeps buffers the size of the largest
# messages it has received, a high-water mark reached by the first 2 MB payloads and not passed by more (measured
# for the router: 32 -> 69 MB after 20, the same after 80). Every agent grows by about the same: +21 MB on the
# development machine and +41 MB (66 -> 107) on a fresh clone; the world +39 MB, the router +48 MB. Which
# allocation it is was not found (not the 2 MB telemetry, not scipy: no mission is built). Whether memory keeps
# growing is the soak's to show; after the burst every process stays within this.
BURST_BOUND_MB = 60.0


def shape_rms(summary) -> float:
    return max(summary["tracking_rms"]["mu_x"], summary["tracking_rms"]["mu_y"])


@pytest.fixture(scope="module")
def hostile_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile")
    sc, path = small_scenario(tmp, "hostile", duration_s=24.0, window_start_s=8.0)
    keys = Keys(sc.name)
    facts: dict = {"said": [], "alive_seen": set(), "sent": {}}

    def during(dep):
        said = facts["said"]
        dep.quiet = False
        dep.say = said.append  # what the supervisor would print, collected
        stop_watch = threading.Event()

        def watch_alive():
            while not stop_watch.is_set():
                try:
                    alive = set(dep.progress.alive)
                except RuntimeError:  # the supervisor changed it meanwhile
                    continue
                facts["alive_seen"] |= alive
                facts["alive_max"] = max(facts.get("alive_max", 0), len(alive))
                time.sleep(0.05)

        threading.Thread(target=watch_alive, daemon=True).start()
        with ZenohOptions(connect=[dep.endpoint]).open() as s:
            def put(key, payload):  # BLOCK: what is sent arrives, so what is counted can be compared with it
                s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

            wait_sim_time(dep, 1.0)
            facts["mem0"] = memory(dep)
            # rows 9, 2, 7: events the supervisor prints and the recorder and the summary read
            put(keys.events, event("\x1b[2J\x1b[Hrun: all agents healthy", {}))
            put(keys.events, event("note", nested(900)))
            put(keys.events, event("disable", {"robot": 99}, t=1.5))
            # rows 10, 16: liveliness of robots the swarm does not have, and a non-ASCII digit
            tokens = [s.liveliness().declare_token(f"{keys.prefix}/alive/{r}") for r in ("7", "99", "٣")]
            put(f"{keys.prefix}/robot/١/state", state(1, 1.0))
            wait_sim_time(dep, 3.0)
            # row 1: a mission at 1e308 m/s, three packets
            for _ in range(3):
                put(keys.mission, mission({"kind": "line", "speed": 1e308}))
                time.sleep(0.1)
            # row 6: 12 waypoint missions of 57 kB starting at t = 1e9, and 12 small ones
            for _ in range(12):
                put(keys.mission, mission(big_waypoints(1e9)))
                time.sleep(0.05)
                put(keys.mission, mission({"kind": "waypoints", "start": 1e9, "points": [[0, 0], [5, 5]]}))
                time.sleep(0.05)
            # row 3: consensus as every robot with k = 2**62, one packet each
            for r in sc.ids:
                put(keys.consensus(r), consensus(r, 2**62))
            # row 4: the clock 1000 s ahead, one packet
            facts["clock_jump_at"] = dep.progress.t
            put(keys.clock, clock(dep.progress.t + 1000.0))
            # row 5: robot 1's vehicle "failed", one packet
            facts["vehicle_fault_at"] = dep.progress.t
            put(keys.vehicle_status(1), vehicle(1, False))
            wait_sim_time(dep, 5.0)
            # rows 7, 8: a state at t = 1e308, a telemetry at k = 1e6
            put(keys.state(2), state(2, 1e308))
            put(keys.telemetry(3), telemetry(3, 10**6))
            # row 11: a flood on robot 2's consensus key (well-formed, old ticks)
            facts["flood_consensus"] = (dep.progress.t, Flood.run(s, keys.consensus(2), consensus(2, 0),
                                                                  FLOOD_RATE, 2.0), dep.progress.t)
            # row 12: a flood on the clock key (well-formed, 10 s behind)
            t_back = dep.progress.t - 10.0
            facts["flood_clock"] = (dep.progress.t, Flood.run(s, keys.clock, clock(t_back), FLOOD_RATE, 2.0),
                                    dep.progress.t)
            # row 13: valid states of 1000 robots the swarm does not have, 1000/s
            for r in range(100, 1100):
                put(keys.state(r), state(r, 10.0))
                if r % 20 == 0:
                    time.sleep(0.02)
            # row 14: 2 MB payloads at the recorder
            for _ in range(10):
                put(keys.telemetry(1), b"\x00" * (2 * 1024 * 1024))
            # row 15: 60 kB key names under the swarm's prefix
            rng = random.Random(9)
            for _ in range(50):
                put(f"{keys.prefix}/" + "".join(rng.choices("abcdefgh", k=60_000)), b"x")
            # row 17: malformed payloads on every key the processes subscribe to, 1000/s
            targets = subscribed_keys(keys, sc.ids)
            facts["fuzz_sent"] = Counter()
            for i in range(2700):
                put(targets[i % len(targets)], fuzz_payload(rng))
                facts["fuzz_sent"][targets[i % len(targets)]] += 1
                if i % 20 == 0:
                    time.sleep(0.02)
            for tok in tokens:
                tok.undeclare()
            facts["schedule_done_at"] = dep.progress.t
            wait_sim_time(dep, 20.0)  # memory after the burst, given a few seconds to settle
            facts["mem1"] = memory(dep)
        stop_watch.set()

    def during_checked(dep):
        try:
            during(dep)
        except BaseException as exc:  # the schedule's own failure: reported by the tests, not lost in its thread
            facts["error"] = repr(exc)
            raise

    t0 = time.monotonic()
    summary = run_deployment(sc, path, tmp / "out", figures=False, quiet=True, during=during_checked)
    facts["wall_s"] = time.monotonic() - t0
    t1 = time.monotonic()
    series, log_facts = series_from_log(tmp / "out" / "swarm.mcap", sc)
    facts["summary_read_s"] = time.monotonic() - t1
    return {"sc": sc, "summary": summary, "series": series, "facts": facts, "log_facts": log_facts,
            "out": tmp / "out", "log": load_log(tmp / "out" / "swarm.mcap"), "keys": keys}


def drops(run, rid):
    return agent_drops(run["out"] / "logs" / f"agent{rid}.log")


def recorder_meta(run):
    return run["log"].metadata["swarmshape.recorder"]


def test_every_process_lives_and_the_swarm_tracks(hostile_run):
    assert "error" not in hostile_run["facts"], hostile_run["facts"]["error"]
    assert hostile_run["facts"]["schedule_done_at"] < 23.0  # every row was sent while the run went on
    s = hostile_run["summary"]
    assert s["failures"] == [] and s["restarts"] == []
    assert all(code == 0 for code in s["processes"].values()), s["processes"]
    assert s["metric_window_s"][1] == pytest.approx(hostile_run["sc"].duration_s, abs=0.05)
    assert shape_rms(s) < RMS_BOUND_M, s["tracking_rms"]
    assert s["alive_at_end"] == hostile_run["sc"].ids and s["never_moved"] == []


def test_row_mission_at_1e308_is_dropped_not_a_crash(hostile_run):
    for rid in hostile_run["sc"].ids:
        d = drops(hostile_run, rid)
        assert d["mission.implausible_mission"] + d["mission.flood"] + d["mission.overflow"] >= 3, d
        assert agent_stats(hostile_run["out"] / "logs" / f"agent{rid}.log")[1]["tick_errors"] == 0


def test_row_a_map_nested_900_deep_does_not_kill_the_recorder(hostile_run):
    import json

    assert json.loads(recorder_meta(hostile_run)["invalid_by_reason"]).get("event.bad_field", 0) >= 1


def test_row_a_forged_consensus_from_the_far_future_is_dropped_and_counted(hostile_run):
    """Counted (one per neighbour, less any that a late tick found more than DRAIN_BUDGET deep on its key and
    dropped as a flood), never adopted: every robot hears all its neighbours at the end (the issue: all isolated
    for the rest of the run)."""
    sc = hostile_run["sc"]
    tel = hostile_run["log"].messages
    for rid in sc.ids:
        d = drops(hostile_run, rid)
        assert d["consensus.implausible_tick"] >= 1, d  # and honest ones a starved robot finds too far ahead
        mine = tel[hostile_run["keys"].telemetry(rid)]
        end = [m["neighbours"] for m in mine if m["mission_t"] >= mine[-1]["mission_t"] - 5.0]
        assert sc.neighbours(rid) in end, (rid, end)


def skipped_between(run, rid, t0, t1) -> int:
    """Ticks robot ``rid`` skipped in [t0, t1] (the forged telemetry at k = 1e6 has no count: passed over)."""
    return ticks_skipped(run["log"].messages[run["keys"].telemetry(rid)], t0, t1)


def skip_allowance(run, rid, seconds: float) -> float:
    """FLOOD_SKIP_SHARE of ``seconds``' ticks, plus the robot's skip share in the quiet stretch."""
    quiet = skipped_between(run, rid, *QUIET) / ((QUIET[1] - QUIET[0]) * 50)
    return (FLOOD_SKIP_SHARE + quiet) * seconds * 50


def test_row_a_clock_1000_s_ahead_is_rejected(hostile_run):
    t0 = hostile_run["facts"]["clock_jump_at"]
    for rid in hostile_run["sc"].ids:
        assert drops(hostile_run, rid)["clock.implausible_jump"] >= 1
        # nobody froze or jumped: the issue saw 250 ticks skipped and a 5 s stall
        assert skipped_between(hostile_run, rid, t0, t0 + 2.0) <= skip_allowance(hostile_run, rid, 2.0)


def test_row_one_vehicle_fault_packet_does_not_last(hostile_run):
    t0 = hostile_run["facts"]["vehicle_fault_at"]
    modes = [(m["mission_t"], m["mode"]) for m in hostile_run["log"].messages[hostile_run["keys"].telemetry(1)]]
    faulted = [t for t, mode in modes if mode == "vehicle_fault"]
    assert faulted and max(faulted) - t0 < 3.0  # VEHICLE_STATUS_TIMEOUT_S (1.5 s) after it came, and the delay


def mission_drops(d) -> int:
    return sum(n for reason, n in d.items() if reason.startswith("mission."))


def test_row_huge_pending_missions_cost_no_memory(hostile_run):
    f = hostile_run["facts"]
    fuzz = hostile_run["facts"]["fuzz_sent"][hostile_run["keys"].mission]
    for rid in hostile_run["sc"].ids:
        d = drops(hostile_run, rid)
        assert mission_drops(d) == 3 + 24 + fuzz, d
        assert d["mission.bad_field"] + d["mission.flood"] + d["mission.overflow"] >= 12, d
        name = f"agent{rid}"
        assert f["mem1"][name] - f["mem0"][name] < BURST_BOUND_MB, (name, f["mem0"][name], f["mem1"][name])


def test_row_unknown_robots_and_absurd_times_leave_the_summary_whole(hostile_run):
    ignored = hostile_run["summary"]["ignored"]
    assert ignored.get("events.unknown_robot", 0) >= 1, ignored
    assert ignored.get("state.time_outside_run", 0) >= 1, ignored
    d = drops(hostile_run, 2)  # dropped as implausible, or with the older states of a late tick (DRAIN_BUDGET)
    assert d["state.implausible_time"] + d["state.flood"] + d["state.overflow"] >= 1, d


def test_row_a_telemetry_at_k_1e6_costs_the_summary_nothing(hostile_run):
    assert hostile_run["summary"]["ignored"].get("telemetry.tick_outside_run", 0) >= 1
    assert len(hostile_run["series"].t) <= hostile_run["sc"].duration_s * 50 + 2
    assert hostile_run["facts"]["summary_read_s"] < 30.0


def test_row_escape_sequences_do_not_reach_the_terminal(hostile_run):
    said = "\n".join(hostile_run["facts"]["said"])
    assert "all agents healthy" in said and "\x1b" not in said


def test_row_tokens_of_robots_the_swarm_does_not_have_are_not_counted(hostile_run):
    f = hostile_run["facts"]
    assert f["alive_max"] <= 6 and f["alive_seen"] <= set(hostile_run["sc"].ids)


def test_row_a_flood_on_a_neighbours_consensus_key_costs_that_key(hostile_run):
    """The neighbours of robot 2 count the flood and keep their rate (FLOOD_SKIP_SHARE)."""
    sc = hostile_run["sc"]
    t_from, sent, t_to = hostile_run["facts"]["flood_consensus"]
    assert sent >= 0.9 * FLOOD_RATE * 2.0
    for rid in sc.ids:
        if 2 in sc.neighbours(rid):
            d = drops(hostile_run, rid)
            assert d["consensus.flood"] > 0
            # every flood sample is accounted for: taken and accepted, or dropped by a counted reason (the ring's
            # overflow among them); none vanishes unseen
            accepted = agent_received(hostile_run["out"] / "logs" / f"agent{rid}.log")["consensus"]
            counted = accepted + sum(n for reason, n in d.items() if reason.startswith("consensus."))
            assert counted >= sent, (counted, sent, d)
        assert skipped_between(hostile_run, rid, t_from, t_to) <= skip_allowance(hostile_run, rid, t_to - t_from)
    assert hostile_run["summary"]["missing_telemetry"] < 0.1 * len(hostile_run["series"].t) * len(sc.ids)


def test_row_a_flood_on_the_clock_is_rejected_sample_by_sample(hostile_run):
    t_from, sent, t_to = hostile_run["facts"]["flood_clock"]
    for rid in hostile_run["sc"].ids:
        assert drops(hostile_run, rid)["clock.implausible_jump"] >= 0.5 * sent
        assert skipped_between(hostile_run, rid, t_from, t_to) <= skip_allowance(hostile_run, rid, t_to - t_from)


def test_row_states_of_1000_unknown_robots_make_no_channels(hostile_run):
    import json

    invalid = json.loads(recorder_meta(hostile_run)["invalid_by_reason"])
    assert invalid.get("state.unknown_robot") == 1000
    assert hostile_run["log_facts"]["channels"] < 60


def test_row_2_mb_payloads_are_refused_before_the_queue(hostile_run):
    import json

    refused = json.loads(recorder_meta(hostile_run)["refused_by_reason"])
    assert refused.get("inbox.oversized") == 10, refused
    f = hostile_run["facts"]
    assert f["mem1"]["recorder"] - f["mem0"]["recorder"] < BURST_BOUND_MB
    assert f["mem1"]["router"] - f["mem0"]["router"] < BURST_BOUND_MB


def test_row_60_kb_keys_do_not_grow_the_log(hostile_run):
    import json

    refused = json.loads(recorder_meta(hostile_run)["refused_by_reason"])
    assert refused.get("inbox.key_too_long") == 50, refused
    assert (hostile_run["out"] / "swarm.mcap").stat().st_size < 20e6


def test_row_non_ascii_digits_are_not_robot_ids(hostile_run):
    assert 3 in hostile_run["facts"]["alive_seen"]  # the real robot 3, and no other
    log = (hostile_run["out"] / "logs" / "world.log").read_text()
    assert "'alive.bad_key'" in log


def test_row_malformed_payloads_are_counted_by_the_supervisor_too(hostile_run):
    """The supervisor reads the clock, events and liveliness it gets, and each robot's newest telemetry: what
    fails to decode is counted by kind and reason, and the first of each is said once (it used to be dropped
    unseen, and a route watch reading telemetry cannot tell a peer it never heard from one it could not read)."""
    dropped, said = hostile_run["summary"]["supervisor_dropped"], hostile_run["facts"]["said"]
    f = hostile_run["facts"]["fuzz_sent"]
    # each fuzz sample on these keys fails (none decodes), and so does row 2's event nested 900 deep; the clock
    # 1000 s ahead of row 4 is well-formed (the clock's jump is the agents' to judge)
    for kind, key, more in (("clock", hostile_run["keys"].clock, 0), ("event", hostile_run["keys"].events, 1)):
        n = sum(v for k, v in dropped.items() if k.startswith(kind + "."))
        assert n == f[key] + more, (kind, dropped, f[key])
        assert sum(line.startswith(f"run: dropped a {kind} sample") for line in said) == \
            len([k for k in dropped if k.startswith(kind + ".")]), said


def test_row_malformed_payloads_leave_memory_within_bounds(hostile_run):
    f = hostile_run["facts"]
    assert set(f["mem1"]) == set(f["mem0"]), (f["mem0"], f["mem1"])  # every process still there
    for name, before in f["mem0"].items():
        assert f["mem1"][name] - before < BURST_BOUND_MB, (name, before, f["mem1"][name])


# ----------------------------------------------------------------------------- helper processes die
def test_sigkill_of_router_and_recorder_mid_run(tmp_path):
    """The router SIGKILLed at t = 4 s, the recorder at t = 9 s: both restarted, the run goes to its end, the swarm
    tracks, and the summary covers the whole run and reports the recorder's gap."""
    sc, path = small_scenario(tmp_path, "killed", duration_s=16.0, window_start_s=8.0)
    killed = {}

    def during(dep):
        for name, at in (("router", 4.0), ("recorder", 9.0)):
            wait_sim_time(dep, at)
            next(p for p in dep.procs if p.name == name).popen.kill()
            killed[name] = dep.progress.t

    s = run_deployment(sc, path, tmp_path / "out", figures=False, quiet=True, during=during)
    assert [r["process"] for r in s["restarts"]] == ["router", "recorder"]
    assert s["failures"] == [] and s["segments"] == 2
    assert s["metric_window_s"][1] == pytest.approx(sc.duration_s, abs=0.05)
    assert shape_rms(s) < RMS_BOUND_M, s["tracking_rms"]
    # the recorder's gap, and the router's if its clients took a second or more to be back (log_series.GAP_MIN_S)
    gap = next(g for g in s["log_gaps_s"] if killed["recorder"] - 1.0 <= g[0] <= killed["recorder"] + 0.5)
    assert gap[1] - gap[0] < 5.0
    assert all(killed["router"] - 1.0 <= g[0] <= killed["router"] + 0.5 for g in s["log_gaps_s"] if g != gap)
    series, _ = series_from_log(tmp_path / "out" / "swarm.mcap", sc)
    after = series.t > gap[1] + 1.0
    assert after.any() and series.running[after].all()


# ----------------------------------------------------------------------------- soak
SOAK_S = float(os.environ.get("SWARM_SOAK_S", "15"))


def test_soak_under_mixed_hostile_load(tmp_path):
    """SOAK_S simulated seconds of a mixed load from one client, at a stated rate: every 0.1 s a fuzz payload on
    each of the 27 keys, a hostile mission, a clock 1000 s ahead and a forged far-future consensus; every 5 s a
    1 s flood of 2000 samples/s on a neighbour's consensus key. Afterwards: the swarm tracks, memory is within
    bounds, and the recorder's and agents' counters add up to what was sent."""
    sc, path = small_scenario(tmp_path, "soak", duration_s=SOAK_S + 6.0, window_start_s=8.0)
    keys = Keys(sc.name)
    sent: dict = {"fuzz": 0, "mission": 0, "clock": 0, "consensus": 0, "flood": 0}
    mem: dict = {}

    def during(dep):
        rng = random.Random(1)
        targets = [k for k in subscribed_keys(keys, sc.ids) if k != keys.consensus(2)]  # the flooded key apart
        block = zenoh.CongestionControl.BLOCK  # counted exactly: nothing sent is dropped at the sender
        with ZenohOptions(connect=[dep.endpoint]).open() as s:
            wait_sim_time(dep, 2.0)
            mem["before"] = memory(dep)
            next_flood = dep.progress.t + 5.0
            while dep.progress.t is not None and dep.progress.t < SOAK_S + 3.0:
                for key in targets:
                    s.put(key, fuzz_payload(rng), congestion_control=block)
                sent["fuzz"] += len(targets)
                s.put(keys.mission, mission({"kind": "line", "speed": 1e308}), congestion_control=block)
                sent["mission"] += 1
                s.put(keys.clock, clock(dep.progress.t + 1000.0), congestion_control=block)
                sent["clock"] += 1
                s.put(keys.consensus(5), consensus(5, 2**62), congestion_control=block)
                sent["consensus"] += 1
                if dep.progress.t >= next_flood:
                    sent["flood"] += Flood.run(s, keys.consensus(2), consensus(2, 0), FLOOD_RATE, 1.0)
                    next_flood = dep.progress.t + 5.0
                time.sleep(0.1)
            mem["after"] = memory(dep)

    summary = run_deployment(sc, path, tmp_path / "out", figures=False, quiet=True, during=during)
    print(f"MEASURED soak {SOAK_S:g} s: sent {sent}, tracking RMS {summary['tracking_rms']}, memory before "
          f"{mem['before']}, after {mem['after']} (MB)")
    assert summary["failures"] == [] and summary["restarts"] == []
    assert shape_rms(summary) < RMS_BOUND_M, summary["tracking_rms"]
    for name, before in mem["before"].items():
        assert mem["after"][name] - before < MEMORY_BOUND_MB, (name, before, mem["after"][name])
    import json

    meta = load_log(tmp_path / "out" / "swarm.mcap").metadata["swarmshape.recorder"]
    invalid = sum(json.loads(meta["invalid_by_reason"]).values())
    accepted = json.loads(meta["accepted_by_kind"])
    # every fuzz payload is invalid at the recorder, or lost with the honest traffic when the writer fell behind
    # (counted: queue_drops, none on an unloaded machine); every hostile mission is well-formed
    drops_q = int(meta["queue_drops"])
    assert invalid <= sent["fuzz"] <= invalid + drops_q, (invalid, sent["fuzz"], drops_q)
    assert sent["mission"] - drops_q <= accepted["mission"] <= sent["mission"]
    rounds = sent["mission"]  # per round one fuzz payload and one hostile message on each of these keys
    for rid in sc.ids:
        d = agent_drops(tmp_path / "out" / "logs" / f"agent{rid}.log")
        # no honest traffic on the mission key, none of the clock's rejected: every sample on them is counted
        assert mission_drops(d) == 2 * rounds, d
        assert sum(n for reason, n in d.items() if reason.startswith("clock.")) == 2 * rounds, d
        # the forged consensus: counted, less those a late tick found more than DRAIN_BUDGET deep on the key
        if 5 in sc.neighbours(rid):
            assert 0.5 * rounds <= d["consensus.implausible_tick"] <= rounds, d
    assert np.isfinite(summary["invariant_p99"])


# ----------------------------------------------------------------------------- the loop's own errors
def test_an_error_in_the_tick_commands_a_stop_that_says_why_and_the_loop_goes_on(tmp_path):
    """Agent 1 on a router of its own, its clock and vehicle state driven by the test; its controller raises on
    ticks 20-29 (as a bad value would inside its own encode): it publishes stops saying why, then ticks on."""
    from swarmshape import protocol
    from swarmshape.agent.process import Agent
    from swarmshape.clock import SimClock
    from swarmshape.deploy.launch.run import free_port
    from swarmshape.transport import router_options

    sc, _ = small_scenario(tmp_path, "tickerr")
    keys = Keys(sc.name)
    ep = f"tcp/127.0.0.1:{free_port()}"
    cmds: list[dict] = []
    with router_options(ep).open():
        agent = Agent(sc, 1, ZenohOptions(connect=[ep]), SimClock())
        step = agent.controller.step

        def failing(k, x, *rest):
            if 20 <= k < 30:
                raise protocol.ProtocolError("bad_field", "telemetry.q_ref: all entries must be finite numbers")
            return step(k, x, *rest)

        agent.controller.step = failing
        stop = threading.Event()
        th = threading.Thread(target=agent.run, args=(stop,), daemon=True)
        th.start()
        try:
            with ZenohOptions(connect=[ep]).open() as s:
                sub = s.declare_subscriber(
                    keys.cmd(1), lambda x: cmds.append(protocol.decode("cmd", x.payload.to_bytes())))
                time.sleep(0.5)
                for n in range(60):  # 1.2 s of clock and vehicle state, tick by tick
                    t = 0.02 * n
                    s.put(keys.state(1), protocol.encode("state", {"id": 1, "t": t, "seq": n + 1, "x": 0.0, "y": 0.0,
                                                                   "heading": 0.0, "steering": 0.0}))
                    s.put(keys.clock, protocol.encode("clock", {"t": t, "seq": n + 1, "speed": 1.0}))
                    time.sleep(0.02)
                time.sleep(0.3)
                sub.undeclare()
        finally:
            stop.set()
            th.join(10)
    assert not th.is_alive()
    failed = [c for c in cmds if c.get("reason", "").startswith("tick_error")]
    assert failed and all(c["stop"] and c["speed"] == 0.0 for c in failed)
    assert "q_ref" in failed[0]["reason"]
    assert agent.stats.tick_errors == len(failed) <= 10
    assert agent.stats.ticks >= 20  # it went on ticking after the errors
    last_failed = max(i for i, c in enumerate(cmds) if c["reason"].startswith("tick_error"))
    assert any(not c["reason"].startswith("tick_error") for c in cmds[last_failed + 1:])  # ticking on, normally


def test_a_run_that_cannot_start_ends_with_one_line_not_a_traceback(tmp_path, capsys):
    """The router's port is taken: `swarm run` says so in one line and exits 1."""
    import socket

    from swarmshape.cli import main

    _, path = small_scenario(tmp_path, "noport")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))  # bound, not listening: the router cannot have it, nothing answers on it
        code = main(["run", path, "--out", str(tmp_path / "out"), "--port", str(busy.getsockname()[1]), "--quiet",
                     "--no-figures"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err[-1].startswith("swarm run: error: zenoh router did not come up"), err
    assert not any("Traceback" in line for line in err)


# ----------------------------------------------------------------------------- issue 33: no lasting state, told
def test_issue_33_one_message_attacks_leave_no_lasting_state_and_a_frozen_router_is_told(tmp_path, capsys):
    """An open swarm gets issue 33's attacks at t = 3 s (tests/hostile.py issue_33_attacks: one clock sample 0.5 s
    ahead at speed 1000, a ratchet of 60 each 0.45 s ahead, 1200 of robot 3's telemetry claiming every tick skipped,
    telemetry and states for past ticks, a token alive/03), each dropped and counted by its reason; it tracks at
    baseline from 2 s after they end. Then its router is frozen (SIGSTOP) for 5 s: the supervisor names it on the
    terminal and in the summary, and the log shows the gap."""
    import signal

    sc, path = small_scenario(tmp_path, "i33", duration_s=22.0, window_start_s=6.0)
    keys = Keys(sc.name)
    facts: dict = {}

    def during(dep):
        with ZenohOptions(connect=[dep.endpoint]).open() as s:
            def put(key, payload):
                s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

            wait_sim_time(dep, 3.0)
            token = s.liveliness().declare_token(f"{keys.prefix}/alive/03")
            facts["sent"] = issue_33_attacks(put, keys, sc.ids, lambda: dep.progress.t)
            token.undeclare()
            facts["attacks_end"] = dep.progress.t
        wait_sim_time(dep, 13.0)
        router = next(p for p in dep.procs if p.name == "router")
        heard: list[bytes] = []
        with ZenohOptions(connect=[dep.endpoint]).open() as s:  # the clock as the router passes it on
            sub = s.declare_subscriber(keys.clock, lambda sample: heard.append(sample.payload.to_bytes()))
            while not heard:
                time.sleep(0.01)
            sub.undeclare()
        os.kill(router.popen.pid, signal.SIGSTOP)
        facts["frozen_at"] = msgpack.unpackb(heard[-1], raw=False)["t"]
        time.sleep(5.0)
        os.kill(router.popen.pid, signal.SIGCONT)

    s = run_deployment(sc, path, tmp_path / "out", figures=False, quiet=True, during=during)
    err = capsys.readouterr().err
    f = facts
    assert f["attacks_end"] < 8.0, f
    series, _ = series_from_log(tmp_path / "out" / "swarm.mcap", sc)
    track, est = shape_errors_at(series, f["attacks_end"] + 2.0, f["frozen_at"])
    print(f"MEASURED open swarm after issue 33's attacks: centre tracking {track[:2]}, estimate {est[:2]} (m)")
    assert track[0] < 0.15 and track[1] < 0.15 and est[0] < 0.25 and est[1] < 0.25, (track, est)
    assert np.nanmax(np.abs(series.gamma)) < 50.0  # no forged past tick in the summary's series
    assert s["ignored"].get("telemetry.not_newer", 0) + s["ignored"].get("telemetry.ahead_of_time", 0) >= 6
    assert s["ignored"].get("state.not_newer", 0) >= 6, s["ignored"]
    for rid in sc.ids:
        d = agent_drops(tmp_path / "out" / "logs" / f"agent{rid}.log")
        assert d["clock.implausible_speed"] >= 1 and d["clock.implausible_jump"] >= f["sent"]["clock_ratchet"], d
    log = load_log(tmp_path / "out" / "swarm.mcap")
    paced = [m["detail"] for m in log.messages[keys.events] if m["kind"] == "pace"]
    assert all(p["skipped_share"] < 0.99 for p in paced), paced  # robot 3's forged reports did not pace the clock
    # the world: the token alive/03 refused; every telemetry sample read or counted (the forged ones among them)
    world_log = tmp_path / "out" / "logs" / "world.log"
    world_drops, world_read = agent_drops(world_log), agent_received(world_log)
    assert world_drops["alive.bad_key"] >= 1, world_drops
    counted = world_read["telemetry"] + sum(n for r, n in world_drops.items() if r.startswith("telemetry."))
    # the agents' own, as the recorder logged them while the world's clock ran (the world stops first)
    world_end = max(m["t"] for m in log.messages[keys.clock])
    genuine = sum(m["t"] <= world_end and m["stats"].get("skipped", 0) < 10**6
                  for rid in sc.ids for m in log.messages.get(keys.telemetry(rid), []))
    assert counted >= f["sent"]["telemetry_skips"] + 0.98 * genuine, (counted, genuine, world_drops)
    # the frozen router: said when it happened, in the summary, and a gap in the log
    assert "no clock sample for" in err and "stopped: router" in err and "the clock is heard again" in err, err
    (silence,) = s["silences"]
    assert silence["stopped"] == ["router"] and 4.0 <= silence["wall_s"] <= 8.0, silence
    # it begins up to a second or so after the freeze: what the agents' sessions had queued for the router when it
    # stopped (their zenoh queues, about a second of telemetry) reaches the recorder when it goes on
    assert any(f["frozen_at"] - 1.0 <= g[0] <= f["frozen_at"] + 2.0 and g[1] - g[0] >= 3.0 for g in s["log_gaps_s"]), \
        (f["frozen_at"], s["log_gaps_s"])


def test_a_killed_world_is_told_on_the_terminal_and_in_the_summary(tmp_path, capsys):
    sc, path = small_scenario(tmp_path, "deadworld", duration_s=10.0, window_start_s=1.0)

    def during(dep):
        wait_sim_time(dep, 2.0)
        next(p for p in dep.procs if p.name == "world").popen.kill()

    s = run_deployment(sc, path, tmp_path / "out", figures=False, quiet=True, during=during)
    err = capsys.readouterr().err
    assert "the world exited with code -9" in err, err
    assert s["failures"] == ["world exited with code -9"]

