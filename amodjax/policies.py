"""Rebalancing policies: pure functions ``(key, obs, state, scenario) -> action (N,)``.

An action is the desired share of the idle vehicles per region (a point of the simplex);
the environment turns it into desired counts and an integer min-cost flow.  Commands find
policies by name through :mod:`amodjax.registry`.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from amodjax.env import EnvState
from amodjax.scenario import Scenario

Policy = Callable[[jax.Array, jax.Array, EnvState, Scenario], jax.Array]


def equal_distribution(key: jax.Array, obs: jax.Array, state: EnvState, scenario: Scenario) -> jax.Array:
    """ED: the same number of idle vehicles in every (real) region."""
    mask = scenario.node_mask.astype(jnp.float32)
    return mask / mask.sum()


def no_rebalancing(key: jax.Array, obs: jax.Array, state: EnvState, scenario: Scenario) -> jax.Array:
    """Keep every vehicle where it is: desire the current idle distribution (no flow)."""
    idle = state.idle.astype(jnp.float32)
    total = idle.sum()
    # floor(idle_i / total * total) <= idle_i: nobody has a deficit, the optimal flow is 0.
    return jnp.where(total > 0, idle / jnp.where(total > 0, total, 1.0), equal_distribution(key, obs, state, scenario))

