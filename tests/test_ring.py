"""The receive ring (the agents' and the world's): a flood longer than the ring is counted, not lost without a trace."""

import threading

from swarmshape.ring import CountingRing


def test_a_ring_keeps_the_latest_and_counts_what_it_pushed_out():
    ring = CountingRing(4)
    for i in range(10):
        ring(i)
    assert ring.take() == ([6, 7, 8, 9], 6)
    assert ring.take() == ([], 0)  # counted once
    ring(10)
    assert ring.take() == ([10], 0)


def test_a_sample_is_in_the_ring_before_its_callback_wakes_anyone():
    """A lock-step agent sleeps until a callback wakes it, then takes the ring. Woken before the sample was in
    it, the loop found the ring empty and slept the full 5 s wait with the sample held (a CI run's robot 6
    went silent that way)."""
    found = []
    ring = CountingRing(4, on_sample=lambda s: found.append(ring.take()))
    ring("state of tick -14")
    assert found == [(["state of tick -14"], 0)]


def test_concurrent_senders_are_counted_exactly():
    """zenoh may call a subscription's callback from several threads: every sample is either taken or counted."""
    ring, seen = CountingRing(64, on_sample=lambda s: None), []
    taken = overflowed = 0

    def send(base: int) -> None:
        for i in range(5000):
            ring(base + i)

    threads = [threading.Thread(target=send, args=(n * 10_000,)) for n in range(4)]
    for th in threads:
        th.start()
    while any(th.is_alive() for th in threads):
        items, over = ring.take()
        seen += items
        taken, overflowed = taken + len(items), overflowed + over
    items, over = ring.take()
    seen += items
    taken, overflowed = taken + len(items), overflowed + over
    assert taken + overflowed == ring.arrived == 20_000
    assert len(set(seen)) == taken  # nothing taken twice
