"""The episode loop: one ``lax.scan`` over the steps of an episode, recording what a caller needs.

Every place that plays an episode step by step (evaluation, A2C's data collection, CQL's
training, the traces behind the plots, MPC's demand) goes through :func:`rollout` and the key
helpers below, so that an episode's demand depends on its key alone and every policy rolled out
with one key meets the same requests (paired comparisons).

Keys: episode ``i`` of seed ``s`` has key ``fold_in(key(s), i)`` (:func:`episode_keys`, independent
of the batch size).  An episode key splits into the demand (reset) key and one key per step
(:func:`split_episode_key`); a step key splits into the policy's key and the environment's
(solver tie-break) key (:func:`split_step_key`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, get_args

import jax
import jax.numpy as jnp
from flax import struct

from amodjax.configs import is_seed
from amodjax.core.env import AMoDEnv, EnvState
from amodjax.core.scenario import Scenario, check_one_city, is_stacked
from amodjax.core.sums import ordered_sum

Policy = Callable[[jax.Array, jax.Array, EnvState, Scenario], jax.Array]
"""``(key, obs (N, F), state, scenario) -> action (N,)``: desired shares of the idle vehicles."""
ActionMode = Literal["mean", "sample"]  # a stochastic policy acts with its mean or with a sample
ACTION_MODES: tuple[str, ...] = get_args(ActionMode)


def seed_key(seed: int) -> jax.Array:
    """``jax.random.key(seed)`` for any seed in [0, 2**63).  JAX's default keys keep only the low 32 bits of a
    seed (``key(2**32)`` is ``key(0)``), so the high half is folded in; a seed below 2**32 keeps its key."""
    if not is_seed(seed):
        raise ValueError(f"seed must be an integer in [0, 2**63), got {seed!r}")
    return fold_high_bits(jax.random.key(int(seed) % 2**32), seed)


def fold_in_seed(key: jax.Array, seed: int) -> jax.Array:
    """``jax.random.fold_in(key, seed)`` for any seed in [0, 2**63) (``fold_in`` takes 32 bits)."""
    return fold_high_bits(jax.random.fold_in(key, int(seed) % 2**32), seed)


def fold_high_bits(key: jax.Array, seed: int) -> jax.Array:
    return jax.random.fold_in(key, int(seed) >> 32) if int(seed) >> 32 else key


def episode_keys(seed: int, episodes: int) -> jax.Array:
    """(episodes,) keys; key ``i`` = ``fold_in(key(seed), i)`` (:func:`seed_key`): independent of the batch size."""
    base = seed_key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(episodes))


def split_episode_key(key: jax.Array, steps: int) -> tuple[jax.Array, jax.Array]:
    """(demand/reset key, (steps,) step keys) of one episode."""
    reset_key, steps_key = jax.random.split(key)
    return reset_key, jax.random.split(steps_key, steps)


def split_step_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(policy key, environment key) of one step."""
    policy_key, env_key = jax.random.split(key)
    return policy_key, env_key


@struct.dataclass
class Transition:
    """One step as :func:`rollout` sees it; a ``record`` function picks what to keep.

    ``obs`` (N, F) and ``state`` are the decision point, ``action`` (N,) what the policy chose
    (with ``policy_key``), ``reward`` () and ``info`` the step's KPIs, ``flow`` (N, N) the
    rebalancing flow applied, ``next_obs`` / ``next_state`` the next decision point.
    """

    policy_key: jax.Array
    obs: jax.Array
    state: EnvState
    action: jax.Array
    reward: jax.Array
    info: dict
    flow: jax.Array
    next_obs: jax.Array
    next_state: EnvState


Record = Callable[[Transition], Any]


def record_kpis(tr: Transition) -> dict[str, jax.Array]:
    """The step's KPIs plus ``fleet`` (idle + in transit after the step: constant, vehicles are conserved)."""
    return {**tr.info, "fleet": tr.next_state.idle.sum() + tr.next_state.in_transit.sum()}


def record_trace(tr: Transition) -> dict[str, jax.Array]:
    """:func:`record_kpis` plus ``idle`` (N,), ``in_transit`` () on the road, ``action`` (N,), ``flow`` (N, N)."""
    return {**record_kpis(tr), "idle": tr.state.idle, "in_transit": tr.state.in_transit.sum(),
            "action": tr.action, "flow": tr.flow}


def check_episode_arguments(policy, key, scenario, what: str, key_shape: tuple) -> None:
    """``TypeError``/``ValueError`` naming ``what``'s argument that is not what it takes: a policy function, a
    :class:`Scenario`, and new-style keys (``jax.random.key``) of ``key_shape`` (None: any length)."""
    if not callable(policy):
        raise TypeError(f"{what} takes a policy function (key, obs, state, scenario) -> action, got {policy!r}"
                        " (a registered policy's name goes to amodjax.evaluate)")
    if not isinstance(scenario, Scenario):
        raise TypeError(f"{what} takes a Scenario (amodjax.make or amodjax.load_scenario), got {scenario!r}")
    typed = isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    raw = isinstance(key, jax.Array) and key.dtype == jnp.uint32 and key.shape[-1:] == (2,)  # jax.random.PRNGKey
    if not (typed or raw):
        raise TypeError(f"{what} takes PRNG keys (jax.random.key(seed), or amodjax.episode_keys(seed, n) for "
                        f"several), got {type(key).__name__} {getattr(key, 'shape', '')}")
    shape = key.shape if typed else key.shape[:-1]
    if len(shape) != len(key_shape):
        raise ValueError(f"{what} takes {'one key' if not key_shape else 'a (B,) array of keys'}, "
                         f"got keys of shape {shape}" + (" (batch_rollout runs several)" if key_shape == () else
                                                         " (rollout runs one)"))


def rollout(env: AMoDEnv, policy: Policy, key: jax.Array, scenario: Scenario,
            record: Record = record_kpis) -> Any:
    """One episode of ``scenario.steps`` steps; ``record`` of every step, stacked on a leading (T,) axis.

    The default records the per-step KPIs (``info`` plus ``fleet``); :func:`record_trace` adds
    the idle vehicles, the action and the flow at each decision point.
    """
    check_episode_arguments(policy, key, scenario, "rollout", key_shape=())
    check_one_city(scenario, "rollout")
    reset_key, step_keys = split_episode_key(key, scenario.steps)
    obs, state = env.reset(reset_key, scenario)

    def body(carry, step_key):
        obs, state = carry
        policy_key, env_key = split_step_key(step_key)
        action = policy(policy_key, obs, state, scenario)
        next_obs, next_state, reward, _, info, flow = env.step_with_flow(env_key, state, action, scenario)
        tr = Transition(policy_key, obs, state, action, reward, info, flow, next_obs, next_state)
        return (next_obs, next_state), record(tr)

    _, recorded = jax.lax.scan(body, (obs, state), step_keys)
    return recorded


def batch_rollout(env: AMoDEnv, policy: Policy, keys: jax.Array, scenario: Scenario,
                  record: Record = record_kpis) -> Any:
    """:func:`rollout` vmapped over ``keys`` (B,); recorded arrays (B, T, ...).  A stacked ``scenario``
    (:func:`~amodjax.core.scenario.stack`, B cities) gives each episode its own city."""
    check_episode_arguments(policy, keys, scenario, "batch_rollout", key_shape=(None,))
    per_episode = 0 if is_stacked(scenario) else None
    if per_episode == 0 and keys.shape[0] != scenario.initial_idle.shape[0]:
        raise ValueError(f"batch_rollout: a stacked scenario of {scenario.initial_idle.shape[0]} cities takes one key "
                         f"per city, got {keys.shape[0]} keys")
    return jax.vmap(lambda k, sc: rollout(env, policy, k, sc, record), in_axes=(0, per_episode))(keys, scenario)


def episode_totals(infos: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Sum the per-step KPIs over the (last) step axis (float sums in a batch-independent order)."""
    return {k: ordered_sum(v, -1) for k, v in infos.items() if k not in ("fleet", "action_sanitised")}
