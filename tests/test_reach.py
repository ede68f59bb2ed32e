"""interaction_reach: listing to each robot only the robots within reach gives the all-to-all commands."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from nsb_swarm.agent.controller import ControlOutput, swarm_velocities
from nsb_swarm.agent.mu import mu_support
from nsb_swarm.world.scenario import Scenario, interaction_reach, load_case

COMPACT = {
    "controller.mu.centres": [-20.0, -10.0, -5.0, 0.0, 40.0, 80.0],
    "controller.mu.outputs": [-4.0, -1.5, -0.5, 0.0, 0.4, 0.0],
}
"""Case a's rule base cut off at sigma* + 80 m = 100 m."""

SWARM_LAST = [
    ("obstacle", "goal", "swarm"),
    ("obstacle", "collision", "goal", "swarm"),
    ("collision", "swarm"),
    ("goal", "obstacle", "swarm"),
]
WHOLE_SWARM = [
    ("obstacle", "swarm", "goal"),
    ("swarm", "collision", "goal", "obstacle"),
    ("obstacle", "goal", "swarm", "collision"),
    ("barycentre", "swarm"),
    ("obstacle", "goal", "swarm", "barycentre"),
]

FIELDS = [field.name for field in dataclasses.fields(ControlOutput)]


def _scenario(stack: tuple[str, ...], compact: bool = True, d_c: float = 5.0) -> Scenario:
    scenario = load_case("a", overrides=COMPACT if compact else {})
    return dataclasses.replace(scenario, params=dataclasses.replace(scenario.params, stack=stack, d_c=d_c))


def _spread_swarms(count: int = 6) -> list[np.ndarray]:
    """Case a's start, spread out so that most pairs are beyond 100 m, and random swarms of 21 robots
    in 400-1000 m squares (some pairs closer than d_c), every one with robots alone in their reach."""
    rng = np.random.default_rng(20261213)
    start = load_case("a").initial_positions
    swarms = [start * 4.0]
    swarms += [rng.uniform(-side / 2, side / 2, (21, 2)) for side in np.linspace(400.0, 1000.0, count)]
    return swarms


def _outputs(scenario: Scenario, positions: np.ndarray, neighbours: np.ndarray | None) -> ControlOutput:
    d_o = scenario.obstacle_radii + scenario.safety_margin
    return swarm_velocities(
        positions, scenario.obstacle_centres, d_o, scenario.goal, scenario.params, neighbours=neighbours
    )


def _within(positions: np.ndarray, reach: float) -> np.ndarray:
    return np.linalg.norm(positions[:, None] - positions[None], axis=-1) < reach


@pytest.mark.parametrize("stack", SWARM_LAST, ids="-".join)
def test_with_the_swarm_task_last_the_neighbourhood_gives_the_all_to_all_commands_bit_for_bit(stack):
    """Every output equal bit for bit, but the swarm task's activity of a robot with nobody within
    reach: it hears no robot (inactive), where all-to-all it hears them all, each contributing 0."""
    scenario = _scenario(stack)
    reach = interaction_reach(scenario)
    assert reach == mu_support(scenario.params.mu) + 1.0
    swarm = stack.index("swarm")
    alone_seen = 0
    for positions in _spread_swarms():
        near = _within(positions, reach)
        full, part = _outputs(scenario, positions, None), _outputs(scenario, positions, near)
        for name in FIELDS:
            if name != "active":
                assert np.array_equal(getattr(full, name), getattr(part, name), equal_nan=True), name
        alone = near.sum(axis=1) == 1  # only itself
        alone_seen += int(alone.sum())
        assert full.active[:, swarm].all() and np.array_equal(part.active[:, swarm], ~alone)
        others = [k for k in range(len(stack)) if k != swarm]
        assert np.array_equal(full.active[:, others], part.active[:, others])
    assert alone_seen > 20  # the case of interest did occur


@pytest.mark.parametrize("stack", WHOLE_SWARM, ids="-".join)
def test_a_stack_that_needs_the_whole_swarm_has_no_neighbourhood(stack):
    assert interaction_reach(_scenario(stack)) == math.inf


def test_a_task_below_the_swarm_task_would_feel_robots_beyond_mus_support():
    """Why such a stack needs the whole swarm: the swarm task's Jacobian has a row towards every heard
    robot, mu = 0 or not, and the tasks below it get only what those rows leave."""
    scenario = _scenario(("obstacle", "swarm", "goal"))
    positions = _spread_swarms()[0]
    within_support = _within(positions, mu_support(scenario.params.mu) + 1.0)
    full, part = _outputs(scenario, positions, None), _outputs(scenario, positions, within_support)
    assert not np.array_equal(full.u, part.u)


def test_the_collision_task_widens_the_reach_to_its_distance():
    scenario = _scenario(("obstacle", "collision", "goal", "swarm"), d_c=150.0)
    assert interaction_reach(scenario) == 151.0
    for positions in _spread_swarms():
        near = _within(positions, 151.0)
        full, part = _outputs(scenario, positions, None), _outputs(scenario, positions, near)
        assert np.array_equal(full.u, part.u)


def test_a_mu_reaching_across_the_arena_lists_everyone():
    assert interaction_reach(_scenario(("obstacle", "goal", "swarm"), compact=False)) == math.inf


def test_the_tasks_that_read_the_neighbours_are_those_interaction_reach_accounts_for():
    """interaction_reach names the tasks whose command depends on other robots (the swarm task's mu
    support, the collision task's d_c, the barycentre task's whole swarm). A new task that reads them
    must be added there, or neighbourhoods would cut what it sees: this finds such a task by evaluating
    every task alone with a neighbour near (inside d_c) and far (inside mu's support), heard and not."""
    from nsb_swarm.agent.controller import robot_velocity
    from nsb_swarm.agent.params import TASK_NAMES, ControllerParams

    goal, obstacles, d_o = np.array([400.0, 400.0]), np.array([[60.0, 0.0]]), np.array([70.0])
    reading = set()
    for task in TASK_NAMES:
        params = ControllerParams(stack=(task,))
        for distance in (3.0, 50.0):
            positions = np.array([[0.0, 0.0], [distance, 1.0]])
            heard, alone = (
                robot_velocity(0, positions, np.array(known), obstacles, d_o, goal, params).u
                for known in ([True, True], [True, False])
            )
            if not np.array_equal(heard, alone):
                reading.add(task)
    assert reading == {"swarm", "collision", "barycentre"}
