"""``swarm plot DIR``: redraw the figures of a run (sim or networked) from its series.npz."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from swarmshape.metrics import Series


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="redraw a run's figures from DIR/series.npz",
                       description="Redraw fig1..fig5 of a run folder written by `swarm sim` or `swarm run`.")
    p.add_argument("dir", type=Path, help="run output folder")
    p.add_argument("--coverage", type=float, default=0.9, help="fraction p the drawn shape covers")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from swarmshape.figures import plot_all

    npz = args.dir / "series.npz"
    if not npz.is_file():
        raise FileNotFoundError(f"{npz} not found: is {args.dir} the --out folder of a run?")
    s = Series.load_npz(npz)
    summary_path = args.dir / "summary.json"
    title = json.loads(summary_path.read_text()).get("scenario", "") if summary_path.exists() else ""
    for p in plot_all(s, args.dir, title=title, coverage=args.coverage):
        print(p)
    return 0
