"""The interaction function mu: values, sign (eq. 13), support, sector bounds and rule-base checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsb_swarm.agent.mu import (
    gazi_passino_sigma_star,
    mu_support,
    mu_value,
    sector_bounds,
    sigma_star,
    validate_mu,
)
from nsb_swarm.agent.params import FuzzyMu, GaziPassinoMu

ARENA_DIAGONAL = 707.2  # the 500 x 500 arena of the paper's Fig. 2: 500 sqrt(2) = 707.1 m
MUS = [FuzzyMu(), GaziPassinoMu()]


def test_fuzzy_mu_interpolates_its_rules_and_is_flat_outside() -> None:
    mu = FuzzyMu(sigma_star=10.0, centres=(-5.0, 0.0, 10.0, 30.0), outputs=(-2.0, 0.0, 1.0, 0.0))
    sigma = np.array([0.0, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 40.0, 50.0, 1e6])
    expected = np.array([-2.0, -2.0, -1.0, 0.0, 0.5, 1.0, 0.5, 0.0, 0.0, 0.0])
    assert np.array_equal(mu_value(mu, sigma), expected)


def test_gazi_passino_mu_is_its_formula() -> None:
    mu = GaziPassinoMu(a=0.01, b=0.5, c=30.0)
    sigma = np.linspace(0.0, 100.0, 11)
    np.testing.assert_allclose(
        mu_value(mu, sigma), sigma * (0.01 - 0.5 * np.exp(-(sigma**2) / 30.0)), rtol=1e-15
    )
    assert gazi_passino_sigma_star(mu) == pytest.approx(math.sqrt(30.0 * math.log(50.0)), rel=1e-15)


def test_default_gazi_passino_zero_is_twenty_metres() -> None:
    mu = GaziPassinoMu()
    assert sigma_star(mu) == pytest.approx(20.0, rel=1e-6)
    assert abs(mu_value(mu, np.array([sigma_star(mu)]))[0]) < 1e-12


@pytest.mark.parametrize("mu", MUS, ids=lambda m: m.kind)
def test_sign_conditions_of_eq_13_over_the_arena(mu: FuzzyMu | GaziPassinoMu) -> None:
    star = sigma_star(mu)
    sigma = np.linspace(0.0, ARENA_DIAGONAL, 100_001)[1:]
    values = mu_value(mu, sigma)
    below, above = sigma < star * (1 - 1e-9), sigma > star * (1 + 1e-9)
    assert np.all(values[below] < 0.0), "repulsion below sigma*"
    assert np.all(values[above] > 0.0), "attraction above sigma* (within the support)"
    assert mu_value(mu, np.array([star]))[0] == pytest.approx(0.0, abs=1e-12)


def test_fuzzy_repulsion_grows_as_robots_get_closer() -> None:
    mu = FuzzyMu()
    sigma = np.linspace(0.0, sigma_star(mu), 2001)
    assert np.all(np.diff(mu_value(mu, sigma)) >= 0.0)
    assert mu_value(mu, np.array([0.0]))[0] == min(mu.outputs)


def test_gazi_passino_repulsion_is_bounded_and_vanishes_at_contact() -> None:
    # Unlike the fuzzy mu, Gazi-Passino repulsion peaks and returns to 0 at sigma = 0.
    mu = GaziPassinoMu()
    sigma = np.linspace(0.0, sigma_star(mu), 2001)
    values = mu_value(mu, sigma)
    assert values[0] == 0.0
    assert values.min() < values[1] < 0.0


def test_fuzzy_attraction_decays_to_exactly_zero_at_its_support() -> None:
    mu = FuzzyMu()
    support = mu_support(mu)
    assert support == mu.sigma_star + mu.centres[-1]
    assert np.all(mu_value(mu, np.array([support, support + 1.0, 1e9])) == 0.0)
    assert mu_value(mu, np.array([support - 1.0]))[0] > 0.0
    assert math.isinf(mu_support(GaziPassinoMu()))


def test_default_fuzzy_mu_meets_the_sector_condition_over_the_arena_diagonal() -> None:
    mu = FuzzyMu()
    k1, k2 = sector_bounds(mu, (0.0, ARENA_DIAGONAL))
    assert 0.0 < k1 < k2
    # By hand: k1 at the far end of the range (attraction decaying), k2 at the closest rule (-4 / -20).
    e_far = ARENA_DIAGONAL - mu.sigma_star
    assert k1 == pytest.approx((1.0 - (e_far - 200.0) / 800.0) / e_far, rel=1e-12)
    assert k2 == pytest.approx(0.2, rel=1e-12)
    assert_sector(mu, (0.0, ARENA_DIAGONAL), k1, k2)


def assert_sector(
    mu: FuzzyMu | GaziPassinoMu, sigma_range: tuple[float, float], k1: float, k2: float
) -> None:
    """k1 e <= mu(e) <= k2 e on a fine grid (e = sigma - sigma*), up to rounding of mu itself."""
    sigma = np.linspace(*sigma_range, 200_001)
    e = sigma - sigma_star(mu)
    values = mu_value(mu, sigma)
    slack = 1e-12 * np.abs(values) + 1e-15
    low, high = np.minimum(k1 * e, k2 * e), np.maximum(k1 * e, k2 * e)
    assert np.all(values >= low - slack)
    assert np.all(values <= high + slack)


def test_fuzzy_sector_bounds_are_tight() -> None:
    mu = FuzzyMu()
    k1, k2 = sector_bounds(mu, (5.0, 300.0))
    sigma = np.linspace(5.0, 300.0, 100_001)
    e = sigma - mu.sigma_star
    keep = e != 0.0
    ratio = mu_value(mu, sigma[keep]) / e[keep]
    assert ratio.min() == pytest.approx(k1, rel=1e-9)
    assert ratio.max() == pytest.approx(k2, rel=1e-9)


def test_gazi_passino_sector_fails_down_to_zero_and_holds_away_from_it() -> None:
    mu = GaziPassinoMu()
    k1, _ = sector_bounds(mu, (0.0, ARENA_DIAGONAL))
    assert k1 == 0.0  # mu(0) = 0: no positive k1 reaches down to touching robots
    k1, k2 = sector_bounds(mu, (1.0, ARENA_DIAGONAL))
    assert 0.0 < k1 < k2
    # k1 and k2 come from a grid; on a finer one they hold to the grid's accuracy (1e-6 relative).
    assert_sector(mu, (1.0, ARENA_DIAGONAL), k1 * (1 - 1e-6), k2 * (1 + 1e-6))
    # Far away exp(-sigma^2 / c) vanishes and mu / e = a sigma / (sigma - sigma*), smallest at the far end;
    # at sigma* mu / e tends to mu'(sigma*) = 2 sigma*^2 a / c.
    star = sigma_star(mu)
    assert k1 == pytest.approx(mu.a * ARENA_DIAGONAL / (ARENA_DIAGONAL - star), rel=1e-12)
    assert k2 >= 2 * star**2 * mu.a / mu.c


def test_sector_bounds_reject_an_empty_range() -> None:
    with pytest.raises(ValueError, match="sigma_range"):
        sector_bounds(FuzzyMu(), (10.0, 10.0))
    with pytest.raises(ValueError, match="sigma_range"):
        sector_bounds(FuzzyMu(), (-1.0, 10.0))


@pytest.mark.parametrize("mu", MUS, ids=lambda m: m.kind)
def test_defaults_are_valid(mu: FuzzyMu | GaziPassinoMu) -> None:
    validate_mu(mu)


BAD_FUZZY = [
    ({"sigma_star": 0.0}, "sigma_star must be a positive"),
    ({"sigma_star": math.nan}, "sigma_star must be a positive"),
    ({"centres": (-5.0, 0.0, 5.0), "outputs": (-1.0, 0.0, 1.0, 0.0)}, "one output per rule"),
    ({"centres": (-5.0, 0.0, math.inf), "outputs": (-1.0, 0.0, 0.0)}, "finite"),
    ({"centres": (-5.0, 0.0, 0.0, 5.0), "outputs": (-1.0, 0.0, 0.0, 0.0)}, "strictly increasing"),
    ({"centres": (-5.0, 10.0, 5.0), "outputs": (-1.0, 1.0, 0.0)}, "strictly increasing"),
    ({"centres": (-5.0, 1.0, 5.0), "outputs": (-1.0, 0.0, 0.0)}, "one centre must be 0"),
    ({"centres": (-5.0, 0.0, 5.0, 9.0), "outputs": (-1.0, 0.1, 1.0, 0.0)}, "output at centre 0 must be 0"),
    ({"centres": (0.0, 5.0, 9.0), "outputs": (0.0, 1.0, 0.0)}, "at least one centre must be negative"),
    ({"centres": (-5.0, -1.0, 0.0, 5.0, 9.0), "outputs": (-1.0, 0.5, 0.0, 1.0, 0.0)}, "must be negative"),
    ({"centres": (-5.0, -1.0, 0.0, 5.0, 9.0), "outputs": (-1.0, -2.0, 0.0, 1.0, 0.0)}, "must increase"),
    ({"centres": (-5.0, 0.0, 5.0), "outputs": (-1.0, 0.0, 0.0)}, "at least two centres must be positive"),
    ({"centres": (-5.0, 0.0, 5.0, 9.0), "outputs": (-1.0, 0.0, 1.0, 0.5)}, "last output must be 0"),
    ({"centres": (-5.0, 0.0, 5.0, 7.0, 9.0), "outputs": (-1.0, 0.0, 1.0, -0.5, 0.0)}, "must be positive"),
    ({"centres": (-5.0, 0.0, 5.0, 7.0, 9.0), "outputs": (-1.0, 0.0, 1.0, 0.0, 0.0)}, "must be positive"),
]


@pytest.mark.parametrize(("fields", "message"), BAD_FUZZY)
def test_fuzzy_rule_base_violations_are_named(fields: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        validate_mu(FuzzyMu(**fields))


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"a": 0.3, "b": 0.2}, "b > a > 0"),
        ({"a": 0.0}, "b > a > 0"),
        ({"a": -0.1}, "b > a > 0"),
        ({"c": 0.0}, "repulsion range c"),
        ({"b": math.inf}, "finite"),
    ],
)
def test_gazi_passino_violations_are_named(fields: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        validate_mu(GaziPassinoMu(**fields))


def test_unknown_mu_type_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown mu"):
        validate_mu(object())  # type: ignore[arg-type]
