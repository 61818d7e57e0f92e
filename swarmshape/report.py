"""What every run leaves in its output folder: summary.json, time series, figures."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from .metrics import Series, summarize, write_summary
from .scenario import Scenario, safety_warnings


def write_csv(s: Series, out: Path) -> None:
    """``shape.csv`` (true and desired shape per sample) and ``robots.csv`` (one row per robot and sample)."""
    a = s.true_shape()
    names = ("mu_x", "mu_y", "theta", "s2", "s1")
    with open(out / "shape.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", *names, *(f"{n}_desired" for n in names)])
        for k in range(len(s.t)):
            w.writerow([f"{s.t[k]:.4f}", *(f"{v:.6g}" for v in a[k]), *(f"{v:.6g}" for v in s.zeta[k])])
    with open(out / "robots.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "id", "alive", "moving", "x", "y", "heading", "steering", "speed", "steer_rate",
                    *(f"est_{n}" for n in names)])
        for k in range(len(s.t)):
            for r, rid in enumerate(s.ids):
                if not s.running[k, r]:
                    continue
                w.writerow([f"{s.t[k]:.4f}", rid, int(s.alive[k, r]), int(s.moving[k, r]),
                            *(f"{v:.6g}" for v in s.x[k, r]), *(f"{v:.6g}" for v in s.u[k, r]),
                            *(f"{v:.6g}" for v in s.estimate[k, r])])


def write_outputs(s: Series, sc: Scenario, out: Path, *, rate_hz: float, wall_s: float, figures: bool = True,
                  title: str = "", extra: dict[str, Any] | None = None) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(s, scenario=sc.name, duration_s=sc.duration_s, rate_hz=rate_hz, wall_s=wall_s,
                        metric_start_s=sc.metric_start_s, extra=extra, safety=(sc.safety, sc.radii))
    summary["safety_warnings"] = safety_warnings(sc)
    write_summary(summary, out / "summary.json")
    s.save_npz(out / "series.npz")
    write_csv(s, out)
    if figures:
        from .figures import fault_events, plot_all

        plot_all(s, out, title=title or sc.name, events=fault_events(sc))
    return summary


def format_summary(summary: dict[str, Any]) -> str:
    """A few human lines for the terminal."""
    def row(d):
        return "  ".join(f"{k}={v:.4g}" if isinstance(v, float) and np.isfinite(v) else f"{k}={v}"
                         for k, v in d.items())

    return "\n".join([
        f"scenario {summary['scenario']}: {summary['robots']} robots, {summary['duration_s']:g} s at "
        f"{summary['rate_hz']:g} Hz, wall {summary['wall_s']:.1f} s; alive at end: {summary['alive_at_end']}",
        f"  tracking RMS (t >= {summary['metric_window_s'][0]:g} s): {row(summary['tracking_rms'])}",
        f"  estimator max error:      {row(summary['estimator_max_error'])}",
        f"  invariant |mean gamma - mean z|: max {max(summary['invariant_max_abs'].values()):.3g}, "
        f"p99 over ticks {summary['invariant_p99']:.3g}",
        *([f"  robots that never moved: {summary['never_moved']} (see their telemetry's mode and disagreement)"]
          if summary.get("never_moved") else []),
        *(["  restarted: " + ", ".join(f"{r['process']} (t = {r['t']})" for r in summary["restarts"])]
          if summary.get("restarts") else []),
        *([f"  failures: {'; '.join(summary['failures'])}"] if summary.get("failures") else []),
        *(["  no clock sample: " + ", ".join(f"t = {s['t']} s for {s['wall_s']} s wall"
                                             + (f" ({', '.join(s['stopped'])} stopped)" if s["stopped"] else "")
                                             for s in summary["silences"])] if summary.get("silences") else []),
        *([f"  not recorded (recorder restarts, no telemetry): {summary['log_gaps_s']} s"]
          if summary.get("log_gaps_s") else []),
        *([f"  the agents could not keep up with x{summary['speed']:g}: the world slowed its clock to as low as "
           f"x{summary['slowest_clock_speed']:.3g} (x{summary.get('achieved_speed') or 0:.3g} over the run)"]
          if (summary.get("slowest_clock_speed") or math.inf) < summary.get("speed", 0) else []),
        *([f"  log messages left out: {summary['ignored']}"] if summary.get("ignored") else []),
        *([f"  safety: closest approach {summary['min_separation_m']:.3f} m, collisions {summary['collisions']}, "
           f"fence violations {summary['fence_violations']}, obstacle hits {summary['obstacle_hits']}, held back by "
           f"the filter {summary['blocked_robot_s']:g} robot-s (longest {summary['blocked_longest_s']:g} s)"]
          if summary.get("min_separation_m") is not None else []),
        *(vehicle_lines(summary.get("vehicles") or {})),
        *(f"  warning: {w}" for w in summary.get("safety_warnings") or ()),
    ])


def vehicle_lines(vehicles: dict) -> list[str]:
    """The bridged robots whose bridge dropped commands, and how often it took none of its agent's (``refusing``:
    the robot did not do what its agent asked, and its agent did not count it as tracking)."""
    out = []
    for rid, v in sorted(vehicles.items(), key=lambda kv: int(kv[0])):
        drops = {k: n for k, n in v.get("drops", {}).items() if k.startswith("cmd.")}
        if drops or v.get("refusing"):
            out.append(f"  robot {rid}'s bridge refused its commands in {v.get('refusing', 0)} of "
                       f"{v.get('statuses', 0)} vehicle statuses; commands dropped: "
                       + (", ".join(f"{k} {n}" for k, n in sorted(drops.items())) or "none"))
    return out
