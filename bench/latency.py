"""``swarm bench --latency``: the one-way latency of a consensus message from one agent process to another, against
bare zenoh-python, measured in the same run.

Both paths have a swarm's topology (two client processes of one zenoh router on loopback) and the agents' QoS
(best-effort). The bare path puts 8 bytes. The agent path puts a consensus message as an agent does (``protocol.
encode`` of a message of the paper's size) and the receiver decodes and checks it as the agent's receive path does
(``protocol.decode``). Linux shares CLOCK_MONOTONIC between processes, so the one-way time is the receiver's clock
at decode minus the sender's stamp. The paths alternate in rounds, so that the machine's load falls on both alike.
"""

from __future__ import annotations

import argparse
import struct
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
import zenoh

from swarmshape import protocol
from swarmshape.transport import ZenohOptions

MODES = ("zenoh", "agent")
KEY = "swarm/bench/robot/1/consensus"


def send(mode: str, connect: str, count: int, rate_hz: float) -> None:
    """The sending process: ``count`` messages at ``rate_hz``, each stamped with CLOCK_MONOTONIC; on the agent's
    path, robot 1's consensus message of the paper's scenario (three neighbours, the edges it owns)."""
    from swarmshape.scenario import load

    from .floor import first_tick_messages

    body = first_tick_messages(load(None))["consensus"]
    with ZenohOptions(mode="client", connect=[connect]).open() as session:
        pub = session.declare_publisher(KEY, reliability=zenoh.Reliability.BEST_EFFORT)
        time.sleep(0.5)  # the router's routes to the receiver, declared before this process started
        next_t = time.monotonic()
        for n in range(1, count + 1):
            stamp = time.monotonic()
            bare = mode == "zenoh"
            pub.put(struct.pack("<d", stamp) if bare else protocol.encode("consensus", {**body, "t": stamp, "seq": n}))
            next_t += 1.0 / rate_hz
            time.sleep(max(0.0, next_t - time.monotonic()))
        time.sleep(0.2)  # the last ones on their way before the session closes


def bench_latency(rounds: int = 3, count: int = 150, rate_hz: float = 50.0) -> dict[str, Any]:
    """``rounds`` rounds of each path, alternating, ``count`` messages each; returns one row of numbers (us)."""
    from .processes import local_router

    got: dict[str, list[float]] = {m: [] for m in MODES}
    mode = ["zenoh"]
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if mode[0] == "zenoh":
            stamp = struct.unpack("<d", payload)[0]
        else:
            stamp = protocol.decode("consensus", payload, sender=1)["t"]
        delay = time.monotonic() - stamp
        with lock:
            got[mode[0]].append(delay)

    with local_router() as (endpoint, _), ZenohOptions(mode="client", connect=[endpoint]).open() as session:
        sub = session.declare_subscriber(KEY, on_sample)
        for _ in range(rounds):
            for m in MODES:
                mode[0] = m
                subprocess.run([sys.executable, "-m", "swarmshape.bench.latency", "--send", m,
                                "--connect", endpoint, "--count", str(count), "--rate", str(rate_hz)],
                               check=True, timeout=60)
        sub.undeclare()
    row: dict[str, Any] = {"case": "latency", "rate_hz": rate_hz, "sent_per_path": rounds * count}
    for m in MODES:
        d = np.array(got[m]) * 1e6
        row[f"{m}_received"] = len(d)
        row[f"{m}_p50_us"] = round(float(np.percentile(d, 50)), 1) if len(d) else None
        row[f"{m}_p99_us"] = round(float(np.percentile(d, 99)), 1) if len(d) else None
    if row["zenoh_p50_us"] and row["agent_p50_us"]:
        row["ratio_p50"] = round(row["agent_p50_us"] / row["zenoh_p50_us"], 2)
        row["ratio_p99"] = round(row["agent_p99_us"] / row["zenoh_p99_us"], 2)
    return row


def main() -> int:
    p = argparse.ArgumentParser(description="the sending side of swarm bench --latency")
    p.add_argument("--send", choices=MODES, required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--count", type=int, default=150)
    p.add_argument("--rate", type=float, default=50.0)
    a = p.parse_args()
    send(a.send, a.connect, a.count, a.rate)
    return 0


if __name__ == "__main__":
    sys.exit(main())
