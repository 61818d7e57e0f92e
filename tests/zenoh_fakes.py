"""Stand-ins for the few zenoh objects a handler reads, for tests that call a process's handlers directly."""

from __future__ import annotations


class Sample:
    """What a handler reads of a zenoh sample: its payload (``sample.payload.to_bytes()``)."""

    def __init__(self, data: bytes):
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class Ring:
    """A subscriber's ring holding the given payloads, drained as the processes drain theirs (try_recv until None)."""

    def __init__(self, *payloads: bytes):
        self._left = [Sample(p) for p in payloads]

    def try_recv(self) -> Sample | None:
        return self._left.pop(0) if self._left else None
