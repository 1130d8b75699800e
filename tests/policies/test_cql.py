"""CQL baseline: hierarchy, leaf distribution, deterministic training, registry entry."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amodjax.cities.synthetic import grid_city
from amodjax.core.env import AMoDEnv, matching_reward
from amodjax.core.episode import batch_rollout, episode_keys
from amodjax.core.scenario import pad
from amodjax.eval.evaluation import evaluate_policy
from amodjax.policies import equal_distribution, registry
from amodjax.policies.cql import (
    VALIDATION_SEED,
    CQLConfig,
    bisection_tree,
    cql_policy,
    empty_table,
    leaf_distribution,
    learn_cql,
    non_ed_share,
    step_rewards,
    train_cql,
)

SMALL = CQLConfig(episodes=16, batch=4, min_visits=1, epsilon=0.5, validations=0)  # explores: non-ED cells visited


def test_hierarchy_covers_each_real_region_once():
    coords = np.random.default_rng(0).uniform(size=(7, 2))
    mask = np.array([True] * 5 + [False] * 2)
    members, left = bisection_tree(coords, mask)
    assert members.shape == (4, 7)
    assert not members[:, 5:].any()
    assert members[0].sum() == 5 and (left <= members).all()
    # the leaves: regions that are in no internal node's children set other than singletons
    right = members & ~left
    children = np.concatenate([left, right])
    leaves = children[children.sum(1) == 1]
    assert sorted(np.flatnonzero(leaves.any(0))) == [0, 1, 2, 3, 4]
    assert leaves.sum(0)[:5].tolist() == [1] * 5


def test_leaf_distribution_is_a_simplex_point_for_any_table():
    scenario = pad(grid_city(2, 3, steps=4), 8)
    table = empty_table(scenario)
    mask = np.asarray(scenario.node_mask)
    for seed in range(5):
        actions = jax.random.randint(jax.random.key(seed), (table.q.shape[0],), 0, table.q.shape[-1])
        dist = np.asarray(leaf_distribution(table, actions, scenario.node_mask))
        assert np.isclose(dist.sum(), 1.0, atol=1e-5) and (dist >= 0).all() and (dist[~mask] == 0).all()


def test_untrained_table_is_equal_distribution():
    scenario = grid_city(3, 3, steps=4)
    _, state = AMoDEnv().reset(jax.random.key(0), scenario)
    action = cql_policy(empty_table(scenario))(jax.random.key(1), None, state, scenario)
    np.testing.assert_allclose(action, equal_distribution(None, None, state, scenario), atol=1e-6)


@pytest.mark.slow
def test_training_is_deterministic_and_learns():
    """Same key, same table; a learning curve per batch; the greedy policy leaves ED's split."""
    scenario = grid_city(2, 2, steps=5)
    env = AMoDEnv()
    a, curve = learn_cql(env, scenario, jax.random.key(3), SMALL)
    b = train_cql(env, scenario, jax.random.key(3), SMALL)
    np.testing.assert_array_equal(a.q, b.q)
    assert curve.shape == (SMALL.episodes // SMALL.batch,) and np.isfinite(np.asarray(curve)).all()
    keys = jax.random.split(jax.random.key(0), 4)
    assert float(non_ed_share(env, empty_table(scenario, SMALL), scenario, keys)) == 0.0  # untrained = ED
    assert 0.0 < float(non_ed_share(env, a, scenario, keys)) <= 1.0
    assert float(jnp.sum(a.visits)) == SMALL.episodes * scenario.steps * a.q.shape[0]
    assert bool(jnp.any(a.q != 0))
    run = evaluate_policy(env, cql_policy(a), scenario, 4, 4, 0)
    assert np.isfinite(run["per_episode"]["reward"]).all()


@pytest.mark.slow
def test_registry_entry_trains_once_and_evaluates():
    context = registry.PolicyContext(AMoDEnv(), grid_city(2, 2, steps=3))
    run = registry.evaluate("cql:8", context, episodes=2, batch=2, seed=0)
    assert run["per_episode"]["reward"].shape == (2,)
    from amodjax.policies import cql

    size = len(cql._TRAINED)
    registry.evaluate("cql:8", context, episodes=2, batch=2, seed=0)
    assert len(cql._TRAINED) == size
    compiled = cql._learn._cache_size()
    registry.evaluate("cql:8:1", context, episodes=2, batch=2, seed=0)  # another training seed: another table
    assert len(cql._TRAINED) == size + 1
    assert cql._learn._cache_size() == compiled  # ... from the same compiled training
    for bad in ("cql:0", "cql:8:", "cql:8:x", "cql:x:1"):
        with pytest.raises(ValueError, match="training seed"):
            registry.check_name(bad)


def test_next_step_credit_sums_to_the_episode_reward_less_the_first_matching():
    """``"next"`` credits step t with step t + 1's matching: over an episode, the return less step 0's matching."""
    scenario = grid_city(2, 2, steps=6)
    env = AMoDEnv()
    table = empty_table(scenario, SMALL)
    keys = jax.random.split(jax.random.key(4), 3)
    rewards = {c: batch_rollout(env, equal_distribution, keys, scenario, step_rewards(env, table, scenario, c))
               for c in ("global", "next")}
    first_matching = batch_rollout(env, equal_distribution, keys, scenario,
                                   lambda tr: matching_reward(tr.state, env.config))[:, 0]
    np.testing.assert_allclose(rewards["next"][..., 0].sum(1), rewards["global"][..., 0].sum(1) - first_matching,
                               rtol=1e-5)
    assert (rewards["next"] == rewards["next"][..., :1]).all()  # every node the same


def test_local_credit_adds_up_over_the_hierarchy():
    """A node's local reward is the sum of its two halves' (2x2 city: root = both 2-region children)."""
    scenario = grid_city(2, 2, steps=6)
    env = AMoDEnv()
    table = empty_table(scenario, SMALL)
    assert table.members.sum(1).tolist() == [4, 2, 2]
    local = batch_rollout(env, equal_distribution, jax.random.split(jax.random.key(5), 3), scenario,
                          step_rewards(env, table, scenario, "local"))
    np.testing.assert_allclose(local[..., 0], local[..., 1] + local[..., 2], rtol=1e-5, atol=1e-4)
    assert np.abs(np.asarray(local[..., 1] - local[..., 2])).max() > 0  # the halves differ: not one shared reward


def test_the_best_validated_table_is_kept():
    """Validating after every batch keeps a table at least as good on the validation episodes as the last one."""
    scenario = grid_city(2, 2, steps=5)
    env = AMoDEnv()
    last = train_cql(env, scenario, jax.random.key(3), SMALL)
    best = train_cql(env, scenario, jax.random.key(3), dataclasses.replace(SMALL, validations=SMALL.episodes))
    val_keys = episode_keys(VALIDATION_SEED, SMALL.val_episodes)

    def score(table):
        return float(batch_rollout(env, cql_policy(table), val_keys, scenario)["reward"].sum(-1).mean())

    assert score(best) >= score(last)
    assert float(jnp.sum(best.visits)) <= float(jnp.sum(last.visits))  # an earlier (or the last) table


def test_bad_cql_settings_are_refused():
    with pytest.raises(ValueError, match="credit must be one of global, next, local"):
        CQLConfig(credit="shared")
    with pytest.raises(ValueError, match="validations must be >= 0"):
        CQLConfig(validations=-1)
