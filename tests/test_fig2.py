"""The four Fig. 2 cases on real runs (a few seeds), and the verdict logic of the reproduction."""

from __future__ import annotations

import copy

import pytest

from nsb_swarm.deploy.reproduce import RATE_TOLERANCE, SeedResult, run_all, seed_failure, summarise_cases
from nsb_swarm.world.scenario import load_case

SEEDS = (0, 1)


@pytest.fixture(scope="module")
def runs() -> dict[tuple[str, int], SeedResult]:
    return {(r.case, r.seed): r for r in run_all(SEEDS, jobs=2)}


def test_case_files_hold_the_papers_gains():
    scenarios = {case: load_case(case) for case in "abcd"}
    table = {case: (s.n_robots, s.params.lambda_o, s.params.lambda_g) for case, s in scenarios.items()}
    assert table == {
        "a": (21, -1.5, 0.05),
        "b": (41, -0.5, 0.05),
        "c": (21, 0.5, 0.05),
        "d": (13, -1.5, -0.05),
    }
    assert all(s.arena == (500.0, 500.0) for s in scenarios.values())
    assert scenarios["a"].steps <= 2000


@pytest.mark.parametrize("case", ["a", "b"])
@pytest.mark.parametrize("seed", SEEDS)
def test_a_and_b_avoid_every_obstacle_and_converge(runs, case, seed):
    m = runs[case, seed].metrics
    assert m["collisions"]["obstacle"]["robots"] == 0
    assert m["safety_zone"]["robots_entered"] > 0, "no robot met an obstacle: the case tests nothing"
    assert m["goal"]["converged"] and m["min_clearance"] > 0
    assert seed_failure(case, m, 0.05) is None


@pytest.mark.parametrize("seed", SEEDS)
def test_c_robots_entering_a_safety_zone_are_driven_into_the_obstacle(runs, seed):
    m = runs["c", seed].metrics
    assert m["collisions"]["obstacle"]["robots"] >= 1
    assert m["safety_zone"]["robots_driven_in"] == m["safety_zone"]["robots_entered"]
    assert not m["goal"]["converged"]
    assert seed_failure("c", m, 0.05) is None


@pytest.mark.parametrize("seed", SEEDS)
def test_d_diverges_at_rate_lambda_g(runs, seed):
    m = runs["d", seed].metrics
    assert not m["goal"]["converged"]
    assert m["goal"]["distance_growth_rate"] == pytest.approx(0.05, rel=RATE_TOLERANCE)
    assert seed_failure("d", m, 0.05) is None


def test_summary_rates_and_verdicts_on_real_runs(runs):
    summaries = {s["case"]: s for s in summarise_cases(list(runs.values()))}
    assert [summaries[c]["verdict"] for c in "abcd"] == ["reproduced"] * 4
    assert summaries["a"]["collision_rate"] == 0.0 and summaries["a"]["convergence_rate"] == 1.0
    assert summaries["c"]["collision_rate"] == 1.0 and summaries["c"]["convergence_rate"] == 0.0
    assert summaries["b"]["details"]["penetration_deeper_than_a"]
    assert summaries["d"]["details"]["growth_rate_range"][0] > 0.045
    assert summaries["c"]["seeds"] == list(SEEDS) and summaries["c"]["N"] == 21
    assert [r.positions is not None for r in runs.values()] == [seed == SEEDS[0] for _, seed in runs]


# Verdict logic on altered metrics: each criterion can fail.


def _altered(runs, case: str, change) -> dict:
    metrics = copy.deepcopy(runs[case, 0].metrics)
    change(metrics)
    return metrics


def test_a_fails_when_a_robot_enters_an_obstacle(runs):
    def hit(m):
        m["collisions"]["obstacle"]["events"] = [
            {"robot": 4, "obstacle": 2, "step": 9, "time": 0.9, "steps_inside": 1}
        ]

    assert "robot 4 in obstacle 2 at t = 0.9 s" in seed_failure("a", _altered(runs, "a", hit), 0.05)


def test_a_fails_when_a_robot_ends_outside_the_goal_radius(runs):
    def stray(m):
        m["goal"]["converged"] = False
        m["goal"]["final_distances"][3] = 50.0

    assert "robots [3] end outside" in seed_failure("a", _altered(runs, "a", stray), 0.05)


def test_c_fails_when_an_entry_escapes(runs):
    def escape(m):
        m["safety_zone"]["entries"][0]["collided"] = False

    robot = runs["c", 0].metrics["safety_zone"]["entries"][0]["robot"]
    assert f"robots [{robot}]" in seed_failure("c", _altered(runs, "c", escape), 0.05)

    def no_hit(m):
        m["collisions"]["obstacle"]["events"] = []

    assert seed_failure("c", _altered(runs, "c", no_hit), 0.05) == "no robot entered an obstacle"


@pytest.mark.parametrize("rate", [0.044, 0.056, None])
def test_d_fails_outside_the_rate_tolerance(runs, rate):
    def set_rate(m):
        m["goal"]["distance_growth_rate"] = rate

    assert "fitted growth rate" in seed_failure("d", _altered(runs, "d", set_rate), 0.05)


def test_b_needs_deeper_penetration_than_a(runs):
    def shallow(result: SeedResult) -> SeedResult:
        metrics = copy.deepcopy(result.metrics)
        metrics["safety_zone"]["max_penetration"] = 0.0
        return SeedResult(result.case, result.seed, metrics)

    results = [shallow(r) if r.case == "b" else r for r in runs.values() if r.case in "ab"]
    summaries = {s["case"]: s for s in summarise_cases(results)}
    assert summaries["b"]["verdict"] == "not reproduced"
    assert not summaries["b"]["details"]["penetration_deeper_than_a"]
    assert summaries["b"]["details"]["failures"] == []
