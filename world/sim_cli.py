"""``swarm sim``: the in-process simulator from the command line."""

from __future__ import annotations

import argparse
import sys

from swarmshape.cli import add_scenario_run_args
from swarmshape.report import format_summary, write_outputs
from swarmshape.scenario import load, safety_warnings

from .sim import MODES, SimOptions, SimResult, simulate


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="simulate a scenario in-process (vectorised reference)",
                       description="Run a scenario in one process: the continuous-time reference (--mode reference, "
                                   "paper gains at reference_hz) or what the agent processes do at their "
                                   "communication rate (--mode rate). Writes summary.json, series.npz, CSVs and "
                                   "figures to --out.")
    add_scenario_run_args(p, "output folder (summary, series, CSVs, figures)")
    p.add_argument("--mode", choices=MODES, default="reference")
    p.add_argument("--rate", type=float, default=None, help="step rate in Hz (default: by mode, from the scenario)")
    p.add_argument("--seed", type=int, default=None, help="radio random seed (rate mode)")
    p.set_defaults(func=run)


def summary_extra(mode: str, res: SimResult) -> dict:
    """What a simulated run adds to its summary.json (shared with ``swarm sweep``)."""
    return {"mode": mode, "estimator": res.estimator_note, "saturated_ticks": res.saturated_ticks}


def run(args: argparse.Namespace) -> int:
    sc = load(args.scenario, args.duration, args.loss)
    for w in safety_warnings(sc):
        print(f"sim: warning: {w}", file=sys.stderr)
    if args.rate is not None and not 0 < args.rate <= 100000:
        raise ValueError("--rate must be in (0, 100000] Hz")

    def progress(t: float, total: float) -> None:
        if not args.quiet and (int(t) % 10 == 0):
            print(f"sim: t = {t:5.1f} / {total:g} s", file=sys.stderr, flush=True)

    res = simulate(sc, SimOptions(mode=args.mode, rate_hz=args.rate, seed=args.seed), progress=progress)
    summary = write_outputs(res.series, sc, args.out, rate_hz=res.rate_hz, wall_s=res.wall_s,
                            figures=not args.no_figures, title=f"{sc.name} ({args.mode}, {res.rate_hz:g} Hz)",
                            extra=summary_extra(args.mode, res))
    if not args.quiet:
        print(f"sim: {res.estimator_note}", file=sys.stderr)
        print(format_summary(summary))
        print(f"wrote {args.out}/summary.json, series.npz, shape.csv, robots.csv"
              + ("" if args.no_figures else ", fig1..fig5 PNGs"))
    return 0
