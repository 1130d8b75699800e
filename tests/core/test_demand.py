"""The Poisson demand sampler: right distribution, padding-stable, policy-independent."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from amodjax.core.demand import (
    MAX_RATE,
    SERIES_MAX_RATE,
    cell_uniform,
    poisson_plan,
    poisson_terms,
    requests_at,
    sample_poisson,
)
from amodjax.core.scenario import ScenarioError, make_scenario


def test_poisson_draws_have_the_right_distribution():
    for lam in (0.05, 1.3, 7.0, 40.0):
        rate = jnp.full((200, 200), lam)
        x = np.asarray(jax.jit(sample_poisson, static_argnums=2)(jax.random.key(1), rate, poisson_terms(lam)))
        assert abs(x.mean() - lam) < 5 * np.sqrt(lam / x.size)
        values, counts = np.unique(x, return_counts=True)
        expected = stats.poisson.pmf(values, lam) * x.size
        keep = expected > 20
        chi2 = ((counts[keep] - expected[keep]) ** 2 / expected[keep]).sum()
        assert chi2 < stats.chi2.ppf(0.999, keep.sum() - 1) + 10, (lam, chi2)


@pytest.mark.parametrize("lam", [0.01, 1.0, 50.0, 90.0, 500.0, 1e4])
def test_mean_and_variance_are_the_rate_at_every_rate(lam):
    """Exact in distribution at any rate: above exp's float32 underflow (~87) too."""
    rate = jnp.full((400, 500), lam)
    x = np.asarray(jax.jit(sample_poisson, static_argnums=2)(jax.random.key(2), rate, poisson_plan(lam)), np.float64)
    n = x.size
    assert abs(x.mean() - lam) < 5 * np.sqrt(lam / n), (lam, x.mean())
    # The sample variance of Poisson draws has variance (lam + 2 lam^2) / n.
    assert abs(x.var() - lam) < 5 * np.sqrt((lam + 2 * lam**2) / n), (lam, x.var())


def test_large_rates_are_padding_stable_and_leave_small_cells_unchanged():
    rate = jnp.asarray(np.random.default_rng(0).choice([0.5, 30.0, 70.0, 5000.0], size=(6, 6)))
    plan = poisson_plan(5000.0)
    a = np.asarray(sample_poisson(jax.random.key(3), rate, plan))
    padded = np.asarray(sample_poisson(jax.random.key(3), jnp.zeros((9, 11)).at[:6, :6].set(rate), plan))
    np.testing.assert_array_equal(a, padded[:6, :6])
    assert padded[6:].sum() == 0 and padded[:, 6:].sum() == 0
    # A city with a large rate somewhere draws its small-rate cells exactly as before.
    small = np.asarray(rate) <= SERIES_MAX_RATE
    only_small = np.asarray(sample_poisson(jax.random.key(3), jnp.where(small, rate, 0.0), poisson_plan(30.0)))
    np.testing.assert_array_equal(a[small], only_small[small])


def test_rates_beyond_the_exact_range_are_refused():
    n, h = 2, 2
    rate = np.zeros((h, n, n))
    rate[0, 0, 1] = 1e300
    with pytest.raises(ScenarioError, match=r"demand rate 1e\+300 at \(t, i, j\) = \(0, 0, 1\) is above 1e\+05"):
        make_scenario(rate, np.ones((h, n, n)), np.ones((h, n, n), int), 1 - np.eye(n, dtype=int), np.ones(n, int),
                      0.5, 1)
    assert MAX_RATE >= 1e4


def test_zero_rate_gives_zero_requests():
    rate = jnp.zeros((5, 5))
    assert int(sample_poisson(jax.random.key(0), rate, 16).sum()) == 0


def test_uniforms_are_padding_stable_and_in_range():
    a = np.asarray(cell_uniform(jax.random.key(3), (6, 6)))
    b = np.asarray(cell_uniform(jax.random.key(3), (9, 11)))
    np.testing.assert_array_equal(a, b[:6, :6])
    assert (b >= 0).all() and (b < 1).all()
    assert not np.array_equal(a, np.asarray(cell_uniform(jax.random.key(4), (6, 6))))


def test_requests_stop_after_the_demand_horizon():
    rate = jnp.full((3, 2, 2), 5.0)
    assert int(requests_at(jax.random.key(0), rate, jnp.asarray(2), 30).sum()) > 0
    assert int(requests_at(jax.random.key(0), rate, jnp.asarray(3), 30).sum()) == 0
