"""A packet delayer below every socket: nftables ``queue`` rules feed it, it holds each packet, then accepts it.

``python -m swarmshape.deploy.netlab.delay --queue N --params FILE [--seed K]`` runs inside a host's network
namespace (deploy/netlab/namespaces.py starts it with :meth:`NetnsLab.set_delay`). FILE holds
``GENERATION DELAY_S JITTER_S``; it is read at the start and again on SIGHUP, and each reading is acknowledged with
``delay: GENERATION ready`` (packets already held keep their due times). It binds netfilter queue ``N``
over a plain netlink socket (no libnetfilter_queue, no pip package: the messages are a few structs),
asks for the packets' metadata only (the payload stays in the kernel), and gives each packet the
verdict ``accept`` ``delay + U(-jitter, jitter)`` seconds after it arrived, never earlier (clamped
at zero). Verdicts go out in due order, which is not arrival order when there is jitter: the kernel
finds a queued packet by its id, so reordering is what a real jittery path does to the packets too.

On SIGTERM it accepts everything it still holds and prints how
many packets it delayed and how late (beyond their due time) it released them: a loaded machine makes
the delay longer, never shorter. If it dies, the queue has no listener and the rules' packets are
passed on undelayed (the rules use ``--queue-bypass``, so that starting and stopping it loses nothing);
the lab checks that it is still running when the delay is changed or cleared.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import heapq
import random
import select
import signal
import socket
import struct
import sys
import time
from pathlib import Path

NETLINK_NETFILTER = 12
SO_RCVBUFFORCE = 33
NFNL_SUBSYS_QUEUE = 3
NFQNL_MSG_PACKET, NFQNL_MSG_VERDICT, NFQNL_MSG_CONFIG = 0, 1, 2
NFQA_PACKET_HDR, NFQA_VERDICT_HDR = 1, 2
NFQA_CFG_CMD, NFQA_CFG_PARAMS, NFQA_CFG_QUEUE_MAXLEN = 1, 2, 3
NFQNL_CFG_CMD_BIND = 1
NFQNL_COPY_META = 1
NF_ACCEPT = 1
NLM_F_REQUEST, NLM_F_ACK = 1, 4
NLMSG_ERROR = 2
QUEUE_MAXLEN = 20000  # packets held at once; at the swarm's ~2000 packets/s and 0.1 s that is 10x headroom


def _attr(kind: int, payload: bytes) -> bytes:
    n = 4 + len(payload)
    return struct.pack("=HH", n, kind) + payload + b"\0" * (-n % 4)


def _msg(msg: int, queue: int, attrs: bytes, flags: int = NLM_F_REQUEST, seq: int = 0) -> bytes:
    body = struct.pack("=BBH", socket.AF_UNSPEC, 0, socket.htons(queue)) + attrs
    return struct.pack("=IHHII", 16 + len(body), (NFNL_SUBSYS_QUEUE << 8) | msg, flags, seq, 0) + body


def _verdict(queue: int, packet_id: int) -> bytes:
    return _msg(NFQNL_MSG_VERDICT, queue, _attr(NFQA_VERDICT_HDR, struct.pack("!II", NF_ACCEPT, packet_id)))


def _packet_ids(data: bytes, errors: list[int] | None = None) -> list[int]:
    """The ids of the queued packets announced in one netlink read. An error the kernel reports is raised,
    or, with ``errors``, appended to it (a verdict for a packet the kernel no longer holds: ENOENT)."""
    ids, off = [], 0
    while off + 16 <= len(data):
        length, kind = struct.unpack_from("=IH", data, off)
        if length < 16:
            break
        if kind == (NFNL_SUBSYS_QUEUE << 8) | NFQNL_MSG_PACKET:
            a = off + 16 + 4  # after nlmsghdr and nfgenmsg
            while a + 4 <= off + length:
                alen, akind = struct.unpack_from("=HH", data, a)
                if alen < 4:
                    break
                if akind & 0x7FFF == NFQA_PACKET_HDR:
                    ids.append(struct.unpack_from("!I", data, a + 4)[0])
                    break
                a += (alen + 3) & ~3
        elif kind == NLMSG_ERROR:
            code = -struct.unpack_from("=i", data, off + 16)[0]
            if code and errors is None:
                raise OSError(code, f"netfilter queue: {errno.errorcode.get(code, code)}")
            if code:
                errors.append(code)
        off += (length + 3) & ~3
    return ids


def bind(queue: int) -> socket.socket:
    """A netlink socket bound to netfilter queue ``queue``, metadata-only copies; raises if the kernel refuses."""
    sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_NETFILTER)
    sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 8 << 20)
    sock.bind((0, 0))
    for seq, attrs in enumerate((
            _attr(NFQA_CFG_CMD, struct.pack("!BBH", NFQNL_CFG_CMD_BIND, 0, 0)),
            _attr(NFQA_CFG_PARAMS, struct.pack("!IB", 0, NFQNL_COPY_META)),
            _attr(NFQA_CFG_QUEUE_MAXLEN, struct.pack("!I", QUEUE_MAXLEN))), start=1):
        sock.send(_msg(NFQNL_MSG_CONFIG, queue, attrs, NLM_F_REQUEST | NLM_F_ACK, seq))
        _packet_ids(sock.recv(65536))  # the ack; an error raises
    return sock


def _send(sock: socket.socket, verdicts: list[bytes]) -> None:
    """Verdicts, many to a datagram (fewer system calls), in chunks well below the socket's send buffer (the
    kernel handles a netlink message to it inside the send call, so a send never waits)."""
    for i in range(0, len(verdicts), 1000):
        sock.send(b"".join(verdicts[i:i + 1000]))


def _read_params(path: str) -> tuple[int, float, float]:
    gen, delay_s, jitter_s = Path(path).read_text().split()
    if not (float(delay_s) >= 0 and 0 <= float(jitter_s) <= float(delay_s)):
        raise ValueError(f"{path}: need delay >= jitter >= 0, got {delay_s} {jitter_s}")
    return int(gen), float(delay_s), float(jitter_s)


def run(queue: int, params: str, seed: int) -> int:
    rng = random.Random(seed)
    stopping, reload = [], [True]
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopping.append(True))
    signal.signal(signal.SIGHUP, lambda *_: reload.append(True))
    sock = bind(queue)
    sock.setblocking(False)
    held: list[tuple[float, int, int]] = []  # (due, arrival order, packet id)
    n = 0
    late: list[float] = []
    errors: list[int] = []
    delay_s = jitter_s = 0.0
    while not stopping:
        if reload:
            reload.clear()
            gen, delay_s, jitter_s = _read_params(params)
            print(f"delay: {gen} ready, queue {queue}, {delay_s * 1e3:g} ms +- {jitter_s * 1e3:g} ms",
                  file=sys.stderr, flush=True)
        wait = min(0.2, max(0.0, held[0][0] - time.monotonic())) if held else 0.2
        with contextlib.suppress(InterruptedError):
            select.select([sock], [], [], wait)
        while True:
            try:
                data = sock.recv(1 << 20)
            except BlockingIOError:
                break
            now = time.monotonic()
            for pid in _packet_ids(data, errors):
                n += 1
                heapq.heappush(held, (now + max(0.0, delay_s + rng.uniform(-jitter_s, jitter_s)), n, pid))
        now = time.monotonic()
        out = []
        while held and held[0][0] <= now:
            due, _, pid = heapq.heappop(held)
            late.append(now - due)
            out.append(_verdict(queue, pid))
        _send(sock, out)
        del late[:-100000]
    _send(sock, [_verdict(queue, pid) for _, _, pid in held])
    late.sort()
    q = (lambda p: late[min(len(late) - 1, int(p * len(late)))] * 1e3) if late else (lambda p: float("nan"))
    print(f"delay: stopped; {n} packets delayed, released late by p50 {q(0.5):.2f} ms, p99 {q(0.99):.2f} ms, "
          f"max {q(1.0):.2f} ms; {len(errors)} verdicts refused", file=sys.stderr, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="netdelay", description=__doc__.splitlines()[0])
    ap.add_argument("--queue", type=int, required=True, help="netfilter queue number (0..65535)")
    ap.add_argument("--params", required=True, help="file with GENERATION DELAY_S JITTER_S (re-read on SIGHUP)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not 0 <= args.queue <= 65535:
        ap.error("--queue must be in 0..65535")
    _read_params(args.params)  # a bad file is an error before anything is bound
    return run(args.queue, args.params, args.seed)


if __name__ == "__main__":
    sys.exit(main())
