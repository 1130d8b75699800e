"""Demand randomisation for training: a city's demand reweighted at random, episode by episode.

A policy trained on one city only sees that city's pattern of demand.  Where its fleet stays
balanced by itself (every region receives about as many trips as it sends), the policy learns to
leave vehicles where they are, which strands them in a city with hubs (``benchmarks/RESULTS.md``
§7).  Reweighting each episode's rates by random *origin* and *destination* factors,

    rate_tij * f_ij,   f_ij = min(a_i b_j / Z, FACTOR_MAX),   a_i = exp(s z_i),  b_j = exp(s w_j),

with ``z, w`` standard normal clipped to +-2 and ``Z`` the demand-weighted mean of ``a_i b_j``
(so the episode's expected number of requests is the city's, up to the clips), makes regions
that send more than they receive and the reverse, on the city's own graph, fleet, prices and
travel times.  ``s`` (the spread) = 0 is the city itself.

A second, optional factor scales the whole episode's demand, ``v = exp(u g)`` with ``g`` standard
normal clipped to +-2 (``u``, the volume spread; 0: none), so the same fleet meets more or fewer
requests than in its city: the ten real cities' fleets range from 2.8 to 10.2 times the requests of
one step (the fleet over the expected requests per step; ``benchmarks/RESULTS.md`` §7), and a policy
trained at one ratio sees only it.

Shapes: one city's arrays as in :class:`amodjax.core.scenario.Scenario` (``vmap`` for several).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from amodjax.core.demand import exact_rate_limit, poisson_plan
from amodjax.core.scenario import Scenario

FACTOR_MAX = 4.0  # a cell's rate grows at most 4x (with_headroom widens the Poisson sampler once for that)
CLIP_SD = 2.0  # the log-factors are clipped at 2 standard deviations: no region's demand vanishes or explodes
VOLUME_STREAM = 1  # the volume factor's key: fold_in(key, 1), so the spread's factors do not depend on it
# The largest spread (and volume spread) taken.  In float32 a_i b_j = exp(s (z_i + w_j)) overflows past s ~ 22
# (|z|, |w| <= 2), and already at 10 a city's cells sit at the cap or near 0: what a larger s would add is NaN.
MAX_SPREAD = 10.0


def check_spread(name: str, value: float) -> float:
    """``value`` if it is a spread this module can apply (``0 <= value <= MAX_SPREAD``), else ``ValueError``
    naming ``name``."""
    if not 0 <= value <= MAX_SPREAD:
        raise ValueError(f"{name} must be in [0, {MAX_SPREAD:g}] (a log-normal sd; larger overflows float32), "
                         f"got {value}")
    return value


def demand_factors(key: jax.Array, num_regions: int, spread: float) -> jax.Array:
    """(N, N) unnormalised factors ``a_i b_j`` (origin i, destination j), log-normal with sd ``spread``."""
    k_origin, k_destination = jax.random.split(key)
    z = jnp.clip(jax.random.normal(k_origin, (num_regions,)), -CLIP_SD, CLIP_SD)
    w = jnp.clip(jax.random.normal(k_destination, (num_regions,)), -CLIP_SD, CLIP_SD)
    return jnp.exp(spread * z)[:, None] * jnp.exp(spread * w)[None, :]


def volume_factor(key: jax.Array, volume: float) -> jax.Array:
    """() the episode's demand scale ``exp(volume g)``, ``g`` standard normal clipped at ``CLIP_SD``."""
    return jnp.exp(volume * jnp.clip(jax.random.normal(jax.random.fold_in(key, VOLUME_STREAM)), -CLIP_SD, CLIP_SD))


def reweight_demand(key: jax.Array, scenario: Scenario, spread: float, volume: float = 0.0) -> Scenario:
    """The city with its rates times ``f_ij`` (times ``v`` with a ``volume`` spread; module docstring)
    and ``expected_revenue`` to match.  Each cell's factor is capped at ``FACTOR_MAX``.

    Prices, times, the graph and the fleet are unchanged (so are the price rankings: they rank
    destinations by price, not by rate).  No rate exceeds what the scenario's Poisson sampler draws
    exactly (:func:`~amodjax.core.demand.exact_rate_limit`), so a city without :func:`with_headroom`
    has its largest reweighted rates capped instead of sampled wrong; with it, nothing is capped.
    """
    rate = scenario.demand_rate
    factors = demand_factors(key, scenario.num_regions, spread)
    window = rate[: scenario.steps].sum(0)  # (N, N) expected requests of the episode
    mean = (window * factors).sum() / jnp.maximum(window.sum(), 1e-30)
    factors = factors / mean
    if volume:
        factors = factors * volume_factor(key, volume)
    factors = jnp.minimum(factors, FACTOR_MAX)
    rate = jnp.minimum(rate * factors, exact_rate_limit(scenario.poisson))
    return scenario.replace(demand_rate=rate, expected_revenue=(rate * scenario.price).sum(-1))


def with_headroom(scenario: Scenario) -> Scenario:
    """The scenario (one city or stacked) with a Poisson sampler exact up to ``FACTOR_MAX`` times its
    largest rate (host side, once before training: the sampler's plan is static)."""
    largest = float(np.asarray(scenario.demand_rate).max())
    return scenario.replace(poisson=scenario.poisson.merge(poisson_plan(largest * FACTOR_MAX)))
