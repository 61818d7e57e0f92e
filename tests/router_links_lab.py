"""Three hosts' routers under cycles of partition and heavy loss: how soon each host hears each other again.

The measurement behind deploy/routing/beats.py (docs/operations.md, *The routers' beats*). Three network namespaces,
each with a real ``swarm router`` (``--link`` as given) and a client of it that publishes a robot-sized burst every
50 ms: nine best-effort samples and one reliable, 300 bytes each. Each cycle cuts host b off for 5 s, heals it, and
8 s later puts 30 % loss on every link for 10 s, then clears it for 8 s. After each heal and each end of loss the
script prints, for every ordered pair of hosts, how long until the listener heard the talker at half its rate
again, or NEVER within the 8 s, and what the routers' logs say they did. Needs root (netlab)::

    sudo .venv/bin/python tests/router_links_lab.py --cycles 8 --link tcp+udp --out runs/links
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HOSTS = ("a", "b", "c")
ROW_S = 0.2  # the client's report period
BURST_S = 0.05

CLIENT = """
import json, sys, threading, time
import zenoh
from swarmshape.transport import client_options, latest_value_qos
name, router, rows, burst = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
s = client_options(router).open()
heard, lock = {}, threading.Lock()
def on(sample):
    h = str(sample.key_expr).split("/")[1]
    with lock:
        heard[h] = heard.get(h, 0) + 1
sub = s.declare_subscriber("lab/**", on)
best = [s.declare_publisher(f"lab/{name}/be/{i}", **latest_value_qos(False)) for i in range(9)]
reliable = s.declare_publisher(f"lab/{name}/rel", reliability=zenoh.Reliability.RELIABLE)
t0, k, payload = time.time(), 0, b"x" * 300
while True:
    k += 1
    for p in best:
        p.put(payload)
    reliable.put(payload)
    if k % rows == 0:
        with lock:
            row, heard = dict(heard), {}
        print(json.dumps({"t": time.time(), "heard": row}), flush=True)
    time.sleep(max(0.0, t0 + k * burst - time.time()))
"""


def run(out: Path, cycles: int, link: str) -> list[tuple[float, str]]:
    sys.path.insert(0, str(REPO))
    from swarmshape.deploy.netlab.namespaces import NetnsLab

    env = {"PYTHONPATH": str(REPO)}
    events: list[tuple[float, str]] = []
    with NetnsLab(list(HOSTS), logdir=out) as lab:
        eps = {h.label: h.endpoint(7447) for h in lab.hosts}
        for i, h in enumerate(HOSTS):
            dial = [a for o in HOSTS[:i] for a in ("--connect", eps[o])]
            lab.spawn(h, f"router-{h}", [sys.executable, "-m", "swarmshape.cli", "router", "--listen", eps[h], *dial,
                                         "--link", link, "--lease-ms", "1000"], env=env, cwd=REPO)
            lab.procs[-1].wait_for_line("router: listening", 20.0)
            lab.spawn(h, h, [sys.executable, "-c", CLIENT, h, eps[h], str(round(ROW_S / BURST_S)), str(BURST_S)],
                      env=env, cwd=REPO)
        _wait_whole(out, 30.0)

        def mark(what: str) -> None:
            events.append((time.time(), what))
            print(time.strftime("%H:%M:%S", time.gmtime()), what, flush=True)

        for _ in range(cycles):
            mark("partition b")
            lab.partition("b")
            time.sleep(5.0)
            mark("heal b")
            lab.heal("b")
            time.sleep(8.0)
            mark("loss 30 %")
            for h in HOSTS:
                lab.set_loss(h, 30)
            time.sleep(10.0)
            mark("loss 0")
            for h in HOSTS:
                lab.set_loss(h, 0)
            time.sleep(8.0)
    return events


def _rows(out: Path, host: str) -> list[dict]:
    return [json.loads(ln) for ln in (out / f"{host}.log").read_text().splitlines() if ln.startswith("{")]


def _wait_whole(out: Path, timeout: float) -> None:
    """Until each host's client has just heard every other host's (the routers linked, the routes declared)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        latest = {h: (_rows(out, h) or [{"heard": {}}])[-1]["heard"] for h in HOSTS}
        if all(set(HOSTS) <= set(heard) for heard in latest.values()):
            return
        time.sleep(0.2)
    raise TimeoutError(f"the three hosts did not hear each other within {timeout:g} s (logs in {out})")


def judge(out: Path, events: list[tuple[float, str]]) -> None:
    rows = {h: _rows(out, h) for h in HOSTS}
    half = 0.5 * 10 * ROW_S / BURST_S  # half the samples a talker sends in a row's time
    never = 0
    for t_end, what in events:
        if what not in ("heal b", "loss 0"):
            continue
        nxt = min([t for t, _ in events if t > t_end] + [t_end + 8.0])
        cells = []
        for listener in HOSTS:
            for talker in (h for h in HOSTS if h != listener):
                ok = [r["t"] for r in rows[listener] if t_end < r["t"] < nxt and r["heard"].get(talker, 0) >= half]
                never += not ok
                cells.append(f"{talker}->{listener} " + (f"{ok[0] - t_end:4.1f}" if ok else "NEVER"))
        print(f"{what:7s} {time.strftime('%H:%M:%S', time.gmtime(t_end))}: " + "  ".join(cells))
    windows = sum(w in ("heal b", "loss 0") for _, w in events)
    print(f"{never} of {6 * windows} pairs not heard again within 8 s")
    for h in HOSTS:
        log = (out / f"router-{h}.log").read_text()
        print(f"router {h}: started afresh {log.count('starting afresh')} times "
              f"({log.count('replaced')} replaced, {log.count('probes arrive')} deaf, "
              f"{log.count('linked, and no beat from it')} silent)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=8)
    ap.add_argument("--link", choices=("tcp", "tcp+udp"), default="tcp+udp")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    judge(args.out, run(args.out, args.cycles, args.link))
    return 0


if __name__ == "__main__":
    sys.exit(main())
