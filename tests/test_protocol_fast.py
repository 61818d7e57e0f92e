"""protocol.decode's compiled path (msgspec) accepts exactly what the schema's Python check accepts, with the same
normalised values, and takes valid messages without the Python check."""

from __future__ import annotations

import math

import msgpack
import pytest

from swarmshape import protocol
from swarmshape.protocol import SCHEMA_VERSION, SCHEMAS, ProtocolError, decode, validate

VALID = {
    "state": {"id": 3, "x": 1.5, "y": -2, "heading": 0.1, "steering": 0.0, "speed": 0.5, "source": "world"},
    "cmd": {"id": 3, "speed": 1.0, "steer_rate": -0.5, "stop": False, "steering": 0.2, "reason": "tracking"},
    "consensus": {"id": 3, "k": 120, "gamma": [1.0, 2, 3.5, 4.0, 5.0, 6.0], "degree": 2,
                  "edges": {4: [0.1] * 6, 7: [0, 0, 0, 0, 0, 1]}, "peers": {1: 119, 4: 118}, "start_k": 50,
                  "anchor": [100, 4, 1.0, 0, 0, 1.0, 1.0, 2.0, 0.3, 4.0, 9]},
    "telemetry": {"id": 3, "k": 7, "estimate": [0.0] * 5, "gamma": [0.0] * 6, "z": [1.0] * 6, "q": [1, 2],
                  "q_ref": [1.0, 2.0], "speed": 0.0, "steer_rate": 0.0, "heading": 0.0, "steering": 0.0,
                  "mode": "tracking", "neighbours": [1, 2], "stats": {"skipped": 0, "nested": {"a": [1, 2]}},
                  "mission_t": 0.14, "zeta": [0.0] * 5, "disagreement": None},
    "vehicle": {"id": 3, "heartbeat_ok": True, "mode": "GUIDED", "armed": True, "drops": {"cmd.no_clock": 4}},
    "clock": {"speed": 1.0},
    "radio": {"loss": 0.1, "delay_s": 0.0, "jitter_s": 0.0, "burst_length": 1.0, "disabled": [2],
              "cut": [[1, 2]], "link_loss": [[1, 3, 0.5], [2, 4, 1]]},
    "event": {"kind": "disable", "detail": {"robot": 2}},
    "mission": {"trajectory": {"kind": "line", "speed": 1.0}},
}

# values a hostile or broken peer might put in any field
HOSTILE = [None, True, False, 0, -1, 2**63, 1.5, math.nan, math.inf, -math.inf, "x", "y" * 300, b"raw", [], [1.0],
           [math.nan] * 6, [1.0] * 6, [True] * 5, [1, -2], [[1, 2]], [[1, -2]], [[1, 2, 1.5]], [[1, 2, "a"]],
           {}, {1: 2}, {-1: 2}, {"a": 1}, {"a": -1}, {"a": True}, {"a" * 65: 1},
           {1: [0.0] * 6}, {1: [0.0] * 5}, {1: True}, {True: 1}, {1: 2.5},
           [1, 2] + [0.0] * 9, [-1, 2] + [0.0] * 9, [1.5, 2] + [0.0] * 9, [1, True] + [0.0] * 9,
           [1, 2, math.nan] + [0.0] * 8, [1, 2] + [0.0] * 10]


def slow(kind: str, payload: bytes) -> dict:
    """The reference: the schema's Python check alone."""
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:
        raise ProtocolError("undecodable", str(exc)) from None
    return validate(kind, msg)


def outcome(f, kind: str, payload: bytes):
    try:
        out = f(kind, payload)
    except ProtocolError as exc:
        return ("error", exc.reason)
    return ("ok", repr(out))  # repr: 1 and 1.0, lists and tuples differ


def cases():
    for kind, body in VALID.items():
        base = {"v": SCHEMA_VERSION, "t": 1.25, "seq": 9, **body}
        yield kind, base
        yield kind, {**base, "extra": [1, 2]}
        for name in SCHEMAS[kind]:
            yield kind, {k: v for k, v in base.items() if k != name}
            for value in HOSTILE:
                yield kind, {**base, name: value}
        yield kind, {**base, "seq": -1}
        yield kind, {**base, "v": SCHEMA_VERSION + 1}
        for tag in (kind, "state" if kind != "state" else "clock", 5, None, "x" * 300):
            yield kind, {**base, protocol.KIND_FIELD: tag}


@pytest.mark.parametrize("kind", list(VALID))
def test_the_compiled_decoder_agrees_with_the_schema_on_hostile_fields(kind):
    n_ok = 0
    for k, msg in cases():
        if k != kind:
            continue
        payload = msgpack.packb(msg, use_bin_type=True)
        assert outcome(decode, kind, payload) == outcome(slow, kind, payload), msg
        n_ok += outcome(slow, kind, payload)[0] == "ok"
    assert n_ok >= 2  # the cases include valid messages, not only rejected ones


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x93\x01", msgpack.packb([1, 2]), msgpack.packb("x"),
                                     b"\x81\xa1v" + b"\xdc\xff\xff" * 3])
def test_garbage_is_refused_with_the_same_reason(payload):
    assert outcome(decode, "state", payload) == outcome(slow, "state", payload)
    assert outcome(decode, "state", payload)[0] == "error"


def test_valid_messages_take_the_compiled_path(monkeypatch):
    """The Python check is the fallback only: if valid messages reached it, decode would cost ten times more."""
    def fail(*_a, **_k):
        raise AssertionError("the Python path ran for a valid message")

    monkeypatch.setattr(protocol.msgpack, "unpackb", fail)
    monkeypatch.setattr(protocol, "validate", fail)
    for kind, body in VALID.items():
        payload = msgpack.packb({"v": SCHEMA_VERSION, "t": 1.0, "seq": 1, **body}, use_bin_type=True)
        assert decode(kind, payload, sender=body.get("id"))["t"] == 1.0


def test_encode_still_refuses_what_the_schema_refuses():
    with pytest.raises(ProtocolError, match="bad_field"):
        protocol.encode("cmd", {**VALID["cmd"], "t": 0.0, "seq": 1, "speed": math.nan})
    with pytest.raises(ProtocolError, match="missing_field"):
        protocol.encode("clock", {"t": 0.0, "seq": 1})
    assert decode("cmd", protocol.encode("cmd", {**VALID["cmd"], "t": 0.0, "seq": 1}))["speed"] == 1.0


def test_a_message_on_the_key_of_another_kind_is_refused_as_that():
    """Every message names its kind: one that arrives under another kind's key (zenoh delivered samples under the
    wrong key after links re-established under loss) is refused as wrong_kind, not read as the key's kind where its
    fields happen to fit, as a vehicle state fits a clock sample (t, seq, speed; extra fields are allowed)."""
    sent = {kind: protocol.encode(kind, {"t": 1.0, "seq": 1, **body}) for kind, body in VALID.items()}
    assert decode("state", sent["state"], sender=3)["speed"] == 0.5
    for kind, payload in sent.items():
        for other in VALID:
            if other != kind:
                with pytest.raises(ProtocolError, match=f"wrong_kind: a {kind} message on a {other} key"):
                    decode(other, payload)
    state_without_its_kind = msgpack.packb({"v": SCHEMA_VERSION, "t": 1.0, "seq": 1, **VALID["state"]})
    assert decode("clock", state_without_its_kind)["speed"] == 0.5  # what an untagged one was taken for
