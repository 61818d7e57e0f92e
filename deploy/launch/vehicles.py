"""Bridged vehicles in ``swarm run``: what each bridge is told, and waiting until every one can move.

The scenario's vehicle table (a robot's own, where it has one) is what the agent's model uses, so it is
what the bridge enforces: the same wheelbase, speed, steering and steering-rate limits reach both.
The mission clock (the world) starts only once every bridge reports its vehicle ``ready`` (armed, in
the bridge's control): a rover still arming would stand still while its agent counts as tracking and
the simulated robots race ahead. Progress and the vehicle's refusals are shown while waiting.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh

from swarmshape import protocol
from swarmshape.protocol import Keys
from swarmshape.scenario import Robot, Scenario
from swarmshape.security import secured
from swarmshape.transport import ZenohOptions

READY_TIMEOUT_S = 150.0  # above the bridge's own start-up bounds (connect 30 s, GUIDED 30 s, arming 90 s)
_REPORT_S = 10.0


class VehiclesNotReadyError(RuntimeError):
    """A bridged vehicle did not become able to move before the mission clock."""


def bridge_args(sc: Scenario, r: Robot, endpoint: str) -> list[str]:
    """The ``swarm bridge`` arguments for bridged robot ``r``: its link, the swarm's datum and its vehicle limits."""
    assert r.mavlink is not None
    v = sc.vehicle_of(r.id)
    datum = ",".join(f"{x:.9f}" for x in sc.datum)
    return ["bridge", "--id", str(r.id), "--mavlink", r.mavlink, "--name", sc.name, "--connect", endpoint,
            f"--datum={datum}", "--arm", "--wheelbase", repr(v.wheelbase), "--max-speed", repr(v.max_speed),
            "--max-steer", repr(math.degrees(v.max_steering)),
            "--max-steer-rate", repr(math.degrees(v.max_steering_rate))]


def wait_until_ready(sc: Scenario, endpoint: str, alive: Callable[[int], str | None], say: Callable[[str], None],
                     stop: threading.Event, timeout_s: float = READY_TIMEOUT_S,
                     keys_dir: Path | None = None) -> float:
    """Block until every bridged robot's vehicle status says ``ready`` (or driving); returns the seconds waited.

    ``alive(rid)`` returns None while robot ``rid``'s bridge process runs, else why it is gone (its exit and last
    log lines). Raises VehiclesNotReadyError on a dead bridge, a stop request or the timeout, naming each vehicle's
    state and last refusal. ``keys_dir``: the swarm's keys folder; the wait then joins over TLS as a read-only observer
    (the recorder's identity, as the run's supervisor does).
    """
    bridged = [r.id for r in sc.robots if r.mavlink is not None]
    if not bridged:
        return 0.0
    keys, t0 = Keys(sc.name), time.monotonic()
    seen: dict[int, tuple[str, str]] = {}
    say(f"run: waiting for the bridged vehicle(s) of robot(s) {bridged} to be ready (up to {timeout_s:g} s; SITL "
        "takes about 45 s after boot)")
    with secured(ZenohOptions(mode="client", connect=[endpoint]), keys_dir, "recorder").open() as session:
        subs = {rid: session.declare_subscriber(keys.vehicle_status(rid), zenoh.handlers.RingChannel(64))
                for rid in bridged}
        next_report = t0 + _REPORT_S
        try:
            while True:
                for rid, sub in subs.items():
                    while (s := sub.try_recv()) is not None:
                        state = _state(s, rid)
                        if state is not None and state != seen.get(rid):
                            seen[rid] = state
                            say(f"run: robot {rid}: vehicle {_describe(state)}")
                waiting = [rid for rid in bridged if seen.get(rid, ("",))[0] not in protocol.VEHICLE_CAN_MOVE]
                waited = time.monotonic() - t0
                if not waiting:
                    say(f"run: every bridged vehicle is ready after {waited:.1f} s; starting the mission clock")
                    return waited
                for rid in waiting:
                    gone = alive(rid)
                    if gone is not None:
                        raise VehiclesNotReadyError(f"the bridge of robot {rid} ended before its vehicle was ready: "
                                                    f"{gone}")
                status = "; ".join(f"robot {rid}: {_describe(seen.get(rid, ('no status yet', '')))}"
                                   for rid in waiting)
                if stop.is_set():
                    raise VehiclesNotReadyError(f"stopped while waiting for the vehicles ({status})")
                if waited >= timeout_s:
                    raise VehiclesNotReadyError(f"vehicle(s) not ready after {timeout_s:g} s: {status}")
                if time.monotonic() >= next_report:
                    next_report += _REPORT_S
                    say(f"run: still waiting ({waited:.0f} s): {status}")
                stop.wait(0.2)
        finally:
            for sub in subs.values():
                sub.undeclare()


def _state(sample: Any, rid: int) -> tuple[str, str] | None:
    with contextlib.suppress(protocol.ProtocolError):
        m = protocol.decode("vehicle", sample.payload.to_bytes(), sender=rid)
        ready = m.get("ready", "ready" if m["heartbeat_ok"] else "connecting")
        return str(ready), str(m.get("refusal", ""))
    return None


def _describe(state: Sequence[str]) -> str:
    ready, refusal = state
    why = f" (last refusal: {refusal})" if refusal and ready not in protocol.VEHICLE_CAN_MOVE else ""
    return protocol.printable(ready + why)
