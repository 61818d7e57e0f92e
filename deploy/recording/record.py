"""``swarm record``: everything on a swarm's keys into one MCAP log that Foxglove opens.

One channel per zenoh key, topic = the key (``swarm/<name>/robot/3/state``, ...), each message
re-encoded from the msgpack wire format to JSON with a JSON Schema derived from
``protocol.SCHEMAS``, because Foxglove decodes JSON but not msgpack. Two more channels:

- ``swarm/<name>/alive/*``: liveliness events ``{key, id, alive}`` (PUT = joined, DELETE = gone),
  including the tokens that already existed when the recorder started;
- ``recorder/invalid``: one record ``{key, kind, reason, detail, size}`` per sample that failed
  ``protocol.decode`` (or had no message key of the swarm); the payload itself is not written.

Beside the raw keys, the swarm as a Foxglove scene (``deploy/viewing/scene.py``: ``/scene/*`` and ``/tf``,
Foxglove's well-known protobuf schemas, at ``scene.SCENE_HZ``), built in the writer thread from the
messages it records; ``--no-scene`` leaves it out.

Times: ``log_time`` is the recorder's receive wall time (ns); ``publish_time`` is the message's own
``t`` (its sender's clock, which is the simulation clock in a simulated run) in ns, or 0 when that
does not fit an unsigned 64-bit ns count. The MCAP ``sequence`` is the message's ``seq``.

Threads: zenoh callbacks only timestamp and enqueue; every MCAP write happens in the thread that
calls :func:`record`. Chunks close at ``mcap_log.CHUNK_SIZE`` or every ``FLUSH_EVERY_S``, whichever
comes first, and are flushed to the OS, so a SIGKILL loses at most the last fraction of a second;
``mcap_log.read_messages`` and ``mcap_log.recover`` read such a file. Metadata records: ``swarmshape``
(swarm name, at the start) and ``swarmshape.recorder`` (the final counters, at a clean stop).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import msgspec
import zenoh
from mcap.writer import Writer

from swarmshape.deploy.recording.mcap_log import FLUSH_EVERY_S, new_writer
from swarmshape.deploy.viewing.scene import CHANNELS as SCENE_CHANNELS
from swarmshape.deploy.viewing.scene import SafetyField, SwarmScene
from swarmshape.protocol import (
    ANCHOR_LENGTH,
    CONSENSUS_COPY,
    MAX_PAYLOAD_BYTES,
    N_CHANNELS,
    SCHEMA_VERSION,
    SCHEMAS,
    DropCounter,
    Keys,
    ProtocolError,
    decode,
    printable,
)
from swarmshape.scenario import load
from swarmshape.security import add_keys_argument, secured
from swarmshape.transport import ZenohOptions, options_from_env

INVALID_TOPIC = "recorder/invalid"
QUEUE_MAX = 50_000  # samples waiting for the writer; beyond this they are dropped and counted
QUEUE_BYTES = 64 * 1024 * 1024  # payload bytes waiting for the writer; beyond this, likewise
MAX_KEY_CHARS = 256  # a longer key is refused before it is queued (no key of a swarm is near this long)
MAX_CHANNELS = 4096  # raw-key channels of one log; samples on further keys are refused
INVALID_PER_S = 50  # recorder/invalid records written per second at most; the rest are counted only
FINAL_DRAIN_S = 3.0  # at a stop, the backlog is written for this long at most; the rest counted as queue drops
KEY_RATE_MAX = 1000  # samples per second one key may queue (honest keys carry one per tick); beyond, refused
_BATCH_S = 0.02  # the writer takes what waits this often (one lock per batch, not a wake-up per sample)

_JSON = msgspec.json.Encoder()  # compact JSON, several times faster than json.dumps on the recorder's messages

_COPY_SUFFIX = f"/{CONSENSUS_COPY}"
_NEAR_PART = "/near/"  # the robots' announcements to each other (Keys.near)
_ROBOT_KEYS: dict[str, Callable[[Keys, int], str]] = {
    "state": Keys.state, "cmd": Keys.cmd, "consensus": Keys.consensus,
    "telemetry": Keys.telemetry, "vehicle": Keys.vehicle_status,
}


def classify(keys: Keys, key: str) -> tuple[str, int | None]:
    """The message kind a key carries and the robot id in it; raises ProtocolError if it carries none."""
    fixed = {keys.clock: "clock", keys.radio: "radio", keys.events: "event", keys.mission: "mission",
             keys.stop: "stop", keys.clear: "clear"}
    if key in fixed:
        return fixed[key], None
    kind = key.rsplit("/", 1)[-1]
    if kind in _ROBOT_KEYS:
        rid = keys.robot_id(key)
        if key == _ROBOT_KEYS[kind](keys, rid):
            return kind, rid
    raise ProtocolError("unknown_key", f"{key!r} is not a message key of swarm {keys.name!r}")


# ----------------------------------------------------------------------------- JSON and schemas
def _field_schema(spec: Any) -> dict[str, Any]:
    """JSON Schema of one protocol field spec (see protocol.SCHEMAS)."""
    if isinstance(spec, tuple):  # ("floats", n)
        return {"type": "array", "items": {"type": "number"}, "minItems": spec[1], "maxItems": spec[1]}
    ids = {"type": "array", "items": {"type": "integer", "minimum": 0}}
    return {
        "float": {"type": "number"},
        "int": {"type": "integer"},
        "bool": {"type": "boolean"},
        "str": {"type": "string"},
        "map": {"type": "object"},
        "counts": {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}},
        "ids": ids,
        "pairs": {"type": "array", "items": {**ids, "minItems": 2, "maxItems": 2}},
        "pairloss": {"type": "array", "items": {"type": "array", "minItems": 3, "maxItems": 3}},
        "seen": {"type": "array", "items": {"type": "array", "minItems": 6, "maxItems": 6}},
        "bodies": {"type": "array", "items": {"type": "array", "minItems": 7, "maxItems": 7}},
        "edges": {"type": "object", "additionalProperties": _field_schema(("floats", N_CHANNELS))},
        "ticks": {"type": "object", "additionalProperties": {"type": "integer"}},
        "anchor": {"type": "array", "items": {"type": "number"}, "minItems": ANCHOR_LENGTH,
                   "maxItems": ANCHOR_LENGTH},
    }[spec]


def json_schema(kind: str) -> dict[str, Any]:
    """JSON Schema of a recorded message kind: a protocol kind, ``alive`` or ``invalid``."""
    if kind == "alive":
        props: dict[str, Any] = {"key": {"type": "string"}, "id": {"type": "integer"},
                                 "alive": {"type": "boolean"}}
        required = list(props)
    elif kind == "invalid":
        props = {"key": {"type": "string"}, "kind": {"type": "string"}, "reason": {"type": "string"},
                 "detail": {"type": "string"}, "size": {"type": "integer"}}
        required = list(props)
    else:
        props, required = {}, []
        for name, spec in SCHEMAS[kind].items():
            optional = isinstance(spec, str) and spec.endswith("?")
            props[name] = _field_schema(spec[:-1] if optional else spec)
            if not optional:
                required.append(name)
    return {"title": f"swarmshape.{kind}", "type": "object", "properties": props, "required": required}


_FREE_FORM = {kind: [name for name, spec in schema.items() if spec in ("map", "map?")]
              for kind, schema in SCHEMAS.items()}  # the fields of each kind that need :func:`jsonable`


def jsonable(x: Any) -> Any:
    """``x`` as plain JSON; only the free-form map fields need it (NaN -> null, bytes -> hex, keys -> str)."""
    if isinstance(x, dict):
        return {k if isinstance(k, str) else str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if x is None or isinstance(x, (str, int, float)):
        return x
    if isinstance(x, (bytes, bytearray)):
        return x.hex()
    return str(x)  # msgpack extension types


# ----------------------------------------------------------------------------- recording
class _Sample(NamedTuple):
    log_time: int  # receive wall time, ns
    key: str
    kind: zenoh.SampleKind
    payload: bytes
    liveliness: bool


class _Inbox:
    """Hands samples from zenoh's callback threads to the writer thread without ever blocking zenoh. What could
    not be a message (too large, a key too long, a flooded key) is counted here and never queued; the queue is
    bounded in samples and in bytes. The writer takes everything waiting at once (:meth:`take`), so a sample
    costs one lock on each side and no wake-up of its own."""

    def __init__(self, refused: DropCounter, key_rate: int = KEY_RATE_MAX) -> None:
        self._items: deque[_Sample] = deque()
        self.dropped = 0
        self.refused = refused  # counted as "inbox.<reason>" (the writer thread counts other labels in it)
        self.queued_bytes = 0
        self.key_rate = key_rate
        self._second, self._per_key = 0, Counter()  # samples of each key in the current wall second
        self._lock = threading.Lock()

    def on_data(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        key = str(sample.key_expr)
        if key.endswith(_COPY_SUFFIX):  # the bytes of a consensus message logged already (or lost on its way)
            return
        if _NEAR_PART in key:  # where the robots are: the log has it from their states
            return
        if len(key) > MAX_KEY_CHARS:
            self._refuse(ProtocolError("key_too_long", f"{len(key)} characters: {printable(key[:60])}..."))
        elif len(sample.payload) > MAX_PAYLOAD_BYTES:
            self._refuse(ProtocolError("oversized", f"{len(sample.payload)} bytes on {printable(key)}"))
        else:
            self._put(_Sample(now, key, sample.kind, sample.payload.to_bytes(), False), rate_limited=True)

    def on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if len(key) > MAX_KEY_CHARS:
            self._refuse(ProtocolError("key_too_long", f"{len(key)} characters"))
        else:
            self._put(_Sample(time.time_ns(), key, sample.kind, b"", True))

    def _refuse(self, err: ProtocolError) -> None:
        with self._lock:
            self.refused.drop("inbox", err)

    def _put(self, sample: _Sample, rate_limited: bool = False) -> None:
        """Queue ``sample`` unless the queue is full, or (``rate_limited``) its key has had its ``key_rate``
        samples this wall second: a flood on one key costs that key, not the rest of the log."""
        size = len(sample.payload) + len(sample.key)
        with self._lock:
            if rate_limited:
                second = sample.log_time // 1_000_000_000
                if second != self._second:
                    self._second, self._per_key = second, Counter()
                self._per_key[sample.key] += 1
                if self._per_key[sample.key] > self.key_rate:
                    self.refused.drop("inbox", ProtocolError(
                        "key_rate", f"more than {self.key_rate} samples/s on {printable(sample.key)}"))
                    return
            if len(self._items) >= QUEUE_MAX or self.queued_bytes + size > QUEUE_BYTES:
                self.dropped += 1
                return
            self.queued_bytes += size
            self._items.append(sample)

    def take(self) -> deque[_Sample]:
        """Every sample waiting, oldest first."""
        with self._lock:
            items, self._items, self.queued_bytes = self._items, deque(), 0
        return items

    def empty(self) -> bool:
        return not self._items


@dataclass
class RecordStats:
    """What a recording saw. ``counts`` is by kind (accepted) and ``kind.reason`` (invalid)."""

    swarm: str
    counts: DropCounter = field(default_factory=DropCounter)
    queue_drops: int = 0  # samples lost because the writer fell QUEUE_MAX (or QUEUE_BYTES) behind
    refused: DropCounter = field(default_factory=DropCounter)  # never queued, or not written: caps (by reason)
    channels: int = 0
    scene_messages: int = 0  # written on the scene's channels (not in ``counts``)
    started_ns: int = 0
    stopped_ns: int = 0

    @property
    def written(self) -> int:
        """Messages written as data, liveliness events included."""
        return sum(self.counts.accepted.values())

    @property
    def invalid(self) -> int:
        return self.counts.total_dropped

    @property
    def received(self) -> int:
        return self.written + self.invalid + self.queue_drops + self.refused.total_dropped

    def metadata(self) -> dict[str, str]:
        return {
            "swarm": self.swarm, "written": str(self.written), "invalid": str(self.invalid),
            "queue_drops": str(self.queue_drops), "channels": str(self.channels),
            "scene_messages": str(self.scene_messages),
            "accepted_by_kind": json.dumps(dict(self.counts.accepted)),
            "invalid_by_reason": json.dumps(dict(self.counts.dropped)),
            "refused_by_reason": json.dumps(dict(self.refused.dropped)),
            "last_error": self.counts.last_error,
            "started_ns": str(self.started_ns), "stopped_ns": str(self.stopped_ns),
        }


class _Sink:
    """Turns samples into MCAP records: validates, picks or creates the channel, writes JSON."""

    def __init__(self, writer: Writer, keys: Keys, stats: RecordStats, scene: SwarmScene | None = None,
                 ids: set[int] | None = None):
        self.writer = writer
        self.keys = keys
        self.stats = stats
        self.scene = scene
        self.ids = ids  # the swarm's robots, when known: others' keys are refused (not a channel each)
        self.alive_topic = f"{keys.prefix}/alive/*"
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._invalid_budget = (0, 0)  # (second, records written in it)

    def write(self, s: _Sample) -> None:
        """One sample into the log; an error of the writer's own is counted and the sample lost, never the log."""
        try:
            self._write(s)
        except Exception as exc:  # noqa: BLE001 - no sample may end the recording
            self.stats.refused.drop("write", ProtocolError("write_error", f"{type(exc).__name__}: {exc}"))

    def _write(self, s: _Sample) -> None:
        if s.liveliness:
            self._alive(s)
            return
        kind = "key"  # the label of a sample whose key names no message kind
        try:
            kind, rid = classify(self.keys, s.key)
            if rid is not None and self.ids is not None and rid not in self.ids:
                raise ProtocolError("unknown_robot", f"robot {rid} is not one of the swarm's")
            if s.kind != zenoh.SampleKind.PUT:
                raise ProtocolError("delete", "a DELETE sample carries no message")
            msg = decode(kind, s.payload, sender=rid)
        except ProtocolError as err:
            self._invalid(s, kind, err)
            return
        if s.key not in self._channels and len(self._channels) >= MAX_CHANNELS:
            self.stats.refused.drop(kind, ProtocolError("channel_cap", f"{MAX_CHANNELS} channels"))
            return
        t_ns = msg["t"] * 1e9
        self._emit(s.key, kind, s.log_time, int(t_ns) if 0 <= t_ns < 2**64 else 0, msg["seq"], msg)
        if self.scene is not None:
            if kind == "telemetry":
                self.scene.telemetry(rid, msg, s.log_time)
            elif kind == "event":
                self.scene.event(msg, s.log_time)
            elif kind == "radio":
                self.scene.radio(msg)

    def _alive(self, s: _Sample) -> None:
        try:
            rid = self.keys.robot_id(s.key)
            if s.key != self.keys.alive(rid):
                raise ProtocolError("bad_key", f"{s.key!r} is not the liveliness key of robot {rid}")
            if self.ids is not None and rid not in self.ids:
                raise ProtocolError("unknown_robot", f"robot {rid} is not one of the swarm's")
        except ProtocolError as err:
            self._invalid(s, "alive", err)
            return
        msg = {"key": s.key, "id": rid, "alive": s.kind == zenoh.SampleKind.PUT}
        self._emit(self.alive_topic, "alive", s.log_time, s.log_time, 0, msg)
        if self.scene is not None:
            self.scene.alive(rid, msg["alive"], s.log_time)

    def write_scene(self, now_ns: int, last: bool = False) -> None:
        """The scene's messages for ``now_ns``, if one is due (or it is the ``last``, which ends the log with the
        swarm as it was heard last): the caller has written every sample received by then, so the frame misses
        none of them."""
        if self.scene is None or not (last or self.scene.due(now_ns)):
            return
        for f in self.scene.frame(now_ns):
            channel = self._channels.get(f.topic)
            if channel is None:
                c = SCENE_CHANNELS[f.topic]
                if c.schema.name not in self._schemas:
                    self._schemas[c.schema.name] = self.writer.register_schema(c.schema.name, c.schema.encoding,
                                                                               c.schema.data)
                channel = self._channels[f.topic] = self.writer.register_channel(
                    f.topic, c.encoding, self._schemas[c.schema.name], {"kind": "scene"})
                self.stats.channels = len(self._channels)
            self.writer.add_message(channel, f.log_time, f.data, f.log_time, 0)
            self.stats.scene_messages += 1

    def _invalid(self, s: _Sample, kind: str, err: ProtocolError) -> None:
        """Count the sample and note it on INVALID_TOPIC, at most INVALID_PER_S a second (a flood of garbage must
        not grow the log at its own rate); its payload is not kept."""
        self.stats.counts.drop(kind, err)
        second, n = self._invalid_budget
        now_s = s.log_time // 1_000_000_000
        if now_s != second:
            second, n = now_s, 0
        self._invalid_budget = (second, n + 1)
        if n >= INVALID_PER_S:
            return
        info = {"key": s.key, "kind": kind, "reason": err.reason, "detail": str(err)[:200], "size": len(s.payload)}
        self._emit(INVALID_TOPIC, "invalid", s.log_time, s.log_time, 0, info, count=False)

    def _emit(self, topic: str, kind: str, log_time: int, publish_time: int, seq: int, msg: dict[str, Any],
              count: bool = True) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self.writer.register_channel(
                topic, "json", self._schema(kind), {"kind": kind})
            self.stats.channels = len(self._channels)
        free_form = _FREE_FORM.get(kind)
        if free_form:  # a validated message is plain JSON but for its free-form maps (json turns int keys to str)
            msg = {**msg, **{f: jsonable(msg[f]) for f in free_form if f in msg}}
        data = _JSON.encode(msg)
        self.writer.add_message(channel, log_time, data, publish_time, seq & 0xFFFFFFFF)
        if count:
            self.stats.counts.ok(kind)

    def _schema(self, kind: str) -> int:
        if kind not in self._schemas:
            self._schemas[kind] = self.writer.register_schema(
                f"swarmshape.{kind}", "jsonschema", json.dumps(json_schema(kind)).encode())
        return self._schemas[kind]


def record(name: str, out_path: str | os.PathLike[str], options: ZenohOptions, stop: threading.Event,
           duration: float | None = None, *, on_ready: Callable[[], None] | None = None,
           on_progress: Callable[[RecordStats], None] | None = None,
           progress_every: float = 2.0, scene: bool = True, ids: set[int] | None = None,
           key_rate: int = KEY_RATE_MAX, field: SafetyField | None = None) -> RecordStats:
    """Record swarm ``name`` into ``out_path`` until ``stop`` is set or ``duration`` seconds pass.

    ``on_ready`` runs once the subscriptions are declared; ``on_progress`` every ``progress_every``
    seconds. Both run in this thread, which is also the only one that writes the file. ``scene``
    adds the Foxglove scene channels (``field``: with the safety discs, the fence and the obstacles). ``ids``: the
    swarm's robots; samples of others are refused. ``key_rate``:
    samples per second one key may queue.
    """
    if duration is not None and not duration > 0:
        raise ValueError(f"record duration must be positive, got {duration}")
    keys = Keys(name)
    stats = RecordStats(swarm=name, started_ns=time.time_ns())
    inbox = _Inbox(stats.refused, key_rate)
    with options.open() as session, open(out_path, "wb") as f:
        writer = new_writer(f, library=f"swarmshape record (wire schema v{SCHEMA_VERSION})")
        writer.add_metadata("swarmshape", {"swarm": name, "prefix": keys.prefix,
                                           "schema_version": str(SCHEMA_VERSION)})
        sink = _Sink(writer, keys, stats, SwarmScene(field=field) if scene else None, ids)
        subscribers = [
            session.liveliness().declare_subscriber(f"{keys.prefix}/alive/*", inbox.on_alive, history=True),
            session.declare_subscriber(keys.all, inbox.on_data),
        ]
        try:
            if on_ready:
                on_ready()
            _drain_until_stopped(inbox, sink, stop, duration, on_progress, progress_every)
        finally:
            for sub in subscribers:
                sub.undeclare()
            # what arrived before the undeclare, for FINAL_DRAIN_S at most (a supervisor waits for a clean stop)
            deadline = time.monotonic() + FINAL_DRAIN_S
            for sample in inbox.take():
                if time.monotonic() < deadline:
                    sink.write(sample)
                else:
                    inbox.dropped += 1
            sink.write_scene(time.time_ns(), last=True)
            stats.queue_drops = inbox.dropped
            stats.stopped_ns = time.time_ns()
            writer.add_metadata("swarmshape.recorder", stats.metadata())
            writer.finish()
    return stats


def _drain_until_stopped(inbox: _Inbox, sink: _Sink, stop: threading.Event, duration: float | None,
                         on_progress: Callable[[RecordStats], None] | None, progress_every: float) -> None:
    """The writer loop: write what waits every _BATCH_S, close a chunk every FLUSH_EVERY_S, report progress."""
    now = time.monotonic()
    deadline = None if duration is None else now + duration
    next_flush, next_progress = now + FLUSH_EVERY_S, now + progress_every
    while not stop.is_set() and (deadline is None or now < deadline):
        now_ns = time.time_ns()  # before the take: whatever arrived by now is in the batch
        for sample in inbox.take():
            sink.write(sample)
        sink.write_scene(now_ns)
        if inbox.empty():
            stop.wait(_BATCH_S if deadline is None else max(0.0, min(_BATCH_S, deadline - time.monotonic())))
        now = time.monotonic()
        if now >= next_flush:
            sink.writer.flush()  # close the chunk and hand it to the OS: what a SIGKILL cannot take
            next_flush = now + FLUSH_EVERY_S
        if on_progress and now >= next_progress:
            sink.stats.queue_drops = inbox.dropped
            on_progress(sink.stats)
            next_progress = now + progress_every


# ----------------------------------------------------------------------------- command line
def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "record", help="record everything on a swarm's keys into one MCAP file",
        description="Record every message and liveliness event of a swarm into one MCAP file "
                    "(JSON with JSON Schemas, readable by Foxglove) until SIGINT/SIGTERM or --duration.")
    p.add_argument("--name", required=True, help="swarm name (keys under swarm/NAME)")
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="the log to write (overwritten)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh router to connect to, repeatable (default: $SWARM_ZENOH_CONNECT "
                        "or tcp/127.0.0.1:7447)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--progress-every", type=float, default=2.0, metavar="S",
                   help="seconds between progress lines on stderr (default 2)")
    p.add_argument("--scenario", default=None, metavar="TOML",
                   help="the swarm's scenario ('paper': the built-in one): the scene draws each robot's safety disc, "
                        "the fence and the obstacles")
    p.add_argument("--ids", default=None, metavar="1,2,...",
                   help="the swarm's robot ids: samples of other robots are refused and counted (default: any)")
    p.add_argument("--key-rate", type=int, default=KEY_RATE_MAX, metavar="N",
                   help=f"samples per second one key may queue; more are refused and counted (default {KEY_RATE_MAX})")
    p.add_argument("--no-scene", action="store_true",
                   help="record only the raw keys, not the Foxglove scene channels (/scene/*, /tf)")
    add_keys_argument(p, "identity recorder")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    options = secured(ZenohOptions(connect=args.connect) if args.connect else options_from_env(), args.keys,
                      "recorder")
    last = [time.monotonic(), 0]

    def progress(stats: RecordStats) -> None:
        now = time.monotonic()
        rate = (stats.received - last[1]) / (now - last[0])
        last[:] = [now, stats.received]
        _say(f"received={stats.received} written={stats.written} invalid={stats.invalid} "
             f"dropped={stats.queue_drops} refused={stats.refused.total_dropped} channels={stats.channels} "
             f"rate={rate:.0f}/s")

    try:
        ids = None if args.ids is None else {int(i) for i in args.ids.split(",") if i.strip()}
    except ValueError:
        raise ValueError(f"--ids {args.ids!r}: expected comma-separated robot ids, e.g. 1,2,3") from None
    field = None if args.scenario is None else SafetyField.of(load(args.scenario))
    try:
        stats = record(args.name, args.out, options, stop, args.duration,
                       on_ready=lambda: _say(f"ready: recording {Keys(args.name).all} to {args.out}"),
                       on_progress=progress, progress_every=args.progress_every, scene=not args.no_scene, ids=ids,
                       key_rate=args.key_rate, field=field)
    except zenoh.ZError as exc:
        _say(f"error: zenoh: {exc}")
        return 1
    _say(f"done: {stats.written} messages and {stats.scene_messages} scene messages on {stats.channels} channels, "
         f"{stats.invalid} invalid, {stats.queue_drops} dropped, refused {dict(stats.refused.dropped)} -> {args.out}")
    return 0


def _say(line: str) -> None:
    print(f"swarm record: {line}", file=sys.stderr, flush=True)
