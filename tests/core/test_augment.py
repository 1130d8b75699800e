"""Demand randomisation: what a reweighted city keeps, what it changes, and its sampler's headroom."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from amodjax.cities.synthetic import grid_city
from amodjax.core.augment import (
    CLIP_SD,
    FACTOR_MAX,
    MAX_SPREAD,
    check_spread,
    reweight_demand,
    volume_factor,
    with_headroom,
)
from amodjax.core.demand import MAX_RATE, PoissonPlan, exact_rate_limit, poisson_terms
from amodjax.core.scenario import demand_profile, pad, stack

CITY = grid_city(3, 3, steps=6, vehicles_per_region=5, seed=0)


def _window(s):
    return np.asarray(s.demand_rate)[: s.steps].sum(0)


def test_spread_zero_is_the_city_itself():
    same = reweight_demand(jax.random.key(0), CITY, 0.0)
    np.testing.assert_allclose(np.asarray(same.demand_rate), np.asarray(CITY.demand_rate), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(same.expected_revenue), np.asarray(CITY.expected_revenue), rtol=1e-6)


def test_reweighting_keeps_the_expected_requests_the_zeros_and_everything_but_the_rates():
    # small enough that no factor reaches the clip; the sampler widened so that no rate is capped
    new = reweight_demand(jax.random.key(1), with_headroom(CITY), 0.3)
    rate, old = np.asarray(new.demand_rate), np.asarray(CITY.demand_rate)
    factors = np.where(old > 0, rate / np.where(old > 0, old, 1), 0)[0]
    assert factors.max() < FACTOR_MAX
    assert _window(new).sum() == pytest.approx(_window(CITY).sum(), rel=1e-5)
    np.testing.assert_array_equal(rate > 0, old > 0)
    # origin times destination factors: f_ij f_kl = f_il f_kj (rank one), the same at every step
    f = factors
    np.testing.assert_allclose(f[0, 1] * f[2, 3], f[0, 3] * f[2, 1], rtol=1e-5)
    np.testing.assert_allclose(np.where(old > 0, rate / np.where(old > 0, old, 1), 0)[3], f * (old[3] > 0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(new.expected_revenue), (rate * np.asarray(new.price)).sum(-1), rtol=1e-5)
    for name in ("price", "trip_time", "rebalancing_time", "initial_idle", "adjacency", "price_rank", "profit_rank"):
        np.testing.assert_array_equal(np.asarray(getattr(new, name)), np.asarray(getattr(CITY, name)))


def test_no_rate_grows_beyond_the_clip_and_the_draw_follows_the_key():
    for seed in range(20):
        new = reweight_demand(jax.random.key(seed), CITY, 3.0)
        assert (np.asarray(new.demand_rate) <= FACTOR_MAX * np.asarray(CITY.demand_rate) * (1 + 1e-6)).all()
    a, b = (np.asarray(reweight_demand(jax.random.key(k), CITY, 0.5).demand_rate) for k in (5, 5))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, np.asarray(reweight_demand(jax.random.key(6), CITY, 0.5).demand_rate))


def test_the_volume_factor_scales_every_rate_alike_and_leaves_the_spread_draw_unchanged():
    roomy = with_headroom(CITY)
    for seed in range(8):
        key = jax.random.key(seed)
        v = float(volume_factor(key, 0.4))
        assert np.exp(-0.4 * CLIP_SD) * (1 - 1e-6) <= v <= np.exp(0.4 * CLIP_SD) * (1 + 1e-6)
        # volume alone: the city's rates times one factor (and its revenue), nothing else changes
        scaled = reweight_demand(key, roomy, 0.0, 0.4)
        np.testing.assert_allclose(np.asarray(scaled.demand_rate), v * np.asarray(CITY.demand_rate), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(scaled.expected_revenue), v * np.asarray(CITY.expected_revenue),
                                   rtol=1e-5)
        # with the spread: the spread's own factors, from the same key, times v, capped at FACTOR_MAX
        both, spread_only = (np.asarray(reweight_demand(key, roomy, 0.2, u).demand_rate) for u in (0.4, 0.0))
        cap = FACTOR_MAX * np.asarray(CITY.demand_rate)
        np.testing.assert_allclose(both, np.minimum(v * spread_only, cap), rtol=1e-5)
    draws = [float(volume_factor(jax.random.key(k), 0.5)) for k in range(64)]
    assert min(draws) < 0.8 and max(draws) > 1.25  # both more and fewer requests than the city's


def test_a_wider_spread_makes_a_balanced_city_more_lopsided():
    rate = CITY.demand_rate
    balanced = CITY.replace(demand_rate=(rate + rate.transpose(0, 2, 1)) / 2)  # each region gets what it sends
    imbalance = {s: np.mean([demand_profile(reweight_demand(jax.random.key(k), balanced, s))["imbalance"]
                             for k in range(16)]) for s in (0.0, 0.5, 1.0)}
    assert imbalance[0.0] < 1e-6 < 0.1 < imbalance[0.5] < imbalance[1.0]


def test_padding_regions_get_no_demand():
    padded = pad(CITY, 12)
    new = reweight_demand(jax.random.key(2), padded, 1.0)
    assert not np.asarray(new.demand_rate)[:, 9:].any() and not np.asarray(new.demand_rate)[:, :, 9:].any()


def test_headroom_makes_the_sampler_exact_for_the_largest_reweighted_rate():
    roomy = with_headroom(CITY)
    largest = float(np.asarray(CITY.demand_rate).max())
    assert roomy.poisson.terms >= poisson_terms(FACTOR_MAX * largest) > CITY.poisson.terms
    both = with_headroom(stack([CITY, grid_city(2, 2, steps=6, vehicles_per_region=5, seed=1)]))
    assert both.poisson.terms >= poisson_terms(FACTOR_MAX * largest)


def test_without_headroom_the_largest_rates_are_capped_at_what_the_sampler_draws_exactly():
    limit = exact_rate_limit(CITY.poisson)
    assert poisson_terms(limit) <= CITY.poisson.terms < poisson_terms(limit * 1.001)  # the plan's own bound
    capped = [np.asarray(reweight_demand(jax.random.key(k), CITY, 3.0).demand_rate).max() for k in range(20)]
    assert max(capped) <= limit < FACTOR_MAX * float(np.asarray(CITY.demand_rate).max())
    assert max(capped) == pytest.approx(limit)  # a wide spread reaches the cap
    assert exact_rate_limit(PoissonPlan(CITY.poisson.terms, True)) == MAX_RATE  # the rejection sampler: any rate


def test_the_largest_spread_taken_gives_finite_rates_and_a_larger_one_is_refused():
    """At MAX_SPREAD every reweighted rate is finite (past ~22 float32 overflows into NaN); beyond it, refused."""
    city = with_headroom(CITY)
    for k in range(64):
        new = reweight_demand(jax.random.key(k), city, MAX_SPREAD, MAX_SPREAD)
        assert np.isfinite(np.asarray(new.demand_rate)).all() and np.isfinite(np.asarray(new.expected_revenue)).all()
    assert check_spread("spread", MAX_SPREAD) == MAX_SPREAD
    for bad in (-1e-9, MAX_SPREAD * 1.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"spread must be in \[0, 10\]"):
            check_spread("spread", bad)
