"""``swarm bench --processes``: what a run of real processes costs on this machine.

It runs a scenario as ``swarm run`` does (router, recorder, world, one agent per robot), samples every
process's CPU time (all its threads) and memory from ``/proc`` while the world's clock runs, and reads the
rest from the processes' own logs: the CPU each agent had used at its first tick (start-up: imports, the
zenoh session), its skipped ticks (over the whole run, and from its recorded telemetry over the second half of
the mission, once started), and the recorder's message count. The same scenario in
``swarm sim --mode rate`` gives the tracking the networked run is compared with. Numbers of one run on a
shared machine: read them as that run's, with the load it ran under (``load_avg`` is in the output).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from swarmshape.scenario import dump_toml, load, load_table, override_table
from swarmshape.world.sim import SimOptions, simulate

_CLK = os.sysconf("SC_CLK_TCK")


@contextmanager
def local_router() -> Iterator[tuple[str, subprocess.Popen]]:
    """A zenoh router of the benches' own on a free loopback port: its endpoint and process, stopped at the end."""
    from swarmshape.deploy.launch.run import free_port, wait_for_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "swarmshape.cli", "router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if not wait_for_port(endpoint, 15.0, router):
            raise RuntimeError(f"bench: the zenoh router did not come up on {endpoint}")
        yield endpoint, router
    finally:
        router.terminate()
        router.wait(10)


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of every thread of ``pid`` so far."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / _CLK


def _memory_mb(pid: int) -> tuple[float, float] | None:
    """RSS and PSS of a process: PSS divides each page shared with other processes (the agents share zenoh's,
    numpy's and Python's code) among them, so it is what one more agent costs a host that runs several."""
    try:
        fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()
                      if ":" in line and not line[0].isdigit())
        return int(fields["Rss"].split()[0]) / 1024, int(fields["Pss"].split()[0]) / 1024
    except (OSError, KeyError, ValueError):
        return None


class _Sampler:
    """CPU and RSS of a deployment's processes, sampled every ``period`` seconds in a thread."""

    def __init__(self, period: float = 0.5):
        self.period = period
        self.samples: list[tuple[float, dict[str, float]]] = []  # (wall, name -> CPU s)
        self.memory: dict[str, tuple[float, float]] = {}  # name -> the largest RSS and PSS seen (MB)

    def __call__(self, dep) -> None:
        while not dep.stop.is_set():
            world = next((p for p in dep.procs if p.name == "world"), None)
            if world is not None and world.popen.poll() is not None:
                return
            snap = {}
            for p in dep.procs:
                cpu = cpu_s(p.popen.pid)
                if cpu is not None:
                    snap[p.name] = cpu
                    now, held = _memory_mb(p.popen.pid) or (0.0, 0.0), self.memory.get(p.name, (0.0, 0.0))
                    self.memory[p.name] = (max(held[0], now[0]), max(held[1], now[1]))
            self.samples.append((time.monotonic(), snap))
            dep.stop.wait(self.period)

    def rates(self, first: float = 0.3, last: float = 0.9) -> tuple[float, dict[str, float]]:
        """CPU (cores) per process over the middle of the run, between fractions ``first`` and ``last``."""
        have = [s for s in self.samples if "world" in s[1]]
        if len(have) < 4:
            return 0.0, {}
        (w0, a), (w1, b) = have[int(len(have) * first)], have[min(len(have) - 1, int(len(have) * last))]
        return w1 - w0, {k: (b[k] - a[k]) / (w1 - w0) for k in b if k in a}


def steady_skipped_pct(mcap: Path, from_t: float, rate_hz: float) -> float | None:
    """The worst agent's share of ticks skipped from mission time ``from_t`` on (%), from the cumulative counts in
    its recorded telemetry: what it sustains once started, without the start-up's transients (all agents' first
    ticks at once, which on two cores stalled every agent of a 16-robot run for one 300-450 ms tick)."""
    from swarmshape.deploy.recording.mcap_log import read_messages

    first: dict[str, tuple[float, int]] = {}
    last: dict[str, tuple[float, int]] = {}
    for topic, _, m in read_messages(mcap):
        if not topic.endswith("/telemetry"):
            continue
        t, skipped = m.get("mission_t"), m.get("stats", {}).get("skipped")
        if not isinstance(t, float | int) or not isinstance(skipped, int) or t < from_t:
            continue
        first.setdefault(topic, (t, skipped))
        last[topic] = (t, skipped)
    shares = [100.0 * (last[k][1] - s0) / ((last[k][0] - t0) * rate_hz + (last[k][1] - s0))
              for k, (t0, s0) in first.items() if last[k][0] > t0]
    return round(max(shares), 3) if shares else None


def bench_processes(scenario: str | None, duration_s: float, out: Path | None = None) -> dict[str, Any]:
    """Run the scenario as processes for ``duration_s`` of mission time; returns one row of numbers."""
    from swarmshape.deploy.launch.run import run_deployment

    out = Path(out or tempfile.mkdtemp(prefix="swarm-bench-"))
    out.mkdir(parents=True, exist_ok=True)
    path = out / "scenario.toml"
    table = override_table(load_table(scenario), duration_s)
    metrics = table.setdefault("metrics", {})
    metrics["window_start_s"] = min(metrics.get("window_start_s", 0.0), duration_s / 2)  # a short run has a window
    path.write_text(dump_toml(table))
    sc = load(path)
    sampler = _Sampler()
    load0 = os.getloadavg()[0]
    # the rate asked, held: the bench measures what the machine sustains, the clock must not slow to it
    summary = run_deployment(sc, str(path), out, figures=False, quiet=True, during=sampler, hold_speed=True)
    span, cpu = sampler.rates()
    agents = {k: v for k, v in cpu.items() if k.startswith("agent")}
    first_tick_cpu, skipped, ticks = [], [], []
    for f in sorted((out / "logs").glob("agent*.log")):
        text = f.read_text(errors="replace")
        if m := re.search(r"first tick -?\d+ after ([\d.]+) s of CPU", text):
            first_tick_cpu.append(float(m[1]))
        if m := re.search(r"stopped after (\d+) ticks; .*'skipped': (\d+)", text):
            ticks.append(int(m[1]))
            skipped.append(int(m[2]))
    rec = re.findall(r"done: (\d+) messages", (out / "logs" / "recorder.log").read_text(errors="replace"))
    rec_cpu = sampler.samples[-1][1].get("recorder") if sampler.samples else None
    ref = simulate(sc, SimOptions(mode="rate"))
    from swarmshape.metrics import summarize

    ref_summary = summarize(ref.series, scenario=sc.name, duration_s=sc.duration_s, rate_hz=ref.rate_hz,
                            wall_s=ref.wall_s, metric_start_s=sc.metric_start_s)

    def mu(s: dict) -> float:
        return float(np.hypot(s["tracking_rms"]["mu_x"], s["tracking_rms"]["mu_y"]))

    per_agent = float(np.mean(list(agents.values()))) if agents else float("nan")
    agent_memory = [m for name, m in sampler.memory.items() if name.startswith("agent")]
    return {
        "case": f"processes:{sc.name}", "robots": len(sc.robots), "rate_hz": sc.rate_hz, "sim_s": sc.duration_s,
        "load_avg": round(load0, 2), "cpu_window_s": round(span, 1),
        "agent_cpu_pct": round(100 * per_agent, 2),
        "agent_cpu_ms_per_tick": round(1e3 * per_agent / sc.rate_hz, 3),
        "all_processes_cores": round(sum(cpu.values()), 3),
        "cores": {k: round(v, 3) for k, v in sorted(cpu.items())},
        "agent_rss_mb_max": round(max((m[0] for m in agent_memory), default=0), 1),
        "agent_pss_mb_max": round(max((m[1] for m in agent_memory), default=0), 1),
        "agent_startup_cpu_s_max": max(first_tick_cpu, default=None),
        "skipped_pct_max": round(max((100 * s / max(1, s + t) for s, t in zip(skipped, ticks, strict=True)),
                                     default=0.0), 3),
        # over the second half of the mission
        "skipped_pct_max_steady": steady_skipped_pct(out / "swarm.mcap", sc.duration_s / 2, sc.rate_hz),
        "recorder_messages": int(rec[-1]) if rec else None,
        "recorder_us_per_message": round(1e6 * rec_cpu / int(rec[-1]), 1) if rec and rec_cpu else None,
        "tracking_mu_rms_m": round(mu(summary), 4), "sim_rate_mu_rms_m": round(mu(ref_summary), 4),
        "failures": summary.get("failures", []),
    }

