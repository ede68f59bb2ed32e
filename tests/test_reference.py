"""The reference simulator: both engines bit for bit, Euler integration of the controller, run directories."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nsb_swarm.agent.controller import swarm_velocities
from nsb_swarm.world.reference import simulate, usable_engine
from nsb_swarm.world.run import MONITOR_FIELDS, RunBuilder, euler_step
from nsb_swarm.world.rundir import read_metrics, read_run, write_run
from nsb_swarm.world.scenario import load_case, parse_scenario

# Robots just outside two safety zones, one of them (robot 0) straight in front of the goal's obstacle,
# so that obstacle, goal and swarm tasks, the singular case and the nearest-obstacle choice all occur.
CROWDED = """
[run]
dt = 0.1
horizon = 6.0
[arena]
size = [200.0, 200.0]
[robots]
positions = [[76.0, 76.0], [80.0, 70.0], [70.0, 82.0], [45.0, 118.0], [118.0, 60.0], [66.0, 79.0]]
[obstacles]
centres = [[100.0, 100.0], [60.0, 140.0], [140.0, 70.0]]
radii = [20.0, 15.0, 10.0]
safety_margin = 10.0
[goal]
position = [160.0, 160.0]
radius = 5.0
"""

VARIANTS = {
    "paper": {},
    "paper-gains-c": {"controller.lambda_o": 0.5},
    "safe-all-vmax-dls-sensing": {
        "controller.preset": "safe",
        "controller.obstacle_mode": "all",
        "controller.v_max": 4.0,
        "controller.pinv": "dls",
        "controller.d_c": 12.0,
        "robots.sensing_range": 15.0,
    },
    "gazi-passino": {"controller.mu.kind": "gazi-passino", "robots.sensing_range": 10.0},
}


def _crowded(**overrides):
    return parse_scenario(CROWDED, "crowded.toml", overrides=overrides)


def _assert_runs_equal(a, b):
    for name in ("positions", "velocities", "active", *MONITOR_FIELDS):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name


@pytest.mark.parametrize("variant", VARIANTS)
def test_batch_and_per_robot_engines_agree_bit_for_bit(variant):
    scenario = _crowded(**VARIANTS[variant])
    batch = simulate(scenario)
    assert batch.active.any(axis=(0, 1)).all(), "every task of the stack should act at some point"
    _assert_runs_equal(batch, simulate(scenario, engine="per-robot"))


def test_engines_agree_on_a_fig2_case():
    scenario = load_case("c", seed=3, overrides={"run.horizon": 3.0})
    _assert_runs_equal(simulate(scenario), simulate(scenario, engine="per-robot"))


def test_limited_sensing_hides_far_obstacles_from_the_monitor():
    far = simulate(_crowded(**{"robots.sensing_range": 10.0}))
    near = simulate(_crowded())
    assert np.isnan(far.sigma_o[0]).any() and not np.isnan(near.sigma_o).any()
    assert np.array_equal(far.positions, near.positions)


def test_the_run_integrates_the_controller_with_euler_steps():
    scenario = _crowded()
    run = simulate(scenario)
    s = scenario
    first = swarm_velocities(s.initial_positions, s.obstacle_centres, s.d_o, s.goal, s.params)
    assert np.array_equal(run.velocities[0], first.u)
    assert np.array_equal(run.positions[0], s.initial_positions)
    for k in range(run.steps):
        assert np.array_equal(run.positions[k + 1], euler_step(run.positions[k], run.velocities[k], s.dt))
    assert run.positions.shape == (61, 6, 2) and run.active.shape == (60, 6, 3)


def test_same_seed_same_run():
    scenario = load_case("a", seed=7, overrides={"run.horizon": 5.0})
    _assert_runs_equal(simulate(scenario), simulate(load_case("a", seed=7, overrides={"run.horizon": 5.0})))


def test_progress_reports_every_step():
    calls = []
    simulate(_crowded(**{"run.horizon": 1.0}), progress=lambda done, total: calls.append((done, total)))
    assert calls == [(k, 10) for k in range(1, 11)]


def test_engine_errors():
    with pytest.raises(ValueError, match="unknown engine"):
        simulate(_crowded(), engine="gpu")
    short_sight = _crowded(**{"robots.sensing_range": 5.0})
    with pytest.raises(ValueError, match=r"robots.sensing_range \(5 m\) of at least obstacles.safety_margin"):
        simulate(short_sight)
    assert usable_engine(short_sight) == "per-robot" and usable_engine(_crowded()) == "batch"


def test_run_directory_round_trip(tmp_path):
    scenario = _crowded()
    builder = RunBuilder(scenario)
    run = simulate(scenario)
    for k in range(run.steps):
        builder.add_step(
            run.velocities[k],
            run.active[k],
            {n: getattr(run, n)[k] for n in MONITOR_FIELDS},
            extras={"deadline_misses": np.full(6, k % 2)},
        )
    with_extras = builder.build()
    metrics = write_run(with_extras, tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {
        "metrics.json",
        "scenario.json",
        "trajectory.npz",
        "trajectories.png",
    }
    assert (tmp_path / "trajectories.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert read_metrics(tmp_path) == metrics == json.loads(json.dumps(metrics, allow_nan=False))
    back = read_run(tmp_path)
    _assert_runs_equal(back, run)
    assert back.scenario == scenario
    assert np.array_equal(back.extras["deadline_misses"], with_extras.extras["deadline_misses"])
    with np.load(tmp_path / "trajectory.npz") as data:
        assert data["tasks"].tolist() == ["obstacle", "goal", "swarm"]
        assert np.array_equal(data["d_o"], scenario.d_o) and data["positions"].shape == (61, 6, 2)
