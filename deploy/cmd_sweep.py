"""The ``sweep`` command: the reference simulator over a grid of parameter values and seeds."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from nsb_swarm.deploy.scenario_args import add_scenario_arguments


def add_parsers(subparsers: Any) -> None:
    """Add ``sweep`` to the ``nsb-swarm`` command."""
    sweep = subparsers.add_parser(
        "sweep",
        help="run the reference simulator over a grid of parameters and seeds",
        description="Run every grid point of the --param values for K seeds each (from --seed, default "
        "the scenario's) on all cores, and write DIR/sweep.csv (one row per run), DIR/summary.csv "
        "(convergence and collision rates per grid point) and DIR/heatmap.png (the rates over a 1-D or "
        "2-D grid). Every grid point is checked before any run.",
        epilog="example: nsb-swarm sweep --case a --param lambda_o=-2:0.5:0.5 "
        "--param lambda_g=-0.05:0.1:0.05 --seeds 4 --set run.horizon=100 --out runs/sweep",
    )
    add_scenario_arguments(sweep)
    sweep.add_argument(
        "--param",
        action="append",
        required=True,
        metavar="NAME=SPEC",
        help="a swept scenario key (repeatable; a bare NAME means controller.NAME); SPEC is "
        "START:STOP:STEP (STOP included when the steps reach it) or v1,v2,... (TOML values)",
    )
    sweep.add_argument("--seeds", type=int, default=4, metavar="K", help="seeds per grid point (default 4)")
    sweep.add_argument("--out", required=True, metavar="DIR", help="directory for the CSV files and heatmap")
    sweep.add_argument("--jobs", type=int, metavar="J", help="worker processes (default: all cores)")
    sweep.set_defaults(func=run_sweep)


def run_sweep(args: argparse.Namespace) -> int:
    """The ``sweep`` command; returns the exit code (2 for a bad parameter or a refused grid point)."""
    from nsb_swarm.deploy.cmd_simulate import ProgressLine
    from nsb_swarm.deploy.sweep import ScenarioSource, SweepError, describe, parse_param, sweep

    if args.seeds < 1 or (args.jobs is not None and args.jobs < 1):
        print("nsb-swarm sweep: --seeds and --jobs must be at least 1", file=sys.stderr)
        return 2
    start = time.perf_counter()
    try:
        params = [parse_param(text) for text in args.param]
        result = sweep(
            ScenarioSource.from_args(args),
            params,
            args.seeds,
            args.out,
            seed=args.seed,
            jobs=args.jobs,
            progress=ProgressLine("sweep (runs)"),
        )
    except SweepError as error:
        print(f"nsb-swarm sweep: {error}", file=sys.stderr)
        return 2
    for row in result.summary:
        point = describe({p.key: row[p.key] for p in params})
        print(f"{point}: convergence {row['convergence_rate']:.0%}, collisions {row['collision_rate']:.0%}")
    heatmap = "heatmap.png" if result.heatmap else "no heatmap (more than two parameters)"
    elapsed = time.perf_counter() - start
    print(
        f"{len(result.rows)} runs over {len(result.summary)} grid points in {elapsed:.0f} s; "
        f"wrote {args.out}: sweep.csv, summary.csv, {heatmap}"
    )
    return 0
