"""Runtime monitor of the NSB controller: the quantities the cascade stability result is about.

The paper's theorem does not hold as stated (see the notes on the model); what holds is that the
obstacle and goal errors converge while the independence condition J_g N_o J_g^T = sin^2(theta) > 0
holds. So each robot reports the Lyapunov function V of those two errors, the independence margin, and
whether it is singular (goal straight behind the obstacle) or stalled.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from nsb_swarm.agent import linalg
from nsb_swarm.agent.linalg import Vec2
from nsb_swarm.agent.params import ControllerParams
from nsb_swarm.agent.tasks import Scene, TaskResult, goal_direction, obstacle_rows


class Readings(NamedTuple):
    """Monitor values per robot, each of shape (R,); see ``ControlOutput`` for their meaning."""

    sigma_o: np.ndarray
    sigma_g: np.ndarray
    V: np.ndarray
    independence: np.ndarray
    singular: np.ndarray
    stalled: np.ndarray


def read(scene: Scene, params: ControllerParams, results: dict[str, TaskResult], u: Vec2) -> Readings:
    """Monitor values for R robots from their scene, the evaluated tasks and the command.

    Args:
        scene: what the robots perceive.
        params: the controller parameters (stack, tolerances).
        results: the evaluated tasks of the stack, by name.
        u: the commanded velocity, m/s.

    Returns:
        The readings.
    """
    obstacle = results.get("obstacle")
    goal = results.get("goal")
    none = np.zeros(scene.robots, dtype=bool)
    obstacle_active = none if obstacle is None else obstacle.active
    goal_active = none if goal is None else goal.active
    independence = _independence(scene, params, obstacle, goal_active)
    singular = obstacle_active & goal_active & (independence < params.singular_tolerance)
    sigma_g = scene.sigma_g
    # Stalled: the goal task asks for at least stall_speed (|lambda_g| sigma_g), the robot moves slower.
    # A robot at the goal, asked for less, is not stalled there.
    pulled = abs(params.lambda_g) * sigma_g >= params.stall_speed
    stalled = goal_active & pulled & (np.sqrt(u.x * u.x + u.y * u.y) < params.stall_speed)
    V = 0.5 * (_obstacle_error_sq(scene, params, obstacle_active) + sigma_g * sigma_g)
    return Readings(_nearest_error(scene), sigma_g, V, independence, singular, stalled)


def _nearest_error(scene: Scene) -> np.ndarray:
    """sigma_o - d_o of the obstacle with the smallest such error, nan without obstacles."""
    error = scene.targets.error
    if error.shape[-1] == 0:
        return np.full(scene.robots, np.nan)
    return error.min(axis=-1)


def _obstacle_error_sq(scene: Scene, params: ControllerParams, active: np.ndarray) -> np.ndarray:
    """sigma~_o^2 summed over the obstacle task's rows, 0 where the task is inactive or absent."""
    if not active.any():  # the sum below is then +0.0 everywhere
        return linalg.zeros(scene.robots)
    rows = obstacle_rows(scene, params.obstacle_mode) & active[..., None]
    error = scene.targets.error
    return linalg.ordered_sum(np.where(rows, error * error, 0.0))


def _independence(
    scene: Scene, params: ControllerParams, obstacle: TaskResult | None, goal_active: np.ndarray
) -> np.ndarray:
    """J_g N_o J_g^T where obstacle and goal are both active, else 1.0.

    N_o is the exact rank-revealing projector whatever the pseudo-inverse mode: the condition is about
    the Jacobians (the rank of [J_o; J_g]), not about how the controller inverts them.
    """
    if obstacle is None or not obstacle.active.any():
        return np.ones(scene.robots)
    j_g = goal_direction(scene, params.goal_epsilon)
    free = linalg.null_apply(linalg.svd_projector(obstacle.gram, params.pinv_tolerance), j_g)
    margin = j_g.x * free.x + j_g.y * free.y
    return np.where(obstacle.active & goal_active, margin, 1.0)
