"""``swarm view``: the swarm's Foxglove scene, live over Foxglove's WebSocket protocol.

A zenoh client like any other swarm process, so any host of a running swarm can start one: it
subscribes to the agents' telemetry, the world's events and radio model and the liveliness tokens
(what ``deploy/viewing/scene.py`` builds the scene from), and serves the scene's channels with the Foxglove
SDK's WebSocket server, behind a proxy that also accepts the protocol's first name, ``foxglove.websocket.v1``
(deploy/viewing/ws_names.py). Open Foxglove, *Open connection* -> *Foxglove WebSocket* -> ``ws://HOST:PORT``, then
import ``docs/foxglove-layout.json``. ``swarm run --live [PORT]`` starts one beside the recorder.

Subscriptions are zenoh ring channels drained once per scene frame in the main thread (no callback
threads; the newest samples win when it falls behind, which the scene does not need anyway).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import foxglove
import zenoh

from swarmshape import protocol
from swarmshape.protocol import Keys
from swarmshape.scenario import load
from swarmshape.security import add_keys_argument, secured
from swarmshape.transport import ZenohOptions, install_stop_handlers, options_from_env

from .scene import CHANNELS, SCENE_HZ, SafetyField, SwarmScene
from .ws_names import FIRST_NAME, NameProxy

RING_DEPTH = 4096  # samples a subscription holds between two frames: 9 agents' 50 Hz telemetry for 9 s


class LiveView:
    """A scene fed from zenoh and published to Foxglove WebSocket clients."""

    def __init__(self, name: str, options: ZenohOptions, host: str = "127.0.0.1", port: int = 8765,
                 rate_hz: float = SCENE_HZ, field: SafetyField | None = None):
        self.keys = Keys(name)
        self.options = options
        self.host, self.port = host, port
        self.scene = SwarmScene(rate_hz=rate_hz, field=field)
        self.counter = protocol.DropCounter()
        self.published = 0
        self.proxy: NameProxy | None = None

    def _drain(self, subs: list) -> None:
        """Fold what arrived into the scene; a sample that fails validation is counted and skipped."""
        tel, events, radio, alive = subs
        now = time.time_ns()
        for sub, kind in ((tel, "telemetry"), (events, "event"), (radio, "radio"), (alive, "alive")):
            while (s := sub.try_recv()) is not None:
                try:
                    if kind == "alive":
                        self.scene.alive(self.keys.robot_id(str(s.key_expr)), s.kind == zenoh.SampleKind.PUT, now)
                    elif kind == "telemetry":
                        rid = self.keys.robot_id(str(s.key_expr))
                        self.scene.telemetry(rid, protocol.decode(kind, s.payload.to_bytes(), sender=rid), now)
                    elif kind == "event":
                        self.scene.event(protocol.decode(kind, s.payload.to_bytes()), now)
                    else:
                        self.scene.radio(protocol.decode(kind, s.payload.to_bytes()))
                except protocol.ProtocolError as err:
                    self.counter.drop(kind, err)
                else:
                    self.counter.ok(kind)

    def run(self, stop: threading.Event, on_ready=None) -> None:
        """Serve until ``stop`` is set; ``on_ready(port)`` runs once the server listens and zenoh is subscribed."""
        ctx = foxglove.Context()
        # the SDK's server on a loopback port of its own; clients reach it through the proxy (both names)
        server = foxglove.start_server(name=f"swarmshape {self.keys.name}", host="127.0.0.1", port=0, context=ctx)
        self.proxy = NameProxy(self.host, self.port, server.port)
        channels = {t: foxglove.Channel(t, schema=c.schema, message_encoding=c.encoding, context=ctx)
                    for t, c in CHANNELS.items()}

        def ring() -> zenoh.handlers.RingChannel:
            return zenoh.handlers.RingChannel(RING_DEPTH)

        try:
            self.proxy.start()
            with self.options.open() as session:
                k = self.keys
                subs = [session.declare_subscriber(f"{k.prefix}/robot/*/telemetry", ring()),
                        session.declare_subscriber(k.events, ring()), session.declare_subscriber(k.radio, ring()),
                        session.liveliness().declare_subscriber(f"{k.prefix}/alive/*", ring(), history=True)]
                if on_ready:
                    on_ready(self.proxy.port)
                try:
                    while not stop.is_set():
                        self._drain(subs)
                        now = time.time_ns()
                        if self.scene.due(now):
                            for f in self.scene.frame(now):
                                channels[f.topic].log(f.data, log_time=f.log_time)
                                self.published += 1
                        stop.wait(self.scene.seconds_to_next(time.time_ns()))
                finally:
                    for s in subs:
                        s.undeclare()
        finally:
            self.proxy.stop()
            server.stop()


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "view", help="serve a running swarm's scene to Foxglove over its WebSocket protocol",
        description="Subscribe to a running swarm (as a zenoh client) and serve its scene (robots, trails, the true, "
                    "desired and estimated shapes, the graph, metrics and the event log) over Foxglove's WebSocket "
                    "protocol. In Foxglove: Open connection -> Foxglove WebSocket -> ws://HOST:PORT.")
    p.add_argument("--name", required=True, help="swarm name (keys under swarm/NAME)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh router to connect to, repeatable (default: $SWARM_ZENOH_CONNECT or tcp/127.0.0.1:7447)")
    p.add_argument("--host", default="127.0.0.1", help="address the WebSocket server binds (default 127.0.0.1; "
                                                       "0.0.0.0 serves other hosts)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765, Foxglove's; 0: a free one)")
    p.add_argument("--rate", type=float, default=SCENE_HZ, help=f"scene frames per second (default {SCENE_HZ:g})")
    p.add_argument("--scenario", default=None, metavar="TOML",
                   help="the swarm's scenario ('paper': the built-in one): the scene draws each robot's safety disc, "
                        "the fence and the obstacles")
    add_keys_argument(p, "identity recorder: a read-only observer")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in [0, 65535], got {args.port}")
    stop = threading.Event()
    install_stop_handlers(stop)
    options = secured(ZenohOptions(connect=args.connect) if args.connect else options_from_env(), args.keys,
                      "recorder")
    view = LiveView(args.name, options, args.host, args.port, args.rate,
                    None if args.scenario is None else SafetyField.of(load(args.scenario)))

    def ready(port: int) -> None:
        _say(f"ready: serving swarm {args.name} on ws://{args.host}:{port}")

    try:
        view.run(stop, on_ready=ready)
    except zenoh.ZError as exc:
        _say(f"error: zenoh: {exc}")
        return 1
    except (RuntimeError, OSError) as exc:  # the SDK's server, the proxy (e.g. the port is taken)
        _say(f"error: {exc}")
        return 1
    _say(f"done: {view.scene.frames} frames, {view.published} messages published, "
         f"{view.proxy.translated} clients by the name {FIRST_NAME}; "
         f"received {dict(view.counter.accepted)}, invalid {dict(view.counter.dropped)}")
    return 0


def _say(line: str) -> None:
    print(f"swarm view: {line}", file=sys.stderr, flush=True)
