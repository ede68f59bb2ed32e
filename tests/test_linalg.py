"""Closed-form 2x2 linear algebra: sums in index order, pseudo-inverses and projectors."""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nsb_swarm.agent import linalg
from nsb_swarm.agent.linalg import Sym2, Vec2

DAMPING = 1e-3
TOLERANCE = 1e-6
MODES = ("svd", "dls")
seeds = st.integers(min_value=0, max_value=2**32 - 1)


def random_jacobians(rng: np.random.Generator, batch: int, rows: int, rank: int) -> np.ndarray:
    """(batch, rows, 2) Jacobians of the given rank (0, 1 or 2), some rows unit vectors, some zero."""
    J = rng.normal(size=(batch, rows, 2)) * rng.uniform(0.1, 10.0, size=(batch, rows, 1))
    if rank == 1:
        direction = rng.normal(size=(batch, 1, 2))
        J = direction * rng.normal(size=(batch, rows, 1))
    if rank == 0:
        J = np.zeros_like(J)
    J[:, rng.random(rows) < 0.3] = 0.0  # padding rows add nothing to the Gram matrix
    return J


def gram(J: np.ndarray) -> Sym2:
    return linalg.gram_of_rows(J[..., 0], J[..., 1])


class Inverse(NamedTuple):
    pinv: Sym2
    projector: Sym2


def inverse(J: np.ndarray, mode: str) -> Inverse:
    G = gram(J)
    return Inverse(
        linalg.pseudo_inverse(G, mode, TOLERANCE, DAMPING), linalg.projector(G, mode, TOLERANCE, DAMPING)
    )


def sequential(values: np.ndarray) -> float:
    return functools.reduce(lambda a, b: a + b, values.tolist(), 0.0)


@pytest.mark.parametrize("width", [1, 7, 300])
def test_ordered_sum_adds_in_index_order(width: int) -> None:
    rng = np.random.default_rng(width)
    values = rng.normal(size=(width, 50)) * 10.0 ** rng.integers(-8, 8, size=(width, 50))
    total = linalg.ordered_sum(values)
    expected = np.array([sequential(row) for row in values])
    assert total.tobytes() == expected.tobytes()


def test_ordered_sum_is_the_same_alone_and_in_a_wide_batch() -> None:
    rng = np.random.default_rng(1)
    values = rng.normal(size=(400, 333)) * 10.0 ** rng.integers(-6, 6, size=(400, 333))
    wide = linalg.ordered_sum(values)
    alone = np.concatenate([linalg.ordered_sum(values[r : r + 1]) for r in range(400)])
    assert wide.tobytes() == alone.tobytes()
    across = linalg.ordered_sum(np.ascontiguousarray(values.T), axis=0)
    assert across.tobytes() == wide.tobytes()


@pytest.mark.parametrize("width", [1, 300])
def test_zeros_anywhere_change_no_bit(width: int) -> None:
    rng = np.random.default_rng(2)
    values = rng.normal(size=(width, 40))
    values[:, ::7] = -0.0
    padded = np.zeros((width, 100))
    padded[:, rng.permutation(100)[:60]] = -0.0
    slots = np.sort(rng.permutation(100)[:40])
    padded[:, slots] = values
    assert linalg.ordered_sum(padded).tobytes() == linalg.ordered_sum(values).tobytes()


def test_sum_of_negative_zeros_is_positive_zero() -> None:
    for width in (1, 300):
        total = linalg.ordered_sum(np.full((width, 5), -0.0))
        assert not np.signbit(total).any()


def test_ordered_sum_of_an_empty_axis_is_zero() -> None:
    assert np.array_equal(linalg.ordered_sum(np.zeros((3, 0))), np.zeros(3))
    assert np.array_equal(linalg.ordered_sum(np.zeros((3, 0, 2)), axis=1), np.zeros((3, 2)))


@pytest.mark.parametrize("rank", [0, 1, 2])
def test_eigenvalues_match_lapack(rank: int) -> None:
    J = random_jacobians(np.random.default_rng(rank), 200, 4, rank)
    G = gram(J)
    l1, l2 = linalg.eigenvalues(G)
    reference = np.linalg.eigvalsh(linalg.as_matrices(G))
    scale = np.maximum(reference[:, 1], 1e-300)
    np.testing.assert_allclose(l1, reference[:, 1], rtol=1e-13, atol=0.0)
    np.testing.assert_allclose(l2 / scale, np.maximum(reference[:, 0], 0.0) / scale, rtol=0.0, atol=1e-13)
    assert np.all(l1 >= l2) and np.all(l2 >= 0.0)


@pytest.mark.parametrize("rank", [0, 1, 2])
@pytest.mark.parametrize("rows", [1, 2, 5])
def test_svd_mode_is_the_moore_penrose_pseudo_inverse(rank: int, rows: int) -> None:
    rng = np.random.default_rng(10 * rank + rows)
    J = random_jacobians(rng, 100, rows, rank)
    v = rng.normal(size=(100, rows))
    inv = inverse(J, "svd")
    JTv = linalg.transpose_times(J[..., 0], J[..., 1], v)
    ours = np.stack(linalg.matvec(inv.pinv, JTv), -1)
    J_pinv = np.linalg.pinv(J, rcond=TOLERANCE)
    expected = np.einsum("bij,bj->bi", J_pinv, v)
    scale = np.linalg.norm(expected, axis=-1, keepdims=True) + 1e-300
    np.testing.assert_allclose(ours / scale, expected / scale, rtol=0.0, atol=1e-10)
    np.testing.assert_allclose(linalg.as_matrices(inv.projector), J_pinv @ J, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("rank", [1, 2])
@pytest.mark.parametrize("rows", [1, 2, 5])
def test_dls_mode_is_damped_least_squares(rows: int, rank: int) -> None:
    rng = np.random.default_rng(rows)
    J = random_jacobians(rng, 100, rows, rank)
    inv = inverse(J, "dls")
    JJt = J @ np.swapaxes(J, 1, 2) + DAMPING**2 * np.eye(rows)
    J_dls = np.swapaxes(J, 1, 2) @ np.linalg.inv(JJt)  # J^T (J J^T + k^2 I)^-1
    v = rng.normal(size=(100, rows))
    ours = np.stack(linalg.matvec(inv.pinv, linalg.transpose_times(J[..., 0], J[..., 1], v)), -1)
    expected = np.einsum("bij,bj->bi", J_dls, v)
    # Forming G = J^T J and J^T v rounds by about eps ||J||^2 and eps ||J|| ||v||; solving with
    # (G + k^2 I)^-1 amplifies both by up to 1 / k^2: the standard perturbation bound, with margin.
    eps = np.finfo(float).eps
    norm_J = np.linalg.norm(J, axis=(1, 2))
    norm_x = np.linalg.norm(expected, axis=1)
    bound = 16 * eps * (norm_J**2 * norm_x + norm_J * np.linalg.norm(v, axis=1)) / DAMPING**2
    assert np.all(np.linalg.norm(ours - expected, axis=1) <= bound + 1e-300)
    P_error = np.abs(linalg.as_matrices(inv.projector) - J_dls @ J).max(axis=(1, 2))
    assert np.all(P_error <= 16 * eps * (norm_J**2 + 1.0) / DAMPING**2)


def damped_bound(J: np.ndarray) -> np.ndarray:
    """The largest deviation of a damped projector from a true one: k^2 / (s_min^2 + k^2) over the
    nonzero singular values s (eigenvalues of J^+ J are s^2 / (s^2 + k^2))."""
    s = np.linalg.svd(J, compute_uv=False)
    s_min = np.where(s > 1e-6 * s[:, :1], s, np.inf).min(axis=1)
    return DAMPING**2 / (s_min**2 + DAMPING**2)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("rank", [0, 1, 2])
def test_null_projector_annihilates_J_and_is_idempotent(mode: str, rank: int) -> None:
    rng = np.random.default_rng(rank)
    J = random_jacobians(rng, 200, 3, rank)
    N = np.eye(2) - linalg.as_matrices(inverse(J, mode).projector)
    scale = np.linalg.norm(J, axis=(1, 2)) + 1e-300
    annihilation = np.abs(J @ N).max(axis=(1, 2)) / scale
    idempotence = np.abs(N @ N - N).max(axis=(1, 2))
    bound = 1e-12 if mode == "svd" else damped_bound(J) * (1 + 1e-6) + 1e-12
    assert np.all(annihilation <= bound)
    assert np.all(idempotence <= bound)


@given(seed=seeds, rows=st.integers(1, 6), rank=st.integers(0, 2), mode=st.sampled_from(MODES))
@settings(derandomize=True, max_examples=60, deadline=None)
def test_projector_properties_hold_for_any_jacobian(seed: int, rows: int, rank: int, mode: str) -> None:
    rng = np.random.default_rng(seed)
    J = random_jacobians(rng, 20, rows, rank)
    P = linalg.as_matrices(inverse(J, mode).projector)
    N = np.eye(2) - P
    assert np.array_equal(P, np.swapaxes(P, 1, 2))
    scale = np.linalg.norm(J, axis=(1, 2)) + 1e-300
    bound = 1e-12 if mode == "svd" else damped_bound(J) * (1 + 1e-6) + 1e-12
    assert np.all(np.abs(J @ N).max(axis=(1, 2)) / scale <= bound)
    assert np.all(np.abs(N @ N - N).max(axis=(1, 2)) <= bound)


@pytest.mark.parametrize("mode", MODES)
def test_zero_gram_gives_exact_zeros(mode: str) -> None:
    inv = inverse(np.zeros((4, 1, 2)), mode)
    assert np.all(linalg.as_matrices(inv.projector) == 0.0)
    v = Vec2(np.arange(4.0), -np.arange(4.0))
    kept = linalg.null_apply(inv.projector, v)
    assert kept.x.tobytes() == v.x.tobytes() and kept.y.tobytes() == v.y.tobytes()
    if mode == "svd":
        assert np.all(linalg.as_matrices(inv.pinv) == 0.0)


def test_full_rank_projector_is_exactly_the_identity() -> None:
    J = random_jacobians(np.random.default_rng(3), 50, 2, 2)
    J[:, :, :] = np.where(np.abs(J) < 1e-3, 1.0, J)  # keep well away from rank 1
    inv = inverse(J, "svd")
    assert np.all(linalg.as_matrices(inv.projector) == np.eye(2))
    v = Vec2(np.ones(50), np.full(50, -3.0))
    kept = linalg.null_apply(inv.projector, v)
    assert np.all(kept.x == 0.0) and np.all(kept.y == 0.0)


def test_cut_off_drops_a_tiny_singular_value() -> None:
    # Rows at an angle of 1e-8 rad: s2 / s1 ~ 1e-8 < 1e-6, so the svd mode sees rank 1.
    angle = 1e-8
    J = np.array([[[1.0, 0.0], [np.cos(angle), np.sin(angle)]]])
    P = linalg.as_matrices(inverse(J, "svd").projector)[0]
    np.testing.assert_allclose(P, [[1.0, 0.0], [0.0, 0.0]], atol=1e-8)
    assert np.isclose(np.trace(P), 1.0, atol=1e-12)


def test_unknown_mode_is_rejected() -> None:
    for function in (linalg.pseudo_inverse, linalg.projector):
        with pytest.raises(ValueError, match="pseudo-inverse mode"):
            function(gram(np.zeros((1, 1, 2))), "qr", TOLERANCE, DAMPING)


# --- One robot's scalars: Python arithmetic, numpy's bits --------------------------------------------

EDGE_VALUES = (0.0, -0.0, 1.0, -1.0, 1e-300, -1e-300, 5e-324, 1e300, 0.1, 3.0, -7.25)


def scalar_grams(seed: int) -> list[Sym2]:
    """Gram matrices of every rank, of one robot each (Python floats): from random Jacobians, from edge
    values (signed zeros, subnormals, huge entries) and from near rank-1 pairs close to the cut-off."""
    rng = np.random.default_rng(seed)
    grams = []
    for rank in (0, 1, 2):
        J = random_jacobians(rng, 20, 3, rank)
        g = gram(J)
        grams += [Sym2(float(g.xx[b]), float(g.xy[b]), float(g.yy[b])) for b in range(20)]
    grams += [Sym2(a, b, c) for a in EDGE_VALUES[:6] for b in EDGE_VALUES[:6] for c in (0.0, 1.0)]
    for angle in (1e-9, 1e-7, 1e-6, 1e-5, 1e-3):
        rows = np.array([[1.0, 0.0], [np.cos(angle), np.sin(angle)]])
        g = linalg.gram_of_rows(rows[:, 0], rows[:, 1])
        grams.append(Sym2(g.xx, g.xy, g.yy))
    return grams


def as_stack(value, shape: tuple[int, ...]):
    """A scalar as an array of ``shape`` (the numpy path), recursively through Sym2/Vec2 tuples."""
    if isinstance(value, tuple):
        return type(value)(*(as_stack(item, shape) for item in value))
    return np.full(shape, value)


def same_bits(scalar, stacked) -> bool:
    if isinstance(scalar, tuple):
        return all(same_bits(a, b) for a, b in zip(scalar, stacked, strict=True))
    assert type(scalar) in (float, bool), f"the scalar path returned a {type(scalar).__name__}"
    return np.asarray(scalar, dtype=float).tobytes() == np.asarray(stacked, dtype=float).reshape(()).tobytes()


# The edge values over- and underflow on purpose (inf and nan, with numpy's warnings, on both paths).
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("shape", [(), (1,)])
@pytest.mark.parametrize("mode", MODES)
def test_closed_forms_on_python_floats_have_numpys_bits(mode: str, shape: tuple[int, ...]) -> None:
    v = Vec2(0.3, -2.0)
    for g in scalar_grams(5):
        for function in (linalg.pseudo_inverse, linalg.projector):
            scalar = function(g, mode, TOLERANCE, DAMPING)
            stacked = function(as_stack(g, shape), mode, TOLERANCE, DAMPING)
            assert same_bits(scalar, stacked), (function.__name__, g)
        scalar_kept = linalg.null_apply(linalg.projector(g, mode, TOLERANCE, DAMPING), v)
        stacked_kept = linalg.null_apply(linalg.projector(as_stack(g, shape), mode, TOLERANCE, DAMPING), v)
        assert same_bits(scalar_kept, stacked_kept), g
        assert same_bits(linalg.eigenvalues(g), linalg.eigenvalues(as_stack(g, shape))), g


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_primitives_on_python_scalars_have_numpys_bits() -> None:
    for x in (*EDGE_VALUES, float("nan"), float("inf"), -float("inf")):
        assert same_bits(linalg.clamp_at_zero(x), np.maximum(np.float64(x), 0.0))
        if not x < 0.0:
            assert same_bits(linalg.sqrt(x), np.sqrt(np.float64(x)))
        for d in EDGE_VALUES:
            for valid in (True, False):
                if valid and d == 0.0:
                    continue
                expected = linalg.safe_divide(np.float64(x), np.array(d), np.array(valid))
                assert same_bits(linalg.safe_divide(x, d, valid), expected), (x, d, valid)
    for a in (False, True):
        for b in (False, True):
            assert linalg.and_not(a, b) is bool(np.array(a) & ~np.array(b))
            assert same_bits(linalg.as_float(b), np.array(b).astype(float))


@pytest.mark.parametrize("width", [1, 2, 20, 300])
def test_one_robots_sum_is_a_python_float_with_the_batch_bits(width: int) -> None:
    rng = np.random.default_rng(width)
    values = rng.normal(size=(4, width)) * 10.0 ** rng.integers(-8, 8, size=(4, width))
    values[0] = -0.0  # a sum of negative zeros is +0.0 on every path
    batch = linalg.ordered_sum(values)
    for row, expected in zip(values, batch, strict=True):
        alone = linalg.ordered_sum(row)
        assert type(alone) is float and np.float64(alone).tobytes() == expected.tobytes()
