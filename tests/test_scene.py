"""The Foxglove scene, live and recorded, from one short 6-robot run of real processes.

A real Foxglove WebSocket client (serverInfo, advertise, subscribe, binary message frames) talks to
``swarm run --live``'s ``swarm view``. It offers both names of the protocol: ``foxglove.websocket.v1``
and ``foxglove.sdk.v1``, the name the SDK's server (0.30) accepts, the same protocol. The scene messages
are decoded with the protobuf schemas the server advertises and the MCAP stores, not with the SDK.
Robot 6 is disabled at t = 4 s, so the scene must mark it failed and draw the shape of the other five.
"""

from __future__ import annotations

import base64
import json
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from websockets.sync.client import connect

from swarmshape.core.shape import abstract_shape
from swarmshape.deploy.launch.run import free_port, run_deployment
from swarmshape.deploy.recording.mcap_log import load_log
from swarmshape.deploy.recording.scene_plot import decoder, plot_scene, read_scene
from swarmshape.deploy.viewing.layout import layout_json
from swarmshape.deploy.viewing.scene import CHANNELS, METRICS_SCHEMA, SCENE_HZ
from swarmshape.protocol import Keys
from swarmshape.scenario import dump_toml, load

REPO = Path(__file__).resolve().parents[1]
IDS = list(range(1, 7))
FAIL_ID, FAIL_AT = 6, 4.0
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
LIVE_TOPICS = ("/scene/robots", "/scene/shapes", "/scene/estimates", "/scene/metrics", "/tf")


def scenario(tmp: Path):
    d = {
        "name": "scene", "duration_s": 8.0, "metrics": {"window_start_s": 6.0},
        "rates": {"control_hz": 50.0, "warmup_s": 2.0},
        "gains": {"kbar": [2.5, 2.5, 3.0, 0.5, 0.5], "kchk": 0.0008},
        "trajectory": {"kind": "line", "origin": [2.25, 0.75], "heading": 0.0, "speed": 0.4, "s2": 0.7, "s1": 2.0},
        "graph": {"edges": [[1, 2], [2, 3], [3, 6], [6, 5], [5, 4], [4, 1], [2, 5], [1, 5], [3, 5]]},
        "robots": [{"id": i, "state": [1.5 * ((i - 1) % 3), 1.5 * ((i - 1) // 3), 0.0, 0.0]} for i in IDS],
        "faults": [{"kind": "disable", "at": FAIL_AT, "robot": FAIL_ID}],
        "network": {"neighbour_timeout_s": 0.5},
    }
    path = tmp / "scene.toml"
    path.write_text(dump_toml(d))
    return load(path), str(path)


def foxglove_client(port: int, received: dict, stop_after_mission_t: float, timeout: float = 60.0) -> None:
    """Connect, read the advertised channels, subscribe to LIVE_TOPICS, decode until the mission reaches
    ``stop_after_mission_t``; fills ``received`` with the advertisement and (arrival, log time, message)."""
    with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        received["subprotocol"] = ws.subprotocol
        channels: dict[int, dict] = {}
        deadline = time.monotonic() + timeout
        while not set(LIVE_TOPICS) <= {c["topic"] for c in channels.values()}:
            msg = json.loads(ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg["op"] == "serverInfo":
                received["server_info"] = msg
            elif msg["op"] == "advertise":
                channels.update({c["id"]: c for c in msg["channels"]})
        received["channels"] = {c["topic"]: c for c in channels.values()}
        subs = {}
        for sub_id, c in enumerate((c for c in channels.values() if c["topic"] in LIVE_TOPICS), start=1):
            subs[sub_id] = c
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": s, "channelId": c["id"]}
                                                                   for s, c in subs.items()]}))
        decoders = {s: (decoder(c["schemaName"], base64.b64decode(c["schema"])) if c["encoding"] == "protobuf"
                        else json.loads) for s, c in subs.items()}
        out = received["messages"] = {t: [] for t in LIVE_TOPICS}
        while time.monotonic() < deadline:
            frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(frame, str):
                continue  # advertise/unadvertise of other channels, status
            assert frame[0] == 0x01, f"unexpected binary opcode {frame[0]}"
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            msg = decoders[sub_id](frame[13:])
            out[subs[sub_id]["topic"]].append((time.monotonic(), log_time, msg))
            if subs[sub_id]["topic"] == "/scene/metrics" and msg["t"] >= stop_after_mission_t:
                return
        raise AssertionError(f"the mission did not reach t = {stop_after_mission_t} s on the live view")


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("scene")
    sc, path = scenario(tmp)
    port = free_port()
    received: dict = {}
    errors: list[BaseException] = []

    def during(dep) -> None:
        try:
            foxglove_client(port, received, stop_after_mission_t=sc.duration_s - 0.5)
        except BaseException as exc:  # reported by the test, not lost in the thread
            errors.append(exc)

    summary = run_deployment(sc, path, tmp / "out", figures=False, quiet=True, during=during, live_port=port)
    assert not errors, errors
    return {"sc": sc, "summary": summary, "live": received, "mcap": tmp / "out" / "swarm.mcap", "out": tmp / "out"}


def entity_ids(update) -> set[str]:
    return {e.id for e in update.entities}


def meta(entity) -> dict[str, str]:
    return {kv.key: kv.value for kv in entity.metadata}


def test_live_scene_over_foxglove_websocket(live_run):
    live, summary = live_run["live"], live_run["summary"]
    assert not summary["failures"], summary["failures"]
    assert live["subprotocol"] == "foxglove.sdk.v1"
    chans = live["channels"]
    for topic in LIVE_TOPICS:  # advertised with the well-known schema the scene declares
        c = CHANNELS[topic]
        assert (chans[topic]["encoding"], chans[topic]["schemaName"]) == (c.encoding, c.schema.name)
    assert chans["/scene/robots"]["schemaName"] == "foxglove.SceneUpdate"
    assert chans["/tf"]["schemaName"] == "foxglove.FrameTransforms"

    # a steady rate: the server stamps each frame when the scene is built, on a 1/SCENE_HZ grid
    robots = live["messages"]["/scene/robots"]
    stamps = np.array([lt for _, lt, _ in robots]) / 1e9
    span = stamps[-1] - stamps[0]
    assert span > 4.0 and len(robots) >= 0.9 * span * SCENE_HZ, (len(robots), span)
    assert abs(np.median(np.diff(stamps)) - 1 / SCENE_HZ) < 0.1 / SCENE_HZ
    arrivals = np.array([a for a, _, _ in robots])
    assert np.max(np.diff(arrivals)) < 1.0  # none held back for long on the way to the client

    # every robot has an entity; the disabled one is marked failed, the others are not
    last = robots[-1][2]
    ents = {e.id: e for e in last.entities}
    assert set(ents) == {f"robot/{i}" for i in IDS}
    status = {int(meta(e)["robot"]): meta(e)["status"] for e in ents.values()}
    assert status[FAIL_ID] == "failed" and "FAILED" in ents[f"robot/{FAIL_ID}"].texts[0].text
    assert all(s not in ("failed", "lost") for i, s in status.items() if i != FAIL_ID), status
    shapes = live["messages"]["/scene/shapes"][-1][2]
    assert entity_ids(shapes) == {"shape/true", "shape/desired"}
    assert all(len(e.lines[0].points) > 20 for e in shapes.entities)
    assert entity_ids(live["messages"]["/scene/estimates"][-1][2]) == {f"estimate/{i}" for i in IDS if i != FAIL_ID}
    tf = live["messages"]["/tf"][-1][2]
    assert {t.child_frame_id for t in tf.transforms} >= {f"robot_{i}" for i in IDS} | {"shape", "desired"}
    m = live["messages"]["/scene/metrics"][-1][2]
    assert set(m) == set(METRICS_SCHEMA["properties"])
    assert m["alive"] == len(IDS) - 1 and m["robots"] == len(IDS)
    # the five track the line: the same tolerance as the processes test's settled window (tests/test_processes.py)
    assert m["tracking_error_centre_m"] < 0.3 and m["invariant"] is not None


def test_recorded_scene_decodes_with_well_known_schemas(live_run):
    path = live_run["mcap"]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {c.topic: (c, summary.schemas[c.schema_id]) for c in summary.channels.values()}
    for topic, c in CHANNELS.items():
        channel, schema = by_topic[topic]
        assert (channel.message_encoding, schema.name, schema.encoding) == (c.encoding, c.schema.name,
                                                                            c.schema.encoding)
    topics = ("/scene/robots", "/scene/shapes", "/scene/estimates", "/scene/graph", "/scene/trails", "/tf",
              "/scene/log")
    scene = read_scene(path, topics)  # decoded with the schemas stored in the file
    robots = scene["/scene/robots"]
    assert len(robots) >= 0.9 * (robots[-1][0] - robots[0][0]) / 1e9 * SCENE_HZ
    # the same entities as the live view showed at its last frame (later, as the run stops, robots go lost)
    _, live_ns, live_last = live_run["live"]["messages"]["/scene/robots"][-1]

    def key_at_live(topic: str) -> int:  # the last frame at or before the live one
        return max(i for i, (lt, _) in enumerate(scene[topic]) if lt <= live_ns)

    assert entity_ids(scene["/scene/robots"][key_at_live("/scene/robots")][1]) == entity_ids(live_last)
    assert entity_ids(scene["/scene/shapes"][key_at_live("/scene/shapes")][1]) == {"shape/true", "shape/desired"}
    assert entity_ids(scene["/scene/estimates"][key_at_live("/scene/estimates")][1]) == {
        f"estimate/{i}" for i in IDS if i != FAIL_ID}
    graph = scene["/scene/graph"][key_at_live("/scene/graph")][1].entities[0]
    g = meta(graph)
    health = dict(e.split(":") for e in g["edges"].split(";"))
    assert {e for e, h in health.items() if h == "down"} == {"3-6", "5-6"}  # robot 6's two edges
    assert int(g["down"]) == 2 and all(h == "two_way" for e, h in health.items() if "6" not in e), health
    logs = [m.message for _, m in scene["/scene/log"]]
    assert any("disable" in t and f"robot {FAIL_ID}" in t for t in logs), logs
    assert any(f"robot {FAIL_ID}:" in t and "failed" in t for t in logs), logs

    # the true shape drawn is Phi of the alive robots' q in the raw telemetry the same recorder wrote
    log, keys = load_log(path), Keys(live_run["sc"].name)
    lt_frame, shapes = scene["/scene/shapes"][key_at_live("/scene/shapes")]
    true_entity = next(e for e in shapes.entities if e.id == "shape/true")
    drawn = np.array(json.loads(meta(true_entity)["shape"]))
    q = []
    for rid in IDS:
        if rid == FAIL_ID:
            continue
        times, msgs = log.log_times[keys.telemetry(rid)], log.messages[keys.telemetry(rid)]
        q.append(msgs[max(i for i, t in enumerate(times) if t <= lt_frame)]["q"])
    assert np.allclose(drawn, abstract_shape(np.array(q)), atol=1e-5)


def test_scene_plot_draws_the_recorded_scene(live_run, tmp_path):
    counts = plot_scene(live_run["mcap"], tmp_path / "scene.png")
    assert counts["/scene/robots"] == len(IDS) and counts["/scene/shapes"] == 2
    assert (tmp_path / "scene.png").stat().st_size > 20_000


def test_committed_layout_is_the_generated_one():
    committed = (REPO / "docs" / "foxglove-layout.json").read_text()
    assert committed == layout_json(), (
        "regenerate: python -m swarmshape.deploy.viewing.layout > docs/foxglove-layout.json")
    text = json.dumps(json.loads(committed))
    for path in (p for p in text.split('"') if p.startswith("/scene/metrics.")):
        node = METRICS_SCHEMA
        for part in path.split(".")[1:]:  # every plotted path names a field of the metrics message
            node = node["properties"][part]
