"""Poisson travel demand, drawn step by step inside the jitted environment.

``jax.random.poisson`` runs data-dependent while-loops that are slow under ``vmap`` on XLA's
CPU backend (about 0.4 us per draw here).  Rates are bounded and known when the scenario is
built, so we draw by inverse-CDF search with a fixed number of terms instead: one uniform per
cell and ``terms`` fused multiply-adds, exact up to a tail mass below ``TAIL`` (1e-12).

The uniform of cell (i, j) is a counter-based hash of (key, i, j) (threefry), so a draw does
not depend on the array's size: padding a city with masked regions leaves its requests
unchanged (and it is faster than ``jax.random.uniform`` here).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.extend.random import threefry_2x32
from scipy.stats import poisson

TAIL = 1e-12


def poisson_terms(max_rate: float) -> int:
    """Number of terms so that ``P(X >= terms) < TAIL`` for every rate up to ``max_rate``."""
    return int(poisson.isf(TAIL, max(max_rate, 1e-6))) + 2


def cell_uniform(key: jax.Array, shape: tuple[int, int], dtype=jnp.float32) -> jax.Array:
    """Uniforms in [0, 1) of shape (n0, n1); cell (i, j) depends only on (key, i, j).

    Each cell's counter ``i << 16 | j`` is hashed on its own (paired with a copy of itself, as
    threefry hashes counters two by two), so any prefix block is the same at any size
    (``n0 < 2**15``, ``n1 < 2**16``).
    """
    n0, n1 = shape
    i = jnp.arange(n0, dtype=jnp.uint32)[:, None]
    j = jnp.arange(n1, dtype=jnp.uint32)[None, :]
    counter = ((i << 16) | j).reshape(-1)
    bits = threefry_2x32(jax.random.key_data(key), jnp.concatenate([counter, counter ^ jnp.uint32(1 << 31)]))
    mantissa = (bits[: counter.size] >> 9) | jnp.uint32(0x3F800000)  # a float in [1, 2)
    return (jax.lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0).reshape(n0, n1).astype(dtype)


def sample_poisson(key: jax.Array, rate: jax.Array, terms: int) -> jax.Array:
    """Poisson draws with rates ``rate`` (N, N), int32; ``terms`` is static."""
    u = cell_uniform(key, rate.shape, rate.dtype)
    p = jnp.exp(-rate)
    cdf = p
    count = (u > cdf).astype(jnp.int32)
    for k in range(1, terms):  # unrolled: XLA fuses it into one elementwise loop
        p = p * rate * (1.0 / k)
        cdf = cdf + p
        count = count + (u > cdf)
    return count


def requests_at(demand_key: jax.Array, rate: jax.Array, t: jax.Array, terms: int) -> jax.Array:
    """Requests (N, N) issued at step ``t`` for rates ``rate`` (H, N, N); none past ``H``.

    Each step draws from ``fold_in(demand_key, t)``, so an episode's demand depends on its
    key only: every policy sees the same requests under the same key.
    """
    h = rate.shape[0]
    lam = jax.lax.dynamic_index_in_dim(rate, jnp.minimum(t, h - 1), keepdims=False)
    lam = jnp.where(t < h, lam, 0.0)
    return sample_poisson(jax.random.fold_in(demand_key, t), lam, terms)


def episode_requests(demand_key: jax.Array, rate: jax.Array, terms: int) -> jax.Array:
    """All requests (H, N, N) that an episode with this demand key would see (for oracles)."""
    return jax.vmap(lambda t: requests_at(demand_key, rate, t, terms))(jnp.arange(rate.shape[0]))
