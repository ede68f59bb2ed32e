"""The attraction/repulsion function mu of the swarm task (eqs. 12-13): evaluation and analysis.

``mu_value`` is what the controller calls on every robot pair; it uses only elementwise operations, exp
and np.interp, so a pair gets the same bits in a batch as alone. The rest describes a mu: its zero
sigma*, its support, its sector bounds, and whether a fuzzy rule base has the shape eq. 13 requires.
"""

from __future__ import annotations

import math

import numpy as np

from nsb_swarm.agent.params import FuzzyMu, GaziPassinoMu, Mu

SECTOR_GRID_POINTS = 100_001
"""Samples over the range used by ``sector_bounds`` for the smooth (Gazi-Passino) function."""


def mu_value(mu: Mu, sigma: np.ndarray) -> np.ndarray:
    """mu(sigma) at inter-robot distances sigma (metres), in metres per second.

    Positive values attract (towards the neighbour), negative values repel.

    Args:
        mu: the interaction function.
        sigma: distances, metres, any shape.

    Returns:
        mu at every distance, same shape.
    """
    if isinstance(mu, FuzzyMu):
        # Complementary triangular sets with singleton outputs defuzzify to linear interpolation.
        return np.interp(sigma - mu.sigma_star, mu.centres, mu.outputs)
    return sigma * (mu.a - mu.b * np.exp(-(sigma * sigma) / mu.c))


def gazi_passino_sigma_star(mu: GaziPassinoMu) -> float:
    """The zero sigma* = sqrt(c ln(b / a)) of a Gazi-Passino function, metres."""
    return math.sqrt(mu.c * math.log(mu.b / mu.a))


def sigma_star(mu: Mu) -> float:
    """The desired inter-robot distance sigma* of any mu (where mu changes sign), metres."""
    if isinstance(mu, FuzzyMu):
        return mu.sigma_star
    return gazi_passino_sigma_star(mu)


def mu_support(mu: Mu) -> float:
    """Distance in metres beyond which mu is exactly 0 (inf when attraction never ends)."""
    if isinstance(mu, FuzzyMu):
        return mu.sigma_star + mu.centres[-1]
    return math.inf


def sector_bounds(mu: Mu, sigma_range: tuple[float, float]) -> tuple[float, float]:
    """The tightest k1, k2 with k1 e <= mu <= k2 e, e = sigma - sigma*, for sigma in the range.

    The stability argument needs 0 < k1 <= k2 (Nga and Lan, eq. 25). k1 and k2 are the infimum and
    supremum of mu / e, whose limit at e = 0 is the slope mu'(sigma*). For a valid fuzzy mu they are
    exact: mu / e is monotone on each linear piece (and constant on the two pieces that meet at e = 0),
    so the range ends and the rule centres inside it are enough. For Gazi-Passino they are taken on a grid
    of ``SECTOR_GRID_POINTS`` samples plus the limit at sigma*. A Gazi-Passino mu has mu(0) = 0, so its
    k1 goes to 0 as the range reaches down to 0.

    Args:
        mu: the interaction function.
        sigma_range: (low, high) distances in metres, 0 <= low < high; the bounds are those of the
            closure of the range.

    Returns:
        (k1, k2) in 1/s.

    Raises:
        ValueError: if the range is empty or negative.
    """
    low, high = sigma_range
    if not 0.0 <= low < high:
        raise ValueError(f"sigma_range must satisfy 0 <= low < high, got {sigma_range}")
    ratios = _fuzzy_ratios(mu, low, high) if isinstance(mu, FuzzyMu) else _gazi_passino_ratios(mu, low, high)
    return float(np.min(ratios)), float(np.max(ratios))


def validate_mu(mu: Mu) -> None:
    """Check that a mu has the shape eq. 13 and the text require.

    Args:
        mu: the interaction function.

    Raises:
        ValueError: naming the first rule that is broken.
    """
    if isinstance(mu, FuzzyMu):
        _validate_fuzzy(mu)
    elif isinstance(mu, GaziPassinoMu):
        _validate_gazi_passino(mu)
    else:
        raise ValueError(f"unknown mu type {type(mu).__name__}")


def _fuzzy_ratios(mu: FuzzyMu, low: float, high: float) -> np.ndarray:
    """mu / e at the range ends and at the rule centres strictly inside, all with e != 0."""
    errors = np.array([low, high]) - mu.sigma_star
    centres = np.asarray(mu.centres)
    inside = centres[(centres > errors[0]) & (centres < errors[1])]
    errors = np.concatenate([errors, inside])
    errors = errors[errors != 0.0]
    return np.interp(errors, mu.centres, mu.outputs) / errors


def _gazi_passino_ratios(mu: GaziPassinoMu, low: float, high: float) -> np.ndarray:
    """mu / e on a grid over [low, high] and its limit at sigma*, leaving out e too small to divide by."""
    star = gazi_passino_sigma_star(mu)
    sigma = np.linspace(low, high, SECTOR_GRID_POINTS)
    error = sigma - star
    keep = np.abs(error) > 1e-6 * star
    ratios = mu_value(mu, sigma[keep]) / error[keep]
    if low <= star <= high:
        # d/dsigma [sigma (a - b exp(-sigma^2 / c))] at sigma*, where b exp(-sigma*^2 / c) = a.
        ratios = np.append(ratios, 2.0 * star * star * mu.a / mu.c)
    return ratios


def _validate_fuzzy(mu: FuzzyMu) -> None:
    """The rule-base checks of ``validate_mu``."""
    centres, outputs = mu.centres, mu.outputs
    if not math.isfinite(mu.sigma_star) or mu.sigma_star <= 0.0:
        raise ValueError(f"sigma_star must be a positive distance, got {mu.sigma_star}")
    if len(centres) != len(outputs):
        raise ValueError(f"{len(centres)} centres but {len(outputs)} outputs: one output per rule")
    if not all(math.isfinite(v) for v in (*centres, *outputs)):
        raise ValueError("centres and outputs must be finite")
    if any(b <= a for a, b in zip(centres[:-1], centres[1:], strict=True)):
        raise ValueError(f"centres must be strictly increasing, got {centres}")
    if 0.0 not in centres:
        raise ValueError(f"one centre must be 0 (e = 0 at sigma = sigma*), got {centres}")
    zero = centres.index(0.0)
    if outputs[zero] != 0.0:
        raise ValueError(f"the output at centre 0 must be 0 (mu(sigma*) = 0), got {outputs[zero]}")
    _validate_repulsion(outputs[: zero + 1])
    _validate_attraction(outputs[zero:])


def _validate_repulsion(outputs: tuple[float, ...]) -> None:
    """Outputs of the negative centres and centre 0: negative, growing towards 0 (repulsion weakens)."""
    if len(outputs) < 2:
        raise ValueError("at least one centre must be negative: mu must repel below sigma*")
    if any(v >= 0.0 for v in outputs[:-1]):
        raise ValueError(f"outputs of negative centres must be negative (repulsion), got {outputs[:-1]}")
    if any(b <= a for a, b in zip(outputs[:-1], outputs[1:], strict=True)):
        raise ValueError(
            f"outputs must increase towards centre 0 (repulsion grows as robots get closer), got {outputs}"
        )


def _validate_attraction(outputs: tuple[float, ...]) -> None:
    """Outputs from centre 0 to the last: positive in between, 0 at the last (attraction decays)."""
    if len(outputs) < 3:
        raise ValueError("at least two centres must be positive: one attracting and a last one at output 0")
    if outputs[-1] != 0.0:
        raise ValueError(f"the last output must be 0 so attraction decays to zero, got {outputs[-1]}")
    if any(v <= 0.0 for v in outputs[1:-1]):
        raise ValueError(
            f"outputs between centre 0 and the last centre must be positive (attraction), got {outputs[1:-1]}"
        )


def _validate_gazi_passino(mu: GaziPassinoMu) -> None:
    """b > a > 0 and c > 0, all finite."""
    if not all(math.isfinite(v) for v in (mu.a, mu.b, mu.c)):
        raise ValueError("a, b and c must be finite")
    if not 0.0 < mu.a < mu.b:
        raise ValueError(
            f"need b > a > 0 (repulsion stronger than attraction near 0), got a={mu.a}, b={mu.b}"
        )
    if mu.c <= 0.0:
        raise ValueError(f"the repulsion range c must be positive, got {mu.c}")
