"""The routers' beats and probes (deploy/routing/beats.py, probes.py): when a host's router finds that another no
longer routes to it, and when it must not (a stall under loss, a transport zenoh is closing, a peer that is not a
router, a late beat, a forged or replayed probe)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import msgspec
from hypothesis import given
from hypothesis import strategies as st

from swarmshape.deploy.launch.run import free_port, wait_for_port
from swarmshape.deploy.routing.beats import (
    AGE_SKEW_S,
    BEAT_KEY,
    DEAF_S,
    MAX_PEERS,
    SILENT_S,
    Beat,
    BeatWatch,
    decode_beat,
    encode_beat,
)
from swarmshape.deploy.routing.probes import (
    CLEAR_LOST,
    CLEAR_WINDOW,
    MAX_KEYS,
    PROBE_LATE_S,
    PROBES_PER_BEAT,
    ProbeSender,
    ProbeWatch,
)
from swarmshape.transport import ZenohOptions, client_options, endpoint_address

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


def probed(sender: ProbeSender, zid: str = OTHER) -> ProbeWatch:
    w = ProbeWatch()
    w.learn(zid, sender.key)
    return w


@given(st.lists(st.booleans(), min_size=1, max_size=150), st.integers(0, 3), st.randoms(use_true_random=False))
def test_a_path_is_clear_exactly_when_the_last_windows_probes_came_with_at_most_one_lost(delivered, spread, rnd):
    """Any pattern of loss, and probes that overtake each other by up to ``spread`` places: clear iff at most
    CLEAR_LOST of the CLEAR_WINDOW sequence numbers up to the highest heard are missing (and the newest fresh)."""
    sender = ProbeSender(9)
    sent = [d for _ in range((len(delivered) + PROBES_PER_BEAT - 1) // PROBES_PER_BEAT) for d in sender.next()]
    arriving = [(i + rnd.uniform(0, spread), d) for i, (d, ok) in enumerate(zip(sent, delivered, strict=False)) if ok]
    w, heard = probed(sender), set()
    for _, d in sorted(arriving):
        seq = msgspec.msgpack.decode(d)[1]
        fits = not heard or seq > max(heard) - CLEAR_WINDOW
        assert w.heard(d, 1.0) == (None if fits and seq not in heard else "replayed")
        assert w.heard(d, 1.0) == "replayed"  # the same probe again
        heard |= {seq} if fits else set()
    in_window = {q for q in heard if heard and q > max(heard) - CLEAR_WINDOW}
    assert (OTHER in w.clear(1.0)) == (len(in_window) >= CLEAR_WINDOW - CLEAR_LOST)
    assert w.clear(1.0 + PROBE_LATE_S + 0.01) == set()  # the newest is stale: not clear, whatever came before


def test_probes_of_another_key_a_forged_signature_or_garbage_are_refused_by_name():
    sender, stranger = ProbeSender(9), ProbeSender(9)
    w = probed(sender)
    good = sender.next()[0]
    forged = bytearray(good)
    forged[-1] ^= 1
    for bad, why in ((stranger.next()[0], "unknown"), (bytes(forged), "forged"), (b"", "malformed"),
                     (b"\xc1", "malformed"), (msgspec.msgpack.encode([1, 2, 3]), "malformed")):
        assert w.heard(bad, 0.0) == why, bad
    assert w.heard(good, 0.0) is None


def test_keys_outlive_transports_within_a_bound():
    """A router process keeps its key for life, so another keeps it past a transport's end; a swarm of routers
    coming and going leaves at most MAX_KEYS."""
    first = ProbeSender(9)
    w = BeatWatch(ME)
    w.opened(OTHER, 0.0)
    w.beat(Beat(OTHER, {}, first.key), 0.0)
    w.closed(OTHER)
    assert w.probes.ports() == {OTHER: 9}
    for i in range(MAX_KEYS + 3):
        w.probes.learn(f"{i:x}", ProbeSender(100 + i).key)
    assert len(w.probes.ports()) == MAX_KEYS


def test_the_address_of_a_locator():
    assert endpoint_address("tls/10.231.0.2:7447") == ("10.231.0.2", 7447)
    assert endpoint_address("quic/10.0.0.1:7447?rel=0") == ("10.0.0.1", 7447)
    assert endpoint_address("udp/[::1]:40000") == ("::1", 40000)


def probes_clear(w: BeatWatch, sender: ProbeSender, t0: float, t1: float, lose=lambda seq: False) -> None:
    t = t0
    while t < t1:
        w.links({OTHER: 2}, t)
        for d in sender.next():
            if not lose(msgspec.msgpack.decode(d)[1]):
                assert w.probes.heard(d, t) is None
        t += 0.1


def test_a_router_whose_beats_stop_on_a_clear_path_is_deaf_within_a_second_and_a_lossy_path_waits():
    sender = ProbeSender(9)
    w = linked_watch()
    w.beat(Beat(OTHER, {ME: 0.0}, sender.key), 0.0)
    beats(w, 0.0, 5.0)
    probes_clear(w, sender, 0.0, 5.0 + DEAF_S - 0.2)
    assert w.lost(5.0 + DEAF_S - 0.2) == []  # nine beats lost in a row: not yet
    probes_clear(w, sender, 5.0 + DEAF_S - 0.2, 5.0 + DEAF_S + 0.05)
    assert [(z, why.startswith("its probes arrive")) for z, why in w.lost(5.0 + DEAF_S + 0.05)] == [(OTHER, True)]
    lossy = linked_watch()  # 30 % loss: beats stall for seconds, and the probes say the path is not clear
    lossy.beat(Beat(OTHER, {ME: 0.0}, sender.key), 0.0)
    probes_clear(lossy, sender, 0.0, SILENT_S - 0.1, lose=lambda seq: seq % 10 < 3)
    assert lossy.lost(SILENT_S - 0.1) == []
    probes_clear(lossy, sender, SILENT_S - 0.1, SILENT_S + 0.05, lose=lambda seq: seq % 10 < 3)
    assert [z for z, _ in lossy.lost(SILENT_S + 0.05)] == [OTHER]  # the beats' own rule still holds


def test_after_a_partition_the_end_that_made_a_new_transport_still_probes_and_the_other_judges_it():
    """After a partition one end keeps its old transport (its links came back to it), the other makes a new one
    on which neither hears the other's beats. The new end kept the old end's key, so it still probes it; the old
    end, whose transport beat before, judges it deaf once the probes are clear. The new end does not judge a
    transport that has not beaten: a new one takes a second or two to carry beats."""
    sender = ProbeSender(9)
    old_end = linked_watch()
    old_end.beat(Beat(OTHER, {ME: 0.0}, sender.key), 0.0)
    beats(old_end, 0.0, 2.0)
    probes_clear(old_end, sender, 10.0, 10.0 + 1.05)  # healed at 10 s: the probes come again
    assert [(z, why.startswith("its probes arrive")) for z, why in old_end.lost(11.05)] == [(OTHER, True)]
    new_end = linked_watch()
    new_end.beat(Beat(OTHER, {ME: 0.0}, sender.key), 0.0)
    new_end.closed(OTHER)  # the partition
    assert new_end.probes.ports() == {OTHER: 9}  # the key outlives the transport: it probes the other end still
    new_end.opened(OTHER, 10.0)
    probes_clear(new_end, sender, 10.0, 10.0 + SILENT_S + 1.0)
    assert new_end.lost(10.0 + SILENT_S + 1.0) == []


def test_malformed_beats_are_refused():
    enc = msgspec.msgpack.encode
    for bad in (enc([ME]), enc(["not hex", {}]), enc([ME, {OTHER: -1.0}]), enc([ME, {OTHER: float("nan")}]),
                enc([ME, {f"{i:x}": 1.0 for i in range(MAX_PEERS + 1)}]), enc([ME, {}, "extra"]), b"\xc1"):
        assert decode_beat(bad) is None, bad


@contextmanager
def running_router(tmp_path: Path):
    """A real ``swarm router`` on a loopback port of its own, its log in ``tmp_path``; yields (endpoint, process)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with open(tmp_path / "router.log", "w") as log:
        router = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "router", "--listen", endpoint],
                                  env=env, cwd=REPO, stderr=log, text=True)
    try:
        assert wait_for_port(endpoint, 15.0), "router did not come up"
        yield endpoint, router
    finally:
        router.terminate()
        router.wait(timeout=10)


def test_a_router_told_it_was_replaced_starts_afresh_and_routes_again(tmp_path):
    """A real router, a peer that beats as another host's router would after zenoh joined a redial to the transport
    it kept (its age of the router's transport far older than the router's of it), and a client of the router:
    the router starts afresh at once, in the same process with a new zenoh id, and routes the peer's samples
    again."""
    with running_router(tmp_path) as (endpoint, router):
        heard: list[str] = []
        router_zids: set[str] = set()
        got = threading.Event()
        peer_opts = ZenohOptions(mode="peer", connect=[endpoint])
        with peer_opts.open() as peer, client_options(endpoint).open() as client:
            me = str(peer.info.zid())
            peer.declare_subscriber(BEAT_KEY, lambda s: (z := decode_beat(s.payload.to_bytes()).zid) != me
                                    and router_zids.add(z))  # zenoh gives the peer its own beats too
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


def test_a_router_that_hears_probes_and_no_beats_starts_afresh_within_a_second_and_probes_back(tmp_path):
    """A real router, and a peer that beats as another host's router with its probes' key, then stops beating and
    only probes (a transport that lost its routes on a clear network): the router starts afresh within DEAF_S
    and the time its process takes to start again. Its own probes reach the peer, signed with the key its beats
    give."""
    with running_router(tmp_path) as (endpoint, router), \
            ZenohOptions(mode="peer", connect=[endpoint]).open() as peer, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        me, sender, theirs = str(peer.info.zid()), ProbeSender(sock.getsockname()[1]), ProbeWatch()
        router_beats: list[Beat] = []
        peer.declare_subscriber(BEAT_KEY, lambda s: (b := decode_beat(s.payload.to_bytes())).zid != me
                                and router_beats.append(b))  # zenoh gives the peer its own beats too

        def beat_period(beats: bool) -> None:
            """The peer's probes to the router (once the router's beat gave their port), its beat if it still
            beats, and the router's probes read."""
            if router_beats:
                first = router_beats[0]
                theirs.learn(first.zid, first.probe)
                for d in sender.next():
                    sock.sendto(d, ("127.0.0.1", first.probe.port))
            if beats:
                peer.put(BEAT_KEY, encode_beat(Beat(me, {}, sender.key)))
            while True:
                try:
                    theirs.heard(sock.recv(64), time.monotonic())
                except BlockingIOError:
                    break
            time.sleep(0.1)

        deadline = time.monotonic() + 15.0  # until the router's probes reach the peer clear: it knows the peer
        while not theirs.clear(time.monotonic()) and time.monotonic() < deadline:
            beat_period(beats=True)
        assert theirs.clear(time.monotonic()), f"no clear path of probes from the router:\n{_text(tmp_path)}"
        stopped = time.monotonic()  # the peer goes deaf: probes only
        while len({b.zid for b in router_beats}) < 2 and time.monotonic() - stopped < 10.0:
            beat_period(beats=False)
        took = time.monotonic() - stopped
        assert len({b.zid for b in router_beats}) == 2, f"the router kept its session for {took:.1f} s:\n" \
                                                        f"{_text(tmp_path)}"
        assert router.poll() is None
    assert f"router {me} no longer routes to this host: its probes arrive and no beat" in _text(tmp_path)
    print(f"\nMEASURED deaf router: started afresh {took:.2f} s after the peer's last beat")
    assert took < DEAF_S + 5.0, took  # the rest is Python starting the router again on a loaded machine


def _text(tmp_path: Path) -> str:
    return (tmp_path / "router.log").read_text()
