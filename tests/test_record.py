"""``swarm record`` as a real process on a real zenoh router: what it writes, what it refuses, and
what of its log survives a SIGKILL."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from mcap.reader import make_reader

from swarmshape.deploy.recording.mcap_log import load_log, new_writer, read_messages, recover
from swarmshape.deploy.recording.record import json_schema
from swarmshape.deploy.viewing.scene import CHANNELS as SCENE_CHANNELS
from swarmshape.protocol import SCHEMA_VERSION, SCHEMAS, Keys, encode, validate
from swarmshape.transport import client_options, router_options

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 15.0


def wait_until(cond: Callable[[], bool], what: str, timeout: float = TIMEOUT_S) -> None:
    """Poll a condition that has no event to wait on (a publisher's matching status)."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


@pytest.fixture
def router() -> Iterator[str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    with router_options(endpoint).open():
        yield endpoint


@pytest.fixture
def client(router: str) -> Iterator[zenoh.Session]:
    with client_options(router).open() as session:
        yield session


class Recorder:
    """``python -m swarmshape.cli record`` in its own process; its stderr lines are what is waited on."""

    def __init__(self, router: str, name: str, out: Path):
        cmd = [sys.executable, "-m", "swarmshape.cli", "record", "--name", name, "--out", str(out),
               "--connect", router, "--progress-every", "0.1"]
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self.closed = False  # stderr reached its end: the recorder has exited
        self._cond = threading.Condition()
        threading.Thread(target=self._read_stderr, daemon=True).start()

    def _read_stderr(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._cond:
                self.lines.append(line.rstrip())
                self._cond.notify_all()
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def wait_line(self, pred: Callable[[str], bool], what: str, timeout: float = TIMEOUT_S) -> str:
        with self._cond:
            if not self._cond.wait_for(lambda: self.closed or any(map(pred, self.lines)), timeout):
                raise AssertionError(f"timed out waiting for the recorder to say {what}: {self.lines}")
            found = [line for line in self.lines if pred(line)]
            assert found, f"the recorder exited before saying {what}: {self.lines}"
            return found[-1]

    def wait_received(self, n: int) -> None:
        def enough(line: str) -> bool:
            m = re.search(r"received=(\d+)", line)
            return m is not None and int(m.group(1)) >= n

        self.wait_line(enough, f"received={n}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(TIMEOUT_S)


StartRecorder = Callable[[str, Path], Recorder]


@pytest.fixture
def start_recorder(router: str) -> Iterator[StartRecorder]:
    started: list[Recorder] = []

    def start(name: str, out: Path) -> Recorder:
        rec = Recorder(router, name, out)
        started.append(rec)
        rec.wait_line(lambda line: "ready" in line, "ready")
        return rec

    yield start
    for rec in started:
        rec.kill()


def publishers(session: zenoh.Session, keys: list[str]) -> dict[str, zenoh.Publisher]:
    """Publishers that block rather than drop, returned once the recorder's subscription reached them."""
    pubs = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys}
    for k, pub in pubs.items():
        wait_until(lambda pub=pub: pub.matching_status.matching, f"the recorder's subscription to {k}")
    return pubs


def valid_messages(keys: Keys, n: int) -> list[tuple[str, str, dict[str, Any]]]:
    """``n`` messages of every kind on every key of two robots and the world: (key, kind, message)."""
    out: list[tuple[str, str, dict[str, Any]]] = []
    for seq in range(n):
        t = 100.0 + 0.01 * seq
        common = {"t": t, "seq": seq}
        for rid in (1, 2):
            floats6 = [0.5 * rid, -1.0, 2.0 * seq, 0.0, 1e-3, 7.0]
            out += [
                (keys.state(rid), "state", {**common, "id": rid, "x": 0.1 * seq, "y": -2.0, "heading": 1.0,
                                            "steering": 0.05, "speed": 0.5, "source": "world"}),
                (keys.cmd(rid), "cmd", {**common, "id": rid, "speed": 1.0, "steer_rate": -0.2,
                                        "stop": False}),
                (keys.consensus(rid), "consensus", {**common, "id": rid, "k": seq, "gamma": floats6,
                                                    "degree": 1, "edges": {rid + 1: floats6},
                                                    "peers": {3 - rid: seq - 1}, "start_k": 3}),
                (keys.telemetry(rid), "telemetry", {
                    **common, "id": rid, "k": seq, "estimate": [1.0, 2.0, 3.0, 4.0, 5.0], "gamma": floats6,
                    "z": floats6, "q": [0.0, 1.0], "q_ref": [0.5, 1.5], "speed": 0.4, "steer_rate": 0.0,
                    "heading": 0.3, "steering": 0.0, "mode": "track", "neighbours": [3 - rid],
                    "stats": {"late": 0, "dt_max": 0.012}, "mission_t": t - 100.0,
                    "zeta": [0.0, 0.0, 1.0, 1.0, 0.0]}),
                (keys.vehicle_status(rid), "vehicle", {**common, "id": rid, "heartbeat_ok": True,
                                                       "mode": "GUIDED", "armed": True}),
            ]
        out += [
            (keys.clock, "clock", {**common, "speed": 2.0}),
            (keys.radio, "radio", {**common, "loss": 0.1, "delay_s": 0.0, "jitter_s": 0.0, "burst_length": 1.0,
                                   "disabled": [2], "cut": [[1, 2]], "link_loss": [[1, 2, 0.5]]}),
            (keys.events, "event", {**common, "kind": "disable", "detail": {"robot": 2}}),
            (keys.mission, "mission", {**common, "trajectory": {"type": "circle", "radius": 5.0}}),
        ]
    return out


def as_recorded(kind: str, msg: dict[str, Any]) -> dict[str, Any]:
    """What the log should hold for a message: the validated message as plain JSON."""
    return json.loads(json.dumps(validate(kind, {"v": SCHEMA_VERSION, **msg})))


def test_records_every_kind_and_refuses_malformed(client: zenoh.Session, start_recorder: StartRecorder,
                                                  tmp_path: Path) -> None:
    keys = Keys("rec1")
    out = tmp_path / "run.mcap"
    early_token = client.liveliness().declare_token(keys.alive(1))  # exists before the recorder: history
    rec = start_recorder(keys.name, out)

    valid = valid_messages(keys, n=15)
    telemetry = next(msg for key, _, msg in valid if key == keys.telemetry(1))
    nan_stats = dict(telemetry, seq=99, stats={"jitter": math.nan})  # maps are free-form: NaN is legal
    valid.append((keys.telemetry(1), "telemetry", nan_stats))
    ok_state = {"t": 1.0, "seq": 0, "id": 1, "x": 0.0, "y": 0.0, "heading": 0.0, "steering": 0.0}
    malformed = [  # (key, payload or None for a DELETE, the drop counter label)
        (keys.state(1), b"\xc1\xc1 not msgpack", "state.undecodable"),
        (keys.state(2), encode("state", {**ok_state, "id": 3}), "state.id_mismatch"),
        (keys.cmd(1), msgpack.packb({"v": SCHEMA_VERSION, "t": 1.0, "seq": 0, "id": 1, "speed": math.nan,
                                     "steer_rate": 0.0, "stop": False}), "cmd.bad_field"),
        (keys.clock, msgpack.packb({"v": SCHEMA_VERSION + 1, "t": 1.0, "seq": 0, "speed": 1.0}), "clock.bad_version"),
        (f"{keys.prefix}/robot/1/bogus", encode("state", ok_state), "key.unknown_key"),
        (f"{keys.prefix}/robot/x/state", encode("state", ok_state), "key.bad_key"),
        (keys.state(1), None, "state.delete"),
    ]
    pubs = publishers(client, sorted({k for k, _, _ in valid} | {k for k, _, _ in malformed}))
    late_token = client.liveliness().declare_token(keys.alive(2))
    half = len(valid) // 2
    for key, kind, msg in valid[:half]:
        pubs[key].put(encode(kind, msg))
    for key, payload, _ in malformed:
        if payload is None:
            pubs[key].delete()
        else:
            pubs[key].put(payload)
    for key, kind, msg in valid[half:]:
        pubs[key].put(encode(kind, msg))
    late_token.undeclare()
    n_alive = 3  # alive/1 PUT (history), alive/2 PUT, alive/2 DELETE
    n_invalid = len(malformed)
    rec.wait_received(len(valid) + n_invalid + n_alive)
    rec.proc.send_signal(signal.SIGTERM)
    assert rec.proc.wait(TIMEOUT_S) == 0
    rec.wait_line(lambda line: line.startswith("swarm record: done"), "done")
    early_token.undeclare()

    # the ordinary reader reads it whole: every channel has a JSON Schema and the published count
    expected_counts = Counter(k for k, _, _ in valid) + Counter({f"{keys.prefix}/alive/*": n_alive,
                                                                 "recorder/invalid": n_invalid})
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    scene_counts = {topic: n for topic, n in counts.items() if topic in SCENE_CHANNELS}
    assert {t: n for t, n in counts.items() if t not in scene_counts} == dict(expected_counts)
    # the telemetry made a scene: its channels carry the SDK's schemas (tests/test_scene.py decodes them)
    assert {"/scene/robots", "/scene/shapes", "/tf", "/scene/metrics"} <= set(scene_counts)
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        if channel.topic in scene_counts:
            c = SCENE_CHANNELS[channel.topic]
            assert (channel.message_encoding, schema.name, schema.data) == (c.encoding, c.schema.name, c.schema.data)
            continue
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        assert json.loads(schema.data)["type"] == "object"
    with open(out, "rb") as f:  # publish_time and sequence come from the message's t and seq
        _, _, first = next(make_reader(f).iter_messages(topics=[keys.state(1)]))
    assert (first.publish_time, first.sequence) == (100 * 10**9, 0)

    # the JSON holds the published values, in order per key
    log = load_log(out)
    assert log.complete
    for key in {k for k, _, _ in valid}:
        expected = [as_recorded(kind, msg) for k, kind, msg in valid if k == key]
        if key == keys.telemetry(1):
            expected[-1]["stats"] = {"jitter": None}
        assert log.messages[key] == expected, key
    assert [(m["id"], m["alive"]) for m in log.messages[f"{keys.prefix}/alive/*"]] == [(1, True), (2, True),
                                                                                       (2, False)]

    # malformed samples: not data, but each one recorded with key and reason, and counted
    invalid = Counter(f"{m['kind']}.{m['reason']}" for m in log.messages["recorder/invalid"])
    assert sum(invalid.values()) == n_invalid and set(invalid) == {label for _, _, label in malformed}
    meta = log.metadata["swarmshape.recorder"]
    assert json.loads(meta["invalid_by_reason"]) == dict(invalid)
    assert int(meta["written"]) == len(valid) + n_alive and meta["queue_drops"] == "0"
    assert log.metadata["swarmshape"]["swarm"] == keys.name


def test_sigkill_loses_only_the_last_chunk(client: zenoh.Session, start_recorder: StartRecorder,
                                           tmp_path: Path) -> None:
    keys = Keys("rec2")
    out, fixed = tmp_path / "killed.mcap", tmp_path / "recovered.mcap"
    rec = start_recorder(keys.name, out)
    pubs = publishers(client, [keys.state(rid) for rid in range(5)])
    sent: dict[tuple[str, int], dict[str, Any]] = {}
    stop = threading.Event()

    def publish_at_1khz() -> None:
        t0 = time.monotonic()
        for seq in range(100_000):
            if stop.is_set():
                return
            for rid in range(5):
                msg = {"t": time.time(), "seq": seq, "id": rid, "x": 0.1 * seq, "y": 1.0, "heading": 0.0,
                       "steering": 0.0}
                sent[(keys.state(rid), seq)] = as_recorded("state", msg)
                pubs[keys.state(rid)].put(encode("state", msg))
            time.sleep(max(0.0, t0 + (seq + 1) * 0.005 - time.monotonic()))  # pacing: 5 keys x 200 Hz

    publisher = threading.Thread(target=publish_at_1khz)
    publisher.start()
    try:
        rec.wait_received(2000)
        rec.proc.kill()
        killed_ns = time.time_ns()
        rec.proc.wait(TIMEOUT_S)
    finally:
        stop.set()
        publisher.join(TIMEOUT_S)

    got = list(read_messages(out))
    assert len(got) >= 1000  # the complete chunks of about 2 s at 1000 msg/s
    for topic, _, msg in got:
        assert msg == sent[(topic, msg["seq"])]
    lost_s = (killed_ns - max(t for _, t, _ in got)) / 1e9
    assert lost_s < 1.5, f"the newest message kept was received {lost_s:.2f} s before the kill"
    assert not load_log(out).complete

    assert recover(out, fixed) == len(got)
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        assert sum(1 for _ in reader.iter_messages()) == len(got)
    assert load_log(fixed).metadata["swarmshape"]["swarm"] == keys.name


def test_json_schemas_follow_the_protocol() -> None:
    for kind, fields in SCHEMAS.items():
        schema = json_schema(kind)
        assert list(schema["properties"]) == list(fields)
        assert schema["required"] == [f for f, spec in fields.items() if not str(spec).endswith("?")]


def test_read_messages_stops_cleanly_at_any_truncation(tmp_path: Path) -> None:
    """Cut a log at every few bytes: what is read is always a prefix of whole chunks, never an error."""
    full = tmp_path / "full.mcap"
    with open(full, "wb") as f:
        writer = new_writer(f, library="test")
        channel = writer.register_channel("a", "json", writer.register_schema("s", "jsonschema", b"{}"))
        for i in range(100):
            writer.add_message(channel, i, json.dumps({"i": i}).encode(), i)
            if i % 10 == 9:
                writer.flush()  # close a chunk, as the recorder does every FLUSH_EVERY_S
            if i == 50:
                writer.add_metadata("m", {"k": "v"})
        writer.finish()
    data = full.read_bytes()
    assert [m["i"] for _, _, m in read_messages(full)] == list(range(100))
    cut = tmp_path / "cut.mcap"
    previous = 0
    for size in range(0, len(data), 11):
        cut.write_bytes(data[:size])
        got = [m["i"] for _, _, m in read_messages(cut)]
        assert got == list(range(len(got))) and len(got) % 10 == 0 and len(got) >= previous
        previous = len(got)
    assert previous == 100
