"""Parameter sweeps: the reference simulator over a grid of scenario values and seeds, on every core.

A parameter is a dotted scenario key (a bare name such as ``lambda_o`` means ``controller.lambda_o``) with
its values, written ``NAME=START:STOP:STEP`` (STOP included when the range reaches it) or
``NAME=v1,v2,...`` (TOML values). The grid is the Cartesian product of the parameters, the first varying
slowest; every grid point runs K consecutive seeds. Every grid point is loaded once before any run, so a
value the scenario refuses is reported before the work starts.

Outputs, all deterministic (same arguments, same files): ``sweep.csv`` with one row per grid point and
seed, ``summary.csv`` with the rates per grid point, and ``heatmap.png`` with the rates over a 1-D or 2-D
grid.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import multiprocessing
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any

import numpy as np

from nsb_swarm.deploy.scenario_args import parse_setting
from nsb_swarm.world.metrics import summarise
from nsb_swarm.world.reference import simulate, usable_engine
from nsb_swarm.world.scenario import Scenario, ScenarioError, load_case, load_scenario

MAX_VALUES = 1000
"""Most values one parameter may take: a longer range is almost certainly a typo in its step."""
MAX_POINTS = 10_000
"""Most grid points a sweep may have."""

RUN_COLUMNS = (
    "converged",
    "collided",
    "robots_in_obstacles",
    "robot_contact_pairs",
    "min_clearance",
    "final_distance_max",
    "time_100",
)
"""Per-run metrics in sweep.csv: every robot within the goal radius at the end (1/0), some robot inside an
obstacle (1/0), how many, robot pairs in contact, smallest clearance to an obstacle surface (m), final
largest distance to the goal (m), first time every robot was within the goal radius (s, empty if never)."""

SUMMARY_COLUMNS = ("runs", "convergence_rate", "collision_rate", "min_clearance", "final_distance_max_mean")
"""Per-point columns of summary.csv: rates are the shares of the point's runs that converged or collided."""

Progress = Callable[[int, int], None]


class SweepError(ValueError):
    """A parameter that cannot be read, or a grid point the scenario refuses."""


@dataclass(frozen=True)
class Param:
    """One swept parameter: a dotted scenario key and the values it takes, in order."""

    key: str
    values: tuple[Any, ...]


def parse_param(text: str) -> Param:
    """``NAME=START:STOP:STEP`` or ``NAME=v1,v2,...`` as a Param.

    A range holds START, START + STEP, ... up to STOP, computed in decimal so that ``-2:0.5:0.25`` gives
    exactly -2.0, -1.75, ..., 0.5; it holds ints when START, STOP and STEP are all ints. List items are
    TOML values (strings need quotes).

    Raises:
        SweepError: no ``=``, an empty name, a malformed range or value, or more than MAX_VALUES values.
    """
    name, sep, spec = text.partition("=")
    name = name.strip()
    if not sep or not name or not spec.strip():
        raise SweepError(f"--param {text!r}: expected NAME=START:STOP:STEP or NAME=v1,v2,...")
    key = name if "." in name else f"controller.{name}"
    if key == "run.seed":  # each point's runs take their seeds from --seed and --seeds
        raise SweepError(f"--param {text!r}: the seeds are the sweep's own: use --seed S --seeds K")
    if "," not in spec and spec.count(":") == 2:
        values = _range(text, *spec.split(":"))
    else:
        values = tuple(_toml_value(text, key, item) for item in spec.split(","))
    if len(values) > MAX_VALUES:
        raise SweepError(f"--param {text!r}: {len(values)} values, more than {MAX_VALUES}")
    return Param(key, values)


def _toml_value(text: str, key: str, item: str) -> Any:
    try:
        return parse_setting(f"{key}={item}")[1]
    except argparse.ArgumentTypeError as error:
        raise SweepError(f"--param {text!r}: {error}") from None


def _range(text: str, *parts: str) -> tuple[float, ...] | tuple[int, ...]:
    try:
        start, stop, step = (Decimal(part.strip()) for part in parts)
    except InvalidOperation:
        raise SweepError(f"--param {text!r}: START:STOP:STEP must be three numbers") from None
    if not all(d.is_finite() for d in (start, stop, step)) or step == 0:
        raise SweepError(f"--param {text!r}: START, STOP and STEP must be finite and STEP non-zero")
    count = int((stop - start) / step) + 1
    if count < 1:
        raise SweepError(f"--param {text!r}: STEP {step} never goes from {start} towards {stop}")
    if count > MAX_VALUES:
        raise SweepError(f"--param {text!r}: {count} values, more than {MAX_VALUES}")
    values = [start + i * step for i in range(count)]
    if all(_is_int(part) for part in parts):
        return tuple(int(v) for v in values)
    return tuple(float(v) for v in values)


def _is_int(text: str) -> bool:
    try:
        int(text)
    except ValueError:
        return False
    return True


def grid(params: Sequence[Param]) -> list[dict[str, Any]]:
    """Every combination of the parameters' values, the first parameter varying slowest.

    Raises:
        SweepError: two parameters name the same key, or there are more than MAX_POINTS combinations.
    """
    keys = [p.key for p in params]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise SweepError(f"--param names {', '.join(repeated)} more than once")
    size = math.prod(len(p.values) for p in params)
    if size > MAX_POINTS:
        raise SweepError(f"the grid has {size} points, more than {MAX_POINTS}")
    return [dict(zip(keys, values, strict=True)) for values in itertools.product(*(p.values for p in params))]


def describe(point: Mapping[str, Any]) -> str:
    """A grid point in words, e.g. ``controller.lambda_o=-2.0, controller.lambda_g=0.05``."""
    return ", ".join(f"{key}={value!r}" for key, value in point.items())


@dataclass(frozen=True)
class ScenarioSource:
    """Where every run's scenario comes from: a packaged case or a file, with fixed overrides.

    Attributes:
        case: a packaged case ("a" .. "d"), or None for ``path``.
        path: a scenario file, used when ``case`` is None.
        overrides: dotted keys applied to every run (the grid point's values come on top).
        allow_unstable_dt: accept |lambda| dt >= 2.
    """

    case: str | None
    path: str | None
    overrides: Mapping[str, Any] = field(default_factory=dict)
    allow_unstable_dt: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ScenarioSource:
        """The source named by the flags of ``add_scenario_arguments`` (``--set`` becomes overrides)."""
        overrides = dict(parse_setting(text) for text in args.set)
        return cls(args.case, args.scenario, overrides, args.allow_unstable_dt)

    def load(self, point: Mapping[str, Any], seed: int | None) -> Scenario:
        """The scenario of one grid point and seed (None: the file's seed).

        Raises:
            ScenarioError: the scenario refuses the point.
        """
        overrides = {**self.overrides, **point}
        if self.case is not None:
            return load_case(self.case, seed, overrides, allow_unstable_dt=self.allow_unstable_dt)
        return load_scenario(self.path, seed, overrides, allow_unstable_dt=self.allow_unstable_dt)


def check_grid(source: ScenarioSource, points: Sequence[Mapping[str, Any]], seed: int | None) -> int:
    """Load every grid point once, with ``seed``; return the seed the first point ran with.

    Raises:
        SweepError: a point the scenario refuses, named with the reason.
    """
    return [_load(source, point, seed).seed for point in points][0]


def _load(source: ScenarioSource, point: Mapping[str, Any], seed: int | None, where: str = "") -> Scenario:
    try:
        return source.load(point, seed)
    except ScenarioError as error:
        raise SweepError(f"grid point {describe(point)}{where}: {error}") from None


def run_row(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The RUN_COLUMNS of one run from its ``summarise`` output."""
    goal, collisions = metrics["goal"], metrics["collisions"]
    robots_in = collisions["obstacle"]["robots"]
    return {
        "converged": int(goal["converged"]),
        "collided": int(robots_in > 0),
        "robots_in_obstacles": robots_in,
        "robot_contact_pairs": collisions["robot"]["pairs"],
        "min_clearance": metrics["min_clearance"],
        "final_distance_max": goal["final_distance_max"],
        "time_100": goal["time_100"],
    }


def run_job(job: tuple[ScenarioSource, int, dict[str, Any], int]) -> dict[str, Any]:
    """Simulate one (grid point, seed) and return its sweep.csv row (the worker's function).

    Raises:
        SweepError: the scenario refuses this seed of the point.
    """
    source, index, point, seed = job
    scenario = _load(source, point, seed, f", seed {seed}")
    metrics = summarise(simulate(scenario, engine=usable_engine(scenario)))
    return {"point": index, **point, "seed": seed, **run_row(metrics)}


def run_grid(
    source: ScenarioSource,
    points: Sequence[dict[str, Any]],
    seeds: Sequence[int],
    jobs: int | None = None,
    progress: Progress | None = None,
) -> list[dict[str, Any]]:
    """Every (grid point, seed), on ``jobs`` processes (default: all cores; 1 runs in this process).

    Returns:
        The sweep.csv rows, ordered by point then seed.
    """
    work = [(source, index, point, seed) for index, point in enumerate(points) for seed in seeds]
    jobs = jobs or os.cpu_count() or 1
    if jobs == 1:
        return _collect(map(run_job, work), len(work), progress)
    # spawn, not fork: the caller may hold threads (Zenoh sessions, test runners) that fork would copy.
    with multiprocessing.get_context("spawn").Pool(jobs) as pool:
        chunk = max(1, len(work) // (4 * jobs))
        return _collect(pool.imap(run_job, work, chunksize=chunk), len(work), progress)


def _collect(rows: Iterable[dict[str, Any]], total: int, progress: Progress | None) -> list[dict[str, Any]]:
    collected = []
    for row in rows:
        collected.append(row)
        if progress is not None:
            progress(len(collected), total)
    return collected


def summary_rows(points: Sequence[Mapping[str, Any]], rows: Sequence[Mapping[str, Any]]) -> list[dict]:
    """The summary.csv rows: per grid point, its runs and rates (see SUMMARY_COLUMNS)."""
    summary = []
    for index, point in enumerate(points):
        runs = [r for r in rows if r["point"] == index]
        clearances = [r["min_clearance"] for r in runs if r["min_clearance"] is not None]
        summary.append(
            {
                "point": index,
                **point,
                "runs": len(runs),
                "convergence_rate": float(np.mean([r["converged"] for r in runs])),
                "collision_rate": float(np.mean([r["collided"] for r in runs])),
                "min_clearance": min(clearances, default=None),
                "final_distance_max_mean": float(np.mean([r["final_distance_max"] for r in runs])),
            }
        )
    return summary


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Rows of equal keys as CSV with a header; None is an empty cell, floats are written exactly."""
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows({k: "" if v is None else v for k, v in row.items()} for row in rows)


def save_heatmap(params: Sequence[Param], summary: Sequence[Mapping[str, Any]], path: Path) -> bool:
    """Convergence and collision rates over the grid: lines over a 1-D grid, two heatmaps over a 2-D one.

    Returns:
        False (and nothing written) for a grid of more than two parameters.
    """
    if len(params) > 2:
        return False
    # matplotlib is imported only here: the workers never plot.
    from matplotlib.figure import Figure

    rates = {
        name: np.array([row[name] for row in summary]).reshape([len(p.values) for p in params])
        for name in ("convergence_rate", "collision_rate")
    }
    if len(params) == 1:
        fig = Figure(figsize=(6, 4), layout="constrained")
        _rate_lines(fig.add_subplot(), params[0], rates)
    else:
        fig = Figure(figsize=(11, 4.5), layout="constrained")
        for ax, (name, values), cmap in zip(
            fig.subplots(1, 2), rates.items(), ("viridis", "Reds"), strict=True
        ):
            _rate_map(fig, ax, params, name, values, cmap)
    fig.savefig(path, dpi=120)
    return True


def _positions(param: Param) -> np.ndarray:
    """Where a parameter's values go on an axis: the values when all are numbers, else 0, 1, 2, ..."""
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in param.values)
    return np.array(param.values, dtype=float) if numeric else np.arange(len(param.values), dtype=float)


def _rate_lines(ax: Any, param: Param, rates: Mapping[str, np.ndarray]) -> None:
    x = _positions(param)
    for name, values in rates.items():
        ax.plot(x, values, marker="o", label=name.replace("_", " "))
    ax.set_xticks(x, [str(v) for v in param.values], fontsize=8)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel(param.key)
    ax.set_ylabel("share of seeds")
    ax.legend(fontsize=8)


def _rate_map(fig: Any, ax: Any, params: Sequence[Param], name: str, values: np.ndarray, cmap: str) -> None:
    rows, cols = params
    image = ax.imshow(values, origin="lower", vmin=0.0, vmax=1.0, cmap=cmap, aspect="auto")
    for (i, j), rate in np.ndenumerate(values):
        red, green, blue, _ = image.cmap(image.norm(rate))
        light = 0.299 * red + 0.587 * green + 0.114 * blue > 0.5  # perceived brightness of the cell
        ax.text(j, i, f"{rate:.2f}", ha="center", va="center", fontsize=7, color="k" if light else "w")
    ax.set_xticks(range(len(cols.values)), [str(v) for v in cols.values], fontsize=7)
    ax.set_yticks(range(len(rows.values)), [str(v) for v in rows.values], fontsize=7)
    ax.set_xlabel(cols.key)
    ax.set_ylabel(rows.key)
    ax.set_title(name.replace("_", " "), fontsize=10)
    fig.colorbar(image, ax=ax, shrink=0.8)


@dataclass(frozen=True)
class SweepResult:
    """What a sweep wrote: its rows, its summary, and the heatmap (None for more than two parameters)."""

    rows: list[dict[str, Any]]
    summary: list[dict[str, Any]]
    heatmap: Path | None


def sweep(
    source: ScenarioSource,
    params: Sequence[Param],
    seeds: int,
    out_dir: str | Path,
    seed: int | None = None,
    jobs: int | None = None,
    progress: Progress | None = None,
) -> SweepResult:
    """Check the grid, run it, write sweep.csv, summary.csv and heatmap.png into ``out_dir``.

    Args:
        source: the scenario.
        params: the swept parameters (at least one).
        seeds: runs per grid point, seeds ``seed`` .. ``seed + seeds - 1``.
        out_dir: the output directory (created if needed).
        seed: the first seed (None: the scenario's own).
        jobs: worker processes (default: all cores).
        progress: called as progress(done, total) after each run.

    Raises:
        SweepError: no parameter, fewer than one seed, a repeated key, or a grid point the scenario
            refuses; nothing has run and nothing is written.
    """
    if not params or seeds < 1:
        raise SweepError("a sweep needs at least one --param and one seed")
    points = grid(params)
    first = check_grid(source, points, seed)
    rows = run_grid(source, points, range(first, first + seeds), jobs, progress)
    summary = summary_rows(points, rows)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "sweep.csv", rows)
    write_csv(out / "summary.csv", summary)
    heatmap = out / "heatmap.png"
    return SweepResult(rows, summary, heatmap if save_heatmap(params, summary, heatmap) else None)
