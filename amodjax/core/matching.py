"""Passenger matching (paper Eq. 2), exact and integral without an LP solver.

max sum_ij x_ij w_ij  s.t.  0 <= x_ij <= d_ij,  sum_j x_ij <= m_i.

The constraints separate by origin: each origin is a unit-weight fractional knapsack, solved
exactly by filling destinations in descending weight (a running sum and a clip).  The
order and its inverse are precomputed per (step, origin) when the scenario is built
(``Scenario.price_rank`` / ``price_position``, ``profit_rank`` / ``profit_position``): sorting
inside a step is slow on XLA's CPU backend, and so is scattering the filled queue back into
destination order (an (N, N) scatter is a serial loop there), which the inverse makes a gather.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from amodjax.core.sums import count_cumsum


def match(idle: jax.Array, requests: jax.Array, weight: jax.Array, rank: jax.Array,
          position: jax.Array) -> jax.Array:
    """Served trips (N, N) int32 of one step.

    Args:
      idle:     (N,) int32 idle vehicles per origin.
      requests: (N, N) int32 requests i -> j.
      weight:   (N, N) objective per served trip (price or profit); trips with weight <= 0
                are not served (they would not raise the objective).
      rank:     (N, N) int, row i = destinations of origin i by descending weight.
      position: (N, N) int, its inverse: ``rank[i, position[i, j]] = j``.
    """
    wanted = jnp.where(weight > 0, requests, 0)
    ordered = jnp.take_along_axis(wanted, rank, axis=1)
    before = count_cumsum(ordered, axis=1) - ordered  # requests ahead in the queue of origin i
    served_ordered = jnp.clip(idle[:, None] - before, 0, ordered)
    return jnp.take_along_axis(served_ordered, position, axis=1)
