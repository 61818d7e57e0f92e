"""``swarm bench``: how fast the in-process simulators are and, with ``--processes``, what a run of real
processes costs (bench/processes.py). Prints a table, writes JSON; asserts nothing."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from swarmshape.scenario import ScenarioError, from_dict, paper
from swarmshape.world.sim import SimOptions, simulate


def large_swarm(n: int, duration_s: float):
    """``n`` robots scattered at random (density ~1 per 4 m^2), random geometric graph, the paper's road."""
    side = 2.0 * n**0.5
    for radius in (3.0, 3.5, 4.0, 5.0):
        try:
            return from_dict({
                "name": f"bench{n}", "duration_s": duration_s, "metrics": {"window_start_s": duration_s / 2},
                "layout": {"kind": "random", "count": n, "area": side, "seed": 1},
                "graph": {"kind": "random_geometric", "radius": radius},
                "trajectory": {"kind": "winding_road", "x0": side / 2},
            })
        except ScenarioError as exc:
            if "not connected" not in str(exc):
                raise
    raise ScenarioError(f"could not build a connected random geometric graph of {n} robots")


def controller_ticks(sc, ticks: int, idle_s: float = 0.0) -> dict:
    """The agents' per-tick work without zenoh: every robot's controller in lock-step, each message encoded and
    decoded as on the wire (vehicles integrated apart, not counted). Thread CPU per robot tick, in microseconds.
    ``idle_s`` > 0 sleeps that long before each robot's tick, as an agent sleeps between its ticks: on the
    development machine (a virtual one) the same work then cost 3-5 times as much (docs/results.md)."""
    import numpy as np

    from swarmshape import protocol
    from swarmshape.agent.robot import RobotController
    from swarmshape.core.vehicle import integrate

    dt = 1.0 / sc.rate_hz
    ctl = {r.id: RobotController(sc, r.id) for r in sc.robots}
    x = {r.id: np.array(r.state, dtype=float) for r in sc.robots}
    inbox: dict[int, list] = {rid: [] for rid in ctl}
    cpu = {"decode": 0.0, "step": 0.0, "encode": 0.0}
    k0 = -int(round(sc.warmup_s * sc.rate_hz))
    for k in range(k0, k0 + ticks):
        sent = {}
        for rid, c in ctl.items():
            if idle_s > 0:
                time.sleep(idle_s)
            t0 = time.thread_time()
            st = protocol.decode("state", protocol.encode("state", {
                "id": rid, "t": k * dt, "seq": k - k0, "x": float(x[rid][0]), "y": float(x[rid][1]),
                "heading": float(x[rid][2]), "steering": float(x[rid][3]), "speed": 0.0}), sender=rid)
            for j, payload in inbox[rid]:
                c.receive(protocol.decode("consensus", payload, sender=j), k)
            t1 = time.thread_time()
            out = c.step(k, np.array([st["x"], st["y"], st["heading"], st["steering"]]))
            t2 = time.thread_time()
            protocol.encode("cmd", {"id": rid, "t": k * dt, "seq": 1, **out.cmd})
            if out.consensus is not None:
                sent[rid] = protocol.encode("consensus", {"id": rid, "t": k * dt, "seq": 1, **out.consensus})
            if out.telemetry is not None:
                protocol.encode("telemetry", {"id": rid, "t": k * dt, "seq": 1, **out.telemetry})
            t3 = time.thread_time()
            cpu["decode"] += t1 - t0
            cpu["step"] += t2 - t1
            cpu["encode"] += t3 - t2
            u = np.array([out.cmd["speed"], out.cmd["steer_rate"]]) * (not out.cmd["stop"])
            x[rid] = integrate(x[rid], u, dt, sc.vehicle)
        inbox = {rid: [(j, sent[j]) for j in ctl[rid].neighbours if j in sent] for rid in ctl}
    n = ticks * len(ctl)
    return {f"{k}_us": round(v / n * 1e6, 1) for k, v in cpu.items()} | {
        "cpu_us_per_robot_tick": round(sum(cpu.values()) / n * 1e6, 1)}


def safety_filter_cost(in_range: int = 10, ticks: int = 2000) -> dict:
    """The safety filter's work in one robot's tick with ``in_range`` robots near it (agent.robot's path: their
    Seen records, the constraints, its speed cap, the guard, its word's promise), thread CPU in microseconds: where
    no constraint binds (the common case, the command kept), where the robots close in and the projection acts,
    and where a robot braked to a stop is asked its top speed (the cap binds: the second projection)."""
    import math

    from swarmshape.core.safety import ANNOUNCE_EVERY, SafetyParams, Seen, SpeedPromise, constraints, guard
    from swarmshape.core.vehicle import VehicleParams

    vp, p, dt = VehicleParams(), SafetyParams(), 0.02
    x, q = (0.0, 0.0, 0.3, 0.1), (0.25, 0.05)
    out = {"case": "safety-filter", "robots_in_range": in_range, "ticks": ticks}
    for label, d, closing, ask in (("free", 2.0, 0.0, 1.0), ("acting", 0.9, 1.0, 1.0), ("capped", 2.0, 0.0, 5.0)):
        table = {j: (0.0, q[0] + d * math.cos(a), q[1] + d * math.sin(a), -closing * math.cos(a),
                     -closing * math.sin(a), 0.3)
                 for j, a in enumerate((2 * math.pi * n / in_range for n in range(in_range)), start=2)}
        statuses = set()
        promise = SpeedPromise(p)
        t0 = time.thread_time()
        for k in range(ticks):
            if label == "capped":  # its last word said it stands
                promise.words.clear()
                promise.said(k * dt - dt, 0.0)
            seen = [Seen(j, px, py, vx, vy, r, dt - t) for j, (t, px, py, vx, vy, r) in table.items()]
            g = guard(x, q, q, (ask, 0.2), (ask, 0.4), constraints(1, *q, vp.radius, seen, p, dt), vp, 0.0008, dt,
                      0.0, p, promise.cap(k * dt))
            if k % ANNOUNCE_EVERY == 0:
                promise.said(k * dt, math.hypot(*g.v))
            statuses.add(g.status)
        out[f"{label}_us"] = round((time.thread_time() - t0) / ticks * 1e6, 1)
        out[f"{label}_status"] = sorted(statuses)
    # and hearing them: each one's announcement decoded and taken into the table (agent.near)
    from swarmshape import protocol
    from swarmshape.agent.near import NearTable, cell_of

    near = NearTable(1, list(range(1, in_range + 2)), p)
    wire = [(cell_of(px, py, near.size), protocol.encode("near", {"id": j, "t": 0.0, "seq": 0, "x": px, "y": py,
                                                                  "vx": vx, "vy": vy, "radius": r}))
            for j, (_, px, py, vx, vy, r) in table.items()]
    t0 = time.thread_time()
    for k in range(ticks):
        for (j, _), (cell, payload) in zip(table.items(), wire, strict=True):
            m = protocol.decode("near", payload, sender=j)
            m["seq"] = k  # as the next tick's would be
            near.take(cell, m, 0.0)
    out["receive_us"] = round((time.thread_time() - t0) / ticks * 1e6, 1)
    return out


def bench(cases: list[str], duration_s: float) -> list[dict]:
    out = []
    for case in cases:
        if case == "safety-filter":
            out.append(safety_filter_cost())
            continue
        if case == "paper-controllers":
            sc = paper()
            ticks = int(round(min(duration_s, 30.0) * sc.rate_hz))
            out.append({"case": case, "robots": len(sc.robots), "rate_hz": sc.rate_hz, "ticks": ticks,
                        **controller_ticks(sc, ticks)})
            continue
        if case == "paper-controllers-idle":  # each robot's tick after a control period's sleep, as in an agent
            sc = paper()
            ticks = int(round(min(duration_s, 3.0) * sc.rate_hz))
            hot, idle = controller_ticks(sc, ticks), controller_ticks(sc, ticks, idle_s=1.0 / sc.rate_hz)
            out.append({"case": case, "robots": len(sc.robots), "rate_hz": sc.rate_hz, "ticks": ticks, **idle,
                        "back_to_back_us_per_robot_tick": hot["cpu_us_per_robot_tick"],
                        "idle_over_back_to_back": round(idle["cpu_us_per_robot_tick"] / hot["cpu_us_per_robot_tick"],
                                                        2)})
            continue
        if case == "paper-reference":
            sc, opts = paper().with_overrides(duration_s=duration_s, metric_start_s=duration_s / 2), \
                SimOptions(mode="reference", record=False)
        elif case == "paper-rate":
            sc, opts = paper().with_overrides(duration_s=duration_s, metric_start_s=duration_s / 2), \
                SimOptions(mode="rate", record=False)
        elif case.startswith("rgg"):
            n = int(case[3:])
            t0 = time.perf_counter()
            sc = large_swarm(n, duration_s)
            build = time.perf_counter() - t0
            opts = SimOptions(mode="rate", rate_hz=50.0, record=False)
        else:
            raise ValueError(f"unknown bench case {case!r}")
        cpu0 = time.process_time()
        res = simulate(sc, opts)
        cpu = time.process_time() - cpu0  # on a shared machine wall time says more about the others
        row = {"case": case, "robots": len(sc.robots), "edges": len(sc.edges), "sim_s": sc.duration_s + sc.warmup_s,
               "rate_hz": res.rate_hz, "ticks": res.ticks, "wall_s": round(res.wall_s, 2),
               "us_per_tick": round(res.wall_s / res.ticks * 1e6, 1),
               "realtime_factor": round((sc.duration_s + sc.warmup_s) / res.wall_s, 1), "cpu_s": round(cpu, 2),
               "cpu_us_per_tick": round(cpu / res.ticks * 1e6, 1)}
        if case.startswith("rgg"):
            row["graph_build_s"] = round(build, 2)
        out.append(row)
    return out


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmark the in-process simulator (prints numbers)",
                       description="Times the paper's scenario at 1 kHz (reference) and at 50 Hz (rate), and a "
                                   "large random-geometric swarm at 50 Hz.")
    p.add_argument("--cases", default="paper-reference,paper-rate,paper-controllers,rgg1000",
                   help="comma-separated: paper-reference, paper-rate, safety-filter (its cost in one robot's tick "
                        "with 10 robots near), paper-controllers (the agents' per-tick work "
                        "in-process, without zenoh, tick after tick), paper-controllers-idle (the same with a control "
                        "period's sleep before each robot's tick, as in an agent), rggN (N robots)")
    p.add_argument("--duration", type=float, default=60.0, help="simulated mission seconds per case")
    p.add_argument("--json", action="store_true", help="print JSON lines instead of a table")
    p.add_argument("--json-out", type=Path, default=None, help="also write all rows to this JSON file")
    p.add_argument("--processes", nargs="?", const="paper", default=None, metavar="SCENARIO",
                   help="also run SCENARIO (default: the paper's) as real processes for --process-duration s and "
                        "report CPU per agent tick, memory, start-up, skipped ticks, recorder cost, tracking")
    p.add_argument("--process-duration", type=float, default=30.0, help="mission seconds of the process run")
    p.add_argument("--process-out", type=Path, default=None, help="folder of the process run (default: a temp dir)")
    p.add_argument("--largest", default=None, metavar="RATES",
                   help="also search, for each comma-separated rate (Hz), the largest grid swarm of real processes "
                        "that holds it with < 1 %% skipped ticks (bench/largest.py; minutes per rate)")
    p.add_argument("--largest-max", type=int, default=64, help="the largest swarm --largest tries")
    p.add_argument("--latency", action="store_true",
                   help="also measure the one-way latency of an agent's consensus message between two processes "
                        "against bare zenoh-python, in the same run (bench/latency.py)")
    p.add_argument("--floor", action="store_true",
                   help="also run the transport floor of the --processes scenario (default: the paper's): skeleton "
                        "processes with the agents' messages and sessions and no controller (bench/floor.py); "
                        "with --processes, the agents' CPU as a multiple of it")
    p.set_defaults(func=main)


def _rates(text: str) -> list[float]:
    try:
        rates = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--largest {text!r}: expected comma-separated rates in Hz, e.g. 50,20") from None
    if not rates or not all(0 < r <= 1000 for r in rates):
        raise ValueError(f"--largest {text!r}: rates must be in (0, 1000] Hz")
    return rates


def main(args: argparse.Namespace) -> int:
    largest = _rates(args.largest) if args.largest is not None else []  # a bad value fails before any case runs
    rows = bench([c.strip() for c in args.cases.split(",") if c.strip()], args.duration)
    for r in rows:
        if args.json:
            print(json.dumps(r))
        elif r["case"] == "safety-filter":
            print(f"{r['case']:>16}: {r['robots_in_range']} robots in range: {r['free_us']} us CPU per robot tick "
                  f"where no constraint binds ({'/'.join(r['free_status'])}), {r['acting_us']} us where the filter "
                  f"acts ({'/'.join(r['acting_status'])}), {r['capped_us']} us where its own words cap its speed "
                  f"({'/'.join(r['capped_status'])}); hearing their announcements {r['receive_us']} us")
        elif "cpu_us_per_robot_tick" in r:
            idle = (f"; {r['idle_over_back_to_back']}x the {r['back_to_back_us_per_robot_tick']} us of ticks back to "
                    "back" if "idle_over_back_to_back" in r else "")
            print(f"{r['case']:>16}: {r['robots']:5d} controllers in lock-step, {r['ticks']} ticks: "
                  f"{r['cpu_us_per_robot_tick']} us CPU per robot tick (decode {r['decode_us']}, step {r['step_us']}, "
                  f"encode {r['encode_us']}){idle}")
        else:
            print(f"{r['case']:>16}: {r['robots']:5d} robots {r['edges']:6d} edges  {r['ticks']:6d} ticks at "
                  f"{r['rate_hz']:g} Hz  wall {r['wall_s']:7.2f} s  {r['us_per_tick']:8.1f} us/tick  "
                  f"x{r['realtime_factor']} real time  CPU {r['cpu_s']:7.2f} s  {r['cpu_us_per_tick']:8.1f} us/tick")
    def report(r: dict, line: str) -> None:
        rows.append(r)
        print(json.dumps(r) if args.json else f"{r['case']:>16}: {line}")

    if args.processes is not None:
        from .processes import bench_processes

        r = bench_processes(None if args.processes == "paper" else args.processes, args.process_duration,
                            args.process_out)
        report(r, f"{r['robots']:5d} agents at {r['rate_hz']:g} Hz, load {r['load_avg']}: agent CPU "
                  f"{r['agent_cpu_pct']} % of a core ({r['agent_cpu_ms_per_tick']} ms/tick, all threads), all "
                  f"processes {r['all_processes_cores']} cores, agent RSS <= {r['agent_rss_mb_max']} MB (PSS "
                  f"{r['agent_pss_mb_max']} MB), start-up "
                  f"<= {r['agent_startup_cpu_s_max']} s CPU, skipped <= {r['skipped_pct_max']} %, recorder "
                  f"{r['recorder_us_per_message']} us CPU/message, tracking mu RMS {r['tracking_mu_rms_m']} m "
                  f"(sim rate {r['sim_rate_mu_rms_m']} m)")
    if args.floor:
        from .floor import bench_floor

        r = bench_floor(None if args.processes in (None, "paper") else args.processes)
        agents = next((a for a in rows if a["case"].startswith("processes:")), None)
        if agents is not None:
            r["agent_over_floor"] = round(agents["agent_cpu_ms_per_tick"] / r["agent_cpu_ms_per_tick"], 2)
        over = f"; the agents of --processes {r['agent_over_floor']}x that" if agents is not None else ""
        report(r, f"{r['robots']:5d} skeleton agents at {r['rate_hz']:g} Hz (the agents' messages and zenoh "
                  f"sessions, no controller), load {r['load_avg']}: {r['agent_cpu_pct']} % of a core "
                  f"({r['agent_cpu_ms_per_tick']} ms/tick, all threads), all processes {r['all_processes_cores']} "
                  f"cores{over}")
    if largest:
        from .largest import bench_largest
    for rate in largest:
        r = bench_largest(rate, cap=args.largest_max, say=lambda line: print(line, file=sys.stderr, flush=True))
        tried = ", ".join(f"{t['robots']}: {t['skipped_pct_max_steady']} %" for t in r["trials"])
        held = f"{r['largest']} agents hold" if r["largest"] else "no size tried holds"
        report(r, f"{held} {rate:g} Hz with < {r['hold_skipped_pct']:g} % skipped ticks once started (worst agent "
                  f"over the second half, per size tried: {tried})")
    if args.latency:
        from .latency import bench_latency

        r = bench_latency()
        report(r, f"one-way, {r['sent_per_path']} messages a path at {r['rate_hz']:g} Hz: bare zenoh "
                  f"p50 {r['zenoh_p50_us']} us, p99 {r['zenoh_p99_us']} us; agent message p50 {r['agent_p50_us']} us, "
                  f"p99 {r['agent_p99_us']} us; ratio p50 {r.get('ratio_p50')}, p99 {r.get('ratio_p99')}")
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(rows, indent=1) + "\n")
    return 0
