"""A hostile client of a running swarm: the well-formed messages with hostile values of issue 9, floods at a stated
rate, fuzz, and the processes' memory and counters to judge the effects by.

Messages are packed by hand (msgpack), not through the validating encoder: a hostile peer does not use it.
"""

from __future__ import annotations

import ast
import contextlib
import random
import re
import time
from collections import Counter
from pathlib import Path

import msgpack
import zenoh

from swarmshape.protocol import N_CHANNELS, SCHEMA_VERSION, Keys

V = SCHEMA_VERSION


def pack(**m) -> bytes:
    return msgpack.packb({"v": V, "seq": 1, **m}, use_bin_type=True)


def consensus(rid: int, k: int, start_k: int | None = None) -> bytes:
    return pack(t=0.0, id=rid, k=k, gamma=[0.0] * N_CHANNELS, degree=1, edges={}, peers={}, start_k=start_k)


def telemetry(rid: int, k: int, stats: dict | None = None) -> bytes:
    """Robot ``rid``'s telemetry of tick ``k`` at 50 Hz, with these ``stats`` (none by default)."""
    z6, z5 = [0.0] * 6, [0.0] * 5
    return pack(t=k / 50, id=rid, k=k, estimate=z5, gamma=z6, z=z6, q=[0.0, 0.0], q_ref=[0.0, 0.0], speed=0.0,
                steer_rate=0.0, heading=0.0, steering=0.0, mode="tracking", neighbours=[], stats=stats or {},
                mission_t=k / 50, zeta=z5)


def state(rid: int, t: float) -> bytes:
    return pack(t=t, id=rid, x=0.0, y=0.0, heading=0.0, steering=0.0, source="world")


def event(kind: str, detail: dict, t: float = 0.0) -> bytes:
    return pack(t=t, kind=kind, detail=detail)


def nested(depth: int) -> dict:
    m: dict = {"leaf": 1}
    for _ in range(depth - 1):
        m = {"d": m}
    return m


def mission(trajectory: dict) -> bytes:
    return pack(t=0.0, trajectory=trajectory)


def clock(t: float, speed: float = 1.0) -> bytes:
    return pack(t=t, speed=speed)


def vehicle(rid: int, ok: bool) -> bytes:
    return pack(t=time.time(), id=rid, heartbeat_ok=ok, mode="GUIDED", armed=True)


def big_waypoints(start: float, nbytes: int = 57_000) -> dict:
    n = nbytes // 20
    return {"kind": "waypoints", "start": start, "points": [[float(i), float(i % 7)] for i in range(n)]}


def subscribed_keys(keys: Keys, ids: list[int]) -> list[str]:
    """Every key a process of the swarm subscribes to (27 for six robots)."""
    out = [keys.mission, keys.clock, keys.radio, keys.events]
    for r in ids:
        out += [keys.state(r), keys.cmd(r), keys.consensus(r), keys.telemetry(r)]
    return out[:27] if len(out) > 27 else out


def fuzz_payload(rng: random.Random) -> bytes:
    """Malformed: random bytes, a truncated message, a map of the wrong types, or a wrong schema version."""
    choice = rng.randrange(4)
    if choice == 0:
        return rng.randbytes(rng.randrange(1, 200))
    if choice == 1:
        return consensus(1, 5)[: rng.randrange(1, 20)]
    if choice == 2:
        return msgpack.packb({"v": V, "t": "now", "seq": -1, "id": [1], "k": None})
    return msgpack.packb({"v": V + 7, "t": 0.0})


class Flood:
    """Puts ``payload`` on ``key`` at ``rate`` samples per second for ``seconds``; returns how many were put."""

    @staticmethod
    def run(session: zenoh.Session, key: str, payload, rate: float, seconds: float) -> int:
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)  # all put arrive
        n, t0 = 0, time.monotonic()
        try:
            while (el := time.monotonic() - t0) < seconds:
                due = int(el * rate)
                while n < due:
                    pub.put(payload(n) if callable(payload) else payload)
                    n += 1
                time.sleep(0.002)
        finally:
            pub.undeclare()
        return n


def rss_mb(pid: int) -> float:
    """Resident memory of a process (MB), from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for {pid}")


def memory(dep) -> dict[str, float]:
    """RSS of every live process of a deployment, by name."""
    out = {}
    for p in dep.procs:
        if p.popen.poll() is None:
            with contextlib.suppress(OSError, RuntimeError):  # it ended meanwhile
                out[p.name] = rss_mb(p.popen.pid)
    return out


_DROPPED = re.compile(r"dropped (\{[^}]*\})")
_RECEIVED = re.compile(r"received (\{[^}]*\}), dropped")


def _last_counter(pattern: re.Pattern, log: Path) -> Counter:
    found = pattern.findall(log.read_text(errors="replace"))
    assert found, f"{log}: the agent did not log its counters (did it stop cleanly?)"
    return Counter(ast.literal_eval(found[-1]))


def agent_drops(log: Path) -> Counter:
    """The drops an agent counted by reason, from the line it logs when it stops."""
    return _last_counter(_DROPPED, log)


def agent_received(log: Path) -> Counter:
    """The messages an agent accepted by kind, from the same line."""
    return _last_counter(_RECEIVED, log)


_STATS = re.compile(r"stopped after (\d+) ticks; (\{[^}]*\})")


def agent_stats(log: Path) -> tuple[int, dict]:
    ticks, stats = _STATS.findall(log.read_text(errors="replace"))[-1]
    return int(ticks), ast.literal_eval(stats)


def forged_skips(rid: int, k: int, n: int) -> bytes:
    """Robot ``rid``'s telemetry of tick ``k`` claiming it skipped ``n`` ticks so far (issue 33: to slow the world)."""
    return telemetry(rid, k, stats={"skipped": n})


def issue_33_attacks(put, keys: Keys, ids: list[int], now) -> dict[str, int]:
    """Issue 33's one-message attacks, sent through ``put(key, payload)``; ``now()`` is the swarm's clock as the
    attacker hears it. Returns what was sent, by attack. Takes about 3 s."""
    sent = Counter()
    put(keys.clock, clock(now() + 0.5, 1000.0))  # one sample 0.5 s ahead at speed 1000
    sent["clock_speed"] += 1
    t = now()
    for n in range(60):  # a ratchet: each 0.45 s ahead of the one before
        put(keys.clock, clock(t + 0.45 * (n + 1) + 0.02 * n))
        sent["clock_ratchet"] += 1
        time.sleep(0.02)
    for n in range(1200):  # robot 3's telemetry claiming every tick skipped, at 1000/s
        k = round(now() * 50)
        put(keys.telemetry(3), forged_skips(3, k, 10**6 + n))
        sent["telemetry_skips"] += 1
        if n % 10 == 0:
            time.sleep(0.01)
    k = round(now() * 50)
    for rid in ids:  # telemetry and states for past ticks, with values far from the truth
        for back in (100, 50, 10):
            put(keys.telemetry(rid), pack(**{**msgpack.unpackb(telemetry(rid, k - back), raw=False),
                                             "gamma": [99.0] * 6, "q": [99.0, 99.0]}))
            put(keys.state(rid), pack(t=(k - back) / 50, id=rid, x=99.0, y=99.0, heading=0.0, steering=0.0,
                                      source="world"))
            sent["past_ticks"] += 1
    return sent
