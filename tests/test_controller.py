"""The NSB controller: the paper's eq. 18, task dynamics, the hierarchy, the monitor, and per-robot
evaluation agreeing bit for bit with the batch."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nsb_swarm.agent import tasks
from nsb_swarm.agent.controller import ControlOutput, robot_velocity, swarm_velocities, validate_params
from nsb_swarm.agent.params import PRESETS, TASK_NAMES, ControllerParams, FuzzyMu, GaziPassinoMu

STACKS = {
    **{name: (name,) for name in TASK_NAMES},
    "paper": PRESETS["paper"],
    "safe": PRESETS["safe"],
    "all-reversed": ("swarm", "collision", "goal", "obstacle", "barycentre"),
    "all": ("obstacle", "collision", "goal", "swarm", "barycentre"),
}
MUS = {"fuzzy": FuzzyMu(), "gazi-passino": GaziPassinoMu()}
DLS_DAMPING = ControllerParams().dls_damping


def scenario(seed: int, n: int = 12, k: int = 4, area: float = 60.0):
    """Random robots, obstacles (safety distances 8-30 m) and goal in a square, with the awkward cases
    included: two coincident robots, one robot on the goal."""
    rng = np.random.default_rng(seed)
    positions = rng.uniform(0.0, area, (n, 2))
    obstacles = rng.uniform(0.0, area, (k, 2))
    d_o = rng.uniform(8.0, 30.0, k)
    goal = rng.uniform(0.0, area, 2)
    if n >= 3:
        positions[1] = positions[0]
        positions[2] = goal
    return positions, obstacles, d_o, goal


def make_params(stack: str = "paper", **fields) -> ControllerParams:
    return ControllerParams(stack=STACKS[stack], d_c=12.0, **fields)


def per_robot(positions, known_rows, obstacles, d_o, goal, params) -> list[ControlOutput]:
    return [
        robot_velocity(i, view, known, obstacles, d_o, goal, params)
        for i, (view, known) in enumerate(known_rows)
    ]


def full_knowledge(positions):
    n = len(positions)
    return [(positions, np.ones(n, dtype=bool))] * n


def masked_knowledge(positions, neighbours):
    """Each robot's view: the rows it does not hear are nan."""
    views = []
    for i, known in enumerate(neighbours):
        view = np.where(known[:, None], positions, np.nan)
        view[i] = positions[i]
        views.append((view, known))
    return views


def assert_identical(
    batch: ControlOutput, rows: list[ControlOutput], robots: list[int] | None = None
) -> None:
    """Every field of the batch equals the per-robot outputs byte for byte (the sign of zero included)."""
    robots = list(range(len(rows))) if robots is None else robots
    for field in dataclasses.fields(ControlOutput):
        expected = getattr(batch, field.name)[robots]
        got = np.concatenate([getattr(row, field.name) for row in rows])
        assert got.dtype == expected.dtype and got.shape == expected.shape, field.name
        assert got.tobytes() == expected.tobytes(), field.name


@pytest.mark.parametrize("v_max", [None, 0.7])
@pytest.mark.parametrize("obstacle_mode", ["nearest", "all"])
@pytest.mark.parametrize("pinv", ["svd", "dls"])
@pytest.mark.parametrize("mu", MUS)
@pytest.mark.parametrize("stack", STACKS)
def test_per_robot_equals_batch_bit_for_bit(stack, mu, pinv, obstacle_mode, v_max) -> None:
    params = make_params(stack, mu=MUS[mu], pinv=pinv, obstacle_mode=obstacle_mode, v_max=v_max)
    for seed in range(2):
        positions, obstacles, d_o, goal = scenario(seed)
        batch = swarm_velocities(positions, obstacles, d_o, goal, params)
        assert_identical(batch, per_robot(positions, full_knowledge(positions), obstacles, d_o, goal, params))


def test_the_scenarios_exercise_every_task_both_ways() -> None:
    """The bit-for-bit grid is only meaningful if each task is active for some robots and not others."""
    positions, obstacles, d_o, goal = scenario(0)
    out = swarm_velocities(positions, obstacles, d_o, goal, make_params("all-reversed", obstacle_mode="all"))
    for k, name in enumerate(STACKS["all-reversed"]):
        # Everyone hears everyone here (the mask test has a deaf robot), and the barycentre is off only
        # on the goal itself.
        if name not in ("swarm", "barycentre"):
            assert out.active[:, k].any() and not out.active[:, k].all(), name
    assert (out.terms != 0.0).any()


@pytest.mark.parametrize("pinv", ["svd", "dls"])
@pytest.mark.parametrize("stack", ["paper", "safe", "all"])
def test_per_robot_with_a_neighbour_mask_and_unknown_nan_rows(stack, pinv) -> None:
    params = make_params(stack, pinv=pinv, v_max=1.0)
    positions, obstacles, d_o, goal = scenario(3, n=15)
    rng = np.random.default_rng(7)
    neighbours = rng.random((15, 15)) < 0.6
    neighbours[4] = False  # robot 4 hears nobody
    batch = swarm_velocities(positions, obstacles, d_o, goal, params, neighbours=neighbours)
    rows = per_robot(positions, masked_knowledge(positions, neighbours), obstacles, d_o, goal, params)
    assert_identical(batch, rows)
    assert not batch.active[4, params.stack.index("swarm")]


@pytest.mark.parametrize("mu", MUS)
@pytest.mark.parametrize("stack", ["paper", "all"])
def test_per_robot_equals_a_wide_batch(stack, mu) -> None:
    """300 robots: the batch sums its neighbours with a loop, a robot alone with a cumulative sum."""
    params = make_params(stack, mu=MUS[mu], v_max=2.0)
    positions, obstacles, d_o, goal = scenario(11, n=300, k=6, area=300.0)
    neighbours = np.random.default_rng(5).random((300, 300)) < 0.9
    batch = swarm_velocities(positions, obstacles, d_o, goal, params, neighbours=neighbours)
    robots = [0, 1, 2, 17, 150, 299]
    views = masked_knowledge(positions, neighbours)
    rows = [robot_velocity(i, *views[i], obstacles, d_o, goal, params) for i in robots]
    assert_identical(batch, rows, robots)


def test_an_unheard_neighbour_is_the_same_as_an_absent_one() -> None:
    """Zero contributions change no bit, so the number of rows a robot is handed does not matter."""
    params = make_params("safe")
    positions, obstacles, d_o, goal = scenario(4, n=10)
    known = np.ones(10, dtype=bool)
    known[[3, 7]] = False
    with_gaps = robot_velocity(0, positions, known, obstacles, d_o, goal, params)
    kept = np.flatnonzero(known)
    without = robot_velocity(0, positions[kept], np.ones(kept.size, bool), obstacles, d_o, goal, params)
    assert with_gaps.u.tobytes() == without.u.tobytes()


def test_a_coincident_robot_contributes_exactly_nothing() -> None:
    params = make_params("safe")
    positions, obstacles, d_o, goal = scenario(5, n=10)  # robots 0 and 1 coincide
    both = swarm_velocities(positions, obstacles, d_o, goal, params)
    alone = swarm_velocities(np.delete(positions, 1, axis=0), obstacles, d_o, goal, params)
    assert both.u[0].tobytes() == alone.u[0].tobytes()


def stack_name(stack: tuple[str, ...]) -> str:
    return "-".join(stack)


@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 14),
    k=st.integers(0, 5),
    stack=st.permutations(TASK_NAMES).flatmap(
        lambda p: st.integers(1, len(TASK_NAMES)).map(lambda m: tuple(p[:m]))
    ),
    mu=st.sampled_from(sorted(MUS)),
    pinv=st.sampled_from(["svd", "dls"]),
    obstacle_mode=st.sampled_from(["nearest", "all"]),
    v_max=st.one_of(st.none(), st.floats(0.05, 5.0)),
    masked=st.booleans(),
)
@settings(derandomize=True, max_examples=150, deadline=None)
def test_per_robot_equals_batch_for_any_configuration(
    seed, n, k, stack, mu, pinv, obstacle_mode, v_max, masked
) -> None:
    params = ControllerParams(
        stack=stack, mu=MUS[mu], pinv=pinv, obstacle_mode=obstacle_mode, v_max=v_max, d_c=10.0
    )
    positions, obstacles, d_o, goal = scenario(seed, n=n, k=k)
    rng = np.random.default_rng(seed)
    neighbours = rng.random((n, n)) < 0.7 if masked else np.ones((n, n), dtype=bool)
    batch = swarm_velocities(
        positions, obstacles, d_o, goal, params, neighbours=neighbours if masked else None
    )
    rows = per_robot(positions, masked_knowledge(positions, neighbours), obstacles, d_o, goal, params)
    assert_identical(batch, rows)


# --- The paper's eq. 18, written out by hand --------------------------------------------------------


def eq18_by_hand(positions, obstacles, d_o, goal, params) -> np.ndarray:
    """u = u_o + N_o u_g + N_og u_s for every robot, straight from eqs. 6-18 with numpy's pinv."""
    mu = params.mu
    u = np.zeros_like(positions)
    for i, p in enumerate(positions):
        sigma_o = np.linalg.norm(obstacles - p, axis=1)
        inside = np.flatnonzero(sigma_o < d_o)
        u_o, N_o, rows = np.zeros(2), np.eye(2), []
        if inside.size:
            o = inside[np.argmin(sigma_o[inside] - d_o[inside])]
            J_o = (obstacles[o] - p) / sigma_o[o]
            u_o = -params.lambda_o * J_o * (sigma_o[o] - d_o[o])  # eq. 8, J_o^+ = J_o^T
            N_o = np.eye(2) - np.outer(J_o, J_o)  # eq. 7
            rows.append(J_o)
        sigma_g = np.linalg.norm(goal - p)
        J_g = (goal - p) / sigma_g
        u_g = params.lambda_g * J_g * sigma_g  # eq. 11
        rows.append(J_g)
        u_s = np.zeros(2)
        for j, q in enumerate(positions):
            sigma = np.linalg.norm(q - p)
            if j != i and sigma > 0:
                u_s += np.interp(sigma - mu.sigma_star, mu.centres, mu.outputs) * (q - p) / sigma  # eq. 12
        J_og = np.array(rows)
        N_og = np.eye(2) - np.linalg.pinv(J_og, rcond=params.pinv_tolerance) @ J_og
        u[i] = u_o + N_o @ u_g + N_og @ u_s  # eq. 18
    return u


@pytest.mark.parametrize("seed", range(6))
def test_paper_preset_is_eq_18(seed: int) -> None:
    params = make_params("paper")
    positions, obstacles, d_o, goal = scenario(seed, n=14)
    positions[2] += 1.0  # eq. 18 has no rule for a robot on the goal
    out = swarm_velocities(positions, obstacles, d_o, goal, params)
    expected = eq18_by_hand(positions, obstacles, d_o, goal, params)
    assert out.active[:, 0].any(), "some robot must be inside a safety distance"
    np.testing.assert_allclose(out.u, expected, rtol=1e-10, atol=1e-12 * np.abs(expected).max())


# --- Task dynamics ------------------------------------------------------------------------------------


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def nearest_direction(positions, obstacles, d_o) -> np.ndarray:
    """J_o of the obstacle with the smallest sigma_o - d_o, for every robot."""
    nearest = np.argmin(np.linalg.norm(obstacles[None] - positions[:, None], axis=2) - d_o, axis=1)
    return unit(obstacles[nearest] - positions)


@pytest.mark.parametrize("stack", ["paper", "safe", "all"])
def test_obstacle_error_decays_at_rate_lambda_o(stack) -> None:
    params = make_params(stack)
    for seed in range(4):
        positions, obstacles, d_o, goal = scenario(seed, n=14)
        out = swarm_velocities(positions, obstacles, d_o, goal, params)
        active = out.active[:, 0]
        rate = -np.sum(nearest_direction(positions, obstacles, d_o) * out.u, axis=1)  # d sigma~_o/dt = -J_o u
        expected = params.lambda_o * out.sigma_o
        rounding = 1e-13 * np.abs(out.terms).sum(axis=(1, 2))
        assert active.any()
        assert np.all(np.abs(rate - expected)[active] <= 1e-10 * np.abs(expected[active]) + rounding[active])


def test_every_active_obstacle_decays_at_rate_lambda_o_in_all_mode() -> None:
    """With one or two independent obstacle rows J_o J_o^+ = I, so each error has its own exponential."""
    params = make_params("paper", obstacle_mode="all")
    checked = 0
    for seed in range(20):
        positions, obstacles, d_o, goal = scenario(seed, n=14)
        out = swarm_velocities(positions, obstacles, d_o, goal, params)
        sigma = np.linalg.norm(obstacles[None] - positions[:, None], axis=2)
        J = (obstacles[None] - positions[:, None]) / sigma[..., None]
        rate = -np.einsum("rkd,rd->rk", J, out.u)
        for r, inside in enumerate(sigma < d_o):
            rows = np.flatnonzero(inside)
            if rows.size == 2:
                a, b = J[r, rows]
                if abs(a[0] * b[1] - a[1] * b[0]) < 1e-3:
                    continue
            if rows.size in (1, 2):
                expected = params.lambda_o * (sigma[r, rows] - d_o[rows])
                np.testing.assert_allclose(rate[r, rows], expected, rtol=1e-9)
                checked += rows.size
    assert checked > 10


def test_goal_error_decays_at_rate_lambda_g_away_from_obstacles() -> None:
    params = make_params("paper")
    for seed in range(4):
        positions, obstacles, d_o, goal = scenario(seed, n=14)
        out = swarm_velocities(positions, obstacles, d_o, goal, params)
        free = ~out.active[:, 0] & out.active[:, 1]
        rate = -np.sum(unit(goal - positions[free]) * out.u[free], axis=1)  # d sigma_g / dt = -J_g u
        expected = -params.lambda_g * out.sigma_g[free]
        assert free.any()
        np.testing.assert_allclose(rate, expected, rtol=1e-9)


@pytest.mark.parametrize("lambda_g", [0.05, -0.05])
def test_euler_run_of_the_goal_task_follows_exp(lambda_g: float) -> None:
    """One robot, no obstacles: sigma_g(t) = sigma_g(0) exp(-lambda_g t) (Fig. 2 d diverges)."""
    params = ControllerParams(lambda_g=lambda_g)
    goal, p = np.array([250.0, 250.0]), np.array([[40.0, 90.0]])
    dt, steps = 0.05, 200
    sigma_0 = np.linalg.norm(goal - p)
    for _ in range(steps):
        p = p + dt * swarm_velocities(p, np.empty((0, 2)), np.empty(0), goal, params).u
    sigma = np.linalg.norm(goal - p)
    x = lambda_g * dt
    assert sigma == pytest.approx(sigma_0 * (1 - x) ** steps, rel=1e-12)  # the exact Euler solution
    assert abs(sigma / (sigma_0 * np.exp(-lambda_g * dt * steps)) - 1) <= steps * x * x  # O(dt) error


def test_euler_run_of_the_obstacle_task_follows_exp() -> None:
    params = ControllerParams(stack=("obstacle",), lambda_o=-1.5)
    obstacle, d_o = np.array([[0.0, 0.0]]), np.array([30.0])
    p = np.array([[6.0, 8.0]])  # 10 m from the centre: sigma~_o = -20 m
    dt, steps = 0.01, 100
    for _ in range(steps):
        p = p + dt * swarm_velocities(p, obstacle, d_o, np.array([400.0, 0.0]), params).u
    error = np.linalg.norm(p) - 30.0
    x = params.lambda_o * dt
    assert error == pytest.approx(-20.0 * (1 + x) ** steps, rel=1e-12)
    assert abs(error / (-20.0 * np.exp(params.lambda_o * dt * steps)) - 1) <= steps * x * x


# --- The hierarchy ------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_lower_tasks_never_disturb_the_obstacle_and_goal_tasks(seed: int) -> None:
    params = make_params("paper")
    positions, obstacles, d_o, goal = scenario(seed, n=14)
    out = swarm_velocities(positions, obstacles, d_o, goal, params)
    J_o = nearest_direction(positions, obstacles, d_o)
    ok = out.active[:, 1]
    J_g = unit(goal - positions[ok])
    below_o = out.terms[:, 1] + out.terms[:, 2]
    scale = np.abs(out.terms).sum(axis=(1, 2))
    active_o = out.active[:, 0]
    assert np.all(np.abs(np.sum(J_o * below_o, axis=1))[active_o] <= 1e-13 * scale[active_o])
    assert np.all(np.abs(np.sum(J_g * out.terms[ok, 2], axis=1)) <= 1e-13 * scale[ok])


@pytest.mark.parametrize("stack", ["paper", "safe", "all", "all-reversed"])
def test_no_task_feels_the_tasks_below_it(stack) -> None:
    """J_k (sum of the terms below k) = 0 for every task k, checked as J_k^T J_k x = 0 (equivalent, since
    x^T J_k^T J_k x = |J_k x|^2)."""
    params = make_params(stack, obstacle_mode="all")
    for seed in range(4):
        positions, obstacles, d_o, goal = scenario(seed, n=14)
        out = swarm_velocities(positions, obstacles, d_o, goal, params)
        scene = tasks.Scene(positions, positions, ~np.eye(14, dtype=bool), obstacles, d_o, goal)
        scale = np.abs(out.terms).sum(axis=(1, 2))
        for k, name in enumerate(params.stack[:-1]):
            G = tasks.TASKS[name](scene, params, True).gram
            x = out.terms[:, k + 1 :].sum(axis=1)
            G_x = np.stack([G.xx * x[:, 0] + G.xy * x[:, 1], G.xy * x[:, 0] + G.yy * x[:, 1]], -1)
            assert np.all(np.linalg.norm(G_x, axis=1) <= 1e-13 * scale * (G.xx + G.yy)), name


def test_independent_obstacle_and_goal_leave_no_room_for_the_swarm() -> None:
    """N_og = 0 when J_o and J_g are independent: the swarm term is exactly zero."""
    params = make_params("paper")
    seen = 0
    for seed in range(6):
        positions, obstacles, d_o, goal = scenario(seed, n=14)
        out = swarm_velocities(positions, obstacles, d_o, goal, params)
        both = out.active[:, 0] & out.active[:, 1] & ~out.singular
        assert np.all(out.terms[both, 2] == 0.0)
        assert np.any(out.terms[~out.active[:, 0], 2] != 0.0)
        seen += both.sum()
    assert seen > 5


def test_independence_margin_is_sin_squared_theta() -> None:
    params = make_params("paper")
    for seed in range(6):
        positions, obstacles, d_o, goal = scenario(seed, n=14)
        out = swarm_velocities(positions, obstacles, d_o, goal, params)
        J_o = nearest_direction(positions, obstacles, d_o)
        both = out.active[:, 0] & out.active[:, 1]
        J_g = unit(goal - positions[both])
        sin_theta = J_o[both, 0] * J_g[:, 1] - J_o[both, 1] * J_g[:, 0]
        np.testing.assert_allclose(out.independence[both], sin_theta**2, rtol=1e-9, atol=1e-15)
        assert np.all(out.independence[~both] == 1.0)


# --- Monitor ------------------------------------------------------------------------------------------


def goal_behind_obstacle(inside_by: float):
    """A robot on the x axis, an obstacle ahead and the goal straight behind it."""
    obstacles, d_o, goal = np.array([[10.0, 0.0]]), np.array([15.0]), np.array([60.0, 0.0])
    positions = np.array([[-5.0 + inside_by, 0.0]])  # 15 - inside_by from the centre
    return positions, obstacles, d_o, goal


@pytest.mark.parametrize("pinv", ["svd", "dls"])
def test_goal_straight_behind_an_obstacle_is_singular_and_stalls(pinv) -> None:
    params = make_params("paper", pinv=pinv)
    positions, obstacles, d_o, goal = goal_behind_obstacle(1e-9)
    out = swarm_velocities(positions, obstacles, d_o, goal, params)
    assert out.singular[0] and out.stalled[0]
    assert out.independence[0] == 0.0
    # N_o u_g = 0: the goal cannot pull (damped: only k^2 / (1 + k^2) of u_g leaks through).
    u_g = params.lambda_g * np.linalg.norm(goal - positions[0])
    leak = 1e-15 if pinv == "svd" else 1.01 * DLS_DAMPING**2 * u_g
    assert np.all(np.abs(out.terms[0, 1]) <= leak)


def test_goal_behind_an_obstacle_is_singular_but_pushed_out_from_deep_inside() -> None:
    out = swarm_velocities(*goal_behind_obstacle(5.0), make_params("paper"))
    assert out.singular[0] and not out.stalled[0]
    np.testing.assert_allclose(out.u[0], [-7.5, 0.0])  # -lambda_o (sigma_o - d_o) J_o^T = 1.5 * -5 * (1, 0)


def test_a_robot_beside_an_obstacle_is_neither_singular_nor_stalled() -> None:
    positions, obstacles, d_o, _ = goal_behind_obstacle(1e-9)
    out = swarm_velocities(positions, obstacles, d_o, np.array([-5.0, 60.0]), make_params("paper"))
    assert not out.singular[0] and not out.stalled[0]
    assert out.independence[0] == pytest.approx(1.0)


@pytest.mark.parametrize(("distance", "stalled"), [(5.7e-4, False), (0.019, False), (0.021, True)])
def test_a_robot_at_the_goal_is_not_stalled_only_one_held_short_of_it(distance, stalled) -> None:
    """|u| < stall_speed (1e-3 m/s) alone flagged a lone robot within 2 cm of the goal (lambda_g = 0.05)
    as stalled; stalled now also needs the goal task to ask for at least that speed. A robot held back
    (here a command forced below it by v_max) further out still is."""
    goal = np.array([100.0, 100.0])
    positions = np.array([[100.0 - distance, 100.0]])
    params = make_params("paper", v_max=1e-4)  # keeps every command below stall_speed
    out = swarm_velocities(positions, np.zeros((0, 2)), np.zeros(0), goal, params)
    assert bool(out.stalled[0]) is stalled


def test_lyapunov_function_and_errors_by_hand() -> None:
    params = make_params("paper")
    positions = np.array([[0.0, 0.0], [100.0, 0.0]])
    obstacles, d_o, goal = (
        np.array([[3.0, 4.0], [100.0, 50.0]]),
        np.array([10.0, 20.0]),
        np.array([0.0, 30.0]),
    )
    out = swarm_velocities(positions, obstacles, d_o, goal, params)
    assert out.active[:, 0].tolist() == [True, False]
    np.testing.assert_allclose(out.sigma_o, [5.0 - 10.0, 50.0 - 20.0])
    np.testing.assert_allclose(out.sigma_g, [30.0, np.hypot(100, 30)])
    np.testing.assert_allclose(out.V, [0.5 * (25.0 + 900.0), 0.5 * (100**2 + 30**2)])


def test_no_obstacles_at_all() -> None:
    positions, _, _, goal = scenario(1)
    out = swarm_velocities(positions, np.empty((0, 2)), np.empty(0), goal, make_params("paper"))
    assert np.all(np.isnan(out.sigma_o)) and not out.active[:, 0].any()
    assert np.all(out.independence == 1.0) and not out.singular.any()


# --- Tasks beyond the paper ---------------------------------------------------------------------------


def test_collision_task_pushes_close_robots_apart_at_rate_lambda_c() -> None:
    params = ControllerParams(stack=("collision", "goal"), d_c=5.0, lambda_c=-1.5)
    positions = np.array([[0.0, 0.0], [1.8, 2.4], [40.0, 0.0]])  # robots 0 and 1 are 3 m apart
    out = swarm_velocities(positions, np.empty((0, 2)), np.empty(0), np.array([20.0, 30.0]), params)
    assert out.active[:, 0].tolist() == [True, True, False]
    J_c = np.array([0.6, 0.8])  # robot 0 towards robot 1
    rate = -J_c @ out.u[0]  # d (sigma_c - d_c) / dt with robot 1 held still
    assert rate == pytest.approx(-1.5 * (3.0 - 5.0), rel=1e-12)


def test_damped_least_squares_stays_within_k_squared_of_the_exact_inverse() -> None:
    """Away from singularities dls differs from svd by about k^2 / s_min^2 (s_min^2 >= sin^2 theta / 2)."""
    for seed in range(4):
        positions, obstacles, d_o, goal = scenario(seed, n=14)
        svd = swarm_velocities(positions, obstacles, d_o, goal, make_params("paper"))
        dls = swarm_velocities(positions, obstacles, d_o, goal, make_params("paper", pinv="dls"))
        far = svd.independence > 0.01
        bound = 8 * DLS_DAMPING**2 / svd.independence * np.abs(svd.terms).sum(axis=(1, 2))
        assert np.all(np.linalg.norm(dls.u - svd.u, axis=1)[far] <= bound[far])
        assert np.any(dls.u != svd.u)


def test_barycentre_task_drives_the_heard_mean_to_the_goal_and_blocks_lower_tasks() -> None:
    params = ControllerParams(stack=("barycentre", "swarm"), lambda_b=0.1)
    positions, _, _, goal = scenario(2, n=8)
    neighbours = np.random.default_rng(1).random((8, 8)) < 0.5
    out = swarm_velocities(positions, np.empty((0, 2)), np.empty(0), goal, params, neighbours=neighbours)
    for i in range(8):
        group = neighbours[i] | (np.arange(8) == i)
        np.testing.assert_allclose(out.u[i], 0.1 * (goal - positions[group].mean(axis=0)), rtol=1e-12)
    assert np.all(out.terms[:, 1] == 0.0)


# --- Parameter validation -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"stack": ("obstacle", "flocking")}, "unknown tasks"),
        ({"stack": ("goal", "goal")}, "at most once"),
        ({"stack": ()}, "at least one task"),
        ({"obstacle_mode": "closest"}, "obstacle_mode"),
        ({"pinv": "qr"}, "pinv must be"),
        ({"pinv_tolerance": 0.0}, "pinv_tolerance"),
        ({"dls_damping": 0.0}, "dls_damping"),
        ({"v_max": 0.0}, "v_max"),
        ({"d_c": -2.0}, "d_c must be positive"),
        ({"goal_epsilon": 0.0}, "goal_epsilon must be positive"),
        ({"singular_tolerance": -1.0}, "singular_tolerance must be non-negative"),
        ({"stall_speed": -5.0}, "stall_speed must be non-negative"),
        ({"mu": FuzzyMu(centres=(0.0, 1.0), outputs=(0.0, 0.0))}, "negative"),
    ],
)
def test_invalid_parameters_are_rejected(fields: dict, message: str) -> None:
    params = ControllerParams(**fields)
    with pytest.raises(ValueError, match=message):
        validate_params(params)
    with pytest.raises(ValueError, match=message):
        swarm_velocities(np.zeros((2, 2)), np.empty((0, 2)), np.empty(0), np.ones(2), params)


def test_mismatched_obstacle_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="safety distances"):
        swarm_velocities(np.zeros((2, 2)), np.ones((3, 2)), np.ones(2), np.ones(2), ControllerParams())


def test_presets_and_defaults_are_valid() -> None:
    for stack, pinv in itertools.product(PRESETS.values(), ["svd", "dls"]):
        validate_params(ControllerParams(stack=stack, pinv=pinv))


def test_every_task_name_has_its_task_and_every_gain_its_stability_check() -> None:
    """The names a stack may use, the task library and the Euler-stability check's gains are three
    tables; a task added to one and not the others would be refused, crash, or go unchecked."""
    from nsb_swarm.world.scenario import _TASK_GAINS

    assert set(tasks.TASKS) == set(TASK_NAMES)
    assert set(_TASK_GAINS) == set(TASK_NAMES) - {"swarm"}  # the swarm task's gain is mu's, unbounded
    assert all(hasattr(ControllerParams(), gain) for gain in _TASK_GAINS.values())
