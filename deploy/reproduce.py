"""Reproducing the paper's Fig. 2: the four cases over many seeds, verdicts from the acceptance criteria.

Seeds 0 .. K-1 of every case are run with the reference simulator. A case's claim counts as reproduced
only when it holds in every seed (the paper states each claim without exception); the rates are reported
next to the verdict, with the seeds that failed and why.

The criteria (CRITERIA) follow the acceptance table of the notes on the paper. Safety-zone entries
count per (robot, obstacle) pair: in case c a robot that grazes one zone and leaves it fails the claim
even if another obstacle later catches it.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nsb_swarm.world.metrics import summarise
from nsb_swarm.world.reference import simulate
from nsb_swarm.world.scenario import CASES, Scenario, load_case

RATE_TOLERANCE = 0.10
"""Relative tolerance on the fitted growth rate of case d, fixed before any run was made."""

CLAIMS = {
    "a": "all robots avoid the obstacles and converge at the goal",
    "b": "as (a), with the safety distance penetrated more than in (a)",
    "c": "some robots do not avoid the obstacles: a robot entering a safety zone is driven into the obstacle",
    "d": "the swarm does not converge: the distance to the goal grows roughly as exp(0.05 t)",
}
"""The claim checked for each case, in words: the paper's, as our notes read it (b's deeper penetration,
c's every entry driven in and d's rate exp(|lambda_g| t) are that reading, not the paper's words)."""

CRITERIA = {
    "a": "in every seed: no robot ever inside an obstacle, every robot within the goal radius at the end",
    "b": "as (a), and the mean over seeds of the deepest safety-distance penetration exceeds that of (a)",
    "c": "in every seed: a robot inside an obstacle, and every safety-zone entry ends inside that obstacle",
    "d": f"in every seed: not converged, and the fitted growth rate of ln(mean distance to the goal) within "
    f"{RATE_TOLERANCE:.0%} of -lambda_g",
}
"""How each verdict is computed from the runs."""


@dataclass(frozen=True)
class SeedResult:
    """One run of one case: its metrics, and the trajectory when it is kept for the figure."""

    case: str
    seed: int
    metrics: dict[str, Any]
    positions: np.ndarray | None = None


def run_seed(case: str, seed: int, keep_positions: bool = False) -> SeedResult:
    """Simulate one seed of one case and summarise it."""
    run = simulate(load_case(case, seed=seed))
    return SeedResult(case, seed, summarise(run), run.positions if keep_positions else None)


def _run_job(job: tuple[str, int, bool]) -> SeedResult:
    return run_seed(*job)


def run_all(
    seeds: Sequence[int],
    jobs: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    cases: Sequence[str] = CASES,
) -> list[SeedResult]:
    """Every (case, seed) on ``jobs`` processes; the first seed of each case keeps its trajectory.

    Args:
        seeds: the seeds of every case.
        jobs: worker processes (default: all cores).
        progress: called as progress(done, total) after each run.
        cases: the cases to run.

    Returns:
        The results sorted by case and seed.
    """
    work = [(case, seed, seed == seeds[0]) for case in cases for seed in seeds]
    results = []
    # spawn, not fork: the caller may hold threads (Zenoh sessions, test runners) that fork would copy.
    with multiprocessing.get_context("spawn").Pool(jobs or os.cpu_count()) as pool:
        for result in pool.imap_unordered(_run_job, work):
            results.append(result)
            if progress is not None:
                progress(len(results), len(work))
    return sorted(results, key=lambda r: (r.case, r.seed))


# ---------------------------------------------------------------------------------------------------------
# Verdicts: pure functions of the metrics.


def seed_failure(case: str, metrics: dict[str, Any], expected_rate: float) -> str | None:
    """Why one run does not show the claim of its case, or None when it does.

    Args:
        case: "a" .. "d".
        metrics: the run's ``summarise`` output.
        expected_rate: the growth rate of the distance to the goal case d expects, 1/s (-lambda_g).
    """
    hits = metrics["collisions"]["obstacle"]["events"]
    goal = metrics["goal"]
    if case in ("a", "b"):
        if hits:
            first = min(hits, key=lambda h: h["time"])
            return (
                f"{len({h['robot'] for h in hits})} robot(s) inside an obstacle (first: robot "
                f"{first['robot']} in obstacle {first['obstacle']} at t = {first['time']:.1f} s)"
            )
        if not goal["converged"]:
            outside = [i for i, d in enumerate(goal["final_distances"]) if d >= goal["radius"]]
            return (
                f"robots {outside} end outside the goal radius (farthest {goal['final_distance_max']:.1f} m)"
            )
        return None
    if case == "c":
        if not hits:
            return "no robot entered an obstacle"
        avoided = [e for e in metrics["safety_zone"]["entries"] if not e["collided"]]
        if avoided:
            return (
                f"{len(avoided)} safety-zone entries did not end in the obstacle (robots "
                f"{sorted({e['robot'] for e in avoided})})"
            )
        return None
    rate = goal["distance_growth_rate"]
    if goal["converged"]:
        return "the swarm converged"
    if rate is None or abs(rate - expected_rate) > RATE_TOLERANCE * abs(expected_rate):
        return f"fitted growth rate {rate} 1/s is not within {RATE_TOLERANCE:.0%} of {expected_rate:g} 1/s"
    return None


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else 0.0


def case_summary(case: str, scenario: Scenario, results: Sequence[SeedResult]) -> dict[str, Any]:
    """The rates, the per-seed failures and the verdict of one case (b's penetration check is added by
    ``summarise_cases``, which sees case a too).

    Args:
        case: "a" .. "d".
        scenario: the case's scenario (any seed: N and gains are the same).
        results: this case's runs.
    """
    p = scenario.params
    expected_rate = -p.lambda_g
    metrics = [r.metrics for r in results]
    failures = [
        {"seed": r.seed, "reason": why}
        for r in results
        if (why := seed_failure(case, r.metrics, expected_rate))
    ]
    penetrations = [m["safety_zone"]["max_penetration"] for m in metrics]
    entries = [e for m in metrics for e in m["safety_zone"]["entries"]]
    times_100 = [m["goal"]["time_100"] for m in metrics]
    rates = [m["goal"]["distance_growth_rate"] for m in metrics]
    clearances = [m["min_clearance"] for m in metrics if m["min_clearance"] is not None]
    return {
        "case": case,
        "N": scenario.n_robots,
        "lambda_o": p.lambda_o,
        "lambda_g": p.lambda_g,
        "seeds": [r.seed for r in results],
        "collision_rate": _mean([m["collisions"]["obstacle"]["robots"] > 0 for m in metrics]),
        "convergence_rate": _mean([m["goal"]["converged"] for m in metrics]),
        "pass_rate": 1.0 - len(failures) / len(results),
        "min_clearance": min(clearances) if clearances else None,
        "expected": CLAIMS[case],
        "criterion": CRITERIA[case],
        "verdict": "reproduced" if not failures else "not reproduced",
        "details": {
            "failures": failures,
            "safety_zone_entry_rate": _mean([m["safety_zone"]["robots_entered"] > 0 for m in metrics]),
            "robots_entered_safety_zone": sum(m["safety_zone"]["robots_entered"] for m in metrics),
            "robots_driven_into_obstacle": sum(m["safety_zone"]["robots_driven_in"] for m in metrics),
            "safety_zone_entries": len(entries),
            "entries_driven_into_obstacle": sum(e["collided"] for e in entries),
            "deepest_entry_not_driven_in": max(
                (e["max_depth"] for e in entries if not e["collided"]), default=None
            ),
            "penetration_mean": _mean(penetrations),
            "penetration_max": max(penetrations),
            "time_100_max": None if None in times_100 else max(times_100),
            "robot_contact_rate": _mean([m["collisions"]["robot"]["pairs"] > 0 for m in metrics]),
            "stall_rate": _mean([m["monitor"]["max_stalled"] > 0 for m in metrics]),
            "growth_rate_expected": expected_rate,
            "growth_rate_mean": None if None in rates else _mean(rates),
            "growth_rate_range": None if None in rates else [min(rates), max(rates)],
        },
    }


def summarise_cases(results: Sequence[SeedResult]) -> list[dict[str, Any]]:
    """Every case's summary, with b's verdict also requiring deeper penetration than a's."""
    cases = sorted({r.case for r in results})
    summaries = {c: case_summary(c, load_case(c), [r for r in results if r.case == c]) for c in cases}
    if "b" in summaries:
        b = summaries["b"]
        a_depth = summaries["a"]["details"]["penetration_mean"] if "a" in summaries else None
        deeper = a_depth is not None and b["details"]["penetration_mean"] > a_depth
        b["details"]["penetration_deeper_than_a"] = deeper
        b["details"]["penetration_mean_a"] = a_depth
        if not deeper:
            b["verdict"] = "not reproduced"
    return [summaries[c] for c in cases]


def write_figure(results: Sequence[SeedResult], path: str | Path) -> None:
    """The 2 x 2 figure of the first seed of each case."""
    from nsb_swarm.world.plots import gains_title, save_panels

    kept = [r for r in results if r.positions is not None]
    panels = [
        (gains_title(r.case, s := load_case(r.case, seed=r.seed)) + f", seed {r.seed}", s, r.positions)
        for r in kept
    ]
    save_panels(panels, path)


def reproduce(
    out_dir: str | Path,
    seeds: int = 20,
    jobs: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run the four cases over seeds 0 .. seeds-1, write summary.json and fig2.png into ``out_dir``.

    Returns:
        The summary written to summary.json.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    results = run_all(list(range(seeds)), jobs, progress)
    summary = {
        "seeds": seeds,
        "seed_rule": "seeds 0 .. K-1 of every case",
        "cases": summarise_cases(results),
        "runtime_s": time.perf_counter() - start,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=False) + "\n")
    write_figure(results, out / "fig2.png")
    return summary
