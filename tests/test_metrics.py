"""Metrics on hand-made trajectories, the Euler step and the run builder."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from nsb_swarm.agent.params import ControllerParams
from nsb_swarm.world.metrics import (
    first_time_within,
    growth_rate,
    json_safe,
    min_inter_robot_distance,
    obstacle_collisions,
    robot_contacts,
    safety_zone_entries,
    step_series,
    summarise,
)
from nsb_swarm.world.run import MONITOR_FIELDS, Run, RunBuilder, euler_step
from nsb_swarm.world.scenario import Scenario


def _scenario(initial: np.ndarray, dt: float = 1.0, steps: int = 1) -> Scenario:
    """One obstacle of radius 10 at (50, 50) with d_o = 15, goal at (90, 90) with radius 2."""
    return Scenario(
        name="hand-made",
        seed=0,
        dt=dt,
        horizon=steps * dt,
        arena=(100.0, 100.0),
        initial_positions=initial,
        obstacle_centres=np.array([[50.0, 50.0]]),
        obstacle_radii=np.array([10.0]),
        safety_margin=5.0,
        goal=np.array([90.0, 90.0]),
        goal_radius=2.0,
        contact_distance=1.0,
        sensing_range=math.inf,
        params=ControllerParams(),
    )


def _run(positions: np.ndarray, dt: float = 1.0) -> Run:
    steps, n = len(positions) - 1, positions.shape[1]
    zeros = np.zeros((steps, n))
    return Run(
        scenario=_scenario(positions[0], dt, steps),
        positions=positions,
        velocities=np.diff(positions, axis=0) / dt,
        active=np.zeros((steps, n, 3), dtype=bool),
        V=zeros,
        independence=zeros + 1.0,
        singular=zeros.astype(bool),
        stalled=zeros.astype(bool),
        saturated=zeros.astype(bool),
        sigma_o=zeros,
    )


def _line(start, end, steps: int) -> np.ndarray:
    """(steps+1, 2) samples from start to end."""
    return np.linspace(start, end, steps + 1)


def test_euler_step_is_p_plus_dt_u():
    p = np.array([[1.0, 2.0], [-3.0, 0.5]])
    u = np.array([[0.1, -0.2], [4.0, 0.0]])
    assert np.array_equal(euler_step(p, u, 0.05), p + 0.05 * u)


def test_run_builder_integrates_and_records():
    s = _scenario(np.array([[0.0, 0.0], [10.0, 0.0]]), dt=0.5, steps=2)
    builder = RunBuilder(s)
    u = np.array([[1.0, 0.0], [0.0, 2.0]])
    monitor = {name: np.zeros(2) for name in MONITOR_FIELDS}
    for _ in range(2):
        builder.add_step(u, np.ones((2, 3), dtype=bool), monitor, extras={"misses": np.array([0, 1])})
    run = builder.build()
    assert run.positions.tolist() == [[[0, 0], [10, 0]], [[0.5, 0], [10, 1]], [[1, 0], [10, 2]]]
    assert run.steps == 2 and run.times.tolist() == [0.0, 0.5, 1.0]
    assert run.extras["misses"].shape == (2, 2) and run.singular.dtype == bool
    assert set(run.monitor()) == set(MONITOR_FIELDS)


def test_empty_run_has_shaped_arrays():
    run = RunBuilder(_scenario(np.zeros((3, 2)))).build()
    assert run.positions.shape == (1, 3, 2) and run.velocities.shape == (0, 3, 2) and run.V.shape == (0, 3)


def test_obstacle_collisions_report_robot_obstacle_and_first_time():
    through = _line([20.0, 50.0], [80.0, 50.0], 6)  # x = 20, 30, ..., 80: inside (d < 10) only at x = 50
    clear = _line([20.0, 80.0], [80.0, 80.0], 6)
    positions = np.stack([clear, through], axis=1)
    events = obstacle_collisions(positions, np.array([[50.0, 50.0]]), np.array([10.0]), dt=0.5)
    assert events == [{"robot": 1, "obstacle": 0, "step": 3, "time": 1.5, "steps_inside": 1}]


def test_robot_contacts_first_contact_per_pair():
    a = _line([0.0, 0.0], [0.0, 0.0], 4)
    b = _line([4.0, 0.0], [0.0, 0.0], 4)  # distance 4, 3, 2, 1, 0: below 1 m from step 4
    c = _line([50.0, 50.0], [50.0, 50.0], 4)
    events = robot_contacts(np.stack([a, b, c], axis=1), contact_distance=1.0, dt=0.1)
    assert events == [{"robots": [0, 1], "step": 4, "time": 0.4}]
    assert min_inter_robot_distance(np.stack([a, b, c], axis=1)).tolist() == [4.0, 3.0, 2.0, 1.0, 0.0]


def test_safety_zone_entries_tell_avoided_from_driven_in():
    grazes = np.array([[50.0, 70.0], [50.0, 63.0], [50.0, 61.0], [50.0, 70.0]])  # depth 15 - 11 = 4
    driven = np.array([[50.0, 70.0], [50.0, 62.0], [50.0, 55.0], [50.0, 58.0]])  # inside at step 2
    entries = safety_zone_entries(
        np.stack([grazes, driven], axis=1),
        np.array([[50.0, 50.0]]),
        np.array([10.0]),
        np.array([15.0]),
        dt=1.0,
    )
    assert entries == [
        {
            "robot": 0,
            "obstacle": 0,
            "entered_step": 1,
            "entered_time": 1.0,
            "max_depth": 4.0,
            "collided": False,
            "collided_step": None,
        },
        {
            "robot": 1,
            "obstacle": 0,
            "entered_step": 1,
            "entered_time": 1.0,
            "max_depth": 10.0,
            "collided": True,
            "collided_step": 2,
        },
    ]


def test_goal_times_for_90_and_100_percent():
    # Robot i of 10 is at the goal from step i on: 9 of 10 (90 %) from step 8, all from step 9.
    steps = np.arange(12)[:, None]
    distances = np.where(steps >= np.arange(10)[None], 0.0, 50.0)
    assert first_time_within(distances, 2.0, 0.9, dt=0.5) == 4.0
    assert first_time_within(distances, 2.0, 1.0, dt=0.5) == 4.5
    assert first_time_within(distances[:9], 2.0, 1.0, dt=0.5) is None


def test_90_percent_of_21_robots_needs_19():
    distances = np.zeros((1, 21))
    distances[0, :3] = 99.0  # 18 of 21 = 85.7 %
    assert first_time_within(distances, 1.0, 0.9, 1.0) is None
    distances[0, 2] = 0.0  # 19 of 21 = 90.5 %
    assert first_time_within(distances, 1.0, 0.9, 1.0) == 0.0


def test_series_clearance_swarm_radius_and_goal_distance():
    square = np.array([[[10.0, 10.0], [14.0, 10.0], [14.0, 14.0], [10.0, 14.0]]])
    positions = np.concatenate([square, square + [20.0, 20.0]])
    series = step_series(_run(positions))
    assert series["swarm_radius"] == pytest.approx([math.sqrt(8.0)] * 2)
    assert series["min_clearance"] == pytest.approx([math.hypot(36, 36) - 10, math.hypot(16, 16) - 10])
    assert series["min_inter_robot"].tolist() == [4.0, 4.0]
    assert series["goal_distance_max"][0] == pytest.approx(math.hypot(80, 80))
    assert series["within_goal"].tolist() == [0.0, 0.0]


def test_growth_rate_recovers_an_exponential():
    t = np.linspace(0.0, 40.0, 401)
    assert growth_rate(t, 3.0 * np.exp(0.05 * t)) == pytest.approx(0.05, rel=1e-12)
    assert growth_rate(t, np.zeros_like(t)) is None


def test_json_safe_replaces_nan_and_numpy_types():
    out = json_safe({"a": np.float64("nan"), "b": [np.int64(3), np.bool_(True), np.inf], "c": np.arange(2)})
    assert out == {"a": None, "b": [3, True, None], "c": [0, 1]}
    assert type(out["b"][0]) is int


def test_summary_of_a_converging_run_is_plain_json():
    robot = np.concatenate([_line([60.0, 80.0], [89.0, 90.0], 5), np.tile([[89.5, 90.0]], (3, 1))])
    summary = summarise(_run(robot[:, None, :], dt=0.5))
    text = json.dumps(summary, allow_nan=False)
    assert json.loads(text) == summary
    assert summary["goal"]["converged"] and summary["goal"]["time_100"] == 2.5
    assert summary["collisions"]["obstacle"]["robots"] == 0 and summary["safety_zone"]["robots_entered"] == 0
    assert summary["min_inter_robot_distance"] is None  # a single robot has no neighbour


def test_summary_counts_collisions_and_driven_in_robots():
    through = _line([20.0, 50.0], [80.0, 50.0], 6)
    summary = summarise(_run(np.stack([through, through + [0.0, 0.5]], axis=1)))
    assert summary["collisions"]["obstacle"]["robots"] == 2
    assert summary["collisions"]["robot"]["pairs"] == 1
    assert summary["safety_zone"]["robots_driven_in"] == 2
    assert summary["safety_zone"]["max_penetration"] == pytest.approx(15.0)
    assert summary["min_clearance"] == pytest.approx(-10.0)
    assert not summary["goal"]["converged"]
