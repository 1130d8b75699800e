"""evaluate_policy compiles once per shape: cities and checkpoints that act alike share it."""

from __future__ import annotations

import jax
import numpy as np

from amodjax.agents import a2c
from amodjax.cities.synthetic import grid_city
from amodjax.core.env import AMoDEnv
from amodjax.core.episode import batch_rollout, episode_keys, episode_totals
from amodjax.eval.evaluation import evaluate_policy
from amodjax.policies.heuristics import equal_distribution

CITY, OTHER = grid_city(3, 3, steps=4), grid_city(3, 3, steps=4, seed=1)


def test_cities_of_one_shape_share_the_compiled_evaluation_and_score_as_alone():
    traces = []

    def counted_ed(key, obs, state, scenario):  # runs when traced, not when executed
        traces.append(1)
        return equal_distribution(key, obs, state, scenario)

    first = evaluate_policy(AMoDEnv(), counted_ed, CITY, 4, 4, 0)
    n = len(traces)
    second = evaluate_policy(AMoDEnv(), counted_ed, OTHER, 4, 4, 0)  # an equal, new environment
    assert n > 0 and len(traces) == n
    alone = jax.jit(lambda k: episode_totals(batch_rollout(AMoDEnv(), equal_distribution, k, OTHER)))
    np.testing.assert_array_equal(second["per_episode"]["reward"], np.asarray(alone(episode_keys(0, 4))["reward"]))
    assert not np.array_equal(first["per_episode"]["reward"], second["per_episode"]["reward"])


def test_checkpoints_that_act_alike_share_the_compiled_evaluation(monkeypatch):
    traces = []
    act = a2c.Actor.__call__

    def counted(self, *args):
        traces.append(1)
        return act(self, *args)

    monkeypatch.setattr(a2c.Actor, "__call__", counted)
    env = AMoDEnv()
    rewards = []
    for lr, seed in ((1e-3, 0), (5e-4, 1)):  # trained differently, act alike
        agent = a2c.A2C(a2c.A2CConfig(actor_lr=lr), env)
        params = jax.tree.map(lambda x, s=seed: x * 10 ** s, agent.init(jax.random.key(seed), CITY).params["actor"])
        rewards.append(evaluate_policy(env, agent.policy(params), CITY, 4, 4, 0)["per_episode"]["reward"])
        if seed == 0:
            n = len(traces)
    assert n > 0 and len(traces) == n
    assert not np.array_equal(*rewards)  # the parameters are arguments, not the first run's constants
    floor = a2c.A2C(a2c.A2CConfig(min_concentration=0.0), env)  # acts otherwise: its own compilation
    evaluate_policy(env, floor.policy(params), CITY, 4, 4, 0)
    assert len(traces) > n
