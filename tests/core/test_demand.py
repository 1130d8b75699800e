"""The Poisson demand sampler: right distribution, padding-stable, policy-independent."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from amodjax.core.demand import cell_uniform, poisson_terms, requests_at, sample_poisson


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
