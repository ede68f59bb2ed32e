"""Controller benchmark: robot-steps per second of the batch and of the per-robot entry point.

The batch (``swarm_velocities``, what the reference simulator calls) and a Python loop of
``robot_velocity`` (what N robot processes do between them) run on the same random scenario of the
paper (500 x 500 arena, paper preset, full pairwise swarm term, a few obstacles), with an Euler step
between controller calls so every step sees a new configuration. Both run on one core: the timing
thread is pinned to a single CPU, and BLAS thread limits are set although the controller makes no BLAS
call. Rates are given per processor second of this process, which other processes on a busy machine
barely distort, and per wall-clock second; on an idle machine the two agree. The first step of both is
compared bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from nsb_swarm.agent.controller import robot_velocity, swarm_velocities
from nsb_swarm.agent.params import ControllerParams
from nsb_swarm.protocol.config import counting_from, positive_float

HELP = "robot-steps per second of the NSB controller, batch and per robot"
DESCRIPTION = (
    "Time swarm_velocities (the whole swarm per call) and a Python loop of robot_velocity (one call per "
    "robot) on the paper's scenario at several swarm sizes, on one CPU core; print a table and write "
    "the figures with a description of the machine to JSON."
)
ARENA = 500.0  # metres, the paper's search space
DT = 0.05  # seconds per Euler step between controller calls
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
TARGETS = {"batch_steps_per_s_at_1000": 20.0, "speedup_at_41": 30.0}
"""What the controller should reach on one core: batch steps per processor second at N = 1000, and the
batch's speedup over the loop at N = 41."""


@dataclass(frozen=True)
class Scenario:
    """A random instance of the paper's setting, metres."""

    positions: np.ndarray
    obstacles: np.ndarray
    d_o: np.ndarray
    goal: np.ndarray


@dataclass(frozen=True)
class Timing:
    """One entry point stepped on one swarm; rates in robot-steps (robot commands computed) per second.

    Attributes:
        steps: controller steps of the whole swarm.
        wall_s: elapsed time, seconds.
        cpu_s: processor time of this process, seconds (what contention from other processes spares).
        robot_steps_per_s: robots x steps / wall_s.
        robot_steps_per_cpu_s: robots x steps / cpu_s.
    """

    steps: int
    wall_s: float
    cpu_s: float
    robot_steps_per_s: float
    robot_steps_per_cpu_s: float


@dataclass(frozen=True)
class Result:
    """Figures of one swarm size: the batch, the per-robot loop, and how they compare.

    Attributes:
        robots: N.
        batch: ``swarm_velocities`` once per step.
        loop: ``robot_velocity`` N times per step.
        speedup: batch over loop in robot-steps per processor second.
        identical: the first step's commands agree bit for bit.
    """

    robots: int
    batch: Timing
    loop: Timing
    speedup: float
    identical: bool


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``nsb-swarm bench controller``."""
    parser.add_argument(
        "--sizes",
        type=counting_from(1),
        nargs="+",
        default=[21, 41, 200, 1000],
        metavar="N",
        help="swarm sizes to time (default: 21 41 200 1000)",
    )
    parser.add_argument(
        "--obstacles",
        type=counting_from(0),
        default=5,
        metavar="K",
        help="obstacles in the arena (default: 5)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the random scenarios (default: 0)")
    parser.add_argument(
        "--batch-seconds",
        type=positive_float,
        default=2.0,
        metavar="S",
        help="time spent stepping the batch per size, at least 3 steps (default: 2.0)",
    )
    parser.add_argument(
        "--loop-seconds",
        type=positive_float,
        default=2.0,
        metavar="S",
        help="time spent stepping the per-robot loop per size, at least 1 step of N calls (default: 2.0)",
    )
    parser.add_argument(
        "--out",
        default="bench-controller.json",
        metavar="FILE",
        help="JSON file for the figures and the machine (default: bench-controller.json)",
    )


def run(args: argparse.Namespace) -> int:
    """The ``bench controller`` command; returns the exit code."""
    setup = single_core()
    params = ControllerParams()
    results = []
    for n in args.sizes:
        case = make_scenario(n, args.obstacles, np.random.default_rng([args.seed, n]))
        results.append(measure(case, params, args.batch_seconds, args.loop_seconds))
        print(format_row(results[-1]), flush=True)
    report = {
        "benchmark": "controller",
        "preset": "paper",
        "obstacles": args.obstacles,
        "seed": args.seed,
        "dt_s": DT,
        "machine": machine() | setup,
        "results": [asdict(r) for r in results],
        "targets": check_targets(results),
    }
    with open(args.out, "w", encoding="utf-8") as stream:
        json.dump(report, stream, indent=2)
    for name, target in report["targets"].items():
        verdict = "met" if target["met"] else "MISSED"
        print(f"{name}: {target['value']:.1f} (target {target['target']:.0f}) {verdict}")
    print(f"wrote {args.out}")
    return 0


def single_core() -> dict[str, object]:
    """Pin the timing thread to one CPU and cap BLAS threads at one; returns what was done.

    The controller makes no BLAS call, so the thread limits matter only to pools started from here on
    (numpy's own pool may already be up); the pinning is what keeps the measurement on one core.
    """
    for name in THREAD_VARIABLES:
        os.environ[name] = "1"
    pinned = None
    if hasattr(os, "sched_setaffinity"):
        pinned = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {pinned})
    return {"pinned_cpu": pinned, "thread_limits": {name: os.environ[name] for name in THREAD_VARIABLES}}


def machine() -> dict[str, object]:
    """CPU model, cores, Python, numpy and platform of this machine."""
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo, or what the platform module knows."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as stream:
            for line in stream:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def make_scenario(n: int, k: int, rng: np.random.Generator) -> Scenario:
    """N robots, K obstacles (radius 10-30 m, margin 5 m) and a goal, uniform in the arena."""
    radius = rng.uniform(10.0, 30.0, k)
    return Scenario(
        positions=rng.uniform(0.0, ARENA, (n, 2)),
        obstacles=rng.uniform(0.1 * ARENA, 0.9 * ARENA, (k, 2)),
        d_o=radius + 5.0,
        goal=rng.uniform(0.0, ARENA, 2),
    )


def batch_step(case: Scenario, params: ControllerParams) -> Callable[[np.ndarray], np.ndarray]:
    """The swarm's commands from one call of the batch entry point."""
    return lambda p: swarm_velocities(p, case.obstacles, case.d_o, case.goal, params).u


def loop_step(case: Scenario, params: ControllerParams) -> Callable[[np.ndarray], np.ndarray]:
    """The swarm's commands from one call of the per-robot entry point per robot."""

    def step(p: np.ndarray) -> np.ndarray:
        known = np.ones(len(p), dtype=bool)
        rows = [
            robot_velocity(i, p, known, case.obstacles, case.d_o, case.goal, params).u for i in range(len(p))
        ]
        return np.concatenate(rows)

    return step


def time_steps(step: Callable[[np.ndarray], np.ndarray], p: np.ndarray, seconds: float, least: int) -> Timing:
    """Euler-step the swarm until ``seconds`` have passed, and at least ``least`` steps."""
    steps, start, cpu_start = 0, time.perf_counter(), time.process_time()
    while steps < least or time.perf_counter() - start < seconds:
        p = p + DT * step(p)
        steps += 1
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    return Timing(steps, wall, cpu, len(p) * steps / wall, len(p) * steps / cpu)


def measure(case: Scenario, params: ControllerParams, batch_seconds: float, loop_seconds: float) -> Result:
    """Time both entry points on one scenario."""
    batch, loop = batch_step(case, params), loop_step(case, params)
    identical = batch(case.positions).tobytes() == loop(case.positions).tobytes()  # also warms up
    batch_timing = time_steps(batch, case.positions, batch_seconds, 3)
    loop_timing = time_steps(loop, case.positions, loop_seconds, 1)
    speedup = batch_timing.robot_steps_per_cpu_s / loop_timing.robot_steps_per_cpu_s
    return Result(len(case.positions), batch_timing, loop_timing, speedup, identical)


def format_row(r: Result) -> str:
    """One line of the table: one swarm size, rates per processor second (wall-clock in brackets)."""
    b, lo = r.batch, r.loop
    return (
        f"N={r.robots:5d}  batch {b.robot_steps_per_cpu_s:10,.0f} robot-steps/s = "
        f"{b.robot_steps_per_cpu_s / r.robots:7.1f} steps/s ({b.robot_steps_per_s / r.robots:7.1f} wall)  "
        f"loop {lo.robot_steps_per_cpu_s:8,.0f} robot-steps/s ({lo.robot_steps_per_s:8,.0f} wall)  "
        f"speedup {r.speedup:5.1f}x  bit-identical {r.identical}"
    )


def check_targets(results: list[Result]) -> dict[str, dict[str, object]]:
    """The targets that the measured sizes allow checking, with their values."""
    by_size = {r.robots: r for r in results}
    checks = {}
    if 1000 in by_size:
        checks["batch_steps_per_s_at_1000"] = by_size[1000].batch.robot_steps_per_cpu_s / 1000
    if 41 in by_size:
        checks["speedup_at_41"] = by_size[41].speedup
    return {
        name: {"value": value, "target": TARGETS[name], "met": value >= TARGETS[name]}
        for name, value in checks.items()
    }
