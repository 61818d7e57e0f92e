"""The live view for every viewer: an outside WebSocket client by either name of the Foxglove protocol.

A `LiveView` on a zenoh peer session of its own (no swarm needed), fed one robot's telemetry by a second
session; the `websockets` client offers one subprotocol name at a time, as the `@foxglove/ws-protocol` client
(`foxglove.websocket.v1` by default) and current Foxglove (`foxglove.sdk.v1`) do.
"""

from __future__ import annotations

import json
import socket
import struct
import threading
import time

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from swarmshape import protocol
from swarmshape.deploy.launch.run import free_port
from swarmshape.deploy.viewing.scene import CHANNELS, TOPIC_ROBOTS
from swarmshape.deploy.viewing.view import LiveView
from swarmshape.deploy.viewing.ws_names import FIRST_NAME, MAX_HEAD_BYTES, SDK_NAME, offered
from swarmshape.protocol import Keys
from swarmshape.transport import ZenohOptions


@pytest.fixture(scope="module")
def live_view():
    """A live view of swarm ``v`` on a free port, with robot 1's telemetry arriving at 20 Hz."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    view = LiveView("v", ZenohOptions(mode="peer", listen=[endpoint]), port=0)
    stop, ready, port = threading.Event(), threading.Event(), []
    server = threading.Thread(target=view.run, args=(stop,), kwargs={"on_ready": lambda p: (port.append(p),
                                                                                              ready.set())})
    server.start()
    assert ready.wait(20), "the live view did not start"

    def feed() -> None:
        key, seq = Keys("v").telemetry(1), 0
        with ZenohOptions(connect=[endpoint]).open() as s:
            while not stop.wait(0.05):
                seq += 1
                s.put(key, protocol.encode("telemetry", {
                    "id": 1, "t": seq * 0.05, "seq": seq, "k": seq, "estimate": [0.0, 0.0, 0.0, 0.5, 1.0],
                    "gamma": [0.0] * 6, "z": [0.0] * 6, "q": [0.0, 0.0], "q_ref": [0.0, 0.0], "speed": 0.0,
                    "steer_rate": 0.0, "heading": 0.0, "steering": 0.0, "mode": "tracking", "neighbours": [],
                    "stats": {}, "mission_t": seq * 0.05, "zeta": [0.0, 0.0, 0.0, 0.5, 1.0]}))

    feeder = threading.Thread(target=feed)
    feeder.start()
    yield view, port[0]
    stop.set()
    feeder.join(10)
    server.join(10)
    assert not server.is_alive() and not feeder.is_alive()


@pytest.mark.parametrize("name", [FIRST_NAME, SDK_NAME])
def test_a_client_by_either_name_gets_the_scene(live_view, name):
    _, port = live_view
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[name], open_timeout=10) as ws:
        assert ws.subprotocol == name
        info = json.loads(ws.recv(timeout=10))
        assert info["op"] == "serverInfo" and info["name"] == "swarmshape v"
        channels: dict[str, dict] = {}
        deadline = time.monotonic() + 10
        while not set(CHANNELS) <= set(channels):
            msg = json.loads(ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        robots = channels[TOPIC_ROBOTS]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": robots["id"]}]}))
        while isinstance(frame := ws.recv(timeout=max(0.1, deadline - time.monotonic())), str):
            pass
        assert frame[0] == 0x01 and struct.unpack_from("<I", frame, 1)[0] == 7  # message data, our subscription


def test_a_client_by_another_name_or_a_broken_handshake_is_refused_and_the_view_serves_on(live_view):
    view, port = live_view
    with pytest.raises(InvalidStatus, match="400"):
        connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v2"], open_timeout=10)
    failed = view.proxy.failed
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:  # a request head that never ends
        s.sendall(b"GET / HTTP/1.1\r\nX-Pad: " + b"a" * (MAX_HEAD_BYTES + 10))
        assert s.recv(100) == b""  # closed, without an answer
    assert view.proxy.failed == failed + 1
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[FIRST_NAME], open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"


def test_offered_names_are_read_from_every_header_line_in_any_case():
    head = (b"GET / HTTP/1.1\r\nHost: x\r\nsec-websocket-protocol: a, foxglove.websocket.v1\r\n"
            b"Sec-WebSocket-Protocol:b\r\n\r\n")
    assert offered(head) == ["a", FIRST_NAME, "b"]
    assert offered(b"HTTP/1.1 101 Switching Protocols\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n") \
        == [SDK_NAME]
