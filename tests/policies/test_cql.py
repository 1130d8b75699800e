"""CQL baseline: hierarchy, leaf distribution, deterministic training, registry entry."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amodjax.cities.synthetic import grid_city
from amodjax.core.env import AMoDEnv
from amodjax.core.scenario import pad
from amodjax.eval.evaluation import evaluate_policy
from amodjax.policies import equal_distribution, registry
from amodjax.policies.cql import (
    CQLConfig,
    bisection_tree,
    cql_policy,
    empty_table,
    leaf_distribution,
    learn_cql,
    non_ed_share,
    train_cql,
)

SMALL = CQLConfig(episodes=16, batch=4, min_visits=1, epsilon=0.5)  # explores: non-ED cells get visits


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


def test_registry_entry_trains_once_and_evaluates():
    context = registry.PolicyContext(AMoDEnv(), grid_city(2, 2, steps=3))
    run = registry.evaluate("cql:8", context, episodes=2, batch=2, seed=0)
    assert run["per_episode"]["reward"].shape == (2,)
    from amodjax.policies import cql

    size = len(cql._TRAINED)
    registry.evaluate("cql:8", context, episodes=2, batch=2, seed=0)
    assert len(cql._TRAINED) == size
    registry.evaluate("cql:8:1", context, episodes=2, batch=2, seed=0)  # another training seed: another table
    assert len(cql._TRAINED) == size + 1
    for bad in ("cql:0", "cql:8:", "cql:8:x", "cql:x:1"):
        with pytest.raises(ValueError, match="training seed"):
            registry.check_name(bad)
