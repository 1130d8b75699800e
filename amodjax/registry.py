"""A small policy registry: a new policy is one decorated function, usable by every command.

Two kinds of entries:

* ``@policy("name")`` — a factory ``(context, argument) -> Policy`` for a pure JAX policy
  ``(key, obs, state, scenario) -> action``; evaluated compiled and vmapped.
* ``@host_runner("name")`` — ``(context, argument, keys) -> per-step info (B, T)`` for a
  planner that runs on the host (e.g. the MPC oracle, which calls an LP solver).

A name may carry an argument after a colon: ``checkpoint:runs/nyc4``, ``mpc:20``.
Every entry sees the same demand under the same episode keys (paired comparisons).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import jax
import numpy as np

from amodjax.env import AMoDEnv
from amodjax.evaluation import KPIS, episode_keys, evaluate_policy
from amodjax.policies import Policy, equal_distribution, no_rebalancing
from amodjax.scenario import Scenario


@dataclass(frozen=True)
class PolicyContext:
    """What a policy factory may need: the environment, the city, the action mode."""

    env: AMoDEnv
    scenario: Scenario
    action: str = "mean"  # for stochastic policies: "mean" or "sample"


PolicyFactory = Callable[[PolicyContext, str | None], Policy]
HostRunner = Callable[[PolicyContext, str | None, jax.Array], dict[str, np.ndarray]]
POLICIES: dict[str, PolicyFactory] = {}
HOST_RUNNERS: dict[str, HostRunner] = {}


def policy(name: str):
    def register(factory: PolicyFactory) -> PolicyFactory:
        POLICIES[name] = factory
        return factory

    return register


def host_runner(name: str):
    def register(runner: HostRunner) -> HostRunner:
        HOST_RUNNERS[name] = runner
        return runner

    return register


def split_name(name: str) -> tuple[str, str | None]:
    base, _, arg = name.partition(":")
    return base, (arg or None)


def known(name: str) -> bool:
    base, _ = split_name(name)
    return base in POLICIES or base in HOST_RUNNERS


def names() -> list[str]:
    return sorted(POLICIES) + sorted(HOST_RUNNERS)


def evaluate(name: str, context: PolicyContext, episodes: int, batch: int, seed: int,
             devices: int | None = 1) -> dict:
    """Per-episode totals and timing of policy ``name`` on ``episodes`` episodes (paired keys)."""
    base, arg = split_name(name)
    if base in POLICIES:
        fn = POLICIES[base](context, arg)
        return evaluate_policy(context.env, fn, context.scenario, episodes, batch, seed, devices)
    if base in HOST_RUNNERS:
        keys = episode_keys(seed, episodes)
        t0 = time.perf_counter()
        infos = HOST_RUNNERS[base](context, arg, keys)
        wall = time.perf_counter() - t0
        per_episode = {k: np.asarray(infos[k]).sum(-1) for k in KPIS}
        return {"per_episode": per_episode, "compile_s": 0.0, "wall_s": wall, "episodes_per_s": episodes / wall}
    raise KeyError(f"unknown policy '{name}' (known: {', '.join(names())}, checkpoint:PATH)")


# -- the built-in policies --------------------------------------------------------------------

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
    """Uniformly random desired distribution (a flat Dirichlet), as RL4AMOD's Random baseline."""

    def act(key, obs, state, scenario):
        x = jax.random.exponential(key, (scenario.num_regions,)) * scenario.node_mask
        return x / x.sum()

    return act


@policy("checkpoint")
def _checkpoint(context: PolicyContext, arg: str | None) -> Policy:
    """A policy trained by train.py: ``checkpoint:RUN_DIR`` or ``checkpoint:FILE``."""
    from amodjax.a2c import policy_from_checkpoint

    if not arg:
        raise ValueError("checkpoint policies need a path: checkpoint:PATH")
    return policy_from_checkpoint(arg, context.env, context.scenario, context.action)[0]


@host_runner("mpc")
def _mpc(context: PolicyContext, arg: str | None, keys: jax.Array) -> dict[str, np.ndarray]:
    """MPC-standard oracle (perfect foresight, HiGHS); ``mpc:H`` sets the horizon."""
    from amodjax.mpc import MPCConfig, mpc_episodes

    config = MPCConfig() if arg is None else MPCConfig(horizon=int(arg))
    return mpc_episodes(context.scenario, keys, config, context.env.config)
from amodjax import cql as _cql  # noqa: E402,F401  (registers "cql")
