"""`swarm router` ends within a second of SIGTERM whatever its clients do (issue 10: twice it ignored SIGTERM
for more than 10 s when a client disconnected at the same moment).

The client here is one that stops reading (SIGSTOP: a frozen process, or a host whose link died): the router
has samples for it queued, and closing its session waited for them (measured before the fix: 10.5 s with a
1 s lease, 12.8 s with 10 s; after it, 0.82 s)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from swarmshape.deploy.launch.run import free_port, wait_for_port
from swarmshape.deploy.routing.router import CLOSE_BOUND_S
from swarmshape.transport import ZenohOptions

REPO = Path(__file__).resolve().parents[1]
SLACK_S = 0.7  # interpreter exit and scheduling on a loaded 2-core machine, beyond the design's close bound
FROZEN_CLIENT = """
import sys, time
from swarmshape.transport import ZenohOptions
s = ZenohOptions(mode="client", connect=[sys.argv[1]]).open()
s.declare_subscriber("flood/**", lambda _sample: None)
print("subscribed", flush=True)
time.sleep(600)
"""


def test_router_exits_within_a_second_of_sigterm_with_a_frozen_client() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    router = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "router", "--listen", endpoint],
                              env=env, cwd=REPO, stderr=subprocess.PIPE, text=True)
    client = None
    try:
        assert wait_for_port(endpoint, 15.0), "router did not come up"
        client = subprocess.Popen([sys.executable, "-c", FROZEN_CLIENT, endpoint], env=env, cwd=REPO,
                                  stdout=subprocess.PIPE, text=True)
        assert client.stdout is not None and client.stdout.readline().strip() == "subscribed"
        with ZenohOptions(mode="client", connect=[endpoint], extra_json5={"connect/timeout_ms": "300"}).open() as s:
            pub = s.declare_publisher("flood/x")
            client.send_signal(signal.SIGSTOP)  # stops reading: its socket fills, the router queues for it
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                pub.put(b"x" * 60_000)
            t0 = time.monotonic()
            router.send_signal(signal.SIGTERM)
            router.wait(timeout=30)
            took = time.monotonic() - t0
        assert took < CLOSE_BOUND_S + SLACK_S, f"router took {took:.2f} s to end on SIGTERM"
        assert router.returncode == 0
    finally:
        for p in (router, client):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
