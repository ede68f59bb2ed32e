"""Speed limit v_max applied with the task hierarchy preserved (Arrichiello et al., IJRR 2010)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nsb_swarm.agent.controller import saturate, swarm_velocities
from nsb_swarm.agent.params import PRESETS, ControllerParams

ROUNDING = 1e-12  # |u| may exceed v_max by rounding in the last bits, never by more


def speeds(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v, axis=-1)


def scaled_level(before: np.ndarray, after: np.ndarray) -> int:
    """The one term that saturation scaled: above it all terms are kept, below it all are dropped."""
    kept = [np.array_equal(a, b) for a, b in zip(before, after, strict=True)]
    return kept.index(False) if False in kept else len(kept)


def test_a_command_within_the_limit_is_untouched() -> None:
    terms = np.array([[[3.0, 0.0], [0.0, 4.0]]])
    scaled, saturated = saturate(terms, 5.0)
    assert scaled.tobytes() == terms.tobytes() and not saturated[0]


def test_the_lowest_term_is_scaled_first() -> None:
    terms = np.array([[[3.0, 0.0], [0.0, 4.0]]])
    scaled, saturated = saturate(terms, 4.0)
    assert saturated[0]
    assert np.array_equal(scaled[0, 0], [3.0, 0.0])
    np.testing.assert_allclose(scaled[0, 1], [0.0, np.sqrt(7.0)], rtol=1e-15)  # |(3, 4 s)| = 4


def test_a_term_that_cannot_fit_is_dropped_and_the_next_one_up_scaled() -> None:
    terms = np.array([[[0.0, 4.0], [3.0, 0.0], [0.0, 5.0]]])
    scaled, _ = saturate(terms, 4.5)  # |(3, 4)| = 5 > 4.5 already: the last term goes, the middle shrinks
    assert np.array_equal(scaled[0, 0], [0.0, 4.0])
    np.testing.assert_allclose(scaled[0, 1], [np.sqrt(4.5**2 - 16.0), 0.0], rtol=1e-15)
    assert np.array_equal(scaled[0, 2], [0.0, 0.0])


def test_a_highest_term_too_fast_alone_is_scaled_to_v_max() -> None:
    terms = np.array([[[6.0, 8.0], [1.0, 0.0]]])
    scaled, saturated = saturate(terms, 2.0)
    assert saturated[0]
    np.testing.assert_allclose(scaled[0, 0], [1.2, 1.6], rtol=1e-15)
    assert np.array_equal(scaled[0, 1], [0.0, 0.0])


def test_scaling_starts_from_the_bottom_even_when_a_higher_partial_sum_is_too_fast() -> None:
    # |t1| = 6 > 5, but t1 + t2 = (4, 0) fits: only t3 is scaled, |(4, 10 s)| = 5, s = 0.3.
    terms = np.array([[[6.0, 0.0], [-2.0, 0.0], [0.0, 10.0]]])
    scaled, _ = saturate(terms, 5.0)
    assert np.array_equal(scaled[0, :2], terms[0, :2])
    np.testing.assert_allclose(scaled[0, 2], [0.0, 3.0], rtol=1e-15)


def test_robots_are_saturated_independently() -> None:
    terms = np.array([[[1.0, 0.0], [0.0, 1.0]], [[10.0, 0.0], [0.0, 1.0]], [[0.0, 0.0], [0.0, 0.0]]])
    scaled, saturated = saturate(terms, 2.0)
    assert saturated.tolist() == [False, True, False]
    assert scaled[[0, 2]].tobytes() == terms[[0, 2]].tobytes()


def scenario(seed: int, n: int = 16):
    rng = np.random.default_rng(seed)
    return (
        rng.uniform(0.0, 80.0, (n, 2)),
        rng.uniform(0.0, 80.0, (4, 2)),
        rng.uniform(8.0, 30.0, 4),
        rng.uniform(0.0, 80.0, 2),
    )


@pytest.mark.parametrize("pinv", ["svd", "dls"])
@pytest.mark.parametrize("stack", sorted(PRESETS))
@pytest.mark.parametrize("v_max", [0.3, 1.0, 3.0])
def test_controller_saturation_keeps_the_limit_and_the_hierarchy(v_max, stack, pinv) -> None:
    free = ControllerParams(stack=PRESETS[stack], pinv=pinv, d_c=10.0)
    limited = ControllerParams(stack=PRESETS[stack], pinv=pinv, d_c=10.0, v_max=v_max)
    for seed in range(3):
        case = scenario(seed)
        before = swarm_velocities(*case, free)
        after = swarm_velocities(*case, limited)
        assert np.all(speeds(after.u) <= v_max * (1 + ROUNDING))
        too_fast = speeds(before.u) > v_max
        assert np.array_equal(after.saturated, too_fast)
        assert after.u[~too_fast].tobytes() == before.u[~too_fast].tobytes()
        np.testing.assert_allclose(speeds(after.u[too_fast]), v_max, rtol=ROUNDING)
        assert after.u.tobytes() == (np.cumsum(after.terms, axis=1)[:, -1] + 0.0).tobytes()  # in stack order
        for r in np.flatnonzero(too_fast):
            assert_hierarchy(before.terms[r], after.terms[r], v_max)


def assert_hierarchy(before: np.ndarray, after: np.ndarray, v_max: float) -> None:
    """Terms above the scaled one are untouched, it is shrunk along itself, those below are dropped, and
    it is the lowest one whose higher terms fit within v_max."""
    k = scaled_level(before, after)
    assert k < len(before)
    assert np.all(after[k + 1 :] == 0.0)
    s = np.linalg.norm(after[k]) / np.linalg.norm(before[k])
    assert 0.0 <= s < 1.0
    np.testing.assert_allclose(after[k], s * before[k], rtol=1e-12, atol=1e-15)
    partial = np.concatenate([[0.0], speeds(np.cumsum(before, axis=0))])
    assert partial[k] <= v_max * (1 + ROUNDING)
    assert np.all(partial[k + 1 :] > v_max)
    if speeds(before[0]) <= v_max:
        assert np.array_equal(after[0], before[0])  # the highest task is kept whenever it fits


def random_terms(seed: int, count: int) -> np.ndarray:
    """(8, count, 2) task terms of magnitudes between 0.01 and 10 m/s."""
    rng = np.random.default_rng(seed)
    return rng.normal(size=(8, count, 2)) * rng.uniform(0.01, 10.0, size=(8, count, 1))


@given(seed=st.integers(0, 2**32 - 1), count=st.integers(1, 5), v_max=st.floats(0.01, 20.0))
@settings(derandomize=True, max_examples=200, deadline=None)
def test_saturation_for_any_terms(seed: int, count: int, v_max: float) -> None:
    terms = random_terms(seed, count)
    scaled, saturated = saturate(terms, v_max)
    u = np.cumsum(scaled, axis=1)[:, -1]
    assert np.all(speeds(u) <= v_max * (1 + ROUNDING))
    assert np.array_equal(saturated, speeds(np.cumsum(terms, axis=1)[:, -1]) > v_max)
    for r in range(len(terms)):
        if saturated[r]:
            assert speeds(u[r]) == pytest.approx(v_max, rel=ROUNDING)
            assert_hierarchy(terms[r], scaled[r], v_max)
        else:
            assert scaled[r].tobytes() == terms[r].tobytes()


def test_no_limit_by_default() -> None:
    out = swarm_velocities(*scenario(0), ControllerParams(lambda_g=5.0))
    assert speeds(out.u).max() > 10.0 and not out.saturated.any()
