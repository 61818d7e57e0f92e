"""What one host of a netlab sees of the swarm, as JSON lines with receive wall times (a lab instrument).

``python -m swarmshape.deploy.netlab.observe --connect EP --name N --out F`` runs inside a host's namespace,
a zenoh client of that host's router, and writes the clock (``c``: t, ``s``: seq, ``w``), the agents'
telemetry (one sample in ``--telemetry-every``, :data:`TELEMETRY_EVERY` by default, per robot; ``r``: robot,
``t``: mission time, ``n``: neighbours, ``q``: its point, ``z``: the desired shape it tracks, ``s``: seq,
``m``: mode, ``o``: its clock offsets) and liveliness (``a``: robot, ``up``); ``w`` is the receive wall time
(s). swarm netlab schedules its faults on the clock it reads here and computes faults.csv from the files of all
hosts (the recorder's host alone does not hear a partitioned host); the netns tests match samples across hosts
by seq to time the link. It is not a host process: a ``kill_host`` leaves it running, and it waits for its
router.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import zenoh

from swarmshape import protocol
from swarmshape.protocol import Keys
from swarmshape.security import add_keys_argument, secured
from swarmshape.transport import ZenohOptions, install_stop_handlers

TELEMETRY_EVERY = 5  # one telemetry sample in this many per robot is decoded and written: 10 Hz at 50 Hz, cheap


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="netobserve", description=__doc__.splitlines()[0])
    ap.add_argument("--connect", required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--telemetry-every", type=int, default=TELEMETRY_EVERY, metavar="N",
                    help=f"write one telemetry sample in N per robot (default {TELEMETRY_EVERY}; 1: all)")
    add_keys_argument(ap, "a secured lab's: the observer reads as the recorder")
    args = ap.parse_args(argv)
    if args.telemetry_every < 1:
        ap.error(f"--telemetry-every: {args.telemetry_every} is not a count of 1 or more")
    keys = Keys(args.name)
    stop = threading.Event()
    install_stop_handlers(stop)
    lock = threading.Lock()
    errors: Counter[str] = Counter()  # samples that failed, by kind and why (the first of each kind is printed)
    seen: dict[str, int] = {}  # telemetry samples per key
    session = None
    while session is None and not stop.is_set():  # its host's router may still be starting (a loaded machine)
        try:
            session = secured(ZenohOptions(mode="client", connect=[args.connect]), args.keys, "recorder").open()
        except zenoh.ZError:
            print(f"netobserve: no router at {args.connect} yet", file=sys.stderr, flush=True)
    if session is None:
        return 0
    with open(args.out, "w", buffering=1) as f, session as s:
        def write(d: dict) -> None:
            with lock:
                f.write(json.dumps(d, separators=(",", ":")) + "\n")

        def guarded(fn):
            def cb(sample) -> None:
                w = time.time()
                try:
                    fn(sample, w)
                except Exception as exc:  # noqa: BLE001 - an observer never stops on a bad sample
                    why = f"{fn.__name__}: {getattr(exc, 'reason', type(exc).__name__)}"
                    with lock:
                        errors[why] += 1
                        first = errors[why] == 1
                    if first:
                        print(f"netobserve: {why}: {protocol.printable(str(exc))[:200]}", file=sys.stderr, flush=True)
            return cb

        def on_clock(sample, w: float) -> None:
            m = protocol.decode("clock", sample.payload.to_bytes())
            write({"c": m["t"], "s": m["seq"], "w": w})

        def on_telemetry(sample, w: float) -> None:
            key = str(sample.key_expr)
            n = seen[key] = seen.get(key, -1) + 1
            if n % args.telemetry_every:
                return
            rid = keys.robot_id(key)
            m = protocol.decode("telemetry", sample.payload.to_bytes(), sender=rid)
            write({"r": rid, "t": m["mission_t"], "n": m["neighbours"], "q": m["q"], "z": m["zeta"],
                   "s": m["seq"], "m": m["mode"], "o": m["stats"].get("clock_offset_ms"), "w": w})

        def on_alive(sample, w: float) -> None:
            write({"a": keys.robot_id(str(sample.key_expr)), "up": sample.kind == zenoh.SampleKind.PUT, "w": w})

        subs = [s.declare_subscriber(keys.clock, guarded(on_clock)),
                s.declare_subscriber(f"{keys.prefix}/robot/*/telemetry", guarded(on_telemetry)),
                s.liveliness().declare_subscriber(f"{keys.prefix}/alive/*", guarded(on_alive), history=True)]
        print("netobserve: ready", file=sys.stderr, flush=True)
        stop.wait()
        for sub in subs:
            sub.undeclare()
    failed = ", ".join(f"{why} {n}" for why, n in sorted(errors.items())) or "none"
    print(f"netobserve: stopped; samples that failed: {failed}", file=sys.stderr, flush=True)
    return 0


class Tail:
    """An observer's file read while it grows: each :meth:`new` gives the lines completed since the last call (a
    partial last line waits for its end; one a killed writer never ended is never given)."""

    def __init__(self, path) -> None:
        self.path, self._pos, self._partial = Path(path), 0, ""

    def new(self) -> list[dict]:
        try:
            with open(self.path) as f:
                f.seek(self._pos)
                chunk = f.read()
                self._pos = f.tell()
        except OSError:  # not written yet
            return []
        lines = (self._partial + chunk).split("\n")
        self._partial = lines.pop()
        out = []
        for line in lines:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out


def read(path) -> list[dict]:
    """The lines of an observer's file, whole."""
    return Tail(path).new()


if __name__ == "__main__":
    sys.exit(main())
