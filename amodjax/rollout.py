"""Whole episodes under ``lax.scan`` and batches of them under ``vmap``."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from amodjax.env import AMoDEnv
from amodjax.policies import Policy
from amodjax.scenario import Scenario


def rollout(env: AMoDEnv, policy: Policy, key: jax.Array, scenario: Scenario,
            trace: bool = False) -> dict[str, jax.Array]:
    """One episode of ``scenario.steps`` steps; returns the per-step ``info`` arrays (T,).

    The episode's demand depends on ``key`` only (not on the policy), so two policies rolled
    out with the same key are compared on the same requests.  ``info["fleet"]`` counts idle
    plus in-transit vehicles after each step (constant: vehicles are conserved).  With
    ``trace=True`` (static) it also records, at each decision point, ``idle`` (T, N),
    ``in_transit`` (T,) vehicles on the road, the ``action`` (T, N) and the rebalancing
    ``flow`` (T, N, N) applied.
    """
    reset_key, steps_key = jax.random.split(key)
    obs, state = env.reset(reset_key, scenario)

    def body(carry, step_key):
        obs, state = carry
        policy_key, env_key = jax.random.split(step_key)
        action = policy(policy_key, obs, state, scenario)
        before = state
        obs, state, _, _, info, flow = env.step_with_flow(env_key, state, action, scenario)
        info["fleet"] = state.idle.sum() + state.in_transit.sum()
        if trace:
            info.update(idle=before.idle, in_transit=before.in_transit.sum(), action=action, flow=flow)
        return (obs, state), info

    _, infos = jax.lax.scan(body, (obs, state), jax.random.split(steps_key, scenario.steps))
    return infos


def episode_totals(infos: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Sum the per-step KPIs over the (last) step axis."""
    return {k: jnp.sum(v, axis=-1) for k, v in infos.items() if k not in ("fleet", "action_sanitised")}


def batch_rollout(env: AMoDEnv, policy: Policy, keys: jax.Array, scenario: Scenario) -> dict[str, jax.Array]:
    """``rollout`` vmapped over keys (B,); per-step arrays (B, T)."""
    return jax.vmap(lambda k: rollout(env, policy, k, scenario))(keys)
