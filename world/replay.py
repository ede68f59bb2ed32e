"""Runs and recordings: a whole Run written to run.mcap, and the Run read back from a recording.

A recording's tick k holds the positions p_k before the step, the command u_k applied during it, the
active tasks and the monitor of step k, as the world node and the reference simulator produce them. The
last position p_S is not a tick of its own: it is one Euler step on from the last tick, computed exactly
as the run computed it, so a Run read back from a complete recording equals the one recorded.
"""

from __future__ import annotations

from os import PathLike

import numpy as np

from nsb_swarm.world.recording import Recording, RunRecorder
from nsb_swarm.world.run import MONITOR_FIELDS, Run, RunBuilder, euler_step
from nsb_swarm.world.scenario import Scenario


def record_run(run: Run, path: str | PathLike[str]) -> None:
    """Write a finished run to an MCAP recording, one tick per step (see world.recording).

    The extras of the run are recorded with every tick; an extra named ``live`` is also the tick's live
    mask (all robots are live without it).

    Args:
        run: the run.
        path: the MCAP file; an existing file is replaced.
    """
    scenario = run.scenario
    live = run.extras.get("live")
    monitor = run.monitor()
    with RunRecorder(path, scenario.to_dict(), scenario.params.stack) as recorder:
        for k in range(run.steps):
            recorder.write_tick(
                k,
                k * scenario.dt,
                run.positions[k],
                run.velocities[k],
                run.active[k],
                {name: values[k] for name, values in monitor.items()},
                live=None if live is None else live[k],
                extras={name: values[k] for name, values in run.extras.items()},
            )


def run_from_recording(rec: Recording) -> Run:
    """The Run a recording holds: every recorded tick, and the position one step after the last.

    A recording cut short (``rec.complete`` False) gives the run up to its last whole tick.

    Raises:
        ValueError: the recording's ticks are not 0, 1, 2, ..., its task names are not the scenario's
            stack, or a monitor field is missing.
        ScenarioError: the recorded scenario cannot be rebuilt.
    """
    scenario = Scenario.from_dict(rec.scenario)
    _check(rec, scenario)
    if len(rec.ticks) == 0:
        return RunBuilder(scenario).build()
    final = euler_step(rec.positions[-1], rec.velocities[-1], scenario.dt)
    return Run(
        scenario=scenario,
        positions=np.concatenate([rec.positions, final[None]]),
        velocities=rec.velocities,
        active=rec.active,
        **{name: rec.monitor[name] for name in MONITOR_FIELDS},
        extras=dict(rec.extras),
    )


def _check(rec: Recording, scenario: Scenario) -> None:
    if not np.array_equal(rec.ticks, np.arange(len(rec.ticks))):
        gap = int(np.flatnonzero(rec.ticks != np.arange(len(rec.ticks)))[0])
        raise ValueError(
            f"the recording's ticks are not consecutive from 0: tick {gap} expected, {rec.ticks[gap]} found"
        )
    if rec.task_names != tuple(scenario.params.stack):
        raise ValueError(
            f"the recording's tasks {list(rec.task_names)} are not the scenario's stack "
            f"{list(scenario.params.stack)}"
        )
    missing = [name for name in MONITOR_FIELDS if name not in rec.monitor]
    if len(rec.ticks) and missing:
        raise ValueError(f"the recording lacks the monitor field(s) {', '.join(missing)}")
