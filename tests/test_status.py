"""`swarm status` against running swarms of processes, open and secured, and its board against hostile messages.

Each run is a short six-robot `swarm run` (its own free port); `swarm status --once` runs as its own process
beside it, as an operator would start it, and its printed table is read. Agent 3 is SIGKILLed while the second
snapshot listens: the table must show its token gone, its telemetry silent and its neighbours' links to it lost.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

import msgpack
import pytest
from test_processes import small_scenario, wait_sim_time

from swarmshape import protocol
from swarmshape.cli import main as swarm
from swarmshape.deploy.run import run_deployment
from swarmshape.deploy.status import MAX_NEIGHBOURS, MAX_ROBOTS, SILENT_AFTER_S, StatusBoard, fit
from swarmshape.protocol import Keys, ProtocolError
from swarmshape.transport import ZenohOptions

pytestmark = pytest.mark.slow

ROW = re.compile(r"^\s*(\d+)\s+(yes|GONE|\?)\s+(.+?)\s{2,}(\d+|-)\s+(\d+|-)\s+(\d+|-)\s+(.*)$")
FORGED_KIND = "\x1b[2Jwiped"  # an event kind that would clear the operator's screen if printed raw


def status(endpoint: str, *args: str, wait: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "status", "--connect", endpoint, "--once",
                             "--wait", str(wait), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def rows(text: str) -> dict[int, dict[str, str]]:
    """The robot rows of a snapshot: id -> alive, mode, links."""
    out = {}
    for line in text.splitlines():
        if m := ROW.match(line):
            out[int(m[1])] = {"alive": m[2], "mode": m[3].strip(), "links": m[7]}
    return out


@pytest.fixture(scope="module", params=["open", "secured"])
def watched_run(request, tmp_path_factory):
    """A 10 s run watched twice: a snapshot of the settled swarm (from t = 2.5 s, for 1.5 s), and one that listens
    for 3 s across agent 3's SIGKILL at t = 5 s (or 0.5 s after it listens, if later). The open run also gets a
    forged event and garbage while the second one listens."""
    tmp = tmp_path_factory.mktemp(request.param)
    secured = request.param == "secured"
    sc, path = small_scenario(tmp, f"status-{request.param}", duration_s=10.0, window_start_s=6.0)
    if secured:
        keys = tmp / "keys"
        assert swarm(["keys", "init", str(keys)]) == 0
        assert swarm(["keys", "issue", str(keys), "--scenario", path]) == 0
        sc, path = small_scenario(tmp, f"status-{request.param}", duration_s=10.0, window_start_s=6.0,
                                  security={"keys": str(keys)})
    # the open run's status names the swarm only; the secured one reads name, robots, graph and keys from the file
    how = [path] if secured else ["--name", sc.name]
    out = {}

    def during(dep):
        wait_sim_time(dep, 2.5)
        first = status(dep.endpoint, *how, wait=1.5)
        wait_sim_time(dep, 4.5)
        second = status(dep.endpoint, *how, wait=3.0)
        assert "listening" in second.stderr.readline()  # subscribed: what follows is heard
        if not secured:
            k = Keys(sc.name)
            with ZenohOptions(connect=[dep.endpoint]).open() as s:
                s.put(k.events, protocol.encode("event", {"t": 4.6, "seq": 1, "kind": FORGED_KIND, "detail": {}}))
                s.put(k.events, b"\xc1 not msgpack")
                s.put(k.clock, msgpack.packb({"v": protocol.SCHEMA_VERSION, "t": 1.0, "seq": 1, "speed": -3.0}))
        wait_sim_time(dep, max(5.0, dep.progress.t + 0.5))  # not before the status has heard robot 3 a while
        next(p for p in dep.procs if p.name == "agent3").popen.kill()
        out["killed_at"] = dep.progress.t
        for name, p in (("first", first), ("second", second)):
            stdout, stderr = p.communicate(timeout=30)
            out[name] = (p.returncode, stdout, stderr)

    summary = run_deployment(sc, path, tmp / "out", figures=False, quiet=True, during=during)
    assert summary["secured"] == secured
    return {"sc": sc, "secured": secured, **out}


def test_status_shows_every_robot_tracking_with_two_way_links(watched_run):
    code, text, err = watched_run["first"]
    assert code == 0, err
    print(text)
    sc = watched_run["sc"]
    assert f"swarm {sc.name}  t = " in text and "robots alive 6/6" in text
    table = rows(text)
    assert sorted(table) == sc.ids
    for rid, row in table.items():
        assert row["alive"] == "yes" and row["mode"] in ("warmup", "settling", "tracking"), (rid, row)
        assert row["links"] == f"ok {','.join(str(j) for j in sorted(sc.neighbours(rid)))}", (rid, row)


def test_status_shows_a_killed_robot_gone_silent_and_its_links_lost(watched_run):
    code, text, err = watched_run["second"]
    assert code == 0, err
    print(text)
    assert watched_run["killed_at"] is not None
    table = rows(text)
    assert table[3]["alive"] == "GONE" and table[3]["mode"].startswith("SILENT"), table[3]
    assert "robots alive 5/6" in text
    for rid in watched_run["sc"].neighbours(3):
        assert "lost 3" in table[rid]["links"] and table[rid]["alive"] == "yes", (rid, table[rid])


@pytest.mark.parametrize("watched_run", ["open"], indirect=True)  # in a secured one, only the world may send them
def test_status_escapes_and_counts_what_it_cannot_trust(watched_run):
    _, text, _ = watched_run["second"]
    assert "\x1b" not in text and "\\x1b[2Jwiped" in text
    assert "event.undecodable 1" in text and "clock.implausible_clock" in text


# ----------------------------------------------------------------------------- the board alone
def _telemetry(rid: int, k: int, neighbours: list[int], stats: dict) -> dict:
    body = {"id": rid, "t": k * 0.02, "seq": k, "k": k, "estimate": [0.0] * 5, "gamma": [0.0] * 6, "z": [0.0] * 6,
            "q": [0.0, 0.0], "q_ref": [0.0, 0.0], "speed": 0.0, "steer_rate": 0.0, "heading": 0.0, "steering": 0.0,
            "mode": "tracking", "neighbours": neighbours, "stats": stats, "mission_t": k * 0.02, "zeta": [0.0] * 5}
    return protocol.decode("telemetry", protocol.encode("telemetry", body), sender=rid)


def test_board_takes_odd_stats_bounds_its_memory_and_shows_vehicles():
    board = StatusBoard("b")
    now = time.monotonic()
    board.telemetry(1, _telemetry(1, 5, [2, 1, *range(3, 3 + 2 * MAX_NEIGHBOURS)],
                                  {"skipped": "many", "dropped": -1, "overruns": 2.0}), now)
    row = board.rows[1]
    assert (row.skipped, row.dropped, row.overruns) == (None, None, 2)
    assert len(row.hears) <= MAX_NEIGHBOURS and len(row.heard_once) <= MAX_NEIGHBOURS and 1 not in row.hears
    with pytest.raises(ProtocolError, match="not_newer"):  # a replayed sample does not turn the table back
        board.telemetry(1, _telemetry(1, 4, [], {}), now)
    for rid in range(2, MAX_ROBOTS + 1):
        board.alive(rid, True)
    with pytest.raises(ProtocolError, match="too_many_robots"):
        board.alive(MAX_ROBOTS + 1, True)
    vehicle = protocol.decode("vehicle", protocol.encode("vehicle", {
        "id": 1, "t": 1.0, "seq": 1, "heartbeat_ok": False, "mode": "HOLD\x07", "armed": True, "ready": "lost"}))
    board.vehicle(1, vehicle, now)
    text = "\n".join(board.lines(now + SILENT_AFTER_S / 2))
    assert "lost HOLD\\x07 armed NO HEARTBEAT" in text and "\x07" not in text
    assert "silent" in "\n".join(board.lines(now + 60.0))


def test_a_frame_fits_the_terminal_and_says_what_did_not():
    lines = [f"row {i} " + "x" * 200 for i in range(50)]
    shown = fit(lines, os.terminal_size((80, 24)))
    assert len(shown) == 23 and all(len(line) <= 80 for line in shown)
    assert shown[-1] == "... 28 more lines: a taller terminal, or --once" and shown[-2].startswith("row 21 ")
    assert fit(lines[:3], os.terminal_size((80, 24))) == [line[:80] for line in lines[:3]]
