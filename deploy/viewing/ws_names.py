"""Both names of the Foxglove WebSocket protocol on one port, in front of the Foxglove SDK's server.

The SDK's server (foxglove-sdk 0.30) accepts only the subprotocol name ``foxglove.sdk.v1`` and refuses with HTTP
400 a client that offers only ``foxglove.websocket.v1``, the protocol's first name (the default of the official
``@foxglove/ws-protocol`` client, of Lichtblick before its sdk.v1 support, of roslibjs-foxglove). The two are the
same protocol today, and the SDK has no setting for another name. So ``swarm view`` serves its port through this
proxy: it reads a client's HTTP upgrade request, and if the client offers the first name only, asks the SDK's
server (on a loopback port of its own) for ``foxglove.sdk.v1`` and answers the client with the name it offered.
The WebSocket accept key depends on the client's key alone, not on the subprotocol, so the handshake stays valid;
after it, bytes pass both ways unchanged. A client that offers ``foxglove.sdk.v1`` passes unchanged.

Bounded: a request head of at most MAX_HEAD_BYTES, read within HEAD_TIMEOUT_S; at most MAX_CLIENTS connections;
each direction waits for the other end to take what it was sent before it reads more.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading

SDK_NAME = "foxglove.sdk.v1"
FIRST_NAME = "foxglove.websocket.v1"
MAX_HEAD_BYTES = 16 * 1024
HEAD_TIMEOUT_S = 10.0
MAX_CLIENTS = 32
CHUNK = 64 * 1024
_END = b"\r\n\r\n"
_HEADER = "sec-websocket-protocol"


def offered(head: bytes) -> list[str]:
    """The subprotocol names an HTTP upgrade request offers, in order (every Sec-WebSocket-Protocol line)."""
    names = []
    for line in head.decode("latin-1").split("\r\n")[1:]:
        field, sep, value = line.partition(":")
        if sep and field.strip().lower() == _HEADER:
            names += [n.strip() for n in value.split(",") if n.strip()]
    return names


def _with_protocol(head: bytes, name: str) -> bytes:
    """``head`` with its Sec-WebSocket-Protocol lines replaced by one naming ``name``."""
    lines = head.decode("latin-1").split("\r\n")
    kept = [line for line in lines if line.partition(":")[0].strip().lower() != _HEADER]
    at = len(kept) - 2  # before the empty lines that end the head
    return "\r\n".join([*kept[:at], f"Sec-WebSocket-Protocol: {name}", *kept[at:]]).encode("latin-1")


class NameProxy:
    """Listen on ``host:port`` and forward to the SDK's server on ``127.0.0.1:upstream_port``, in a thread of its
    own (``start`` returns once it listens; ``port`` is then the port it got)."""

    def __init__(self, host: str, port: int, upstream_port: int):
        self.host, self.port, self.upstream_port = host, port, upstream_port
        self.clients = 0
        self.translated = 0  # connections that offered only the first name
        self.failed = 0  # refused (over MAX_CLIENTS, a request head too long or too slow) or ended by an error
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="ws-names", daemon=True)
        self._server: asyncio.Server | None = None

    def start(self) -> None:
        self._thread.start()
        self._server = asyncio.run_coroutine_threadsafe(
            asyncio.start_server(self._serve, self.host, self.port, limit=MAX_HEAD_BYTES), self._loop).result()
        self.port = self._server.sockets[0].getsockname()[1]

    def stop(self) -> None:
        async def close() -> None:
            self._server.close()
            for task in asyncio.all_tasks() - {asyncio.current_task()}:
                task.cancel()

        if self._server is not None:
            asyncio.run_coroutine_threadsafe(close(), self._loop).result(5.0)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        if not self._thread.is_alive():
            self._loop.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        upstream = None
        try:
            if self.clients >= MAX_CLIENTS:
                self.failed += 1
                return
            self.clients += 1
            try:
                head = await asyncio.wait_for(reader.readuntil(_END), HEAD_TIMEOUT_S)
                names = offered(head)
                alias = FIRST_NAME if FIRST_NAME in names and SDK_NAME not in names else None
                up_reader, upstream = await asyncio.open_connection("127.0.0.1", self.upstream_port,
                                                                    limit=MAX_HEAD_BYTES)
                upstream.write(head if alias is None else _with_protocol(head, SDK_NAME))
                answer = await asyncio.wait_for(up_reader.readuntil(_END), HEAD_TIMEOUT_S)
                if alias is not None and SDK_NAME in offered(answer):
                    answer = _with_protocol(answer, alias)
                    self.translated += 1
                writer.write(answer)
                await asyncio.gather(_pipe(reader, upstream), _pipe(up_reader, writer))
            finally:
                self.clients -= 1
        except (TimeoutError, asyncio.LimitOverrunError, asyncio.IncompleteReadError, ConnectionError, OSError):
            self.failed += 1
        finally:
            for w in (writer, upstream):
                if w is not None:
                    w.close()


async def _pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
    """Copy until ``src`` ends, then end ``dst``; a write waits until ``dst`` has taken the one before."""
    try:
        while chunk := await src.read(CHUNK):
            dst.write(chunk)
            await dst.drain()
    finally:
        if not dst.is_closing() and dst.can_write_eof():
            with contextlib.suppress(OSError):  # the other end is gone already
                dst.write_eof()
