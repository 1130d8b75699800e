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

from amodjax.configs import is_seed
from amodjax.core.env import AMoDEnv
from amodjax.core.episode import ACTION_MODES, ActionMode, Policy, episode_keys
from amodjax.core.scenario import Scenario, check_one_city
from amodjax.distributed import stack_processes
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
ARGUMENTS: dict[str, str | None] = {}  # name -> what its ":ARG" is ("PATH", "H", ...), None = takes none
SAMPLING: set[str] = set()  # names whose actions follow PolicyContext.action (the others ignore it)
INTEGER_ARGUMENTS = ("H",)  # argument names that must be positive integers
SEEDED_ARGUMENTS = ("EPISODES[:SEED]",)  # a positive integer, optionally ":" and a training seed >= 0


def policy(name: str, argument: str | None = None, samples: bool = False):
    """Register a factory as policy ``name``; ``argument`` names what ``name:ARG`` takes (None: nothing);
    ``samples``: its actions follow the context's action mode (mean or sampled)."""

    def register(factory: PolicyFactory) -> PolicyFactory:
        POLICIES[name], ARGUMENTS[name] = factory, argument
        if samples:
            SAMPLING.add(name)
        return factory

    return register


def host_runner(name: str, argument: str | None = None):
    """Register a host-side planner as policy ``name`` (``argument`` as for :func:`policy`)."""

    def register(runner: HostRunner) -> HostRunner:
        HOST_RUNNERS[name], ARGUMENTS[name] = runner, argument
        return runner

    return register


def split_name(name: str) -> tuple[str, str | None]:
    base, _, arg = name.partition(":")
    return base, (arg or None)


def known(name: str) -> bool:
    base, _ = split_name(name)
    return base in POLICIES or base in HOST_RUNNERS


def check_name(name: str) -> str:
    """``name`` if it is a registered policy with a valid argument, else ``ValueError`` saying what is wrong
    (``TypeError`` for something that is not a name, such as a policy function)."""
    if not isinstance(name, str):
        raise TypeError(f"policy must be a registered name (see available_policies()), got {name!r}: "
                        "rollout() and batch_rollout() take a policy function, and "
                        "@amodjax.policies.registry.policy(NAME) registers one by name")
    base, arg = split_name(name)
    if not known(base):
        raise ValueError(f"unknown policy {base!r} (known: {', '.join(names())})")
    expected = ARGUMENTS.get(base)
    if expected is None and (arg is not None or name.endswith(":")):
        raise ValueError(f"policy {base!r} takes no argument, got {name!r}")
    if expected == "PATH" and arg is None:
        raise ValueError(f"policy {base!r} needs a path: {base}:PATH")
    if expected in INTEGER_ARGUMENTS and arg is not None and not (arg.isdigit() and int(arg) > 0):
        raise ValueError(f"{base}:{expected} needs a positive integer {expected}, got {arg!r}")
    if expected in SEEDED_ARGUMENTS and arg is not None:
        first, _, seed = arg.partition(":")
        if not (first.isdigit() and int(first) > 0) or (":" in arg and not seed.isdigit()):
            raise ValueError(f"{base}:{expected} needs a positive integer, optionally followed by ':' and a "
                             f"training seed >= 0 (e.g. {base}:3000:1), got {arg!r}")
    return name


def follows_action(name: str) -> bool:
    """Whether policy ``name``'s actions depend on the action mode (a checkpoint's Dirichlet mean or draws)."""
    return split_name(name)[0] in SAMPLING


def names() -> list[str]:
    return sorted(POLICIES) + sorted(HOST_RUNNERS)


def evaluate(name: str, context: PolicyContext, episodes: int, batch: int, seed: int,
             devices: int | None = 1) -> dict:
    """Per-episode totals and timing of policy ``name`` on ``episodes`` episodes (paired keys)."""
    base, arg = split_name(check_name(name))
    if context.action not in ACTION_MODES:
        raise ValueError(f"action must be one of {list(ACTION_MODES)}, got {context.action!r}")
    if not is_seed(seed):
        raise ValueError(f"seed must be an integer in [0, 2**63), got {seed!r}")
    check_one_city(context.scenario, "evaluate")  # a stacked one would average its cities' episodes
    if base in POLICIES:
        fn = POLICIES[base](context, arg)
        return evaluate_policy(context.env, fn, context.scenario, episodes, batch, seed, devices)
    if base in HOST_RUNNERS:
        # episode e runs on process e % P (P processes in the run), its totals are gathered on all
        procs, share = jax.process_count(), -(-episodes // jax.process_count())
        mine = np.arange(jax.process_index(), episodes, procs)
        local = np.zeros((len(KPIS), share), np.float32)  # this process's episodes, padded to the share
        t0 = time.perf_counter()
        if len(mine):
            infos = HOST_RUNNERS[base](context, arg, episode_keys(seed, episodes)[mine])
            local[:, : len(mine)] = [np.asarray(infos[k]).sum(-1) for k in KPIS]
        wall = time.perf_counter() - t0
        gathered = stack_processes(local)  # (P, KPIs, share): episode p + P j at [p, :, j]
        per_episode = {k: gathered[:, i].T.reshape(-1)[:episodes] for i, k in enumerate(KPIS)}
        return {"per_episode": per_episode, "compile_s": 0.0, "wall_s": wall, "episodes_per_s": episodes / wall,
                "batch": 1}  # one episode at a time on the host
    raise KeyError(f"unknown policy '{name}' (known: {', '.join(names())}, checkpoint:PATH)")
