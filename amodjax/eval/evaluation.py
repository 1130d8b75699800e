"""Evaluate a policy over many episodes: one compiled, vmapped batch function, reused."""

from __future__ import annotations

import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, NamedSharding, PartitionSpec
from jax.tree_util import Partial

from amodjax.core.env import AMoDEnv
from amodjax.core.episode import Policy, batch_rollout, episode_keys, episode_totals
from amodjax.core.scenario import Scenario
from amodjax.distributed import fetch, put

KPIS = ("reward", "served_demand", "requests", "revenue", "trip_cost", "rebalancing_cost",
        "rebalancing_vehicles", "matching_reward")


def episode_sharding(devices: int | None = None) -> NamedSharding | None:
    """Sharding of a batch of episodes over the first ``devices`` devices (None: all of them; None is returned
    for one).  ``ValueError`` for a count outside ``[1, jax.device_count()]``."""
    available = jax.device_count()
    if devices is not None and not 1 <= devices <= available:
        raise ValueError(f"--devices must be in [1, {available}] (the devices JAX sees), got {devices}")
    devices = available if devices is None else devices
    if devices <= 1:
        return None
    # Auto axis types: with the default (explicit) mesh a vmapped solver fails to find the axis.
    mesh = jax.make_mesh((devices,), ("episodes",), axis_types=(AxisType.Auto,),
                         devices=jax.devices()[:devices])
    return NamedSharding(mesh, PartitionSpec("episodes"))


@partial(jax.jit, static_argnums=0)
def _batch_totals(env: AMoDEnv, policy: Partial, keys: jax.Array, scenario: Scenario) -> dict:
    """Per-episode totals of a batch.  Policy and scenario are arguments, not constants: evaluations
    of one shape (cities, checkpoints acting alike) share the compilation, and compute as training did."""
    return episode_totals(batch_rollout(env, policy, keys, scenario))


def evaluate_policy(
    env: AMoDEnv, policy: Policy, scenario: Scenario, episodes: int, batch: int, seed: int,
    devices: int | None = 1,
) -> dict:
    """Run ``episodes`` episodes in vmapped batches of ``batch``; per-episode totals and timing.

    The last batch is padded to full size so one compiled function serves every batch.
    ``compile_s`` is the first call's extra time (0 when an evaluation of the same shapes, policy
    structure and environment compiled it before); ``wall_s`` excludes it.  With ``devices``
    > 1 (``None``: all that JAX sees, over every process of a multi-process run) each batch is
    split over the devices (``jax.sharding``; the batch is rounded up to a multiple of the device
    count); results are identical.
    """
    if episodes < 1 or batch < 1:
        raise ValueError(f"episodes and batch must be >= 1, got {episodes} and {batch}")
    sharding = episode_sharding(devices)
    batch = min(batch, episodes)
    if sharding is not None:
        width = sharding.mesh.size
        batch = -(-batch // width) * width
    keys = episode_keys(seed, episodes)
    n_batches = -(-episodes // batch)
    keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], n_batches * batch - episodes, axis=0)])
    if sharding is not None:
        keys = put(keys, sharding)
    policy = policy if isinstance(policy, Partial) else Partial(policy)

    t0 = time.perf_counter()
    compiled = _batch_totals.lower(env, policy, keys[:batch], scenario).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    parts = [jax.block_until_ready(compiled(policy, keys[b * batch : (b + 1) * batch], scenario))
             for b in range(n_batches)]
    wall_s = time.perf_counter() - t0
    parts = fetch(parts)  # with several processes, every process gets every episode's totals
    per_episode = {k: np.concatenate([p[k] for p in parts])[:episodes] for k in KPIS}
    return {
        "per_episode": per_episode,
        "compile_s": compile_s,
        "wall_s": wall_s,
        "episodes_per_s": episodes / wall_s,
        "batch": batch,  # the batch used (capped at episodes, rounded up to the device count)
    }


def summarize(per_episode: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Mean and std (over episodes) of every KPI."""
    return {k: {"mean": float(np.mean(v)), "std": float(np.std(v))} for k, v in per_episode.items()}
