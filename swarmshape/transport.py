"""Zenoh session configuration shared by every process.

One topology everywhere: a zenoh router per host, every swarm process a client
of its host's router, routers connected to each other across hosts. Multicast
scouting is always off (endpoints are explicit), as ZENOH-NOTES.md advises.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field

import zenoh

_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+$")


class TransportError(ValueError):
    pass


def check_endpoint(endpoint: str) -> str:
    if not _ENDPOINT_RE.match(endpoint):
        raise TransportError(f"zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7447")
    return endpoint


@dataclass
class ZenohOptions:
    """How a process joins the swarm's zenoh network."""

    mode: str = "client"  # client | peer | router
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = field(default_factory=list)
    lease_ms: int = 3000  # how soon a silent peer's liveliness token is dropped (ZENOH-NOTES.md)
    extra_json5: dict[str, str] = field(default_factory=dict)

    def config(self) -> zenoh.Config:
        if self.mode not in ("client", "peer", "router"):
            raise TransportError(f"zenoh mode {self.mode!r} must be client, peer or router")
        for e in [*self.connect, *self.listen]:
            check_endpoint(e)
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "true" if self.mode != "client" else "false")
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("transport/link/tx/lease", str(int(self.lease_ms)))
        if self.mode == "client":
            # keep retrying the router rather than failing the open if it is a moment late
            conf.insert_json5("connect/timeout_ms", "10000")
        for k, v in self.extra_json5.items():
            conf.insert_json5(k, v)
        return conf

    def open(self) -> zenoh.Session:
        return zenoh.open(self.config())


def router_options(listen: str, connect: list[str] | None = None) -> ZenohOptions:
    return ZenohOptions(mode="router", listen=[listen], connect=list(connect or []))


def client_options(router: str) -> ZenohOptions:
    return ZenohOptions(mode="client", connect=[router])


def options_from_env(default_router: str = "tcp/127.0.0.1:7447") -> ZenohOptions:
    """Client options from ``SWARM_ZENOH_CONNECT`` (comma-separated endpoints) or the default router."""
    eps = [e.strip() for e in os.environ.get("SWARM_ZENOH_CONNECT", default_router).split(",") if e.strip()]
    return ZenohOptions(mode="client", connect=eps)


def install_stop_handlers(stop) -> None:
    """SIGTERM and SIGINT set ``stop`` so a process leaves its ``with session`` block and exits cleanly."""
    import signal

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
