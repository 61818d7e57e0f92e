"""Keys and wire messages of a swarm: the one module every process imports.

Every message is a msgpack map with a schema version ``v``, its kind ``msg``, SI units and an
explicit timestamp ``t`` (seconds on the clock the sender runs on). Receivers
call :func:`decode`, which validates type, shape, finiteness, sender id against
the key, version and size, and raises :class:`ProtocolError` naming the problem;
:class:`DropCounter` counts what was dropped, by reason. Nothing malformed gets
past :func:`decode`, so nothing malformed reaches the control core.

The schemas are written once, in :data:`SCHEMAS`; :func:`validate` checks a
decoded map against them in Python and names what is wrong. Every process
decodes tens of messages a tick, so :func:`decode` first reads the payload
with a compiled msgspec decoder built from the same schemas (MessagePack read
and checked in one call, about a tenth of the cost); only a payload that
decoder rejects takes the Python path, which either names the problem or
accepts the message (the fast path is never more lenient than the schema).
"""

from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass
from typing import Annotated, Any

import msgpack
import msgspec

SCHEMA_VERSION = 4  # 3: consensus.start_k (replaces settled), radio.jitter_s and radio.burst_length; 4: anchor
MAX_PAYLOAD_BYTES = 64 * 1024
N_CHANNELS = 6  # consensus channels: mu_x, mu_y, 2 dx dy, dx^2 - dy^2, p_x^2, p_y^2

_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


class ProtocolError(ValueError):
    """A message or key that fails validation; ``reason`` is a short counter label."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


# ----------------------------------------------------------------------------- keys
CONSENSUS_COPY = "consensus_copy"  # the last part of the key of consensus copies (Keys.consensus_copy)


@dataclass(frozen=True)
class Keys:
    """Key expressions of one swarm, all under ``swarm/<name>``."""

    name: str

    def __post_init__(self) -> None:
        if not _NAME_RE.match(self.name):
            raise ValueError(f"swarm name {self.name!r} must be 1-64 characters of [A-Za-z0-9_-]")

    @property
    def prefix(self) -> str:
        return f"swarm/{self.name}"

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    def state(self, rid: int | str) -> str:
        return f"{self.prefix}/robot/{rid}/state"

    def cmd(self, rid: int | str) -> str:
        return f"{self.prefix}/robot/{rid}/cmd"

    def consensus(self, rid: int | str) -> str:
        return f"{self.prefix}/robot/{rid}/consensus"

    def consensus_copy(self, rid: int | str) -> str:
        """The same consensus messages again, later in their tick (``network.consensus_copies``): a key of its own,
        so that only the neighbours that gain from them, on other hosts, receive them."""
        return f"{self.prefix}/robot/{rid}/{CONSENSUS_COPY}"

    def telemetry(self, rid: int | str) -> str:
        return f"{self.prefix}/robot/{rid}/telemetry"

    def step(self, rid: int | str) -> str:
        """World -> agent, in a lock-step run: which of the robot's neighbours' messages its radio lets through."""
        return f"{self.prefix}/robot/{rid}/step"

    def vehicle_status(self, rid: int | str) -> str:
        """Bridge -> agent: the link to the real vehicle (heartbeat, mode, armed)."""
        return f"{self.prefix}/robot/{rid}/vehicle"

    def alive(self, rid: int | str) -> str:
        return f"{self.prefix}/alive/{rid}"

    @property
    def mission(self) -> str:
        return f"{self.prefix}/mission"

    @property
    def stop(self) -> str:
        """Operator -> every agent and bridge: stop every robot now and stay stopped, or resume (``swarm stop``)."""
        return f"{self.prefix}/operator/stop"

    @property
    def clear(self) -> str:
        """Operator -> every agent: a silent robot's body is not there any more (``swarm clear``)."""
        return f"{self.prefix}/operator/clear"

    def near(self, cell: tuple[int, int], rid: int | str) -> str:
        """Agent -> every robot near it: where its body is (``core.safety``). The key names the robot's cell of the
        swarm frame, so a robot subscribes only to the cells around it (:meth:`near_cell`)."""
        return f"{self.prefix}/near/{cell[0]}/{cell[1]}/{rid}"

    def near_cell(self, cell: tuple[int, int]) -> str:
        """Every robot's announcements from one cell."""
        return f"{self.prefix}/near/{cell[0]}/{cell[1]}/*"

    def near_any_cell(self, rid: int | str) -> str:
        """One robot's announcements from whichever cell it is in (its grant)."""
        return f"{self.prefix}/near/*/*/{rid}"

    @property
    def near_all(self) -> str:
        return f"{self.prefix}/near/**"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/world/clock"

    @property
    def radio(self) -> str:
        return f"{self.prefix}/world/radio"

    @property
    def events(self) -> str:
        return f"{self.prefix}/world/events"

    def robot_id(self, key: str) -> int:
        """The robot id in ``swarm/<name>/robot/<id>/...``, ``swarm/<name>/alive/<id>`` or
        ``swarm/<name>/near/<cx>/<cy>/<id>``, written as ``str(id)`` writes it (no sign, no leading zero): every
        process reads ids from keys with this one function."""
        parts = str(key).split("/")
        if len(parts) == 6 and parts[:3] == ["swarm", self.name, "near"]:  # swarm/<name>/near/<cx>/<cy>/<id>
            parts = parts[:2] + ["robot", parts[5]]
        if len(parts) >= 4 and parts[0] == "swarm" and parts[1] == self.name and parts[2] in ("robot", "alive"):
            digits = parts[3]
            # ASCII digits only: int() also reads other scripts' digits ("٣" is 3) and signs and spaces; and in one
            # form: with "03" read as 3, a token alive/03 going away made the world take robot 3 for silent
            if not (digits.isascii() and digits.isdigit() and len(digits) <= MAX_ID_DIGITS
                    and (digits == "0" or not digits.startswith("0"))):
                raise ProtocolError("bad_key", f"robot id in {printable(key[:80])!r} is not a canonical decimal "
                                    "robot id")
            return int(digits)
        raise ProtocolError("bad_key", f"{key!r} is not a robot key of swarm {self.name!r}")


# ----------------------------------------------------------------------------- schemas
# A field spec is one of: "float" (finite), "int", "bool", "str", ("floats", n) (list of n finite floats),
# ("floats?", n) (same, or None), "ids" (list of non-negative ints), "edges" (map int -> n floats),
# "ticks" (map non-negative int -> int), "anchor" ([tick, robot id, 9 finite floats]),
# "map" (any map; checked by the kind's own validator), "counts" (map short label -> non-negative int), plus
# optional fields marked with a trailing "?".
_COMMON = {"v": "int", "t": "float", "seq": "int"}
# Every message this build sends names its kind in KIND_FIELD, and a message that names another kind than its key's
# is refused (reason wrong_kind). A message without it (an older build's, or packed by hand) is read as its key
# says. Why: zenoh 1.10 delivered samples under other keys than they were put on, after router links re-established
# under heavy loss, and a schema that allows extra fields reads some of them as the key's kind: a moving vehicle's
# state is a clock sample at its speed (docs/operations.md, the messages).
KIND_FIELD = "msg"
SCHEMAS: dict[str, dict[str, Any]] = {
    # vehicle -> agent. x, y east/north in the swarm's frame (m); heading from east, CCW (rad);
    # steering angle (rad); speed (m/s, signed, measured). source: "world" or "bridge".
    "state": {**_COMMON, "id": "int", "x": "float", "y": "float", "heading": "float",
              "steering": "float", "speed": "float?", "source": "str?"},
    # agent -> vehicle: forward speed (m/s) and steering rate (rad/s); stop=True means brake and hold.
    "cmd": {**_COMMON, "id": "int", "speed": "float", "steer_rate": "float", "stop": "bool",
            "steering": "float?", "reason": "str?"},
    # agent -> neighbours: tick index k, estimates gamma (6 channels), degree (active edges), the edge
    # states this robot owns (to neighbours with a larger id), the neighbours it hears, each with the tick k
    # of its message this tick used (the two-way link check, and the echo an owner measures its link's
    # delay by), the tick the swarm started moving as far as the sender knows (None: not started), and the
    # newest anchor of the formation frame it knows (core.frame.Anchor.to_wire; None: none yet).
    "consensus": {**_COMMON, "id": "int", "k": "int", "gamma": ("floats", N_CHANNELS), "degree": "int",
                  "edges": "edges", "peers": "ticks", "start_k": "int?", "anchor": "anchor?"},
    # agent -> recorder: what the agent believes and does, and its loop statistics.
    "telemetry": {**_COMMON, "id": "int", "k": "int", "estimate": ("floats", 5), "gamma": ("floats", N_CHANNELS),
                  "z": ("floats", N_CHANNELS), "q": ("floats", 2), "q_ref": ("floats", 2),
                  "speed": "float", "steer_rate": "float", "heading": "float", "steering": "float",
                  "mode": "str", "neighbours": "ids", "stats": "map", "mission_t": "float",
                  "zeta": ("floats", 5), "disagreement": "float?"},
    # bridge -> agent: the health of the real vehicle link. ready: what the vehicle can do (connecting, arming,
    # ready, driving, refusing, handed_off, lost; only ready and driving can move); refusal: the vehicle's last
    # refusal; drops: the messages the bridge dropped since it started, by "kind.reason" (cmd.no_clock, ...).
    "vehicle": {**_COMMON, "id": "int", "heartbeat_ok": "bool", "mode": "str", "armed": "bool",
                "detail": "str?", "ready": "str?", "refusal": "str?", "drops": "counts?"},
    # world -> agent, in a lock-step run (swarm run --lockstep), before the clock of tick k: which neighbours'
    # consensus messages of tick k - 1 the radio lets through to this robot, each with the tick it is first used in;
    # and the other robots' announcements (near) the robot holds at tick k: [id, tick sent, x, y, vx, vy] each.
    "step": {**_COMMON, "id": "int", "k": "int", "arrivals": "ticks", "near": "seen?"},
    # world -> all: simulation clock (t is the simulation time), speed-up factor.
    "clock": {**_COMMON, "speed": "float"},
    # world -> agents: the radio model the agents' receive path honours.
    "radio": {**_COMMON, "loss": "float", "delay_s": "float", "jitter_s": "float", "burst_length": "float",
              "disabled": "ids", "cut": "pairs",
              "link_loss": "pairloss"},
    # world -> all: a fault or mission event that took effect (for the log).
    "event": {**_COMMON, "kind": "str", "detail": "map"},
    # operator -> all: a new desired trajectory, switched to at mission time ``start``.
    "mission": {**_COMMON, "trajectory": "map"},
    # operator -> agents and bridges: stop=True stops every robot and latches; stop=False (swarm resume) releases.
    # t is the operator's wall clock (Unix seconds): the newest order wins, wherever it was heard first.
    "stop": {**_COMMON, "stop": "bool", "reason": "str?"},
    # operator -> agents: robot ``robot``, which fell silent, is not where it was last heard (it was carried off):
    # no word of it said before the order is a body any more. t is the operator's wall clock, as for stop.
    "clear": {**_COMMON, "robot": "int"},
    # agent -> robots near it: its look-ahead point (x, y, m, swarm frame), the velocity it commands that point to
    # (m/s) and the radius of its body around the point (m); t on the swarm clock. silent: the robots it holds that
    # fell silent, each [id, x, y, vx, vy, radius, t last heard], so a robot that comes near one later knows it.
    "near": {**_COMMON, "id": "int", "x": "float", "y": "float", "vx": "float", "vy": "float", "radius": "float",
             "silent": "bodies?"},
}


# the vehicle kind's ready; refusing: commands arrive and the bridge takes none of them (its drops say why)
VEHICLE_READY = ("connecting", "arming", "ready", "driving", "refusing", "handed_off", "lost")
VEHICLE_CAN_MOVE = ("ready", "driving")  # the ready states in which an agent may count its vehicle as able to move
VEHICLE_STATUS_TIMEOUT_S = 1.5  # a bridge repeats its vehicle status every 0.5 s: older than this, it says nothing

MAX_ID_DIGITS = 9  # robot ids below 10**9
MAX_SILENT = 32  # silent robots one announcement passes on (near.silent)
ANCHOR_LENGTH = 11  # a frame anchor on the wire: tick, proposer, T (2 x 2, row-major), nominal shape (5)
# A free-form map field nests at most MAP_DEPTH deep and holds at most MAP_ITEMS entries in all, every list element and
# every coordinate counted: a waypoint mission of trajectory.MAX_WAYPOINTS (512) points holds 3 a point and a few
# parameters (with 256, missions of more than 84 points were refused as too large).
MAP_DEPTH, MAP_ITEMS = 6, 2048
COUNTS_ITEMS, COUNTS_LABEL = 64, 64  # a counts field: at most this many entries, labels at most this long


def printable(text: Any) -> str:
    """``text`` with control characters escaped: what came from the network never drives the user's terminal."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


def _bounded_map(value: dict) -> bool:
    """Whether a map nests at most MAP_DEPTH deep and holds at most MAP_ITEMS entries in all (iteratively: a map
    nested a thousand deep must not exhaust the stack of whoever checks it)."""
    todo, items = [(value, 1)], 0
    while todo:
        v, depth = todo.pop()
        if depth > MAP_DEPTH:
            return False
        children = v.values() if isinstance(v, dict) else v
        for c in children:
            items += 1
            if items > MAP_ITEMS:
                return False
            if isinstance(c, (dict, list, tuple)):
                todo.append((c, depth + 1))
    return True


def _is_finite_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_field(kind: str, name: str, spec: Any, value: Any) -> Any:
    def bad(what: str) -> ProtocolError:
        return ProtocolError("bad_field", f"{kind}.{name}: {what}")

    if spec == "float":
        if not _is_finite_number(value):
            raise bad(f"expected a finite number, got {value!r:.40}")
        return float(value)
    if spec == "int":
        if not isinstance(value, int) or isinstance(value, bool):
            raise bad(f"expected an integer, got {type(value).__name__}")
        return value
    if spec == "bool":
        if not isinstance(value, bool):
            raise bad(f"expected a boolean, got {type(value).__name__}")
        return value
    if spec == "str":
        if not isinstance(value, str) or len(value) > 256:
            raise bad("expected a string of at most 256 characters")
        return value
    if spec == "map":
        if not isinstance(value, dict):
            raise bad("expected a map")
        if not _bounded_map(value):
            raise bad(f"map nested deeper than {MAP_DEPTH} or with more than {MAP_ITEMS} entries")
        return value
    if spec == "counts":
        if not (isinstance(value, dict) and len(value) <= COUNTS_ITEMS
                and all(isinstance(k, str) and len(k) <= COUNTS_LABEL for k in value)
                and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in value.values())):
            raise bad(f"expected a map of at most {COUNTS_ITEMS} labels of at most {COUNTS_LABEL} characters -> "
                      "non-negative integer")
        return dict(value)
    if spec == "ids":
        if not isinstance(value, (list, tuple)) or len(value) > 10000:
            raise bad("expected a list of robot ids")
        if not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in value):
            raise bad("robot ids must be non-negative integers")
        return [int(i) for i in value]
    if spec == "ticks":
        if not isinstance(value, dict) or len(value) > 10000:
            raise bad("expected a map of robot id -> tick")
        for j, k in value.items():
            if not isinstance(j, int) or isinstance(j, bool) or j < 0:
                raise bad("keys must be non-negative integer robot ids")
            if not isinstance(k, int) or isinstance(k, bool):
                raise bad(f"[{j}]: expected an integer tick")
        return {int(j): int(k) for j, k in value.items()}
    if spec == "anchor":
        if not (isinstance(value, (list, tuple)) and len(value) == ANCHOR_LENGTH
                and all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in value[:2])
                and all(_is_finite_number(x) for x in value[2:])):
            raise bad(f"expected [tick, robot id, {ANCHOR_LENGTH - 2} finite numbers]")
        return [int(value[0]), int(value[1]), *(float(x) for x in value[2:])]
    if spec == "seen":
        if not isinstance(value, (list, tuple)) or len(value) > 100000:
            raise bad("expected a list of [id, tick, x, y, vx, vy]")
        out = []
        for e in value:
            if not (isinstance(e, (list, tuple)) and len(e) == 6
                    and isinstance(e[0], int) and not isinstance(e[0], bool) and e[0] >= 0
                    and isinstance(e[1], int) and not isinstance(e[1], bool)
                    and all(_is_finite_number(v) for v in e[2:])):
                raise bad("each entry must be [id, tick, x, y, vx, vy] with finite numbers")
            out.append([int(e[0]), int(e[1]), *(float(v) for v in e[2:])])
        return out
    if spec == "bodies":
        if not isinstance(value, (list, tuple)) or len(value) > MAX_SILENT:
            raise bad(f"expected at most {MAX_SILENT} bodies [id, x, y, vx, vy, radius, t]")
        out = []
        for e in value:
            if not (isinstance(e, (list, tuple)) and len(e) == 7 and isinstance(e[0], int)
                    and not isinstance(e[0], bool) and e[0] >= 0 and all(_is_finite_number(v) for v in e[1:])):
                raise bad("each body must be [id, x, y, vx, vy, radius, t] with finite numbers")
            out.append([int(e[0]), *(float(v) for v in e[1:])])
        return out
    if spec == "pairs":
        if not isinstance(value, (list, tuple)) or len(value) > 100000:
            raise bad("expected a list of [i, j] pairs")
        out = []
        for p in value:
            if not (isinstance(p, (list, tuple)) and len(p) == 2
                    and all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in p)):
                raise bad("each pair must be two non-negative integers")
            out.append((int(p[0]), int(p[1])))
        return out
    if spec == "pairloss":
        if not isinstance(value, (list, tuple)) or len(value) > 100000:
            raise bad("expected a list of [i, j, loss]")
        out = []
        for p in value:
            if not (isinstance(p, (list, tuple)) and len(p) == 3
                    and all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in p[:2])
                    and _is_finite_number(p[2]) and 0.0 <= p[2] <= 1.0):
                raise bad("each entry must be [i, j, loss] with loss in [0, 1]")
            out.append((int(p[0]), int(p[1]), float(p[2])))
        return out
    if spec == "edges":
        if not isinstance(value, dict) or len(value) > 10000:
            raise bad("expected a map of neighbour id -> edge state")
        out = {}
        for j, xi in value.items():
            if not isinstance(j, int) or isinstance(j, bool) or j < 0:
                raise bad("edge keys must be non-negative integer robot ids")
            out[j] = _check_field(kind, f"{name}[{j}]", ("floats", N_CHANNELS), xi)
        return out
    if isinstance(spec, tuple) and spec[0] == "floats":
        n = spec[1]
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise bad(f"expected a list of {n} numbers")
        if not all(_is_finite_number(x) for x in value):
            raise bad("all entries must be finite numbers")
        return [float(x) for x in value]
    raise AssertionError(f"unknown spec {spec!r}")  # pragma: no cover - schema bug


def validate(kind: str, msg: Any) -> dict[str, Any]:
    """Check ``msg`` against the schema of ``kind``; returns a normalised copy."""
    schema = SCHEMAS[kind]
    if not isinstance(msg, dict):
        raise ProtocolError("not_a_map", f"{kind} message is a {type(msg).__name__}")
    version = msg.get("v")
    if version != SCHEMA_VERSION:
        raise ProtocolError("bad_version", f"{kind} message has schema version {version!r}, "
                            f"this build speaks {SCHEMA_VERSION}")
    tag = msg.get(KIND_FIELD)
    if tag is not None and tag != kind:
        raise ProtocolError("wrong_kind", f"a {printable(tag)[:40]} message on a {kind} key")
    out: dict[str, Any] = {}
    for name, spec in schema.items():
        optional = isinstance(spec, str) and spec.endswith("?")
        base = spec[:-1] if optional else spec
        if name not in msg or msg[name] is None:
            if optional:
                continue
            raise ProtocolError("missing_field", f"{kind}.{name}")
        out[name] = _check_field(kind, name, base, msg[name])
    if out["seq"] < 0:
        raise ProtocolError("bad_field", f"{kind}.seq is negative")
    return out


# ----------------------------------------------------------------------------- the compiled fast path
_FINITE = msgspec.Meta(ge=-1.7976931348623157e308, le=1.7976931348623157e308)  # rejects NaN and +-inf too
_ID = Annotated[int, msgspec.Meta(ge=0)]


def _floats(n: int) -> Any:
    return Annotated[list[Annotated[float, _FINITE]], msgspec.Meta(min_length=n, max_length=n)]


def _fast_type(spec: Any) -> Any:
    """The msgspec type that accepts exactly what :func:`_check_field` accepts for ``spec`` (maps: their type
    only; their bounds are checked after decoding)."""
    if isinstance(spec, tuple):
        return _floats(spec[1])
    return {
        "float": Annotated[float, _FINITE], "int": int, "bool": bool, "map": dict,
        "str": Annotated[str, msgspec.Meta(max_length=256)],
        "ids": Annotated[list[_ID], msgspec.Meta(max_length=10000)],
        "counts": Annotated[dict[Annotated[str, msgspec.Meta(max_length=COUNTS_LABEL)], _ID],
                            msgspec.Meta(max_length=COUNTS_ITEMS)],
        "ticks": Annotated[dict[_ID, int], msgspec.Meta(max_length=10000)],
        "edges": Annotated[dict[_ID, _floats(N_CHANNELS)], msgspec.Meta(max_length=10000)],
        "pairs": Annotated[list[tuple[_ID, _ID]], msgspec.Meta(max_length=100000)],
        "pairloss": Annotated[list[tuple[_ID, _ID, Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]]],
                              msgspec.Meta(max_length=100000)],
        "anchor": tuple[(_ID, _ID, *[Annotated[float, _FINITE]] * (ANCHOR_LENGTH - 2))],
        "seen": Annotated[list[tuple[_ID, int, *[Annotated[float, _FINITE]] * 4]], msgspec.Meta(max_length=100000)],
        "bodies": Annotated[list[tuple[_ID, *[Annotated[float, _FINITE]] * 6]], msgspec.Meta(max_length=MAX_SILENT)],
    }[spec]


def _fast_decoder(kind: str) -> tuple[msgspec.msgpack.Decoder, type, tuple[str, ...], tuple[str, ...]]:
    fields, maps = [], []
    for name, spec in SCHEMAS[kind].items():
        optional = isinstance(spec, str) and spec.endswith("?")
        base = spec[:-1] if optional else spec
        t = _fast_type(base)
        fields.append((name, t | None, None) if optional else (name, t))
        if base == "map":
            maps.append(name)
    fields.append((KIND_FIELD, str | None, None))
    struct = msgspec.defstruct(f"{kind.capitalize()}Message", fields)
    return msgspec.msgpack.Decoder(struct), struct, tuple(SCHEMAS[kind]), tuple(maps)


_FAST = {kind: _fast_decoder(kind) for kind in SCHEMAS}


def _fast(kind: str, obj: Any) -> dict[str, Any] | None:
    """The normalised message from a decoded struct, or None where it needs the full check (version, seq, maps)."""
    _, _, names, maps = _FAST[kind]
    if obj.v != SCHEMA_VERSION or obj.seq < 0 or getattr(obj, KIND_FIELD) not in (None, kind) \
            or not all(_bounded_map(getattr(obj, m)) for m in maps):
        return None
    out = {name: value for name in names if (value := getattr(obj, name)) is not None}
    if "anchor" in out:  # a list, as the Python path gives it
        out["anchor"] = list(out["anchor"])
    if "near" in out and kind == "step":
        out["near"] = [list(e) for e in out["near"]]
    if "silent" in out:
        out["silent"] = [list(e) for e in out["silent"]]
    return out


def encode(kind: str, msg: dict[str, Any]) -> bytes:
    """Validate and pack a message (``v`` is filled in); raises ProtocolError on a bad message."""
    full = {"v": SCHEMA_VERSION, KIND_FIELD: kind, **msg}
    try:
        ok = _fast(kind, msgspec.convert(full, _FAST[kind][1])) is not None
    except (msgspec.ValidationError, TypeError):
        ok = False
    if not ok:
        validate(kind, full)
    data = msgspec.msgpack.encode(full)  # the bytes msgpack.packb(full, use_bin_type=True) gives, faster
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("oversized", f"{kind} message is {len(data)} bytes")
    return data


def decode(kind: str, payload: bytes | bytearray | memoryview, *, sender: int | None = None) -> dict[str, Any]:
    """Unpack and validate one received payload; ``sender`` is the robot id taken from the key."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("oversized", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        out = _fast(kind, _FAST[kind][0].decode(payload))
    except (msgspec.DecodeError, RecursionError, TypeError, ValueError):  # ValidationError is a DecodeError
        out = None
    if out is None:  # not a valid message: the Python path says why (or, if the schema allows it, accepts it)
        try:
            msg = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)
        except Exception as exc:  # msgpack raises several unrelated types on garbage
            raise ProtocolError("undecodable", f"{type(exc).__name__}: {exc}") from None
        out = validate(kind, msg)
    if sender is not None and "id" in out and out["id"] != sender:
        raise ProtocolError("id_mismatch", f"{kind} from key of robot {sender} says id {out['id']}")
    return out


class Order:
    """The newest ``(t, seq)`` taken from each sender: a message not newer than it was replayed, duplicated or
    overtaken on the way (two paths, a router restart) and is refused (reason ``not_newer``), so an old command,
    state or mission does not displace a newer one. ``t`` first: a sender that restarts counts ``seq`` from 1
    again, but its clock has moved on.

    After ``patience`` refusals in a row from one sender the next message is taken and the order restarts from it:
    the newest may itself be the bad one (a sender whose clock stepped back, or on an open swarm a forged message
    from the far future), and it must not silence the sender for good. Only who may publish on the sender's key
    can make use of that, which in a secured swarm is the sender itself (swarmshape/security.py)."""

    def __init__(self, patience: int = 5) -> None:
        self.patience = patience
        self._last: dict[Any, tuple[float, int]] = {}
        self._refused: Counter[Any] = Counter()

    def check(self, sender: Any, m: dict[str, Any]) -> None:
        """Take ``m`` (a validated message) from ``sender`` or raise ProtocolError."""
        now, last = (m["t"], m["seq"]), self._last.get(sender)
        if last is not None and now <= last and self._refused[sender] < self.patience:
            self._refused[sender] += 1
            raise ProtocolError("not_newer", f"t = {now[0]:.3f} s, seq {now[1]} from {sender} after t = "
                                f"{last[0]:.3f} s, seq {last[1]}")
        self._last[sender], self._refused[sender] = now, 0


class DropCounter:
    """Counts accepted and dropped messages by kind and reason; thread-safe enough for callbacks."""

    def __init__(self) -> None:
        self.accepted: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.last_error: str = ""

    def ok(self, kind: str) -> None:
        self.accepted[kind] += 1

    def drop(self, kind: str, err: ProtocolError, count: int = 1) -> None:
        self.dropped[f"{kind}.{err.reason}"] += count
        self.last_error = f"{kind}: {err}"

    @property
    def total_dropped(self) -> int:
        return sum(self.dropped.values())

    def snapshot(self) -> dict[str, Any]:
        return {"accepted": dict(self.accepted), "dropped": dict(self.dropped)}
