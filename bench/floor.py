"""``swarm bench --floor``: what the transport alone costs an agent, the floor under ``--processes``.

A swarm of skeleton processes with the agents' message pattern and nothing else: a router, a world that puts the
clock and every robot's vehicle state each tick, and per robot a process with the agent's zenoh session
(:func:`~swarmshape.transport.lean_runtime`, a client of the router), its subscriptions of every tick (the clock,
its vehicle state, its neighbours' consensus messages) into the agent's own receive ring, and each tick its
three messages (command, consensus, telemetry) put with the agents' QoS, at their encoded size in the scenario
(one controller tick, encoded as on the wire). No decoding, no controller: the CPU such a process uses per tick is
what zenoh-python costs an agent of that swarm on this machine, whatever the agent's own code does. Next to
``--processes``, the two rows say how much of an agent's tick is the swarm's code and how much the transport.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from swarmshape.scenario import load

from .processes import cpu_s, local_router

SETTLE_S = 3.0  # after the epoch, before the CPU window: sessions open, routes declared, first ticks out
CLOSE_BOUND_S = 2.0  # how long a stopping skeleton waits for its session to close


def first_tick_messages(sc) -> dict[str, dict]:
    """One robot's messages of a tick, and the world's, by kind: what the controller of the scenario's first robot
    sends on its first tick after one message of each neighbour (its consensus message then holds its edges and
    peers). The benches send messages of this size and shape."""
    from swarmshape.agent.robot import RobotController

    rid = sc.ids[0]
    ctl = RobotController(sc, rid)
    dt, k0 = 1.0 / sc.rate_hz, -int(round(sc.warmup_s * sc.rate_hz))
    x = np.array(sc.robot(rid).state, dtype=float)
    for j in sc.neighbours(rid):  # one message of each neighbour, so the edges are up
        ctl.receive({"id": j, "k": k0, "gamma": [0.0] * 6, "degree": 1, "edges": {}, "peers": {rid: k0},
                     "start_k": None, "anchor": None}, k0)
    out = ctl.step(k0 + 1, x)
    head = {"id": rid, "t": (k0 + 1) * dt, "seq": 1}
    state = {**head, **dict(zip(("x", "y", "heading", "steering"), x.tolist(), strict=True)), "speed": 0.0,
             "source": "world"}
    return {"cmd": {**head, **out.cmd}, "consensus": {**head, **out.consensus},
            "telemetry": {**head, **out.telemetry}, "state": state, "clock": {"t": 0.0, "seq": 1, "speed": 1.0}}


def message_sizes(sc) -> dict[str, int]:
    """Encoded sizes of :func:`first_tick_messages`, by kind."""
    from swarmshape import protocol

    return {kind: len(protocol.encode(kind, m)) for kind, m in first_tick_messages(sc).items()}


def _skeleton(role: str, endpoint: str, scenario: str | None, rid: int, epoch: float, sizes: dict[str, int]) -> None:
    """One skeleton process, ticking on CLOCK_MONOTONIC from ``epoch`` until SIGTERM; then it prints how many
    ticks it ran and how many samples each subscription got from ``SETTLE_S`` after the epoch on, when every
    skeleton is up (a floor only counts if the messages flowed)."""
    from swarmshape.protocol import Keys
    from swarmshape.ring import CountingRing
    from swarmshape.transport import ZenohOptions, close_within, install_stop_handlers, latest_value_qos, lean_runtime

    lean_runtime()
    stop = threading.Event()
    install_stop_handlers(stop)
    sc = load(scenario)
    keys, dt, latest = Keys(sc.name), 1.0 / sc.rate_hz, latest_value_qos(False)
    session = ZenohOptions(mode="client", connect=[endpoint]).open()
    if role == "world":
        rings = [CountingRing(64)]
        _subs = [session.declare_subscriber(keys.cmd("*"), rings[0])]  # held as long as the session
        pubs = [(session.declare_publisher(keys.clock, **latest), b"c" * sizes["clock"])]
        pubs += [(session.declare_publisher(keys.state(r), **latest), b"s" * sizes["state"]) for r in sc.ids]
        lead = 0.0
    else:
        heard = [keys.clock, keys.state(rid), *(keys.consensus(j) for j in sc.neighbours(rid))]
        rings = [CountingRing(8) for _ in heard]
        _subs = [session.declare_subscriber(key, ring) for key, ring in zip(heard, rings, strict=True)]
        pubs = [(session.declare_publisher(keys.cmd(rid), **latest), b"m" * sizes["cmd"]),
                (session.declare_publisher(keys.consensus(rid), **latest), b"x" * sizes["consensus"]),
                (session.declare_publisher(keys.telemetry(rid)), b"t" * sizes["telemetry"])]
        lead = dt / 10  # an agent ticks once the world's tick is out, as on the world's clock
    k = max(0, math.ceil((time.monotonic() - epoch) / dt))  # a process up late does not catch up in a burst
    count_from, counted = max(k, math.ceil(SETTLE_S / dt)), [0] * len(rings)
    while not stop.wait(max(0.0, epoch + k * dt + lead - time.monotonic())):
        if k == count_from:
            counted = [ring.arrived for ring in rings]
        for ring in rings:
            ring.take()
        for pub, payload in pubs:
            pub.put(payload)
        k += 1
    arrived = [ring.arrived - before for ring, before in zip(rings, counted, strict=True)]
    print(json.dumps({"ticks": k - count_from, "arrived": arrived}), flush=True)
    if not close_within(session, CLOSE_BOUND_S):  # what it had to say is said; a close held up by the router
        os._exit(0)  # (every skeleton closing at once) must not hold the bench


def _report(name: str, out: str) -> dict[str, Any]:
    """A skeleton's last line: its ticks and arrivals (it prints them as it stops)."""
    try:
        said = json.loads(out.strip().splitlines()[-1])
        return {"ticks": int(said["ticks"]), "arrived": [int(a) for a in said["arrived"]]}
    except (IndexError, KeyError, TypeError, ValueError):
        tail = out[-200:]
        raise RuntimeError(f"bench: skeleton {name} did not report its counts as it stopped ({tail!r})") from None


def bench_floor(scenario: str | None, duration_s: float = 20.0) -> dict[str, Any]:
    """The skeleton swarm of ``scenario`` for ``duration_s`` of CPU window; returns one row of numbers."""
    sc = load(scenario)
    sizes = message_sizes(sc)
    with local_router() as (endpoint, router):
        epoch = time.monotonic() + SETTLE_S
        common = ["--connect", endpoint, "--epoch", repr(epoch), "--sizes", json.dumps(sizes)]
        if scenario is not None:
            common += ["--scenario", scenario]
        skeletons: dict[str, subprocess.Popen] = {}
        try:
            for name, role, rid in [("world", "world", 0), *((f"agent{r}", "agent", r) for r in sc.ids)]:
                skeletons[name] = subprocess.Popen([sys.executable, "-m", "swarmshape.bench.floor", "--role",
                                                    role, "--id", str(rid), *common], stdout=subprocess.PIPE, text=True)
            procs = {"router": router, **skeletons}
            time.sleep(2 * SETTLE_S)  # the CPU window starts once every skeleton has ticked for a while
            load0 = os.getloadavg()[0]
            t0, c0 = time.monotonic(), {n: cpu_s(p.pid) for n, p in procs.items()}
            time.sleep(duration_s)
            t1, c1 = time.monotonic(), {n: cpu_s(p.pid) for n, p in procs.items()}
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                raise RuntimeError(f"bench: skeleton processes {dead} exited early (exit codes "
                                   f"{[procs[n].returncode for n in dead]})")
            for p in skeletons.values():  # all at once: one ticking on alone would count what the others no longer send
                p.send_signal(signal.SIGTERM)
            said = {n: _report(n, p.communicate(timeout=20)[0]) for n, p in skeletons.items()}
        finally:
            for p in skeletons.values():
                p.kill()
                p.wait(10)
    # each subscription gets one sample per tick of its sender; the world's, one per agent
    heard = [min(a / max(1, s["ticks"] * (len(sc.ids) if n == "world" else 1)) for a in s["arrived"])
             for n, s in said.items()]
    cores = {n: (c1[n] - c0[n]) / (t1 - t0) for n in procs if c0[n] is not None and c1[n] is not None}
    agent = float(np.mean([v for n, v in cores.items() if n.startswith("agent")]))
    return {"case": f"floor:{sc.name}", "robots": len(sc.robots), "rate_hz": sc.rate_hz, "load_avg": round(load0, 2),
            "cpu_window_s": round(t1 - t0, 1), "message_bytes": sizes,
            "agent_cpu_pct": round(100 * agent, 2), "agent_cpu_ms_per_tick": round(1e3 * agent / sc.rate_hz, 3),
            "world_cores": round(cores["world"], 3), "router_cores": round(cores["router"], 3),
            "all_processes_cores": round(sum(cores.values()), 3),
            "received_share_min": round(min(heard), 3)}


def main() -> int:
    p = argparse.ArgumentParser(description="one skeleton process of swarm bench --floor")
    p.add_argument("--role", choices=("world", "agent"), required=True)
    p.add_argument("--id", type=int, default=0)
    p.add_argument("--connect", required=True)
    p.add_argument("--scenario")
    p.add_argument("--epoch", type=float, required=True)
    p.add_argument("--sizes", type=json.loads, required=True)
    a = p.parse_args()
    _skeleton(a.role, a.connect, a.scenario, a.id, a.epoch, a.sizes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
