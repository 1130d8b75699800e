"""The policy registry: a new policy is one decorated function in its own module, usable by every command.

Two kinds of entries:

* ``@policy("name")`` — a factory ``(context, argument) -> Policy`` for a pure JAX policy
  ``(key, obs, state, scenario) -> action``; evaluated compiled and vmapped.
* ``@host_runner("name")`` — ``(context, argument, keys) -> per-step info (B, T)`` for a
  planner that runs on the host (e.g. the MPC oracle, which calls an LP solver).

A name may carry an argument after a colon: ``checkpoint:runs/nyc4``, ``mpc:20``.
Every entry sees the same demand under the same episode keys (paired comparisons).
Each policy module registers itself; :mod:`amodjax.policies` imports the built-ins.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import jax
import numpy as np

from amodjax.core.env import AMoDEnv
from amodjax.core.episode import ActionMode, Policy, episode_keys
from amodjax.core.scenario import Scenario
from amodjax.eval.evaluation import KPIS, evaluate_policy


@dataclass(frozen=True)
class PolicyContext:
    """What a policy factory may need: the environment, the city, the action mode."""

    env: AMoDEnv
    scenario: Scenario
    action: ActionMode = "mean"  # for stochastic policies: "mean" or "sample"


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
        return {"per_episode": per_episode, "compile_s": 0.0, "wall_s": wall, "episodes_per_s": episodes / wall,
                "batch": 1}  # one episode at a time on the host
    raise KeyError(f"unknown policy '{name}' (known: {', '.join(names())}, checkpoint:PATH)")
