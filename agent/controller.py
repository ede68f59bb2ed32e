"""The NSB controller: the paper's supervisor composing a configurable stack of tasks.

u = sum_k N_{<k} u_k, where N_{<k} = I - J_{<k}^+ J_{<k} is the augmented null-space projector of all the
tasks above task k (eq. 18 generalised). With the paper stack (obstacle, goal, swarm) this is exactly
u = u_o + N_o u_g + N_og u_s.

Both entry points call one kernel over a leading robot axis: ``swarm_velocities`` for the whole swarm at
once (the reference simulator), ``robot_velocity`` for one robot from its own view (the robot process).
The kernel uses elementwise IEEE operations, exp and np.interp only, and sums in index order, so the two
agree bit for bit.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from nsb_swarm.agent import linalg, monitor
from nsb_swarm.agent.linalg import PINV_MODES, Vec2
from nsb_swarm.agent.mu import validate_mu
from nsb_swarm.agent.params import TASK_NAMES, ControllerParams
from nsb_swarm.agent.tasks import TASKS, Scene, TaskResult, projector

OBSTACLE_MODES = ("nearest", "all")
"""How many obstacles the obstacle task stacks: the nearest inside its safety distance, or all inside."""


@dataclass(frozen=True)
class ControlOutput:
    """The commands of R robots and what the controller saw on the way (T = len(params.stack)).

    Attributes:
        u: (R, 2) commanded velocity, m/s, after the optional v_max saturation.
        terms: (R, T, 2) each task's projected contribution N_{<k} u_k in stack order, m/s, scaled as
            the saturation left it, so that u is their sum in stack order.
        active: (R, T) bool, task k is active for robot r.
        sigma_o: (R,) sigma_o - d_o of the nearest obstacle by that error, metres; nan if K == 0.
        sigma_g: (R,) distance to the goal, metres.
        V: (R,) 1/2 (sigma~_o^2 + sigma~_g^2), m^2; the obstacle part only while the obstacle task is
            active (summed over its rows), the goal part always.
        independence: (R,) J_g N_o J_g^T = sin^2(theta) while obstacle and goal are both active, else 1.0.
        singular: (R,) bool, obstacle and goal active and independence < singular_tolerance.
        stalled: (R,) bool, goal task active and |u| < stall_speed.
        saturated: (R,) bool, v_max scaled this robot's command.
    """

    u: np.ndarray
    terms: np.ndarray
    active: np.ndarray
    sigma_o: np.ndarray
    sigma_g: np.ndarray
    V: np.ndarray
    independence: np.ndarray
    singular: np.ndarray
    stalled: np.ndarray
    saturated: np.ndarray


def validate_params(params: ControllerParams) -> None:
    """Check a parameter set before it drives a robot.

    Args:
        params: the controller parameters.

    Raises:
        ValueError: naming the first field that is wrong.
    """
    unknown = [name for name in params.stack if name not in TASK_NAMES]
    if unknown:
        raise ValueError(f"unknown tasks {unknown} in the stack; known: {TASK_NAMES}")
    if not params.stack:
        raise ValueError(f"the stack must name at least one task (known: {TASK_NAMES})")
    if len(set(params.stack)) != len(params.stack):
        raise ValueError(f"the stack must name each task at most once, got {params.stack}")
    if params.obstacle_mode not in OBSTACLE_MODES:
        raise ValueError(f"obstacle_mode must be one of {OBSTACLE_MODES}, got {params.obstacle_mode!r}")
    if params.pinv not in PINV_MODES:
        raise ValueError(f"pinv must be one of {PINV_MODES}, got {params.pinv!r}")
    for name in ("lambda_o", "lambda_g", "lambda_c", "lambda_b"):
        if not math.isfinite(getattr(params, name)):
            raise ValueError(f"{name} must be a finite number, got {getattr(params, name)}")
    if not 0.0 < params.pinv_tolerance < 1.0:
        raise ValueError(f"pinv_tolerance must be in (0, 1), got {params.pinv_tolerance}")
    if not params.dls_damping > 0.0:
        raise ValueError(f"dls_damping must be positive, got {params.dls_damping}")
    if params.v_max is not None and not params.v_max > 0.0:
        raise ValueError(f"v_max must be positive or None, got {params.v_max}")
    for name in ("d_c", "goal_epsilon"):
        if not getattr(params, name) > 0.0:
            raise ValueError(f"{name} must be positive, got {getattr(params, name)}")
    for name in ("singular_tolerance", "stall_speed"):
        if not getattr(params, name) >= 0.0:
            raise ValueError(f"{name} must be non-negative, got {getattr(params, name)}")
    validate_mu(params.mu)


def swarm_velocities(
    positions: np.ndarray,
    obstacles: np.ndarray,
    d_o: np.ndarray,
    goal: np.ndarray,
    params: ControllerParams,
    neighbours: np.ndarray | None = None,
) -> ControlOutput:
    """NSB commands of every robot at once.

    Args:
        positions: (N, 2) robot positions, metres, finite.
        obstacles: (K, 2) obstacle centres, metres; K may be 0.
        d_o: (K,) safety distances measured from the centres (radius + margin), metres.
        goal: (2,) goal position, metres.
        params: the controller parameters.
        neighbours: optional (N, N) bool, ``neighbours[i, j]`` when robot i hears robot j (the diagonal
            is ignored); by default everyone hears everyone.

    Returns:
        The commands and monitor values with R = N.
    """
    positions = np.asarray(positions, dtype=float)
    not_self = ~np.eye(positions.shape[0], dtype=bool)
    heard = not_self if neighbours is None else np.asarray(neighbours, dtype=bool) & not_self
    return _control(_scene(positions, positions, heard, obstacles, d_o, goal), params)


def robot_velocity(
    i: int,
    positions: np.ndarray,
    known: np.ndarray,
    obstacles: np.ndarray,
    d_o: np.ndarray,
    goal: np.ndarray,
    params: ControllerParams,
) -> ControlOutput:
    """NSB command of robot i from its own view of the swarm (what one robot process calls).

    Args:
        i: the robot's index in ``positions``.
        positions: (N, 2) the swarm as robot i knows it, metres; row i is its own position (finite),
            rows it does not know may hold anything (nan included).
        known: (N,) bool, the rows that are valid; ``known[i]`` is ignored.
        obstacles: (K, 2) obstacle centres, metres; K may be 0.
        d_o: (K,) safety distances measured from the centres, metres.
        goal: (2,) goal position, metres.
        params: the controller parameters.

    Returns:
        The command and monitor values with R = 1; equal bit for bit to row i of ``swarm_velocities``
        given the same positions and ``neighbours[i] == known``.
    """
    positions = np.asarray(positions, dtype=float)
    known = np.asarray(known, dtype=bool)
    heard = known.copy()
    heard[i] = False
    # Unknown rows are never heard; finite stand-ins keep nan out of the arithmetic.
    others = np.where(known[:, None], positions, 0.0)
    # Without a robot axis (see Scene): the same operations on scalars instead of arrays of one.
    out = _control(_scene(positions[i], others, heard, obstacles, d_o, goal), params)
    return ControlOutput(*(np.asarray(getattr(out, name))[None] for name in _OUTPUT_FIELDS))


_OUTPUT_FIELDS = tuple(field.name for field in dataclasses.fields(ControlOutput))


def saturate(terms: np.ndarray, v_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Limit |u| to v_max keeping the hierarchy (Arrichiello et al., IJRR 2010).

    When the sum of the terms is too fast, the lowest-priority term is scaled down first: by s in [0, 1]
    with |a + s b| = v_max, a the sum of the terms above it. If even s = 0 is too fast it is dropped
    and the next one up is scaled, and so on; a highest term that is too fast alone is scaled to v_max.
    Hence the scaled term is the lowest one whose higher terms sum to at most v_max.

    Args:
        terms: (R, T, 2) projected task contributions, highest priority first, m/s (or (T, 2)).
        v_max: the speed limit, m/s, positive.

    Returns:
        The scaled terms (R, T, 2), whose sum in stack order has norm v_max up to rounding where it was
        above, and (R,) bool: which robots were scaled.
    """
    shape = terms.shape
    terms = terms.reshape(-1, *shape[-2:])  # one robot axis, whether there was one or not
    robots, count, _ = terms.shape
    partial = np.concatenate([np.zeros((robots, 1, 2)), np.cumsum(terms, axis=1)], axis=1)
    speed_sq = partial[..., 0] * partial[..., 0] + partial[..., 1] * partial[..., 1]
    limit_sq = v_max * v_max
    saturated = speed_sq[:, count] > limit_sq
    fits = speed_sq[:, :count] <= limit_sq  # the empty sum always fits
    scaled = count - 1 - np.argmax(fits[:, ::-1], axis=1)
    rows = np.arange(robots)
    s = _fit_scale(partial[rows, scaled], terms[rows, scaled], v_max)
    level = np.arange(count)
    scale = np.where(level < scaled[:, None], 1.0, np.where(level == scaled[:, None], s[:, None], 0.0))
    scale = np.where(saturated[:, None], scale, 1.0)
    return (terms * scale[..., None]).reshape(shape), saturated.reshape(shape[:-2])


def _fit_scale(a: np.ndarray, b: np.ndarray, v_max: float) -> np.ndarray:
    """The root s >= 0 of |a + s b| = v_max for |a| <= v_max, clipped to [0, 1]; a, b of shape (R, 2).

    s^2 |b|^2 + 2 s a.b - (v_max^2 - |a|^2) = 0; each branch avoids the cancellation of the other.
    """
    ab = a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]
    bb = b[:, 0] * b[:, 0] + b[:, 1] * b[:, 1]
    room = np.maximum(v_max * v_max - (a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1]), 0.0)
    root = np.sqrt(ab * ab + bb * room)
    forward = linalg.safe_divide(room, ab + root, ab + root > 0.0)
    backward = linalg.safe_divide(root - ab, bb, bb > 0.0)
    return np.clip(np.where(ab >= 0.0, forward, backward), 0.0, 1.0)


def _scene(
    p: np.ndarray,
    others: np.ndarray,
    heard: np.ndarray,
    obstacles: np.ndarray,
    d_o: np.ndarray,
    goal: np.ndarray,
) -> Scene:
    """A scene with the obstacle and goal inputs brought to float arrays of their documented shapes."""
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 2)
    d_o = np.asarray(d_o, dtype=float).reshape(-1)
    if d_o.shape[0] != obstacles.shape[0]:
        raise ValueError(f"{obstacles.shape[0]} obstacles but {d_o.shape[0]} safety distances")
    return Scene(p, others, heard, obstacles, d_o, np.asarray(goal, dtype=float).reshape(2))


@functools.lru_cache(maxsize=64)
def _validated(params: ControllerParams) -> None:
    """``validate_params`` once per distinct parameter set: robots call the controller every tick."""
    validate_params(params)


def _control(scene: Scene, params: ControllerParams) -> ControlOutput:
    """The kernel shared by both entry points: evaluate the stack, compose, saturate, monitor."""
    _validated(params)
    results, terms, active = _compose(scene, params)
    saturated = np.zeros(scene.robots, dtype=bool)
    if params.v_max is not None:
        terms, saturated = saturate(terms, params.v_max)
    u = linalg.ordered_sum(terms, axis=-2)
    readings = monitor.read(scene, params, results, Vec2(u[..., 0], u[..., 1]))
    return ControlOutput(u, terms, active, *readings, saturated)


def _compose(scene: Scene, params: ControllerParams) -> tuple[dict[str, TaskResult], np.ndarray, np.ndarray]:
    """Evaluate the tasks in stack order and project each onto the null space of those above it.

    Returns:
        The tasks by name, the terms N_{<k} u_k (R, T, 2) and the activity (R, T).
    """
    count = len(params.stack)
    terms = np.empty((*scene.robots, count, 2))
    active = np.empty((*scene.robots, count), dtype=bool)
    higher: linalg.Sym2 | None = None  # G_{<k}; None above the first task, where N_{<1} = I
    results: dict[str, TaskResult] = {}
    for k, name in enumerate(params.stack):
        has_lower = k < count - 1
        result = TASKS[name](scene, params, has_lower)
        term = result.velocity
        if higher is not None:
            term = linalg.null_apply(projector(params, higher), term)
        terms[..., k, 0], terms[..., k, 1] = term
        active[..., k] = result.active
        if has_lower:
            # G_{<k+1} = G_{<k} + J_k^T J_k: the Gram matrix of the augmented (stacked) Jacobian.
            higher = result.gram if higher is None else linalg.add(higher, result.gram)
        results[name] = result
    return results, terms, active
