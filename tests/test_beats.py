"""The routers' beats (deploy/routing/beats.py): when a host's router finds that another no longer routes to it, and
when it must not (a stall under loss, a transport zenoh is closing, a peer that is not a router, a late beat)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
from hypothesis import given
from hypothesis import strategies as st

from swarmshape.deploy.launch.run import free_port, wait_for_port
from swarmshape.deploy.routing.beats import (
    AGE_SKEW_S,
    BEAT_KEY,
    MAX_PEERS,
    SILENT_S,
    Beat,
    BeatWatch,
    decode_beat,
    encode_beat,
)
from swarmshape.transport import ZenohOptions, client_options

REPO = Path(__file__).resolve().parents[1]
ME, OTHER = "a" * 32, "b" * 32


def linked_watch(now: float = 0.0) -> BeatWatch:
    w = BeatWatch(ME)
    w.opened(OTHER, now)
    w.links({OTHER: 2}, now)
    return w


def beats(w: BeatWatch, t0: float, t1: float, their_age=lambda t: t, step: float = 0.1) -> None:
    t = t0
    while t < t1:
        w.links({OTHER: 2}, t)
        w.beat(Beat(OTHER, {ME: their_age(t)}), t)
        t += step


def test_a_router_whose_beats_stop_while_linked_is_lost_after_the_silence_but_not_before():
    w = linked_watch()
    beats(w, 0.0, 5.0)
    w.links({OTHER: 2}, 5.0 + SILENT_S - 0.2)
    assert w.lost(5.0 + SILENT_S - 0.2) == []  # under heavy loss beats stopped for up to 8.9 s and came back
    w.links({OTHER: 2}, 5.0 + SILENT_S)
    assert [z for z, _ in w.lost(5.0 + SILENT_S)] == [OTHER]


def test_silence_counts_only_while_linked_and_only_for_routers_that_beat():
    w = linked_watch()
    beats(w, 0.0, 5.0)
    w.links({}, 6.0)  # zenoh is closing the transport: no link left
    w.links({OTHER: 1}, 12.0)  # a redial joined it
    assert w.lost(12.0 + SILENT_S - 0.5) == []  # linked for less than SILENT_S since
    w.links({OTHER: 1}, 12.0 + SILENT_S)
    assert [z for z, _ in w.lost(12.0 + SILENT_S)] == [OTHER]
    quiet = BeatWatch(ME)  # a peer that is not one of the swarm's routers never beats
    quiet.opened(OTHER, 0.0)
    quiet.links({OTHER: 1}, 0.0)
    quiet.links({OTHER: 1}, 100.0)
    assert quiet.lost(100.0) == []


def test_a_new_transport_forgets_what_the_last_one_showed():
    w = linked_watch()
    beats(w, 0.0, 2.0)
    w.closed(OTHER)
    w.opened(OTHER, 30.0)
    w.links({OTHER: 1}, 30.0)
    w.links({OTHER: 1}, 30.0 + SILENT_S)
    assert w.lost(30.0 + SILENT_S) == []  # it has not beaten on this transport yet


def test_the_other_end_keeping_an_older_transport_is_a_replaced_one_at_once():
    w = BeatWatch(ME)
    beats(w, 0.0, 0.1)  # no transport open: not judged
    assert w.lost(0.1) == []
    w.opened(OTHER, 40.0)
    w.links({OTHER: 1}, 40.0)
    # the other end answers on the transport it kept from the start of the run: 40 s old against 0.3 s here
    w.beat(Beat(OTHER, {ME: 40.3}), 40.3)
    assert [z for z, _ in w.lost(40.3)] == [OTHER]


def test_a_slow_handshake_or_a_late_beat_is_no_replaced_transport():
    w = linked_watch(10.0)
    # the other end opened its half up to a few seconds earlier (its last handshake message retransmitted) ...
    beats(w, 10.0, 20.0, their_age=lambda t: t - 10.0 + AGE_SKEW_S - 0.5)
    # ... and a beat held 4 s in a stalled queue says its transport was younger than it is
    w.beat(Beat(OTHER, {ME: 12.0 - 10.0}), 16.0)
    assert w.lost(16.0) == []


def test_ages_list_the_open_transports_within_the_bound():
    w = BeatWatch(ME)
    for i in range(MAX_PEERS + 5):
        w.opened(f"{i:x}", float(i))
    ages = w.ages(100.0)
    assert len(ages) == MAX_PEERS and ages["0"] == 100.0
    assert decode_beat(encode_beat(Beat(ME, ages))) == Beat(ME, ages)


@given(st.binary(max_size=200))
def test_any_bytes_decode_to_a_valid_beat_or_none(payload):
    beat = decode_beat(payload)
    assert beat is None or (len(beat.zid) <= 32 and len(beat.ages) <= MAX_PEERS)


def test_malformed_beats_are_refused():
    enc = msgspec.msgpack.encode
    for bad in (enc([ME]), enc(["not hex", {}]), enc([ME, {OTHER: -1.0}]), enc([ME, {OTHER: float("nan")}]),
                enc([ME, {f"{i:x}": 1.0 for i in range(MAX_PEERS + 1)}]), enc([ME, {}, "extra"]), b"\xc1"):
        assert decode_beat(bad) is None, bad


def test_a_router_told_it_was_replaced_starts_afresh_and_routes_again(tmp_path):
    """A real router, a peer that beats as another host's router would after zenoh joined a redial to the transport
    it kept (its age of the router's transport far older than the router's of it), and a client of the router:
    the router starts afresh at once, in the same process with a new zenoh id, and routes the peer's samples
    again."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with open(tmp_path / "router.log", "w") as log:
        router = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "router", "--listen", endpoint],
                                  env=env, cwd=REPO, stderr=log, text=True)
    try:
        assert wait_for_port(endpoint, 15.0), "router did not come up"
        heard: list[str] = []
        router_zids: set[str] = set()
        got = threading.Event()
        peer_opts = ZenohOptions(mode="peer", connect=[endpoint])
        with peer_opts.open() as peer, client_options(endpoint).open() as client:
            me = str(peer.info.zid())
            peer.declare_subscriber(BEAT_KEY, lambda s: router_zids.add(decode_beat(s.payload.to_bytes()).zid))
            client.declare_subscriber("beats-test/x", lambda s: (heard.append(s.payload.to_string()), got.set()))
            deadline = time.monotonic() + 10.0
            while not router_zids and time.monotonic() < deadline:
                time.sleep(0.1)
            assert router_zids, "no beat from the router"
            first = next(iter(router_zids))
            t0 = time.monotonic()
            while time.monotonic() - t0 < 8.0 and len(router_zids) < 2:
                peer.put(BEAT_KEY, encode_beat(Beat(me, {first: 600.0})))
                time.sleep(0.1)
            took = time.monotonic() - t0
            # judged on the first such beat (the unit tests above); the rest is the process starting again
            assert len(router_zids) == 2, f"the router kept its session for {took:.1f} s:\n{_text(tmp_path)}"
            assert router.poll() is None  # the same process: a supervisor sees no death
            deadline = time.monotonic() + 10.0  # the client and the peer link to the new session
            while not got.is_set() and time.monotonic() < deadline:
                peer.put("beats-test/x", "after")
                time.sleep(0.2)
            assert "after" in heard, "nothing routed after the router started afresh"
        assert f"router {me} no longer routes to this host: it kept a transport" in _text(tmp_path)
    finally:
        router.terminate()
        router.wait(timeout=10)


def _text(tmp_path: Path) -> str:
    return (tmp_path / "router.log").read_text()
