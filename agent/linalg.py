"""Closed-form linear algebra of the plane, exact across batch sizes.

Every Jacobian of a robot in the plane has two columns, so its Gram matrix G = J^T J is a symmetric
positive semi-definite 2x2 matrix, and everything NSB needs from J follows from G alone:

    J^+ v = G^+ (J^T v),        J^+ J = G^+ G (the projector onto the row space of J).

The functions here evaluate those closed forms with elementwise IEEE operations only (+ - * / sqrt and
comparisons). No LAPACK routine is called: a stacked np.linalg call may round differently from a single
one, while an elementwise formula gives every robot the same bits whether it is computed alone or in a
batch of a thousand. Stacks of matrices are held as their three components (``Sym2``), each an array of
any common shape (the leading robot axis and whatever follows).

One robot evaluated alone has no robot axis, and its per-robot values are then plain Python floats and
bools: the elementwise primitives below (``sqrt``, ``divide``, ``clamp_at_zero``, ``safe_divide``,
``and_not``, ``as_float``) compute those with Python arithmetic, which performs the same IEEE 754 binary64
operations as numpy (correctly rounded + - * / and sqrt, no fused multiply-add) several times faster than
numpy does on scalars. Anything else (arrays, numpy scalars, 0-d arrays) takes the numpy path, so the
formulas are written once and a mixture of both kinds is still exact.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class Sym2(NamedTuple):
    """A stack of symmetric 2x2 matrices [[xx, xy], [xy, yy]]; the three components share one shape."""

    xx: np.ndarray
    xy: np.ndarray
    yy: np.ndarray


class Vec2(NamedTuple):
    """A stack of plane vectors (x, y); the two components share one shape."""

    x: np.ndarray
    y: np.ndarray


PINV_MODES = ("svd", "dls")
"""Pseudo-inverse modes: rank-revealing cut-off on the singular values, or damped least squares."""


def ordered_sum(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """Sum along ``axis`` strictly in index order, starting from +0.0.

    np.sum adds pairwise in blocks whose layout depends on the array's shape and strides, so the same
    numbers can round differently in a batch and alone. Here every sum is ((0 + x_0) + x_1) + ...,
    whatever the shape. Seeding with +0.0 makes entries that are exactly zero (of either sign) change
    nothing wherever they sit, so padding a reduction with zeros never alters its bits.

    Three evaluations of that same order: a Python loop for a single row (one robot's sum, returned as
    a Python float), a cumulative sum for narrow stacks, a loop over the summed axis, vectorised across
    the rest, for wide ones (a whole swarm), where it is several times faster. They give identical bits;
    the + 0.0 after the cumulative sum turns a sum of negative zeros into +0.0, as the seed does in the
    loops.

    Args:
        values: finite numbers; masked entries must already be exactly zero.
        axis: the axis to reduce.

    Returns:
        The sums, with ``axis`` removed (zeros when the axis is empty); a Python float for a 1-d input.
    """
    length = values.shape[axis]
    if length == 0:
        return np.zeros(np.delete(values.shape, axis))
    if values.ndim == 1:  # one robot's sum: the same additions on Python floats, a Python float
        total = 0.0
        for value in values.tolist():
            total += value
        return total
    if values.size < _LOOP_MIN_WIDTH * length:
        return np.cumsum(values, axis=axis).take(-1, axis=axis) + 0.0
    rows = np.moveaxis(values, axis, 0)
    total = np.zeros(rows.shape[1:])
    for row in rows:
        total += row
    return total


_LOOP_MIN_WIDTH = 256
"""Sums over this many independent lanes or more run as a loop over the summed axis (measured)."""


def gram_of_rows(jx: np.ndarray, jy: np.ndarray) -> Sym2:
    """Gram matrix J^T J of Jacobians whose rows are (jx, jy) along the last axis.

    Args:
        jx: first column of J, shape (..., rows); rows that are not in the task hold exactly 0.
        jy: second column of J, same shape.

    Returns:
        J^T J for each leading index, summed over the rows in index order.
    """
    return Sym2(ordered_sum(jx * jx), ordered_sum(jx * jy), ordered_sum(jy * jy))


def transpose_times(jx: np.ndarray, jy: np.ndarray, v: np.ndarray) -> Vec2:
    """J^T v for Jacobians with rows (jx, jy) along the last axis and one task value per row.

    Args:
        jx: first column of J, shape (..., rows).
        jy: second column of J, same shape.
        v: task-space values, same shape (0 on rows that are not in the task).

    Returns:
        J^T v for each leading index, summed over the rows in index order.
    """
    return Vec2(ordered_sum(jx * v), ordered_sum(jy * v))


def outer(x: np.ndarray, y: np.ndarray) -> Sym2:
    """The Gram matrix n n^T of a single row n = (x, y)."""
    return Sym2(x * x, x * y, y * y)


def add(a: Sym2, b: Sym2) -> Sym2:
    """Elementwise sum of two stacks of symmetric matrices."""
    return Sym2(a.xx + b.xx, a.xy + b.xy, a.yy + b.yy)


def matvec(m: Sym2, v: Vec2) -> Vec2:
    """The product M v for each entry of the stacks."""
    return Vec2(m.xx * v.x + m.xy * v.y, m.xy * v.x + m.yy * v.y)


def null_apply(projector: Sym2, v: Vec2) -> Vec2:
    """(I - P) v: the part of v that the projector P leaves to lower-priority tasks.

    Written as v - P v so that P = 0 returns v bit for bit and P = I returns exactly 0.
    """
    pv = matvec(projector, v)
    return Vec2(v.x - pv.x, v.y - pv.y)


def determinant(g: Sym2) -> np.ndarray:
    """det G, clamped at 0: a PSD Gram matrix has none below, only rounding puts it there."""
    return clamp_at_zero(g.xx * g.yy - g.xy * g.xy)


def eigenvalues(g: Sym2) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues l1 >= l2 >= 0 of symmetric PSD 2x2 matrices (the squared singular values of J).

    l1 = m + sqrt(h^2 + xy^2) with m, h the half sum and half difference of the diagonal has no
    cancellation; l2 = det / l1 avoids the cancellation of m - sqrt(...) when G is nearly rank 1.
    """
    l1, l2, _ = _eigen(g)
    return l1, l2


def _eigen(g: Sym2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """l1, l2 (see ``eigenvalues``) and det G."""
    half_sum = 0.5 * (g.xx + g.yy)
    half_diff = 0.5 * (g.xx - g.yy)
    l1 = half_sum + sqrt(half_diff * half_diff + g.xy * g.xy)
    det = determinant(g)
    return l1, safe_divide(det, l1, l1 > 0.0), det


class _Spectrum(NamedTuple):
    """Eigenvalues of G, its determinant, and its rank under the relative singular-value cut-off."""

    l1: np.ndarray
    l2: np.ndarray
    det: np.ndarray
    full_rank: np.ndarray
    rank_one: np.ndarray


def _spectrum(g: Sym2, tolerance: float) -> _Spectrum:
    """See ``eigenvalues``; s_2 = sqrt(l2) < tolerance * s_1 counts as zero, i.e. l2 < tolerance^2 l1."""
    l1, l2, det = _eigen(g)
    nonzero = l1 > 0.0
    full_rank = nonzero & (l2 >= tolerance * tolerance * l1)
    return _Spectrum(l1, l2, det, full_rank, and_not(nonzero, full_rank))


def _top_projector(g: Sym2, spectrum: _Spectrum, scale: np.ndarray) -> Sym2:
    """(G - l2 I) * scale, which is P1 (l1 - l2) * scale; exactly 0 wherever ``scale`` is 0."""
    return Sym2((g.xx - spectrum.l2) * scale, g.xy * scale, (g.yy - spectrum.l2) * scale)


def svd_pinv(g: Sym2, tolerance: float) -> Sym2:
    """G^+ with a relative cut-off, so that J^+ v = G^+ (J^T v) is the Moore-Penrose pseudo-inverse.

    A singular value s_2 below ``tolerance`` * s_1 counts as zero, as in np.linalg.pinv with
    rcond = tolerance. Rank 2: G^-1 = adj(G) / det G. Rank 1: P1 / l1 with P1 = (G - l2 I) / (l1 - l2),
    the spectral projector of l1. Rank 0: exactly 0. The three cases are disjoint, so the result is their
    sum, each exactly 0 outside its own case.

    The cut-off compares eigenvalues of G, l2 < tolerance^2 l1, and those carry absolute rounding errors
    of about 1e-16 l1, so tolerances below about 1e-7 cannot be resolved.

    Args:
        g: Gram matrices J^T J.
        tolerance: relative singular-value cut-off, in (0, 1).

    Returns:
        G^+.
    """
    spectrum = _spectrum(g, tolerance)
    inv_det = safe_divide(1.0, spectrum.det, spectrum.full_rank)
    top = _top_projector(
        g, spectrum, safe_divide(1.0, (spectrum.l1 - spectrum.l2) * spectrum.l1, spectrum.rank_one)
    )
    return Sym2(g.yy * inv_det + top.xx, top.xy - g.xy * inv_det, g.xx * inv_det + top.yy)


def svd_projector(g: Sym2, tolerance: float) -> Sym2:
    """J^+ J, the projector onto the row space of J, with the cut-off of ``svd_pinv``.

    Rank 2: exactly I. Rank 1: P1 = (G - l2 I) / (l1 - l2). Rank 0: exactly 0.

    Args:
        g: Gram matrices J^T J.
        tolerance: relative singular-value cut-off, in (0, 1).

    Returns:
        J^+ J.
    """
    spectrum = _spectrum(g, tolerance)
    top = _top_projector(g, spectrum, safe_divide(1.0, spectrum.l1 - spectrum.l2, spectrum.rank_one))
    identity_part = as_float(spectrum.full_rank)
    return Sym2(top.xx + identity_part, top.xy, top.yy + identity_part)


def dls_pinv(g: Sym2, damping: float) -> Sym2:
    """Damped least squares: J^+ = J^T (J J^T + k^2 I)^-1 = (G + k^2 I)^-1 J^T, so this returns
    (G + k^2 I)^-1 = adj(A) / det A with A = G + k^2 I.

    Args:
        g: Gram matrices J^T J.
        damping: the damping factor k (same units as the entries of J).

    Returns:
        (G + k^2 I)^-1.
    """
    k2 = damping * damping
    inv_det = divide(1.0, _damped_determinant(g, k2))
    return Sym2((g.yy + k2) * inv_det, -g.xy * inv_det, (g.xx + k2) * inv_det)


def dls_projector(g: Sym2, damping: float) -> Sym2:
    """The damped projector (G + k^2 I)^-1 G = [[det G + k^2 xx, k^2 xy], [k^2 xy, det G + k^2 yy]] / det A:
    symmetric, exactly 0 for G = 0, and free of the cancellation of I - k^2 A^-1.

    Args:
        g: Gram matrices J^T J.
        damping: the damping factor k (same units as the entries of J).

    Returns:
        (G + k^2 I)^-1 G.
    """
    k2 = damping * damping
    det_g = determinant(g)
    inv_det = divide(1.0, _damped_determinant(g, k2))
    return Sym2((det_g + k2 * g.xx) * inv_det, k2 * g.xy * inv_det, (det_g + k2 * g.yy) * inv_det)


def _damped_determinant(g: Sym2, k2: float) -> np.ndarray:
    """det (G + k^2 I) = det G + k^2 trace G + k^4, positive for k > 0."""
    return determinant(g) + k2 * (g.xx + g.yy) + k2 * k2


def pseudo_inverse(g: Sym2, mode: str, tolerance: float, damping: float) -> Sym2:
    """The operator P with J^+ v = P (J^T v) in the chosen mode.

    Args:
        g: Gram matrices J^T J.
        mode: ``"svd"`` (see ``svd_pinv``) or ``"dls"`` (see ``dls_pinv``).
        tolerance: relative singular-value cut-off of the svd mode.
        damping: damping factor k of the dls mode.

    Returns:
        G^+ or (G + k^2 I)^-1.

    Raises:
        ValueError: for an unknown mode.
    """
    if mode == "svd":
        return svd_pinv(g, tolerance)
    if mode == "dls":
        return dls_pinv(g, damping)
    raise ValueError(f"unknown pseudo-inverse mode {mode!r}; expected one of {PINV_MODES}")


def projector(g: Sym2, mode: str, tolerance: float, damping: float) -> Sym2:
    """J^+ J in the chosen mode (arguments as for ``pseudo_inverse``).

    Raises:
        ValueError: for an unknown mode.
    """
    if mode == "svd":
        return svd_projector(g, tolerance)
    if mode == "dls":
        return dls_projector(g, damping)
    raise ValueError(f"unknown pseudo-inverse mode {mode!r}; expected one of {PINV_MODES}")


def as_matrices(m: Sym2) -> np.ndarray:
    """The stack as ordinary arrays of shape (..., 2, 2), for inspection and tests."""
    return np.stack([np.stack([m.xx, m.xy], -1), np.stack([m.xy, m.yy], -1)], -2)


def zeros(shape: tuple[int, ...]) -> np.ndarray | float:
    """Exactly +0.0 for a per-robot quantity of ``shape``: a Python float without a robot axis (shape
    ()), an array of zeros with one."""
    return np.zeros(shape) if shape else 0.0


def safe_divide(numerator: np.ndarray | float, denominator: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """numerator / denominator where ``valid``, exactly +0.0 elsewhere, without a division warning.

    Args:
        numerator: dividends, of the denominator's shape or broadcastable to it.
        denominator: divisors, nonzero and finite where ``valid``.
        valid: bool, broadcastable to the denominator's shape (a Python bool: one robot's scalars).

    Returns:
        The quotients, of the denominator's shape.
    """
    if type(valid) is bool:
        return divide(numerator, denominator) if valid else 0.0
    return np.divide(numerator, denominator, out=np.zeros(np.shape(denominator)), where=valid)


def divide(numerator: np.ndarray | float, denominator: np.ndarray | float) -> np.ndarray | float:
    """numerator / denominator with IEEE results (inf or nan, and numpy's warning) for a zero divisor,
    where Python's own float division would raise."""
    if type(denominator) is float and denominator == 0.0:
        return float(np.divide(np.float64(numerator), denominator))
    return numerator / denominator


def sqrt(x: np.ndarray | float) -> np.ndarray | float:
    """The square root, correctly rounded: math.sqrt for a Python float, np.sqrt otherwise."""
    return math.sqrt(x) if type(x) is float else np.sqrt(x)


def clamp_at_zero(x: np.ndarray | float) -> np.ndarray | float:
    """np.maximum(x, 0.0), with its very results on a Python float: +0.0 for -0.0, nan kept."""
    if type(x) is float:
        return x if x > 0.0 or x != x else 0.0
    return np.maximum(x, 0.0)


def and_not(a: np.ndarray | bool, b: np.ndarray | bool) -> np.ndarray | bool:
    """a and not b, elementwise (Python bools stay bools: ~True is -2, not False)."""
    if type(b) is bool:
        return bool(a) and not b
    return a & ~b


def as_float(flag: np.ndarray | bool) -> np.ndarray | float:
    """1.0 where ``flag``, 0.0 elsewhere."""
    if type(flag) is bool:
        return float(flag)
    return flag.astype(float)
