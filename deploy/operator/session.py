"""What the operator's commands share (``swarm mission``, ``swarm stop``, ``swarm resume``): a session as the
``operator`` identity and an order published reliably, in copies, once some process of the swarm listens."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from swarmshape.security import secured
from swarmshape.transport import ZenohOptions

OPERATOR = "operator"  # the one identity that may send missions and stops (swarmshape/security.py)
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
