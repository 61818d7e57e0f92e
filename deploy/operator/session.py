"""What the operator's commands share (``swarm mission``, ``swarm stop``, ``swarm resume``, ``swarm clear``): a
session as the ``operator`` identity, an order published reliably, in copies, once some process of the swarm
listens, and the agents' word that they took it (their telemetry). In a secured swarm the operator may only
publish; it reads as the recorder (read-only) when the recorder's certificate is in the keys folder, and
otherwise says that it could not confirm."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import zenoh

from swarmshape import protocol
from swarmshape.protocol import Keys, ProtocolError
from swarmshape.security import Credentials, secured
from swarmshape.transport import ZenohOptions

OPERATOR = "operator"  # the one identity that may send missions, stops and clears (swarmshape/security.py)
READER = "recorder"  # the read-only identity the confirmation reads telemetry as, in a secured swarm
COPIES = 4  # an order goes out this many times, all the same t and seq, so a receiver takes it once
COPY_SPAN_S = 0.3  # over this long
CONFIRM_S = 2.0  # default wait for the agents' word; an agent that took the order says so in its next tick
CONNECT_TIMEOUT_MS = 5000  # how long an operator's command tries its router before it says none is reachable
WAIT_SUBSCRIBERS_S = 5.0  # how long it waits for a subscriber of its key before it says the swarm is not there


def operator_options(connect: str, keys: Path | None, role: str = OPERATOR) -> ZenohOptions:
    """A command's client of router ``connect``, as identity ``role`` when the swarm has keys."""
    return secured(ZenohOptions(connect=[connect], extra_json5={"connect/timeout_ms": str(CONNECT_TIMEOUT_MS)}),
                   keys, role)


def open_session(options: ZenohOptions) -> zenoh.Session:
    """The session, or a TimeoutError that names the router (no traceback for the user: swarmshape/cli.py)."""
    try:
        return options.open()
    except zenoh.ZError as exc:
        why = str(exc).split(" at /", 1)[0]  # zenoh appends the place in its source
        raise TimeoutError(f"no router reachable at {', '.join(options.connect)} ({why})") from None


def publish_copies(session: zenoh.Session, key: str, payloads: Sequence[bytes], interval_s: float = 0.0,
                   wait_subscribers_s: float = WAIT_SUBSCRIBERS_S) -> float:
    """Put ``payloads`` on ``key`` in order, ``interval_s`` apart, reliably, once some process subscribes to it;
    raises TimeoutError when none does within ``wait_subscribers_s``. Copies because an order is rare and small and
    a receiver that missed one sample (a reconnecting link) must still get it. Returns when the first went out
    (``time.monotonic``)."""
    pub = session.declare_publisher(key, reliability=zenoh.Reliability.RELIABLE,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        deadline = time.monotonic() + wait_subscribers_s
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        if not pub.matching_status.matching:
            raise TimeoutError(f"nothing subscribes to {key} (is the swarm running, and is its router the one "
                               "this command connects to?)")
        first = time.monotonic()
        for n, payload in enumerate(payloads):
            if n and interval_s > 0:
                time.sleep(interval_s)
            pub.put(payload)
        return first
    finally:
        pub.undeclare()


def _reader(connect: str, keys: Path) -> ZenohOptions | None:
    """How to read the agents' telemetry in a secured swarm: as the recorder, if its certificate is in the keys
    folder (None: it is not)."""
    creds = Credentials(keys, READER)
    return operator_options(connect, keys, READER) if creds.cert.is_file() and creds.key.is_file() else None


def send_watching(name: str, ids: list[int], key: str, payload: bytes, connect: str, keys: Path | None,
                  confirm_s: float, took: Callable[[dict[str, Any]], bool]) -> dict[int, float] | None:
    """Publish ``payload`` on ``key`` in COPIES copies through router ``connect``, and wait up to ``confirm_s`` for
    each agent of ``ids`` to say in its telemetry's stats that it ``took`` it. Returns, for each agent that did,
    how long after the first copy it said so (s); None when there is no way to read them."""
    k = Keys(name)
    said: dict[int, float] = {}  # written in zenoh's thread, read here: single dict operations

    def on_telemetry(sample: zenoh.Sample) -> None:
        try:
            rid = k.robot_id(str(sample.key_expr))
            stats = protocol.decode("telemetry", sample.payload.to_bytes(), sender=rid)["stats"]
        except ProtocolError:
            return
        if rid in ids and rid not in said and took(stats):
            said[rid] = time.monotonic()

    with ExitStack() as stack:
        session = stack.enter_context(open_session(operator_options(connect, keys)))
        reader = session if keys is None else _reader(connect, keys)
        if isinstance(reader, ZenohOptions):
            reader = stack.enter_context(open_session(reader))
        tel = None if reader is None else reader.declare_subscriber(f"{k.prefix}/robot/*/telemetry", on_telemetry)
        t0 = publish_copies(session, key, [payload] * COPIES, COPY_SPAN_S / (COPIES - 1))
        if tel is None:
            return None
        deadline = t0 + confirm_s
        while len(said) < len(set(ids)) and time.monotonic() < deadline:
            time.sleep(0.02)
        tel.undeclare()
    return {rid: at - t0 for rid, at in sorted(said.items())}
