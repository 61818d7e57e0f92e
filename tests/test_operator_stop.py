"""The operator's stop: the latch rule as properties, then `swarm stop` and `swarm resume` on a secured swarm of
real processes, through an agent's restart and an attack with a robot's certificate.

The live part is one six-robot `swarm run` with `[security] keys` (module fixture). Every time it is judged on is
the recorder's receive time (its MCAP log_time): the stop message and the vehicles' states reach it through the
same router, so their difference is what the swarm took to stop, on one clock.
"""

from __future__ import annotations

import ast
import math
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_processes import small_scenario, wait_sim_time

from swarmshape import protocol
from swarmshape.cli import main as swarm
from swarmshape.deploy.launch.run import free_port, run_deployment
from swarmshape.deploy.recording.mcap_log import load_log
from swarmshape.operator_stop import (
    DUPLICATE,
    MAX_AHEAD_S,
    NOT_NEWER,
    TAKEN,
    StopLatch,
    StopOrder,
    latch_path,
    newest,
    read_latch,
)
from swarmshape.protocol import Keys
from swarmshape.security import secured
from swarmshape.transport import ZenohOptions

NOW = 1.8e9  # a receiver's wall clock in the properties (Unix s)

orders = st.builds(StopOrder, t=st.floats(NOW - 100.0, NOW + MAX_AHEAD_S), seq=st.integers(0, 3),
                   stop=st.booleans(), reason=st.sampled_from(["", "test"]))
malformed = st.one_of(
    st.builds(StopOrder, t=st.sampled_from([math.nan, math.inf, -math.inf]), seq=st.integers(0, 3),
              stop=st.booleans()),
    st.builds(StopOrder, t=st.floats(NOW + MAX_AHEAD_S, 1e300, exclude_min=True), seq=st.integers(0, 3),
              stop=st.booleans()),
    st.builds(StopOrder, t=st.floats(0.0, NOW), seq=st.integers(max_value=-1), stop=st.booleans()),
    st.builds(StopOrder, t=st.floats(0.0, NOW), seq=st.integers(0, 3), stop=st.sampled_from([0, 1, None, "yes"])),
    st.builds(StopOrder, t=st.floats(0.0, NOW), seq=st.integers(0, 3), stop=st.booleans(),
              reason=st.integers(257, 300).map(lambda n: "r" * n)),
)


def fold(arrivals, held=None):
    for order in arrivals:
        held, _ = newest(held, order, NOW)
    return held


# ----------------------------------------------------------------------------- the latch rule
@given(st.lists(orders, min_size=1, max_size=12), st.randoms(use_true_random=False))
def test_the_newest_order_wins_whatever_order_they_arrive_in(arrivals, rnd):
    shuffled = list(arrivals)
    rnd.shuffle(shuffled)
    assert fold(shuffled).rank == fold(arrivals).rank == max(o.rank for o in arrivals)


@given(st.lists(orders, max_size=8), orders)
def test_a_copy_of_an_order_changes_nothing(before, order):
    held = fold([*before, order])
    again, verdict = newest(held, order, NOW)
    assert again == held and verdict in (DUPLICATE, NOT_NEWER)
    assert fold([*before, order, order, order]) == held


@given(st.one_of(st.none(), orders), malformed)
def test_a_malformed_order_never_changes_what_is_held(held, bad):
    after, verdict = newest(held, bad, NOW)
    assert after is held and verdict in ("bad_field", "implausible_future")


def test_stop_wins_a_tie_and_a_newer_resume_releases():
    stop, resume = StopOrder(NOW, 1, True), StopOrder(NOW, 1, False)
    assert fold([stop, resume]) == fold([resume, stop]) == stop
    assert newest(stop, StopOrder(NOW + 0.001, 1, False), NOW) == (StopOrder(NOW + 0.001, 1, False), TAKEN)


def test_the_latch_file_keeps_the_order_and_an_unreadable_one_holds_a_stop(tmp_path):
    path = latch_path(tmp_path, 1)
    assert StopLatch(path).held is None and not path.exists()  # nothing latched yet: free to move
    latch = StopLatch(path)
    assert latch.offer(StopOrder(NOW, 1, True, "test"), NOW) == TAKEN
    assert not path.exists() and latch.save() == "" and StopLatch(path).stopped  # written when saved
    assert read_latch(path) == StopOrder(NOW, 1, True, "test")
    assert latch.offer(StopOrder(NOW, 1, True, "test"), NOW) == DUPLICATE
    assert latch.offer(StopOrder(math.nan, 1, False), NOW) == "bad_field" and StopLatch(path).stopped
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # written beside it and renamed: no leftovers
    for garbage in ("", "{", '{"t": NaN, "seq": 1, "stop": false}', '{"t": 1.0, "seq": 1, "stop": "no"}', "[]"):
        path.write_text(garbage)
        latch = StopLatch(path)
        assert latch.stopped and latch.problem, garbage  # it may have said stop
        # released only by an order given after it was written: it may have held any order until then
        written = path.stat().st_mtime + MAX_AHEAD_S
        assert latch.offer(StopOrder(written - 1.0, 1, False), written) == NOT_NEWER and latch.stopped
        assert latch.offer(StopOrder(written + 1.0, 1, False), written) == TAKEN and not latch.stopped
        latch.save()
        assert read_latch(path) == StopOrder(written + 1.0, 1, False)


def _took(path, order: StopOrder) -> None:
    latch = StopLatch(path)
    assert latch.offer(order, time.time()) == TAKEN and latch.save() == ""


def test_an_agent_that_missed_an_order_takes_it_from_its_hosts_other_latches(tmp_path):
    at = time.time() - 10.0  # on this machine's clock: an unreadable latch is judged by when it was written
    _took(latch_path(tmp_path, 1), StopOrder(at, 1, True))  # agent 1 took a stop
    assert StopLatch(latch_path(tmp_path, 7)).stopped  # agent 7 was not running then: it starts stopped
    _took(latch_path(tmp_path, 2), StopOrder(at + 1.0, 1, False))  # agent 2 took the resume after it
    assert not StopLatch(latch_path(tmp_path, 1)).stopped  # agent 1 restarts released, though its file says stop
    latch_path(tmp_path, 3).write_text("{")  # agent 3's latch broke after: it might have held a newer stop
    assert StopLatch(latch_path(tmp_path, 1)).stopped and StopLatch(latch_path(tmp_path, 3)).stopped


def test_a_latch_that_cannot_be_written_still_holds_the_order(tmp_path):
    latch = StopLatch(tmp_path / "gone" / "agent-1.stop")  # its folder is not there
    assert latch.offer(StopOrder(NOW, 1, True), NOW) == TAKEN
    assert "gone" in latch.save() and latch.stopped


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarmshape.cli", *args], capture_output=True, text=True,
                          timeout=60)


def test_swarm_stop_without_a_router_says_so_in_one_line(tmp_path):
    _, path = small_scenario(tmp_path, "norouter")
    r = _cli("stop", path, "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 1, r.stderr
    assert r.stderr.startswith("swarm stop: error: no router reachable at tcp/127.0.0.1:"), r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


# ----------------------------------------------------------------------------- a secured swarm of processes
V = protocol.SCHEMA_VERSION
REASON = "test stop"


def _malformed_orders() -> dict[str, bytes]:
    """What a broken operator's tool might send, by the reason the agents drop it for."""
    return {
        "bad_field": msgpack.packb({"v": V, "msg": "stop", "t": math.nan, "seq": 1, "stop": True}),
        "wrong_kind": protocol.encode("mission", {"t": time.time(), "seq": 1, "trajectory": {"kind": "hold"}}),
        "implausible_future": protocol.encode("stop", {"t": time.time() + 3600.0, "seq": 1, "stop": False}),
        "not_a_map": msgpack.packb([1, 2, 3]),
    }


LATE, RESTARTED = 4, 2  # the agent down while the stop is sent, and the one killed while it holds


def _kill(dep, rid: int) -> tuple[object, int]:
    """SIGKILL robot ``rid``'s agent; returns its process and when it died (ns)."""
    victim = next(p for p in dep.procs if p.name == f"agent{rid}")
    victim.popen.kill()
    victim.popen.wait()
    return victim, time.time_ns()


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """From t = 2 s agent-3's certificate sends a stop and the operator's malformed orders; at t = 3.5 s agent LATE
    is SIGKILLed; at 4.5 s `swarm stop`; at 5 s agent LATE is started again (its own latch says nothing: it never
    took an order); at 6.5 s agent RESTARTED is SIGKILLed and started again; a second after both tick again, `swarm
    resume`, and 3 s later the run ends. Each is started with its own command line: the run's latch folder."""
    tmp = tmp_path_factory.mktemp("stop")
    d = tmp / "keys"
    _, plain = small_scenario(tmp, "ids")  # the same robots: the identities to issue
    assert swarm(["keys", "init", str(d)]) == 0 and swarm(["keys", "issue", str(d), "--scenario", plain]) == 0
    # long enough for a loaded machine's slow restarts: the run is ended once the resume has been seen
    sc, path = small_scenario(tmp, "stop", duration_s=60.0, security={"keys": str(d)})
    k = Keys(sc.name)
    facts: dict = {}

    def during(dep):
        try:
            steps(dep)
        finally:
            dep.stop.set()

    def steps(dep):
        forged = protocol.encode("stop", {"t": time.time(), "seq": 1, "stop": True, "reason": "forged by agent-3"})
        with secured(ZenohOptions(connect=[dep.endpoint]), d, "agent-3").open() as robot, \
                secured(ZenohOptions(connect=[dep.endpoint]), d, "operator").open() as operator:
            wait_sim_time(dep, 2.0)
            for _ in range(5):
                robot.put(k.stop, forged)
                for payload in _malformed_orders().values():
                    operator.put(k.stop, payload)
                time.sleep(0.05)
        wait_sim_time(dep, 3.5)
        late, facts["late_killed_ns"] = _kill(dep, LATE)
        wait_sim_time(dep, 4.5)
        facts["stop"] = _cli("stop", path, "--connect", dep.endpoint, "--reason", REASON)
        wait_sim_time(dep, 5.0)
        dep._popen(late, "a")
        wait_sim_time(dep, 6.5)
        restarted, facts["killed_ns"] = _kill(dep, RESTARTED)
        dep._popen(restarted, "a")
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not all(p.log.read_text().count("first tick") >= 2
                                                      for p in (late, restarted)):
            time.sleep(0.05)
        wait_sim_time(dep, dep.progress.t + 1.0)
        facts["resume"] = _cli("resume", path, "--connect", dep.endpoint)
        wait_sim_time(dep, dep.progress.t + 3.0)

    summary = run_deployment(sc, path, tmp / "run", figures=False, quiet=True, during=during)
    return {"sc": sc, "summary": summary, "facts": facts, "out": tmp / "run",
            "log": load_log(tmp / "run" / "swarm.mcap")}


def _order_ns(log, k: Keys, stop: bool) -> int:
    """When the recorder received the first copy of the operator's stop (or resume)."""
    return min(lt for m, lt in zip(log.messages[k.stop], log.log_times[k.stop], strict=True)
               if m["stop"] is stop and m["t"] < time.time() and m.get("reason", "") == (REASON if stop else ""))


def _states(log, k: Keys, rid: int) -> tuple[np.ndarray, np.ndarray]:
    """Robot ``rid``'s recorded states: receive times (ns) and rows of x, y, speed."""
    ms = log.messages[k.state(rid)]
    return np.array(log.log_times[k.state(rid)]), np.array([[m["x"], m["y"], m["speed"]] for m in ms])


def test_swarm_stop_halts_every_robot_within_half_a_second(stopped_run):
    sc, log, facts = stopped_run["sc"], stopped_run["log"], stopped_run["facts"]
    k = Keys(sc.name)
    # the agent that was down does not confirm, and the command says so
    assert facts["stop"].returncode == 1, facts["stop"].stderr
    assert "5 of 6 agents confirmed" in facts["stop"].stderr, facts["stop"].stderr
    assert f"robots [{LATE}] did not" in facts["stop"].stderr, facts["stop"].stderr
    stop_ns, resume_ns = _order_ns(log, k, True), _order_ns(log, k, False)
    halted = {}
    for rid in sc.ids:
        at, x = _states(log, k, rid)
        before = (at > stop_ns - 1e9) & (at < stop_ns)
        assert rid == LATE or x[before, 2].max() > 0.1, f"robot {rid} was not moving before the stop"
        held = (at >= stop_ns) & (at < resume_ns)
        moving = np.flatnonzero(held & (x[:, 2] != 0.0))
        last_moving = at[moving[-1]] if moving.size else stop_ns
        halted[rid] = round(float(last_moving - stop_ns) / 1e9, 3)
        assert halted[rid] <= 0.5, f"robot {rid} still moved {halted[rid]:.3f} s after the stop"
        # kinematic vehicles brake at once (swarmshape/vehicle_sim.py): standing means not one micrometre of motion
        still = held & (at > last_moving)
        assert np.ptp(x[still, 0]) < 1e-6 and np.ptp(x[still, 1]) < 1e-6, f"robot {rid} crept while stopped"
    print(f"MEASURED stop: each robot's last moving state came {halted} s after the stop reached the recorder")
    reports = [m for rid in sc.ids for m, lt in zip(log.messages[k.telemetry(rid)], log.log_times[k.telemetry(rid)],
                                                    strict=True) if stop_ns + 0.5e9 <= lt < resume_ns]
    assert {m["mode"] for m in reports} == {"stopped"}
    # the reference stays at the robot's own point: released, it starts from where it stands
    assert max(np.hypot(*np.subtract(m["q_ref"], m["q"])) for m in reports) < 1e-9
    events = [m for m in log.messages[k.events] if m["kind"] in ("operator_stop", "operator_resume")]
    assert [m["kind"] for m in events] == ["operator_stop", "operator_resume"], events  # 4 copies each: one event


@pytest.mark.parametrize(("rid", "killed"), [(RESTARTED, "killed_ns"), (LATE, "late_killed_ns")],
                         ids=["killed while stopped", "down when the stop came"])
def test_a_restarted_agent_comes_back_stopped(stopped_run, rid, killed):
    """The agent killed while the stop held starts from its own latch, the one that was down when the stop came
    from its host's other agents' latches: both stand still from their first tick to the resume."""
    sc, log, facts, out = stopped_run["sc"], stopped_run["log"], stopped_run["facts"], stopped_run["out"]
    k = Keys(sc.name)
    resume_ns = _order_ns(log, k, False)
    after = [(m, lt) for m, lt in zip(log.messages[k.telemetry(rid)], log.log_times[k.telemetry(rid)], strict=True)
             if facts[killed] < lt < resume_ns]
    assert len(after) >= sc.rate_hz * 0.5, "the restarted agent did not run before the resume"
    assert {m["mode"] for m, _ in after} == {"stopped"}
    cmds = [m for m, lt in zip(log.messages[k.cmd(rid)], log.log_times[k.cmd(rid)], strict=True)
            if facts[killed] < lt < resume_ns]
    assert cmds and all(m["stop"] and m["speed"] == 0.0 for m in cmds)
    assert "starts stopped: the operator's stop" in (out / "logs" / f"agent{rid}.log").read_text()
    assert set(stopped_run["summary"]["failures"]) <= {f"agent{j} exited with code -9" for j in (LATE, RESTARTED)}


def test_swarm_resume_releases_every_robot(stopped_run):
    sc, log, facts = stopped_run["sc"], stopped_run["log"], stopped_run["facts"]
    k = Keys(sc.name)
    assert facts["resume"].returncode == 0, facts["resume"].stderr
    assert "6 of 6 agents confirmed" in facts["resume"].stderr, facts["resume"].stderr
    resume_ns = _order_ns(log, k, False)
    for rid in sc.ids:
        at, x = _states(log, k, rid)
        again = (at > resume_ns) & (at < resume_ns + 3e9)
        assert x[again, 2].max() > 0.1, f"robot {rid} did not move again within 3 s of the resume"
    latch = read_latch(latch_path(stopped_run["out"] / "latch", 1))
    assert latch is not None and not latch.stop


def test_a_robots_certificate_cannot_stop_the_swarm_and_malformed_orders_are_counted(stopped_run):
    sc, log, out = stopped_run["sc"], stopped_run["log"], stopped_run["out"]
    k = Keys(sc.name)
    stop_ns = _order_ns(log, k, True)
    # the recorder reads everything the router lets in: agent-3's stop is not there, and nothing stopped before
    # the operator's order
    assert not any("forged" in m.get("reason", "") for m in log.messages[k.stop])
    early = {m["mode"] for rid in sc.ids for m, lt in zip(log.messages[k.telemetry(rid)],
                                                          log.log_times[k.telemetry(rid)], strict=True)
             if lt < stop_ns}
    assert "stopped" not in early and "tracking" in early, early
    for rid in set(sc.ids) - {LATE, RESTARTED}:  # the others' logs end with their second lives, after the garbage
        last = (out / "logs" / f"agent{rid}.log").read_text().splitlines()[-1]
        dropped = ast.literal_eval(last.split("dropped ", 1)[1].split(", radio lost", 1)[0])
        assert {f"stop.{r}" for r in _malformed_orders()} <= set(dropped), (rid, dropped)
        assert all(dropped[f"stop.{r}"] == 5 for r in _malformed_orders()), (rid, dropped)
