"""`swarm status` against running swarms of processes, open and secured, and its board against hostile messages.

Each run is a short six-robot `swarm run` (its own free port); `swarm status --once` runs as its own process
beside it, as an operator would start it, and its printed table is read. Agent 3 is SIGKILLed while the second
one listens: its table must show the token gone, the telemetry silent and the neighbours' links to it lost.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import msgpack
import pytest
from test_processes import small_scenario, wait_sim_time

from swarmshape import protocol
from swarmshape.cli import main as swarm
from swarmshape.deploy.launch.run import run_deployment
from swarmshape.deploy.operator.status import MAX_NEIGHBOURS, MAX_ROBOTS, SILENT_AFTER_S, StatusBoard, fit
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
    """A 10 s run watched by two `swarm status --once` started at once, each stopped (SIGTERM: it prints what it
    heard) when the test has what it wants: the first at t = 3 s, the settled swarm; the second 1.5 s after agent
    3's SIGKILL at t = 5 s. The open run also gets a forged event and garbage while the second one listens. Sim time
    never runs ahead of wall time (the world only slows), so 1.5 s of it is past the status's 1 s silence."""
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
    out, errors = {}, []

    def during(dep):
        try:
            first, second = status(dep.endpoint, *how, wait=60), status(dep.endpoint, *how, wait=60)
            for p in (first, second):
                assert "listening" in p.stderr.readline()  # subscribed: what follows is heard
            wait_sim_time(dep, max(3.0, (dep.progress.t or 0.0) + 1.0))
            first.send_signal(signal.SIGTERM)
            if not secured:
                k = Keys(sc.name)
                with ZenohOptions(connect=[dep.endpoint]).open() as s:
                    s.put(k.events, protocol.encode("event", {"t": 4.6, "seq": 1, "kind": FORGED_KIND, "detail": {}}))
                    s.put(k.events, b"\xc1 not msgpack")
                    s.put(k.clock, msgpack.packb({"v": protocol.SCHEMA_VERSION, "t": 1.0, "seq": 1, "speed": -3.0}))
            wait_sim_time(dep, 5.0)
            next(p for p in dep.procs if p.name == "agent3").popen.kill()
            out["killed_at"] = dep.progress.t
            wait_sim_time(dep, out["killed_at"] + 1.5)
            second.send_signal(signal.SIGTERM)
            for name, p in (("first", first), ("second", second)):
                stdout, stderr = p.communicate(timeout=30)
                out[name] = (p.returncode, stdout, stderr)
        except BaseException as exc:  # reported by the fixture, not lost in the thread
            errors.append(exc)

    summary = run_deployment(sc, path, tmp / "out", figures=False, quiet=True, during=during)
    assert not errors, errors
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
                                  {"skipped": 2.0, "dropped": -1}), now)
    row = board.rows[1]
    assert (row.skipped, row.dropped) == (2, None)
    assert len(row.hears) == len(row.heard_once) == MAX_NEIGHBOURS - 1 and 1 not in row.hears  # its own id: dropped
    board.telemetry(1, _telemetry(1, 6, [2], {"skipped": "many", "dropped": True}), now)
    assert (row.skipped, row.dropped, row.hears) == (None, None, (2,))
    with pytest.raises(ProtocolError, match="not_newer"):  # a replayed sample does not turn the table back
        board.telemetry(1, _telemetry(1, 4, [], {}), now)
    assert row.k == 6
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
