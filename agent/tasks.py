"""The task library of the NSB stack, each task evaluated for R robots at once.

A task turns what a robot perceives (``Scene``) into its Jacobian, through the Gram matrix J^T J of its
rows, and its own task velocity u_k. A task that is inactive for a robot contributes zero rows: its Gram
matrix and velocity are exactly 0 there. Every sum over neighbours or obstacles goes through
``ordered_sum``, and every masked entry is set with np.where, so a robot computed alone and the same
robot in a batch get identical bits.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from nsb_swarm.agent import linalg
from nsb_swarm.agent.linalg import Sym2, Vec2
from nsb_swarm.agent.mu import mu_value
from nsb_swarm.agent.params import ControllerParams


class TaskResult(NamedTuple):
    """One task evaluated for R robots.

    Attributes:
        gram: J_k^T J_k per robot (components of shape (R,)), or None when it was not asked for.
        velocity: the task velocity u_k per robot, m/s (components of shape (R,)).
        active: (R,) bool, whether the task has any row for the robot.
    """

    gram: Sym2 | None
    velocity: Vec2
    active: np.ndarray


class Pairs(NamedTuple):
    """Geometry of every robot towards every other, shape (R, M).

    Attributes:
        dx: x component of p_j - p_i, metres.
        dy: y component of p_j - p_i, metres.
        distance: ||p_j - p_i||, metres.
        usable: neighbour j is heard by robot i and not at its very position (direction defined).
    """

    dx: np.ndarray
    dy: np.ndarray
    distance: np.ndarray
    usable: np.ndarray


class Targets(NamedTuple):
    """Geometry of R robots towards K obstacle centres, shape (R, K).

    Attributes:
        dx: x component of p_o - p_i, metres.
        dy: y component of p_o - p_i, metres.
        distance: sigma_o = ||p_o - p_i|| (eq. 6), metres.
        error: sigma~_o = sigma_o - d_o, metres (negative inside the safety distance).
    """

    dx: np.ndarray
    dy: np.ndarray
    distance: np.ndarray
    error: np.ndarray


@dataclass(frozen=True)
class Scene:
    """What R robots perceive, the common input of every task.

    The robot axis may also be absent (p of shape (2,), heard of shape (M,)): one robot's own view,
    which the robot process evaluates. Every per-robot quantity is then a scalar instead of an array of
    shape (R,), mostly a Python float or bool (see ``linalg``), several times cheaper than an array of
    one element, with the same bits.

    Attributes:
        p: (R, 2) own positions, metres (or (2,)).
        others: (M, 2) the swarm's positions as known, metres; finite everywhere (rows that are not
            heard may hold any finite value).
        heard: (R, M) bool, robot r hears robot j; False on the robot itself (or (M,)).
        obstacles: (K, 2) obstacle centres, metres (K may be 0).
        d_o: (K,) safety distances from the centres, metres.
        goal: (2,) goal position, metres.
    """

    p: np.ndarray
    others: np.ndarray
    heard: np.ndarray
    obstacles: np.ndarray
    d_o: np.ndarray
    goal: np.ndarray

    @property
    def robots(self) -> tuple[int, ...]:
        """The shape of a per-robot quantity: (R,), or () without a robot axis."""
        return self.p.shape[:-1]

    @cached_property
    def pairs(self) -> Pairs:
        """Robot-to-neighbour geometry, computed once for the swarm and collision tasks."""
        dx = self.others[:, 0] - self.p[..., 0, None]
        dy = self.others[:, 1] - self.p[..., 1, None]
        # In place, to spare the swarm-sized temporaries; the same operations as sqrt(dx*dx + dy*dy).
        distance = np.multiply(dx, dx)
        distance += np.multiply(dy, dy)
        np.sqrt(distance, out=distance)
        usable = np.greater(distance, 0.0)
        usable &= self.heard
        return Pairs(dx, dy, distance, usable)

    @cached_property
    def targets(self) -> Targets:
        """Robot-to-obstacle geometry."""
        dx = self.obstacles[:, 0] - self.p[..., 0, None]
        dy = self.obstacles[:, 1] - self.p[..., 1, None]
        distance = np.sqrt(dx * dx + dy * dy)
        return Targets(dx, dy, distance, distance - self.d_o)

    @cached_property
    def to_goal(self) -> Vec2:
        """p_g - p_i, metres (Python floats without a robot axis: see ``linalg``)."""
        if not self.robots:
            (gx, gy), (px, py) = self.goal.tolist(), self.p.tolist()
            return Vec2(gx - px, gy - py)
        return Vec2(self.goal[0] - self.p[..., 0], self.goal[1] - self.p[..., 1])

    @cached_property
    def sigma_g(self) -> np.ndarray:
        """Distance to the goal sigma_g = ||p_g - p_i|| (eq. 9), metres."""
        v = self.to_goal
        return linalg.sqrt(v.x * v.x + v.y * v.y)


def pseudo_inverse(params: ControllerParams, gram: Sym2) -> Sym2:
    """The operator P with J^+ v = P (J^T v), from J^T J in the pseudo-inverse mode of ``params``."""
    return linalg.pseudo_inverse(gram, params.pinv, params.pinv_tolerance, params.dls_damping)


def projector(params: ControllerParams, gram: Sym2) -> Sym2:
    """J^+ J from J^T J in the pseudo-inverse mode of ``params``."""
    return linalg.projector(gram, params.pinv, params.pinv_tolerance, params.dls_damping)


def avoidance(
    dx: np.ndarray,
    dy: np.ndarray,
    distance: np.ndarray,
    safety: np.ndarray | float,
    rows: np.ndarray,
    gain: float,
    params: ControllerParams,
) -> TaskResult:
    """Keep-away task from a set of points (eqs. 6-8): one row per point in ``rows``.

    Each row is J = (p_t - p_i)^T / ||p_t - p_i||, the unit vector from the robot to the point, with task
    value v = -gain (sigma - d); u = J^+ v. With a single row J^+ = J^T, so this is eq. 8 exactly. It
    serves the obstacle task (gain lambda_o, d = d_o) and inter-robot collision avoidance (lambda_c, d_c).

    Args:
        dx: (R, P) x component of p_t - p_i, metres.
        dy: (R, P) y component, metres.
        distance: (R, P) sigma = ||p_t - p_i||, metres.
        safety: safety distance d, metres, broadcastable to (R, P).
        rows: (R, P) bool, the points that are rows of the task (each needs distance > 0).
        gain: the task gain, 1/s (stable when negative).
        params: pseudo-inverse settings.

    Returns:
        The task, with its Gram matrix always computed.
    """
    if not rows.any():  # no row for any robot: what the formulas below give then, exactly +0.0
        zero = linalg.zeros(rows.shape[:-1])
        return TaskResult(Sym2(zero, zero, zero), Vec2(zero, zero), rows.any(axis=-1))
    jx = linalg.safe_divide(dx, distance, rows)
    jy = linalg.safe_divide(dy, distance, rows)
    value = np.where(rows, -gain * (distance - safety), 0.0)
    gram = linalg.gram_of_rows(jx, jy)
    velocity = linalg.matvec(pseudo_inverse(params, gram), linalg.transpose_times(jx, jy, value))
    return TaskResult(gram, velocity, rows.any(axis=-1))


def obstacle_rows(scene: Scene, mode: str) -> np.ndarray:
    """(R, K) bool: the obstacles that are rows of the obstacle task.

    An obstacle counts while sigma_o < d_o (inside its safety distance; otherwise the robot could never
    leave the circle of radius d_o) and sigma_o > 0 (J_o is undefined at the centre). ``"nearest"``
    keeps only the one with the smallest sigma_o - d_o, the first in index order on a tie.
    """
    t = scene.targets
    inside = (t.error < 0.0) & (t.distance > 0.0)
    if mode == "all" or inside.shape[-1] == 0:
        return inside
    nearest = np.argmin(np.where(inside, t.error, np.inf), axis=-1)
    return inside & (np.arange(inside.shape[-1]) == nearest[..., None])


def obstacle_task(scene: Scene, params: ControllerParams, need_gram: bool) -> TaskResult:
    """Obstacle avoidance, eqs. 6-8: u_o = -lambda_o J_o^+ (sigma_o - d_o) while inside d_o."""
    t = scene.targets
    rows = obstacle_rows(scene, params.obstacle_mode)
    return avoidance(t.dx, t.dy, t.distance, scene.d_o, rows, params.lambda_o, params)


def goal_direction(scene: Scene, epsilon: float) -> Vec2:
    """J_g = (p_g - p_i)^T / sigma_g (eq. 9) as a vector; exactly 0 where sigma_g < epsilon (undefined)."""
    sigma = scene.sigma_g
    active = sigma >= epsilon
    return Vec2(
        linalg.safe_divide(scene.to_goal.x, sigma, active), linalg.safe_divide(scene.to_goal.y, sigma, active)
    )


def goal_task(scene: Scene, params: ControllerParams, need_gram: bool) -> TaskResult:
    """Move to the goal, eqs. 9-11: u_g = lambda_g J_g^+ sigma_g (d_g = 0), off below goal_epsilon.

    With the svd pseudo-inverse this is lambda_g (p_g - p_i) up to rounding; J_g^+ is taken through
    the Gram matrix like every other pseudo-inverse so that the dls mode damps it too.
    """
    sigma = scene.sigma_g
    active = sigma >= params.goal_epsilon
    j_g = goal_direction(scene, params.goal_epsilon)
    gram = linalg.outer(j_g.x, j_g.y)
    value = params.lambda_g * sigma
    velocity = linalg.matvec(pseudo_inverse(params, gram), Vec2(j_g.x * value, j_g.y * value))
    return TaskResult(gram, velocity, active)


def swarm_task(scene: Scene, params: ControllerParams, need_gram: bool) -> TaskResult:
    """Keep the swarm, eq. 12: u_s = sum over heard j of mu(sigma_ij) (p_j - p_i) / sigma_ij.

    This is J_s^T mu with the rows of J_s the unit vectors towards the neighbours: the transpose, since
    J_s^+ is not J_s^T (the paper's eq. 15 is wrong there). Coincident robots contribute nothing. The
    Gram matrix J_s^T J_s is only needed when a task sits below this one, and costs three more sums.
    """
    pairs = scene.pairs
    weight = linalg.safe_divide(mu_value(params.mu, pairs.distance), pairs.distance, pairs.usable)
    velocity = Vec2(linalg.ordered_sum(weight * pairs.dx), linalg.ordered_sum(weight * pairs.dy))
    gram = None
    if need_gram:
        jx = linalg.safe_divide(pairs.dx, pairs.distance, pairs.usable)
        jy = linalg.safe_divide(pairs.dy, pairs.distance, pairs.usable)
        gram = linalg.gram_of_rows(jx, jy)
    return TaskResult(gram, velocity, scene.heard.any(axis=-1))


def collision_task(scene: Scene, params: ControllerParams, need_gram: bool) -> TaskResult:
    """Inter-robot collision avoidance (not in the paper): the obstacle task applied to every heard
    neighbour closer than d_c, each one a row, with gain lambda_c."""
    pairs = scene.pairs
    rows = pairs.usable & (pairs.distance < params.d_c)
    return avoidance(pairs.dx, pairs.dy, pairs.distance, params.d_c, rows, params.lambda_c, params)


def barycentre_task(scene: Scene, params: ControllerParams, need_gram: bool) -> TaskResult:
    """Drive the barycentre of the heard swarm (self included) to the goal (Antonelli et al. 2008).

    u_b = lambda_b J_b^+ (p_g - p_bar) with J_b taken as I_2. The true Jacobian of p_bar with respect to
    one robot is I_2 / n: the same projector, and a J_b^+ = n I_2 that only rescales the gain. With I_2,
    when every robot hears the whole swarm each one moves by lambda_b (p_g - p_bar), so the barycentre
    itself converges at rate lambda_b. While active it leaves no null space to the tasks below. Off when
    the barycentre is within goal_epsilon of the goal.
    """
    heard = scene.heard
    count = 1.0 + np.count_nonzero(heard, axis=-1)
    # Self first, then the neighbours in index order: the same order for every robot, batch or alone.
    sum_x = scene.p[..., 0] + linalg.ordered_sum(np.where(heard, scene.others[:, 0], 0.0))
    sum_y = scene.p[..., 1] + linalg.ordered_sum(np.where(heard, scene.others[:, 1], 0.0))
    error = Vec2(scene.goal[0] - sum_x / count, scene.goal[1] - sum_y / count)
    active = np.sqrt(error.x * error.x + error.y * error.y) >= params.goal_epsilon
    on = active.astype(float)
    gram = Sym2(on, np.zeros(active.shape), on)  # J_b^T J_b = I_2 while active
    value = Vec2(
        np.where(active, params.lambda_b * error.x, 0.0), np.where(active, params.lambda_b * error.y, 0.0)
    )
    return TaskResult(gram, linalg.matvec(pseudo_inverse(params, gram), value), active)


Task = Callable[[Scene, ControllerParams, bool], TaskResult]
"""A task: (scene, params, need_gram) -> its Jacobian's Gram matrix, velocity and activity."""

TASKS: dict[str, Task] = {
    "obstacle": obstacle_task,
    "goal": goal_task,
    "swarm": swarm_task,
    "collision": collision_task,
    "barycentre": barycentre_task,
}
"""Every task by the name used in ``ControllerParams.stack``."""
