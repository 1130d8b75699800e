"""Poisson travel demand, drawn step by step inside the jitted environment.

Two exact samplers, chosen per cell by its rate, so a draw never depends on the other cells:

* rates up to ``SERIES_MAX_RATE`` (every built-in city at its calibrated demand): inverse-CDF
  search with a fixed number of terms, one uniform per cell and ``terms`` fused
  multiply-adds, exact up to a tail mass below ``TAIL`` (1e-12). ``jax.random.poisson``'s
  data-dependent loops are slow under ``vmap`` on XLA's CPU backend (~0.4 us per draw), this
  is not.  Above ``SERIES_MAX_RATE`` the series would need ever more terms (and ``exp(-rate)``
  underflows in float32 past ~87), so
* larger rates, up to ``MAX_RATE``, use ``jax.random.poisson`` (transformed rejection, PTRS:
  a constant expected number of rounds at any rate) with a key of the cell's own.  Above
  ``MAX_RATE`` float32 PTRS loses accuracy (its variance is off by 0.7% at 3e5), so
  scenarios are refused there (``amodjax.core.scenario.make_scenario``).

Which sampler a scenario needs is static (:class:`PoissonPlan`), so a city whose rates are
all small pays nothing for the large-rate path.

The uniform and the key of cell (i, j) are counter-based hashes of (key, i, j) (threefry), so
a draw does not depend on the array's size: padding a city with masked regions leaves its
requests unchanged (and it is faster than ``jax.random.uniform`` here).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.extend.random import threefry_2x32
from scipy.stats import poisson

TAIL = 1e-12
SERIES_MAX_RATE = 60.0  # above every built-in city's rates; exp(-60) is still a normal float32
MAX_RATE = 1e5  # requests per step and OD pair; float32 PTRS is exact in mean and variance up to here


class PoissonPlan(NamedTuple):
    """Static shape of the sampler for a scenario (hashable: a jit-static field).

    terms: terms of the inverse-CDF series (enough for rates up to ``min(max_rate, SERIES_MAX_RATE)``).
    large: some rate exceeds ``SERIES_MAX_RATE``, so the rejection sampler is compiled in.
    """

    terms: int
    large: bool

    def merge(self, other: PoissonPlan) -> PoissonPlan:
        """A plan that is exact for both scenarios' rates (for stacking cities)."""
        return PoissonPlan(max(self.terms, other.terms), self.large or other.large)


def poisson_terms(max_rate: float) -> int:
    """Number of terms so that ``P(X >= terms) < TAIL`` for every rate up to ``max_rate``."""
    return int(poisson.isf(TAIL, max(max_rate, 1e-6))) + 2


def poisson_plan(max_rate: float) -> PoissonPlan:
    """The sampler that is exact for rates in ``[0, max_rate]``."""
    return PoissonPlan(poisson_terms(min(max_rate, SERIES_MAX_RATE)), bool(max_rate > SERIES_MAX_RATE))


@functools.cache
def exact_rate_limit(plan: PoissonPlan) -> float:
    """The largest rate that ``plan`` samples exactly (static): ``MAX_RATE`` with the rejection sampler,
    else the largest rate whose series needs at most ``plan.terms`` terms (a larger one would be cut
    off at ``terms`` requests)."""
    if plan.large:
        return MAX_RATE
    if poisson_terms(SERIES_MAX_RATE) <= plan.terms:
        return SERIES_MAX_RATE
    fits, too_large = 0.0, SERIES_MAX_RATE  # bisection: poisson_terms is non-decreasing in the rate
    for _ in range(50):
        mid = (fits + too_large) / 2
        fits, too_large = (mid, too_large) if poisson_terms(mid) <= plan.terms else (fits, mid)
    return fits


def _cell_counters(shape: tuple[int, int]) -> jax.Array:
    """(n0 * n1,) uint32 counter ``i << 16 | j`` of each cell, row-major."""
    n0, n1 = shape
    i = jnp.arange(n0, dtype=jnp.uint32)[:, None]
    j = jnp.arange(n1, dtype=jnp.uint32)[None, :]
    return ((i << 16) | j).reshape(-1)


def cell_uniform(key: jax.Array, shape: tuple[int, int], dtype=jnp.float32) -> jax.Array:
    """Uniforms in [0, 1) of shape (n0, n1); cell (i, j) depends only on (key, i, j).

    Each cell's counter ``i << 16 | j`` is hashed on its own (paired with a copy of itself, as
    threefry hashes counters two by two), so any prefix block is the same at any size
    (``n0 < 2**15``, ``n1 < 2**16``).
    """
    counter = _cell_counters(shape)
    bits = threefry_2x32(jax.random.key_data(key), jnp.concatenate([counter, counter ^ jnp.uint32(1 << 31)]))
    mantissa = (bits[: counter.size] >> 9) | jnp.uint32(0x3F800000)  # a float in [1, 2)
    return (jax.lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0).reshape(shape).astype(dtype)


def _series_poisson(u: jax.Array, rate: jax.Array, terms: int) -> jax.Array:
    """Inverse CDF: the least ``k < terms`` with ``u <= P(X <= k)`` (else ``terms``)."""
    p = jnp.exp(-rate)
    cdf = p
    count = (u > cdf).astype(jnp.int32)
    for k in range(1, terms):  # unrolled: XLA fuses it into one elementwise loop
        p = p * rate * (1.0 / k)
        cdf = cdf + p
        count = count + (u > cdf)
    return count


def _rejection_poisson(key: jax.Array, rate: jax.Array) -> jax.Array:
    """``jax.random.poisson`` per cell with the key ``fold_in(key, counter)`` (padding-stable)."""
    keys = jax.vmap(jax.random.fold_in, (None, 0))(key, _cell_counters(rate.shape))
    draws = jax.vmap(jax.random.poisson)(keys, rate.reshape(-1))
    return draws.reshape(rate.shape).astype(jnp.int32)


def sample_poisson(key: jax.Array, rate: jax.Array, plan: PoissonPlan | int) -> jax.Array:
    """Poisson draws (N, N) int32 with rates ``rate`` (N, N); ``plan`` is static.

    An int ``plan`` is the number of series terms with no large rates (rates must then be at
    most ``SERIES_MAX_RATE``).
    """
    plan = plan if isinstance(plan, PoissonPlan) else PoissonPlan(int(plan), False)
    u = cell_uniform(key, rate.shape, rate.dtype)
    if not plan.large:
        return _series_poisson(u, rate, plan.terms)
    large = rate > SERIES_MAX_RATE
    small = _series_poisson(u, jnp.where(large, 0.0, rate), plan.terms)
    # The rejection sampler's own key, so its uniforms are independent of the series' ``u``.
    big = _rejection_poisson(jax.random.fold_in(key, 1 << 30), jnp.where(large, rate, SERIES_MAX_RATE + 1.0))
    return jnp.where(large, big, small)


def requests_at(demand_key: jax.Array, rate: jax.Array, t: jax.Array, plan: PoissonPlan | int) -> jax.Array:
    """Requests (N, N) issued at step ``t`` for rates ``rate`` (H, N, N); none past ``H``.

    Each step draws from ``fold_in(demand_key, t)``, so an episode's demand depends on its
    key only: every policy sees the same requests under the same key.
    """
    h = rate.shape[0]
    lam = jax.lax.dynamic_index_in_dim(rate, jnp.minimum(t, h - 1), keepdims=False)
    lam = jnp.where(t < h, lam, 0.0)
    return sample_poisson(jax.random.fold_in(demand_key, t), lam, plan)


def episode_requests(demand_key: jax.Array, rate: jax.Array, plan: PoissonPlan | int) -> jax.Array:
    """All requests (H, N, N) that an episode with this demand key would see (for oracles)."""
    return jax.vmap(lambda t: requests_at(demand_key, rate, t, plan))(jnp.arange(rate.shape[0]))
