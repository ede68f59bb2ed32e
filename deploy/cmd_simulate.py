"""The ``simulate`` and ``reproduce`` commands: the reference simulator from the command line."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from nsb_swarm.deploy.scenario_args import add_scenario_arguments, scenario_from_args
from nsb_swarm.world.progress import StatusLine


class ProgressLine:
    """Progress of a batch of work on a ``StatusLine`` (stderr): redrawn at most every ``interval``
    seconds on a terminal, a line every few seconds in a log."""

    def __init__(self, label: str, stream: TextIO | None = None, interval: float = 0.25) -> None:
        self.label = label
        self.status = StatusLine(stream, refresh_s=interval)
        self.start = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        """Report ``done`` of ``total`` units of work."""
        final = done >= total
        if self.status.due(final):
            elapsed = time.perf_counter() - self.start
            self.status.show(
                f"{self.label}: {done}/{total} ({100 * done // total} %), {elapsed:.1f} s", final
            )


def add_parsers(subparsers: Any) -> None:
    """Add ``simulate`` and ``reproduce`` to the ``nsb-swarm`` command."""
    simulate = subparsers.add_parser(
        "simulate",
        help="run the reference simulator on one scenario",
        description="Run the centralised reference simulator and write a run directory: metrics.json, "
        "trajectory.npz, scenario.json, trajectories.png and run.mcap.",
    )
    add_scenario_arguments(simulate)
    simulate.add_argument(
        "--out", required=True, metavar="DIR", help="run directory to write (created if needed)"
    )
    simulate.add_argument(
        "--engine",
        choices=("auto", "batch", "per-robot"),
        default="auto",
        help="batch: the whole swarm per controller call (fast; needs a sensing range of at least the "
        "safety margin); per-robot: one call per robot, as robot processes do (identical results); auto "
        "(default): batch where it can",
    )
    simulate.set_defaults(func=run_simulate)
    reproduce = subparsers.add_parser(
        "reproduce",
        help="reproduce the paper's Fig. 2 over many seeds",
        description="Run the four Fig. 2 cases over seeds 0 .. K-1 and write summary.json (rates and a "
        "verdict per case, from the acceptance criteria) and fig2.png (the first seed of each case).",
    )
    reproduce.add_argument(
        "--out", required=True, metavar="DIR", help="directory for summary.json and fig2.png"
    )
    reproduce.add_argument("--seeds", type=int, default=20, metavar="K", help="seeds per case (default: 20)")
    reproduce.add_argument("--jobs", type=int, metavar="J", help="worker processes (default: all cores)")
    reproduce.set_defaults(func=run_reproduce)


def run_simulate(args: argparse.Namespace) -> int:
    """The ``simulate`` command; returns the exit code (2 for a bad scenario)."""
    from nsb_swarm.world.reference import simulate, usable_engine
    from nsb_swarm.world.replay import record_run
    from nsb_swarm.world.rundir import write_run
    from nsb_swarm.world.scenario import ScenarioError

    try:
        scenario = scenario_from_args(args)
        engine = usable_engine(scenario) if args.engine == "auto" else args.engine
        run = simulate(scenario, ProgressLine(f"simulate {scenario.name}"), engine=engine)
    except (ScenarioError, ValueError) as error:
        print(f"nsb-swarm simulate: {error}", file=sys.stderr)
        return 2
    metrics = write_run(run, args.out)
    record_run(run, Path(args.out) / "run.mcap")
    print(simulate_summary(metrics, args.out))
    return 0


def simulate_summary(m: dict[str, Any], out: str) -> str:
    """The lines ``simulate`` (and a world that wrote its run) print of a run's ``metrics.json`` ``m``,
    written to the run directory ``out``."""
    goal, hits = m["goal"], m["collisions"]
    within = "yes" if goal["converged"] else "no"
    reached = ""
    if goal["time_100"] is not None:  # the first time every robot was within the radius
        reached = f", all within {goal['radius']:g} m first at t = {goal['time_100']:.1f} s"
        reached += "" if goal["converged"] else ", not at the end"
    clearance = "n/a" if m["min_clearance"] is None else f"{m['min_clearance']:.2f} m"
    return (
        f"{m['scenario']} seed {m['seed']}: {m['robots']} robots, {m['steps']} steps\n"
        f"  robots inside an obstacle: {hits['obstacle']['robots']}; "
        f"robot pairs in contact: {hits['robot']['pairs']}\n"
        f"  min obstacle clearance: {clearance}; deepest safety-zone penetration: "
        f"{m['safety_zone']['max_penetration']:.2f} m\n"
        f"  converged: {within} (final distance to goal: mean {goal['final_distance_mean']:.2f} m, max "
        f"{goal['final_distance_max']:.2f} m{reached})\n"
        f"  wrote {out}"
    )


def run_reproduce(args: argparse.Namespace) -> int:
    """The ``reproduce`` command; returns the exit code."""
    from nsb_swarm.deploy.reproduce import reproduce

    if args.seeds < 1 or (args.jobs is not None and args.jobs < 1):
        print("nsb-swarm reproduce: --seeds and --jobs must be at least 1", file=sys.stderr)
        return 2
    summary = reproduce(args.out, args.seeds, args.jobs, ProgressLine("reproduce (runs)"))
    for case in summary["cases"]:
        print(
            f"({case['case']}) N = {case['N']}, lambda_o = {case['lambda_o']:g}, "
            f"lambda_g = {case['lambda_g']:g}: "
            f"{case['verdict']} (pass {case['pass_rate']:.0%}, collisions {case['collision_rate']:.0%}, "
            f"convergence {case['convergence_rate']:.0%})"
        )
    print(f"{summary['seeds']} seeds per case in {summary['runtime_s']:.0f} s; wrote {args.out}")
    return 0
