"""The centralised reference simulator: every robot's controller evaluated in one process, step by step.

Two engines give identical runs: "batch" evaluates the whole swarm at once (swarm_velocities), "per-robot"
calls robot_velocity once per robot with exactly the inputs a robot process receives (the oracle for
the distributed runtime).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields, replace

import numpy as np

from nsb_swarm.agent.controller import ControlOutput, robot_velocity, swarm_velocities
from nsb_swarm.world.run import MONITOR_FIELDS, Run, RunBuilder
from nsb_swarm.world.scenario import Scenario

ENGINES = ("batch", "per-robot")


def usable_engine(scenario: Scenario) -> str:
    """The faster engine that can run ``scenario``: the batch engine needs every obstacle within a
    safety distance to be sensed (a sensing range of at least the safety margin); the per-robot engine
    gives the same run without that condition, more slowly."""
    return "batch" if scenario.sensing_range >= scenario.safety_margin else "per-robot"


Progress = Callable[[int, int], None]
"""Called as progress(steps_done, steps_total) after every step."""


def per_robot_output(scenario: Scenario, positions: np.ndarray) -> ControlOutput:
    """Every robot's command computed the way a robot process computes it, stacked into one output.

    Args:
        scenario: the scenario (obstacles, goal, parameters).
        positions: (N, 2) true positions, m; every robot knows every other robot.
    """
    known = np.ones(len(positions), dtype=bool)
    sensed = scenario.sensed(positions)
    outputs = [
        robot_velocity(
            i,
            positions,
            known,
            scenario.obstacle_centres[sensed[i]],
            scenario.d_o[sensed[i]],
            scenario.goal,
            scenario.params,
        )
        for i in range(len(positions))
    ]
    return ControlOutput(
        **{f.name: np.concatenate([getattr(o, f.name) for o in outputs]) for f in fields(ControlOutput)}
    )


def batch_output(scenario: Scenario, positions: np.ndarray) -> ControlOutput:
    """The whole swarm's commands in one controller call.

    A robot's command depends only on obstacles inside their safety distance, so handing every robot all
    obstacles equals handing it the sensed ones whenever the sensing range reaches past the safety
    margin; only the monitor's sigma_o differs, for robots that sense no obstacle at all (nan).
    """
    out = swarm_velocities(positions, scenario.obstacle_centres, scenario.d_o, scenario.goal, scenario.params)
    blind = ~scenario.sensed(positions).any(axis=1)
    return replace(out, sigma_o=np.where(blind, np.nan, out.sigma_o))


def simulate(scenario: Scenario, progress: Progress | None = None, engine: str = "batch") -> Run:
    """Run a scenario from its initial positions over its horizon.

    Args:
        scenario: what to run.
        progress: optional callback, see ``Progress``.
        engine: "batch" or "per-robot".

    Returns:
        The recorded run.

    Raises:
        ValueError: an unknown engine, or "batch" with a sensing range shorter than the safety margin
            (a robot would act on an obstacle it cannot sense: use "per-robot").
    """
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; engines are {', '.join(ENGINES)}")
    if engine == "batch" and usable_engine(scenario) != "batch":
        raise ValueError(
            f"the batch engine needs robots.sensing_range ({scenario.sensing_range:g} m) of at least "
            f"obstacles.safety_margin ({scenario.safety_margin:g} m): use the per-robot engine"
        )
    control = batch_output if engine == "batch" else per_robot_output
    builder = RunBuilder(scenario)
    for step in range(scenario.steps):
        out = control(scenario, builder.positions)
        builder.add_step(out.u, out.active, {name: getattr(out, name) for name in MONITOR_FIELDS})
        if progress is not None:
            progress(step + 1, scenario.steps)
    return builder.build()
