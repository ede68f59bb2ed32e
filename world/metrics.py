"""Metrics of a run: collisions, clearances, convergence, cohesion, the monitor; pure functions over arrays.

Conventions: positions are (S+1, N, 2) samples at t = k dt; a robot is inside an obstacle when its distance
to the centre is below the radius, inside a safety zone when below d_o; two robots collide when closer
than the contact distance. Everything returned by ``summarise`` is plain JSON (NaN and inf become null).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from nsb_swarm.world.run import Run

_CHUNK = 256
"""Steps per block when a per-step array over robot pairs would be large."""


def obstacle_distances(positions: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Distances from robots to obstacle centres, m: (..., N, 2) and (K, 2) give (..., N, K)."""
    return np.linalg.norm(positions[..., :, None, :] - centres, axis=-1)


def pair_distances(positions: np.ndarray) -> np.ndarray:
    """Distances between robots, m: (..., N, 2) gives (..., N, N) with inf on the diagonal."""
    distances = np.linalg.norm(positions[..., :, None, :] - positions[..., None, :, :], axis=-1)
    n = positions.shape[-2]
    distances[..., np.arange(n), np.arange(n)] = np.inf
    return distances


def _chunks(positions: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    for start in range(0, len(positions), _CHUNK):
        yield start, positions[start : start + _CHUNK]


def min_inter_robot_distance(positions: np.ndarray) -> np.ndarray:
    """(S+1,) the smallest distance between two robots at every step, m (inf for one robot)."""
    return np.concatenate([pair_distances(block).min(axis=(-2, -1)) for _, block in _chunks(positions)])


def first_true(mask: np.ndarray) -> np.ndarray:
    """Index of the first True along axis 0, or -1 where there is none: (S, ...) gives (...)."""
    return np.where(mask.any(axis=0), mask.argmax(axis=0), -1)


def obstacle_collisions(
    positions: np.ndarray, centres: np.ndarray, radii: np.ndarray, dt: float
) -> list[dict]:
    """Every (robot, obstacle) pair where the robot was ever inside the obstacle.

    Args:
        positions: (S+1, N, 2) positions, m.
        centres: (K, 2) obstacle centres, m.
        radii: (K,) obstacle radii, m.
        dt: step, s.

    Returns:
        One dict per pair: robot, obstacle, step and time (s) of the first sample inside, steps inside.
    """
    inside = obstacle_distances(positions, centres) < radii
    first, count = first_true(inside), inside.sum(axis=0)
    return [
        {
            "robot": int(i),
            "obstacle": int(k),
            "step": int(first[i, k]),
            "time": float(first[i, k] * dt),
            "steps_inside": int(count[i, k]),
        }
        for i, k in np.argwhere(first >= 0)
    ]


def robot_contacts(positions: np.ndarray, contact_distance: float, dt: float) -> list[dict]:
    """Every pair of robots that came closer than the contact distance, with the first step it happened.

    Returns:
        One dict per pair: robots [i, j] with i < j, step and time (s) of the first contact.
    """
    n = positions.shape[1]
    first = np.full((n, n), -1)
    for start, block in _chunks(positions):
        hit = first_true(pair_distances(block) < contact_distance)
        first = np.where((first < 0) & (hit >= 0), hit + start, first)
    return [
        {"robots": [int(i), int(j)], "step": int(first[i, j]), "time": float(first[i, j] * dt)}
        for i, j in np.argwhere(np.triu(first >= 0, k=1))
    ]


def safety_zone_entries(
    positions: np.ndarray, centres: np.ndarray, radii: np.ndarray, d_o: np.ndarray, dt: float
) -> list[dict]:
    """Every (robot, obstacle) pair where the robot entered the safety zone, and whether it was then driven
    into the obstacle.

    Returns:
        One dict per pair: robot, obstacle, entered_step, entered_time (s), max_depth below d_o (m), collided
        (inside the obstacle at or after the entry), collided_step (or None).
    """
    distances = obstacle_distances(positions, centres)
    entered = first_true(distances < d_o)
    entries = []
    for i, k in np.argwhere(entered >= 0):
        after = distances[entered[i, k] :, i, k]
        hit = first_true(after < radii[k])
        entries.append(
            {
                "robot": int(i),
                "obstacle": int(k),
                "entered_step": int(entered[i, k]),
                "entered_time": float(entered[i, k] * dt),
                "max_depth": float(d_o[k] - after.min()),
                "collided": bool(hit >= 0),
                "collided_step": int(entered[i, k] + hit) if hit >= 0 else None,
            }
        )
    return entries


def first_time_within(goal_distance: np.ndarray, radius: float, fraction: float, dt: float) -> float | None:
    """The first time at least ``fraction`` of the robots are within ``radius`` of the goal.

    Args:
        goal_distance: (S+1, N) distances to the goal, m.
        radius: goal radius, m.
        fraction: share of the robots, in (0, 1].
        dt: step, s.

    Returns:
        The time in s, or None if it never happens.
    """
    # Compare counts, not shares, so that 90 % of 21 robots means 19 robots with no rounding surprise.
    needed = math.ceil(fraction * goal_distance.shape[1] - 1e-9)
    step = first_true((goal_distance < radius).sum(axis=1) >= needed)
    return None if step < 0 else float(step * dt)


def growth_rate(times: np.ndarray, values: np.ndarray) -> float | None:
    """Least-squares slope of ln(values) against time, 1/s: the rate r of values ~ exp(r t).

    Returns:
        The rate, or None when a value is not positive or there are fewer than two samples.
    """
    if len(values) < 2 or not np.all(values > 0):
        return None
    return float(np.polyfit(times, np.log(values), 1)[0])


def step_series(run: Run) -> dict[str, np.ndarray]:
    """Per-step metrics. Position-based series have S+1 samples, monitor-based ones S.

    Returns:
        goal_distance ((S+1, N), m) and, each of shape (S+1,) or (S,): min_clearance (distance to the
        nearest obstacle surface, min over robots, m; nan without obstacles), min_inter_robot (m),
        goal_distance_mean and goal_distance_max (m), swarm_radius (max distance to the centroid, m),
        within_goal (share of robots within the goal radius), stalled_count, singular_count, V_mean, V_max,
        independence_min.
    """
    s = run.scenario
    goal_distance = np.linalg.norm(run.positions - s.goal, axis=-1)
    centroid = run.positions.mean(axis=1, keepdims=True)
    clearance = obstacle_distances(run.positions, s.obstacle_centres) - s.obstacle_radii
    return {
        "goal_distance": goal_distance,
        "min_clearance": clearance.min(axis=(1, 2))
        if clearance.size
        else np.full(len(run.positions), np.nan),
        "min_inter_robot": min_inter_robot_distance(run.positions),
        "goal_distance_mean": goal_distance.mean(axis=1),
        "goal_distance_max": goal_distance.max(axis=1),
        "swarm_radius": np.linalg.norm(run.positions - centroid, axis=-1).max(axis=1),
        "within_goal": (goal_distance < s.goal_radius).mean(axis=1),
        "stalled_count": run.stalled.sum(axis=1),
        "singular_count": run.singular.sum(axis=1),
        "V_mean": run.V.mean(axis=1),
        "V_max": run.V.max(axis=1),
        "independence_min": run.independence.min(axis=1),
    }


def summarise(run: Run, series: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Everything metrics.json holds about a run (plain JSON types, no NaN).

    Args:
        run: the run.
        series: ``step_series(run)`` if already computed.
    """
    s, dt = run.scenario, run.scenario.dt
    series = step_series(run) if series is None else series
    goal_distance = series["goal_distance"]
    final = goal_distance[-1]
    hits = obstacle_collisions(run.positions, s.obstacle_centres, s.obstacle_radii, dt)
    contacts = robot_contacts(run.positions, s.contact_distance, dt)
    entries = safety_zone_entries(run.positions, s.obstacle_centres, s.obstacle_radii, s.d_o, dt)
    entered = sorted({e["robot"] for e in entries})
    summary = {
        "scenario": s.name,
        "seed": s.seed,
        "robots": s.n_robots,
        "steps": run.steps,
        "horizon": s.horizon,
        "min_clearance": _min(series["min_clearance"]),
        "min_inter_robot_distance": _min(series["min_inter_robot"]),
        "collisions": {
            "obstacle": {"robots": len({h["robot"] for h in hits}), "events": hits},
            "robot": {"pairs": len(contacts), "events": contacts},
        },
        "safety_zone": {
            "max_penetration": max((e["max_depth"] for e in entries), default=0.0),
            "robots_entered": len(entered),
            "robots_driven_in": len({e["robot"] for e in entries if e["collided"]}),
            "entries": entries,
        },
        "goal": {
            "radius": s.goal_radius,
            "time_90": first_time_within(goal_distance, s.goal_radius, 0.9, dt),
            "time_100": first_time_within(goal_distance, s.goal_radius, 1.0, dt),
            "final_distances": final.tolist(),
            "final_distance_mean": float(final.mean()),
            "final_distance_max": float(final.max()),
            "converged": bool(np.all(final < s.goal_radius)),
            "distance_growth_rate": growth_rate(run.times, series["goal_distance_mean"]),
        },
        "swarm": {
            "final_radius": float(series["swarm_radius"][-1]),
            "max_radius": float(series["swarm_radius"].max()),
            "final_min_inter_robot_distance": float(series["min_inter_robot"][-1]),
        },
        "monitor": {
            "max_stalled": _max(series["stalled_count"]),
            "steps_with_stall": int(np.count_nonzero(series["stalled_count"])),
            "max_singular": _max(series["singular_count"]),
            "steps_with_singular": int(np.count_nonzero(series["singular_count"])),
            "V_max": _max(series["V_max"]),
            "independence_min": _min(series["independence_min"]),
        },
    }
    return json_safe(summary)


def _min(values: np.ndarray) -> float | None:
    return float(np.nanmin(values)) if np.any(np.isfinite(values)) else None


def _max(values: np.ndarray) -> float | None:
    return float(np.nanmax(values)) if np.any(np.isfinite(values)) else None


def json_safe(value: Any) -> Any:
    """A copy of nested dicts/lists with numpy scalars made Python numbers and NaN or inf made None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [json_safe(v) for v in value]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    return value


# --- network runs: how stale the applied commands' data were ---------------------------------------

AGE_PERCENTILES = (50, 90, 99)

BEHIND_TICKS = 2
"""Realtime: a swarm whose 90th-percentile command age is above this many ticks has fallen behind the
world's clock (a robot that keeps up answers state k within a tick or two)."""


def age_summary(ages: np.ndarray) -> dict[str, float] | None:
    """Mean, 50th, 90th and 99th percentiles and maximum of the finite entries of ``ages``; None when
    there are none."""
    finite = ages[np.isfinite(ages)]
    if not finite.size:
        return None
    quantiles = {f"p{q}": float(np.percentile(finite, q)) for q in AGE_PERCENTILES}
    return {"mean": float(finite.mean()), **quantiles, "max": float(finite.max())}


def staleness(run: Run) -> dict[str, dict[str, float] | None]:
    """How old the data behind the applied commands were, in ticks, over every robot-tick with a command:
    ``data_age_ticks`` (the oldest neighbour pose a command used) and ``command_age_ticks`` (ticks since
    the state a command answered; always 0 in lockstep)."""
    return {
        f"{name}_ticks": age_summary(run.extras[name]) if name in run.extras else None
        for name in ("data_age", "command_age")
    }


def fell_behind(ages: dict[str, dict[str, float] | None]) -> str | None:
    """What to tell the user of a realtime run whose robots fell behind the world's clock (``staleness``),
    or None if they kept up."""
    command = ages["command_age_ticks"]
    if command is None or command["p90"] <= BEHIND_TICKS:
        return None
    return (
        f"the robots fell behind the realtime clock: a tenth of the commands applied were "
        f"{command['p90']:.0f} or more ticks old (the oldest {command['max']:.0f}), and the run's "
        f"dynamics include that lag; run fewer robots per core or a lower --realtime-factor"
    )


KEPT_CLOCK = 0.9
"""A realtime world that played fewer than this fraction of the ticks per second asked fell behind."""


def world_behind(tick_wall_s: Sequence[float], asked_per_s: float) -> str | None:
    """What to tell the user of a realtime world that could not play ``asked_per_s`` ticks a second
    (``realtime_factor / dt``), from the wall times its ticks started (``tick_wall_s``, s; the first tick
    is a barrier and left out), or None if it kept its clock (or played too few ticks to tell)."""
    if len(tick_wall_s) < 3 or not tick_wall_s[-1] > tick_wall_s[1]:
        return None
    played = (len(tick_wall_s) - 2) / (tick_wall_s[-1] - tick_wall_s[1])
    if not played < KEPT_CLOCK * asked_per_s:
        return None
    return (
        f"the world fell behind its own clock: it played {played:.1f} ticks/s of the {asked_per_s:.1f} "
        f"asked (from its second tick on: the first waits for the swarm), so simulated time ran at "
        f"{played / asked_per_s:.2f} of the speed asked; run fewer robots per core or a lower "
        "--realtime-factor"
    )
