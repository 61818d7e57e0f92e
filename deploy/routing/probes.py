"""Whether the network path from another host's router is clear: probes, datagrams outside zenoh.

A router's beats (deploy/routing/beats.py) travel inside zenoh, so when they stop the router cannot tell a
path that loses packets (the beats stall and come back by themselves) from a clear path on a transport that
no longer carries them (a pair of routers deaf after heavy loss: declarations lost, or TCP backed off for
seconds after the loss ended). Probes tell them apart. Each router sends :data:`PROBES_PER_BEAT` small UDP
datagrams to every router it links to with each beat, on a socket of its own; a path is *clear* while at most
:data:`CLEAR_LOST` of the last :data:`CLEAR_WINDOW` probes from that router were lost and the newest is
fresh. A router whose path is clear and whose beats have stopped is deaf: the router starts afresh within
about a second of a loss's end instead of the beats' 10 s.

Probes carry nothing but a sequence number, signed: a router draws a random key per process and gives it to
the others in its beats (inside zenoh, so in a secured swarm under TLS). A probe whose signature or sequence
number does not fit (forged, replayed, from an older process) is dropped and counted. What a probe can do is
bounded: it can only make a path look clear, and a path's clearness starts a router afresh only while that
router's beats are already silent on a linked transport.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import socket
from typing import Annotated

import msgspec

from swarmshape.transport import endpoint_address

PROBES_PER_BEAT = 3  # 30 a second: under 30 % loss, 29 of 30 get through once in 3000 windows
CLEAR_WINDOW = 30  # the probes a clear path is judged on (the last second's)
CLEAR_LOST = 1  # of which at most this many may be lost
PROBE_LATE_S = 0.5  # a path whose newest probe is older is not clear (the sender stopped, or every probe is lost)
MAX_DATAGRAMS = 256  # read per beat at most; the rest waits in the socket's buffer, which the kernel bounds
MAX_KEYS = 64  # other routers' keys kept (as many as a beat lists transports)
_ID_BYTES, _KEY_BYTES, _MAC_BYTES = 8, 16, 16


class ProbeKey(msgspec.Struct, array_like=True, forbid_unknown_fields=True):
    """What a router's beat says of its probes: the UDP port they come from and go to, and how they are signed."""

    port: Annotated[int, msgspec.Meta(ge=1, le=65535)]
    id: Annotated[bytes, msgspec.Meta(min_length=_ID_BYTES, max_length=_ID_BYTES)]
    key: Annotated[bytes, msgspec.Meta(min_length=_KEY_BYTES, max_length=_KEY_BYTES)]


class _Probe(msgspec.Struct, array_like=True, forbid_unknown_fields=True):
    id: Annotated[bytes, msgspec.Meta(min_length=_ID_BYTES, max_length=_ID_BYTES)]
    seq: Annotated[int, msgspec.Meta(ge=0, le=2**62)]
    mac: Annotated[bytes, msgspec.Meta(min_length=_MAC_BYTES, max_length=_MAC_BYTES)]


_decoder = msgspec.msgpack.Decoder(_Probe)
_encode = msgspec.msgpack.Encoder().encode


def _mac(key: bytes, pid: bytes, seq: int) -> bytes:
    return hmac.digest(key, pid + seq.to_bytes(8, "big"), hashlib.sha256)[:_MAC_BYTES]


class ProbeSender:
    """This router's probes: its key, and the next sequence number."""

    def __init__(self, port: int) -> None:
        self.key = ProbeKey(port, os.urandom(_ID_BYTES), os.urandom(_KEY_BYTES))
        self._seq = 0

    def next(self) -> list[bytes]:
        """The datagrams of one beat, the same for every router it goes to."""
        out = [_encode(_Probe(self.key.id, s, _mac(self.key.key, self.key.id, s)))
               for s in range(self._seq, self._seq + PROBES_PER_BEAT)]
        self._seq += PROBES_PER_BEAT
        return out


class _Path:
    __slots__ = ("zid", "key", "port", "high", "mask", "at")

    def __init__(self, zid: str, key: ProbeKey) -> None:
        self.zid, self.key, self.port = zid, key.key, key.port
        self.high, self.mask, self.at = -1, 0, -1e18  # highest sequence number heard; bit i: high - i heard; when
        # the last probe came (a key not heard from yet is the first a new one replaces)


class ProbeWatch:
    """The probes heard from each router whose key its beats gave; :meth:`clear` names the routers whose path
    is clear now.

    A key is a router process's for its whole life, so it is kept when a transport to that router closes: after
    a partition, the end that made a new transport, on which the other's beats may never come, still probes the
    end that kept the old one, which then judges it. At most :data:`MAX_KEYS` are kept; a new one beyond them
    replaces the one heard from least recently."""

    def __init__(self) -> None:
        self._paths: dict[bytes, _Path] = {}  # probe id -> that router's path

    def learn(self, zid: str, key: ProbeKey) -> None:
        """A beat of ``zid`` gave its probes' key (each of its beats does; a new one replaces the last)."""
        path = self._paths.get(key.id)
        if path is not None and path.zid == zid and path.key == key.key and path.port == key.port:
            return
        for pid in [pid for pid, p in self._paths.items() if p.zid == zid or pid == key.id]:
            del self._paths[pid]
        if len(self._paths) >= MAX_KEYS:
            del self._paths[min(self._paths, key=lambda pid: self._paths[pid].at)]
        self._paths[key.id] = _Path(zid, key)

    def ports(self) -> dict[str, int]:
        """The UDP port of each known router's probes, where this router's go."""
        return {p.zid: p.port for p in self._paths.values()}

    def heard(self, payload: bytes, now: float) -> str | None:
        """A datagram came to the probe socket: None if it is a probe of a known router, new and signed right,
        else why it is dropped (the caller counts it): ``malformed``, ``unknown`` (no beat gave its key yet, or
        it is a stranger's), ``forged`` (its signature does not fit) or ``replayed`` (heard already, or older
        than the window)."""
        try:
            probe = _decoder.decode(payload)
        except msgspec.DecodeError:
            return "malformed"
        path = self._paths.get(probe.id)
        if path is None:
            return "unknown"
        if not hmac.compare_digest(probe.mac, _mac(path.key, probe.id, probe.seq)):
            return "forged"
        if probe.seq > path.high:
            path.mask = ((path.mask << min(probe.seq - path.high, CLEAR_WINDOW)) | 1) & ((1 << CLEAR_WINDOW) - 1)
            path.high = probe.seq
        else:
            bit = 1 << (path.high - probe.seq) if path.high - probe.seq < CLEAR_WINDOW else 0
            if not bit or path.mask & bit:
                return "replayed"
            path.mask |= bit  # one that came late, behind a newer one
        path.at = now
        return None

    def clear(self, now: float) -> set[str]:
        """The routers whose path here is clear: their newest probe fresh, at most CLEAR_LOST of their last
        CLEAR_WINDOW lost."""
        return {p.zid for p in self._paths.values()
                if now - p.at <= PROBE_LATE_S and p.mask.bit_count() >= CLEAR_WINDOW - CLEAR_LOST}


def probe_socket(listen: str) -> socket.socket:
    """A non-blocking UDP socket on the address of the router's ``listen`` endpoint, on a port of the system's
    choosing (the beats tell it)."""
    host, _ = endpoint_address(listen)
    family, _, _, _, addr = socket.getaddrinfo(host, 0, type=socket.SOCK_DGRAM)[0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    sock.bind(addr)
    sock.setblocking(False)
    return sock
