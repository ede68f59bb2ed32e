"""A run directory: metrics.json, trajectory.npz, scenario.json and trajectories.png.

metrics.json is ``metrics.summarise`` plus ``series``, the per-step series of ``metrics.step_series`` as
lists (null where a value is undefined). trajectory.npz holds ``positions`` (S+1, N, 2), ``velocities``
(S, N, 2), ``active`` (S, N, T) with the task names in ``tasks``, the monitor arrays (S, N) by name,
``times`` (S+1,), every robot's distance to the goal ``goal_distance`` (S+1, N), the geometry
(``obstacle_centres``, ``obstacle_radii``, ``d_o``, ``goal``, ``goal_radius``, ``arena``), extras as
``extra_<name>``, and the scenario as JSON text in ``scenario`` so that ``read_run`` rebuilds the Run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from nsb_swarm.world.metrics import json_safe, step_series, summarise
from nsb_swarm.world.run import MONITOR_FIELDS, Run
from nsb_swarm.world.scenario import Scenario

_EXTRA = "extra_"


RUN_FILES = ("metrics.json", "trajectory.npz", "scenario.json", "trajectories.png")
"""The files ``write_run`` writes."""


def file_in_the_way(out: str | Path) -> str | None:
    """Why the directory ``out`` (an ``--out``) cannot be written because a file stands there, or None."""
    if Path(out).exists() and not Path(out).is_dir():
        return f"--out {out} is a file, not a directory"
    return None


def write_run(run: Run, out_dir: str | Path, plot: bool = True) -> dict[str, Any]:
    """Write a run directory (created if needed).

    Args:
        run: the run.
        out_dir: the directory.
        plot: also draw trajectories.png.

    Returns:
        The metrics written to metrics.json.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    series = step_series(run)
    metrics = summarise(run, series)
    # The (S+1, N) distances to the goal go to trajectory.npz only: as JSON they would dwarf the rest.
    scalar = {name: values.tolist() for name, values in series.items() if name != "goal_distance"}
    metrics["series"] = json_safe(scalar)
    (out / "metrics.json").write_text(json.dumps(metrics, allow_nan=False) + "\n")
    scenario_json = json.dumps(run.scenario.to_dict(), allow_nan=False)
    (out / "scenario.json").write_text(scenario_json + "\n")
    np.savez_compressed(
        out / "trajectory.npz",
        **_arrays(run),
        goal_distance=series["goal_distance"],
        scenario=np.array(scenario_json),
    )
    if plot:
        # matplotlib is imported only here: processes that never plot do not pay for it.
        from nsb_swarm.world.plots import save_trajectories

        save_trajectories(run.scenario, run.positions, out / "trajectories.png")
    return metrics


def _arrays(run: Run) -> dict[str, np.ndarray]:
    s = run.scenario
    return {
        "positions": run.positions,
        "velocities": run.velocities,
        "active": run.active,
        "tasks": np.array(s.params.stack),
        "times": run.times,
        **run.monitor(),
        "obstacle_centres": s.obstacle_centres,
        "obstacle_radii": s.obstacle_radii,
        "d_o": s.d_o,
        "goal": s.goal,
        "goal_radius": np.array(s.goal_radius),
        "arena": np.array(s.arena),
        **{_EXTRA + name: value for name, value in run.extras.items()},
    }


def read_run(out_dir: str | Path) -> Run:
    """Rebuild the Run stored in a run directory by ``write_run``."""
    with np.load(Path(out_dir) / "trajectory.npz") as data:
        return Run(
            scenario=Scenario.from_dict(json.loads(str(data["scenario"]))),
            positions=data["positions"],
            velocities=data["velocities"],
            active=data["active"],
            **{name: data[name] for name in MONITOR_FIELDS},
            extras={key[len(_EXTRA) :]: data[key] for key in data.files if key.startswith(_EXTRA)},
        )


def read_metrics(out_dir: str | Path) -> dict[str, Any]:
    """The metrics.json of a run directory."""
    return json.loads((Path(out_dir) / "metrics.json").read_text())
