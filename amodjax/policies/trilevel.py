"""The exact MPC-tri-level optimum of a tiny city: dynamic programming over the simulator's states.

The tri-level problem (the paper's oracle): with perfect foresight of one episode's demand,
choose the desired idle distribution of every step so that the episode's reward is maximal,
where the lower levels are the simulator's own: the greedy matching of each step and the
min-cost rebalancing flow that meets the desired counts.  It is bilevel and NP-hard; on a tiny
city it is solved exactly here by enumerating every action the environment can tell apart:

* An action ``a`` reaches the environment as ``d_i = floor(a_i * M)`` (``M`` idle vehicles,
  :func:`amodjax.core.actions.desired_counts`), so the distinct actions are the integer vectors
  ``d >= 0`` on the ``R`` real regions with ``M - R < sum(d) <= M`` (each is ``floor`` of some
  point of the simplex): :func:`reachable_counts`.
* Demand comes from the episode key and the solver's tie-breaks from the step keys, so the
  future of an episode depends on the step and on ``(idle, in_transit)`` after the matching
  alone.  The states reached at one step are merged, keeping the best reward so far; the
  value of a state includes its step's matching reward, so merged states are truly
  equivalent (their differing matching revenues are accounted before the merge).

The issue asked for a MILP with the lower levels' optimality conditions; this search needs no
re-modelling of the greedy matching's ranks and ties or of the flow's tie-breaks (each would
itself need checking against the simulator), is exact by construction, and reaches the same
sizes a MIP of that form could.  :func:`exact_trilevel` raises ``ValueError`` past
``max_transitions`` instead of running for hours.

Shapes: ``N`` regions (``R`` real), ``T`` steps, ``S`` states of a step, ``C`` candidate transitions.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import jax
import numpy as np

from amodjax.core.env import AMoDEnv, EnvConfig, matching_reward
from amodjax.core.episode import split_episode_key, split_step_key
from amodjax.core.scenario import Scenario


@dataclass(frozen=True)
class TriLevelOptimum:
    """``reward`` of the best episode, its desired counts ``desired`` (T, N), states searched per step."""

    reward: float
    desired: np.ndarray
    states: tuple[int, ...]


def reachable_counts(idle_total: int, mask: np.ndarray) -> np.ndarray:
    """Every desired-count vector (C, N) int32 an action can give ``idle_total`` idle vehicles over the
    real regions ``mask`` (N,): ``d >= 0``, 0 on padding, ``idle_total - R < sum(d) <= idle_total``."""
    real = np.flatnonzero(mask)
    rows = []
    for total in range(max(idle_total - len(real) + 1, 0), idle_total + 1):
        for multiset in itertools.combinations_with_replacement(range(len(real)), total):
            d = np.zeros(mask.shape[0], np.int32)
            np.add.at(d, real[list(multiset)], 1)
            rows.append(d)
    return np.stack(rows)


def _transition(config, key, demand_key, state, desired, scenario):
    """One step from desired counts: (next state without its demand key, -rebalancing cost, next
    matching reward).  The states of a search share the episode's demand key, kept apart so the
    rest of a state lives on the host as plain arrays."""
    state = state.replace(demand_key=demand_key)
    _, next_state, reward, _, _, _ = AMoDEnv(config).step_to_counts(key, state, desired, scenario)
    return (next_state.replace(demand_key=None), reward - matching_reward(state, config),
            matching_reward(next_state, config))


_transitions = jax.jit(jax.vmap(_transition, in_axes=(None, None, None, 0, 0, None)), static_argnums=0)
_reset = jax.jit(lambda config, key, scenario: AMoDEnv(config).reset(key, scenario)[1], static_argnums=0)


CHUNK = 256  # transitions per compiled call: one compilation whatever the number of states


def _step_all(config, key, demand_key, frontier, origin, desired, scenario):
    """:func:`_transition` of every candidate (state ``origin[c]`` of ``frontier``, counts ``desired[c]``),
    in padded chunks of :data:`CHUNK`; (next states (C,), -rebalancing costs (C,), next matching rewards (C,))."""
    count = len(origin)
    pad = -count % CHUNK
    origin = np.concatenate([origin, np.zeros(pad, origin.dtype)])
    desired = np.concatenate([desired, np.zeros((pad, desired.shape[1]), desired.dtype)])
    chunks = []
    for i in range(0, len(origin), CHUNK):
        rows = origin[i : i + CHUNK]
        states = jax.tree.map(lambda x, rows=rows: x[rows], frontier)
        chunks.append(_transitions(config, key, demand_key, states, desired[i : i + CHUNK], scenario))
    states, cost, matching = jax.tree.map(lambda *xs: np.concatenate(xs)[:count], *chunks)
    return states, cost.astype(np.float64), matching.astype(np.float64)


DEFAULT_ENV_CONFIG = EnvConfig()


def exact_trilevel(scenario: Scenario, key: jax.Array, env_config: EnvConfig = DEFAULT_ENV_CONFIG,
                   max_transitions: int = 200_000) -> TriLevelOptimum:
    """The tri-level optimum of the episode of ``key`` (the demand of ``rollout(env, policy, key, scenario)``).

    Forward dynamic programming over the merged states of each step (see the module docstring);
    ``ValueError`` when a step would need more than ``max_transitions`` simulator steps.
    """
    mask = np.asarray(scenario.node_mask, bool)
    reset_key, step_keys = split_episode_key(key, scenario.steps)
    start = _reset(env_config, reset_key, scenario)
    value = np.array([matching_reward(start, env_config)], np.float64)
    frontier = jax.tree.map(lambda x: np.asarray(x)[None], start.replace(demand_key=None))  # S = 1, on the host
    parents, choices, sizes = [], [], []
    for t in range(scenario.steps):
        totals = frontier.idle.sum(1)
        options = {int(m): reachable_counts(int(m), mask) for m in np.unique(totals)}
        origin = np.concatenate([np.full(len(options[int(m)]), s) for s, m in enumerate(totals)])
        desired = np.concatenate([options[int(m)] for m in totals])
        count = len(origin)
        if count > max_transitions:
            raise ValueError(f"exact tri-level search: step {t} has {count:,} transitions "
                             f"({len(totals):,} states), over max_transitions={max_transitions:,}; "
                             "the city or the fleet is too big for an exact search")
        _, env_key = split_step_key(step_keys[t])
        nxt, step_value, next_matching = _step_all(env_config, env_key, start.demand_key, frontier, origin, desired,
                                                   scenario)
        total = value[origin] + step_value
        if t < scenario.steps - 1:  # the matching after the last step is not part of the episode
            total = total + next_matching
        # merge equal (idle, in_transit): the best candidate of each group survives
        signature = np.concatenate([nxt.idle, nxt.in_transit.reshape(count, -1)], 1)
        _, group = np.unique(signature, axis=0, return_inverse=True)
        group = group.reshape(-1)
        order = np.lexsort((-total, group))  # by group, best first
        best = order[np.r_[True, group[order][1:] != group[order][:-1]]]
        frontier = jax.tree.map(lambda x, best=best: x[best], nxt)
        value = total[best]
        parents.append(origin[best])
        choices.append(desired[best])
        sizes.append(len(totals))
    # follow the parents back from the best final state
    node = int(np.argmax(value))
    plan = []
    for t in reversed(range(scenario.steps)):
        plan.append(choices[t][node])
        node = int(parents[t][node])
    return TriLevelOptimum(reward=float(value.max()), desired=np.stack(plan[::-1]), states=tuple(sizes))
