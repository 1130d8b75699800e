"""Heuristic rebalancing policies: pure functions ``(key, obs, state, scenario) -> action (N,)``.

An action is the desired share of the idle vehicles per region (a point of the simplex);
the environment turns it into desired counts and an integer min-cost flow.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from amodjax.core.env import EnvState
from amodjax.core.episode import Policy
from amodjax.core.scenario import Scenario
from amodjax.policies.registry import PolicyContext, policy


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


def random_distribution(key: jax.Array, obs: jax.Array, state: EnvState, scenario: Scenario) -> jax.Array:
    """A uniformly random desired distribution (a flat Dirichlet), as RL4AMOD's Random baseline."""
    x = jax.random.exponential(key, (scenario.num_regions,)) * scenario.node_mask
    return x / x.sum()


@policy("ed")
def _ed(context: PolicyContext, arg: str | None) -> Policy:
    """Equal distribution of the idle vehicles over the regions."""
    return equal_distribution


@policy("none")
def _none(context: PolicyContext, arg: str | None) -> Policy:
    """No rebalancing."""
    return no_rebalancing


@policy("random")
def _random(context: PolicyContext, arg: str | None) -> Policy:
    """Uniformly random desired distribution (a flat Dirichlet)."""
    return random_distribution
