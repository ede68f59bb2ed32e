"""The ``experiment`` command: a fault-injection experiment, faulty and control runs over seeds, and its
report."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from nsb_swarm.deploy.cmd_swarm import add_live_argument
from nsb_swarm.protocol.config import positive_float

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_NOT_RUN = 4


def add_parsers(subparsers: Any) -> None:
    """Add ``experiment`` to the ``nsb-swarm`` command."""
    parser = subparsers.add_parser(
        "experiment",
        help="run a fault-injection experiment and write its report",
        description="For each seed, launch the experiment's scenario as a real swarm twice on loopback: "
        "once with the fault schedule (DIR/seed-<s>/faulty) and once without it (DIR/seed-<s>/control). "
        "Process faults, the world's crash and kernel packet drop are applied by this command at the "
        "scheduled simulated times; message and sensing faults by the processes themselves. Writes "
        "DIR/report.json (provenance, faults as applied, detection latency, recovery time, invariant "
        "verdicts per seed and their rates) and DIR/report.png (timelines of the first seed, control "
        "dashed, fault windows shaded). Exit code 0 when the experiment ran, whatever its verdicts; 2 for a "
        "file that cannot be used; 4 when a kernel fault cannot be applied on this machine (nothing is "
        "run; report.json says why).",
        epilog="example: nsb-swarm experiment deploy/experiments/crash-30.toml --out runs/crash-30 --seeds 2",
    )
    parser.add_argument("experiment", metavar="EXPERIMENT.toml", help="the experiment file (docs/FAULTS.md)")
    parser.add_argument("--out", required=True, metavar="DIR", help="directory for the runs and the report")
    parser.add_argument(
        "--seeds",
        type=int,
        metavar="K",
        help="run scenario seeds 0..K-1 instead of the file's `seeds` (each: a faulty and a control run)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="J",
        help="runs made at the same time (default 1: on a small machine, parallel swarms slow each other "
        "down and the latencies measured include that)",
    )
    parser.add_argument(
        "--lease",
        type=positive_float,
        default=1.5,
        metavar="S",
        help="Zenoh transport lease of every process: a paused process is noticed after it, s (default 1.5)",
    )
    parser.add_argument(
        "--deadline",
        type=positive_float,
        default=2.0,
        metavar="S",
        help="lockstep: the world's longest wait for the commands of one tick, s (default 2); the robots "
        "wait half of it for their neighbours' poses",
    )
    parser.add_argument(
        "--stall",
        type=positive_float,
        default=60.0,
        metavar="S",
        help="stop a run whose world reports no new tick for this long and report it stalled, s (default 60)",
    )
    parser.add_argument(
        "--timeout",
        type=positive_float,
        metavar="S",
        help="stop a run that takes longer than this and report it timed out, s (default: no limit)",
    )
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: rebuild DIR/report.json and DIR/report.png from the runs already in DIR (the "
        "seeds found there, or those of --seeds)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines, only the summary")
    add_live_argument(parser, "each faulty run, as it runs (needs --jobs 1),")
    parser.set_defaults(func=run_experiment_command)


def run_experiment_command(args: argparse.Namespace) -> int:
    """The ``experiment`` command; returns the exit code."""
    from nsb_swarm.deploy.experiment import (
        RunOptions,
        check_runs_of,
        report_experiment,
        run_experiment,
        seeds_in,
    )
    from nsb_swarm.deploy.schedule import ScheduleError, load_experiment
    from nsb_swarm.world.scenario import ScenarioError

    if (args.seeds is not None and args.seeds < 1) or args.jobs < 1:
        print("nsb-swarm experiment: --seeds and --jobs must be at least 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.live is not None and args.jobs > 1:
        print("nsb-swarm experiment: --live serves one run at a time: use it with --jobs 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    started = time.monotonic()
    options = RunOptions(
        lease_s=args.lease,
        deadline_s=args.deadline,
        stall_s=args.stall,
        timeout_s=args.timeout,
        live_port=args.live,
    )
    progress = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    try:
        experiment = load_experiment(args.experiment)
        seeds = experiment.run_seeds if args.seeds is None else tuple(range(args.seeds))
        if args.report_only:
            seeds = seeds_in(args.out) if args.seeds is None else seeds
            check_runs_of(experiment, args.out, seeds)
            settings = {**_recorded_settings(args.out), "report_only": True}
            report = report_experiment(experiment, args.out, seeds, settings)
        else:
            report = run_experiment(experiment, args.out, seeds, args.jobs, options, progress)
    except (ScheduleError, ScenarioError, ValueError) as error:
        print(f"nsb-swarm experiment: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(summary(report, args.out, time.monotonic() - started))
    return EXIT_OK if report["status"] == "completed" else EXIT_NOT_RUN


def _recorded_settings(out: str) -> dict[str, Any]:
    """The settings (--jobs, supervision options) the runs in ``out`` were made with, as its report.json
    says, so that a rebuilt report keeps them, with ``runs_made_by``: the code (git revision, package
    versions) and machine that report's provenance gives, the rebuilt report's own being the rebuild's;
    empty without a readable report."""
    import json
    from pathlib import Path

    try:
        earlier = json.loads((Path(out) / "report.json").read_text())
        settings, made = earlier.get("settings", {}), earlier.get("provenance", {})
    except (OSError, ValueError, AttributeError):
        return {}
    if not isinstance(settings, dict) or not isinstance(made, dict):
        return {}
    kept = {k: v for k, v in settings.items() if k != "report_only"}
    if "runs_made_by" not in kept:  # a report rebuilt before keeps the first one's
        kept["runs_made_by"] = {k: made.get(k) for k in ("git", "versions", "machine")}
    return kept


def summary(report: dict[str, Any], out: str, elapsed_s: float) -> str:
    """The lines printed at the end: verdict rates, latencies, recovery, where the report is."""
    name = report["provenance"]["experiment"]["name"]
    if report["status"] != "completed":
        return f"{name}: NOT RUN: {report['reason']}\nwrote {out}/report.json"
    total = report["aggregate"]
    n = total["seeds"]
    lines = [f"{name}: {n} seed(s) in {elapsed_s:.0f} s; runs completed: {_completed(total, n)}"]
    for invariant, row in total["invariants"].items():
        need = "required" if row["expected"] else "not required"
        lines.append(
            f"  {invariant:9s} {row['passed']}/{n} passed ({need}); control runs {row['control_passed']}/{n}"
        )
    for key, stats in total["detection"].items():
        if stats["n"]:
            unit = "ticks" if key.endswith("ticks") else "s"
            lines.append(
                f"  {key}: mean {stats['mean']:.3g} {unit}, max {stats['max']:.3g} {unit} ({stats['n']})"
            )
    rec = total["recovery"]
    lines.append(f"  recovered in {rec['recovered']}/{n} seed(s); {_median(rec['recovery_s'])}")
    unapplied = [len(seed["faults"]["not_applied"]) for seed in report["seeds"]]
    if any(unapplied):
        lines.append(
            f"  faults never applied: {sum(unapplied)}, in {sum(map(bool, unapplied))}/{n} seed(s)"
            " (report.json: seeds[].faults.not_applied)"
        )
    lines.append(f"  every required invariant held: {'yes' if total['all_expected_hold'] else 'NO'}")
    lines.append(f"wrote {out}/report.json and {out}/report.png")
    return "\n".join(lines)


def _completed(total: dict[str, Any], n: int) -> str:
    done = total["runs_completed"]
    return f"faulty {done['faulty']}/{n}, control {done['control']}/{n}"


def _median(stats: dict[str, Any]) -> str:
    return (
        "no recovery time"
        if not stats["n"]
        else f"recovery time median {stats['median']:.1f} s, max {stats['max']:.1f} s"
    )
