"""Reading a run's log into a series (deploy/recording/log_series.py): which robots count as running, so that the
invariant is judged on complete ticks only."""

import json
from collections import Counter

import numpy as np

from swarmshape.deploy.recording.log_series import series_from_log
from swarmshape.deploy.recording.mcap_log import new_writer
from swarmshape.metrics import invariant_per_tick
from swarmshape.protocol import Keys
from swarmshape.scenario import from_dict

EDGES = [[1, 2], [2, 3]]


def telemetry(rid: int, k: int, dt: float, live: list[int]) -> dict:
    """A telemetry sample whose gamma and z agree (the invariant holds over every robot)."""
    return {"k": k, "mission_t": k * dt, "q": [float(rid), 0.0], "heading": 0.0, "steering": 0.0, "speed": 0.0,
            "steer_rate": 0.0, "estimate": [1.0, 0.0, 0.0, 1.0, 1.0], "gamma": [float(rid)] * 6,
            "z": [float(rid)] * 6, "mode": "tracking", "zeta": [1.0, 0.0, 0.0, 1.0, 1.0], "neighbours": live,
            "stats": {}}


def test_a_robot_its_neighbours_list_live_runs_though_the_recorder_no_longer_hears_it(tmp_path):
    """Robot 3's telemetry stops reaching the recorder at tick 100 while robot 2 still lists it live (the routes
    from its host to the recorder's were lost after a netlab loss): its ticks from then are incomplete, not ticks
    of a swarm of two, whose "invariant" would be the mean of two robots' gamma and z (2.4-3.8 in such a run)."""
    sc = from_dict({"name": "ls", "duration_s": 4.0, "metrics": {"window_start_s": 1.0},
                    "rates": {"control_hz": 50.0, "warmup_s": 0.0}, "graph": {"edges": EDGES},
                    "robots": [{"id": i, "state": [float(i), 0.0, 0.0, 0.0]} for i in (1, 2, 3)]})
    dt, keys, path = 1.0 / sc.rate_hz, Keys(sc.name), tmp_path / "swarm.mcap"
    with open(path, "wb") as f:
        w = new_writer(f, "test")
        ch = {rid: w.register_channel(keys.telemetry(rid), "json", 0) for rid in (1, 2, 3)}
        for k in range(200):
            lists = {1: [2], 2: [1, 3], 3: [2]}
            for rid in (1, 2, 3):
                if rid == 3 and k >= 100:
                    continue  # lost on the way to the recorder; robot 2 still hears it
                w.add_message(ch[rid], k, json.dumps(telemetry(rid, k, dt, lists[rid])).encode(), k, k)
        w.finish()
    s, facts = series_from_log(path, sc)
    col = s.ids.index(3)
    assert s.running[s.t < 100 * dt, col].all() and s.running[(s.t >= 100 * dt) & (s.t < 199 * dt), col].all()
    inv = invariant_per_tick(s)
    assert np.isfinite(inv[s.t < 100 * dt]).all() and np.nanmax(inv[s.t < 100 * dt]) < 1e-12
    assert np.isnan(inv[(s.t >= 100 * dt) & (s.t < 199 * dt)]).all()  # incomplete: not judged
    assert facts["missing_telemetry"] >= 99


def test_records_forged_for_past_ticks_or_far_ahead_leave_the_series_as_the_robots_sent_it(tmp_path):
    """Issue 33: telemetry and states forged for past ticks went into the log, and the summary believed them (4.9 m
    against a true 0.34 m). Each robot's records are taken in time order, once per tick, no further ahead than the
    log's wall time allows; the desired shape is the one most robots report; a silence of every robot's telemetry
    is a gap of the log."""
    sc = from_dict({"name": "ls", "duration_s": 8.0, "metrics": {"window_start_s": 1.0},
                    "rates": {"control_hz": 50.0, "warmup_s": 0.0}, "graph": {"edges": EDGES},
                    "robots": [{"id": i, "state": [float(i), 0.0, 0.0, 0.0]} for i in (1, 2, 3)]})
    dt, keys, path = 1.0 / sc.rate_hz, Keys(sc.name), tmp_path / "swarm.mcap"
    lists = {1: [2], 2: [1, 3], 3: [2]}
    ignored_sent = Counter()
    with open(path, "wb") as f:
        w = new_writer(f, "test")
        tel = {rid: w.register_channel(keys.telemetry(rid), "json", 0) for rid in (1, 2, 3)}
        st = {rid: w.register_channel(keys.state(rid), "json", 0) for rid in (1, 2, 3)}
        for k in range(400):
            wall = int(k * dt * 1e9) + (int(3e9) if k >= 250 else 0)  # nothing recorded for 3 s from tick 200
            if 200 <= k < 250:
                continue
            for rid in (1, 2, 3):
                m = telemetry(rid, k, dt, lists[rid])
                if rid == 3:  # robot 3 reports another desired shape: the swarm's is the one most robots tracked
                    m["zeta"] = [50.0, 0.0, 0.0, 1.0, 1.0]
                w.add_message(tel[rid], wall, json.dumps(m).encode(), wall, k)
                state = {"t": k * dt, "x": float(rid), "y": 0.0, "heading": 0.0, "steering": 0.0}
                w.add_message(st[rid], wall, json.dumps(state).encode(), wall, k)
            if k in (100, 150):  # forged: robot 1's telemetry and state for past ticks, and a tick far ahead
                forged = telemetry(1, k - 50, dt, [2]) | {"q": [99.0, 99.0], "gamma": [99.0] * 6}
                for fk in (k - 50, k - 1, k, k + 100):
                    w.add_message(tel[1], wall, json.dumps(forged | {"k": fk}).encode(), wall, 0)
                    w.add_message(st[1], wall, json.dumps({"t": fk * dt, "x": 99.0, "y": 99.0, "heading": 0.0,
                                                           "steering": 0.0}).encode(), wall, 0)
                ignored_sent.update({"telemetry": 4, "state": 4})
        w.finish()
    s, facts = series_from_log(path, sc)
    col = s.ids.index(1)
    assert (s.x[:, col, 0] == 1.0).all() and (s.x[:, col, 1] == 0.0).all()
    assert np.nanmax(np.abs(s.gamma[:, col] - 1.0)) == 0.0
    assert (s.zeta == [1.0, 0.0, 0.0, 1.0, 1.0]).all()
    ign = facts["ignored"]
    for kind in ("telemetry", "state"):
        assert ign.get(f"{kind}.not_newer", 0) + ign.get(f"{kind}.ahead_of_time", 0) == ignored_sent[kind], ign
    assert facts["log_gaps_s"] == [[200 * dt, 250 * dt]]
