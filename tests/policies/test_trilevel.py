"""MPC-tri-level bracket on tiny cities: mpc3 <= exact tri-level optimum <= MPC-standard, per episode."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from amodjax import policies
from amodjax.cities.synthetic import grid_city
from amodjax.core.actions import desired_counts
from amodjax.core.env import AMoDEnv, EnvConfig
from amodjax.core.episode import batch_rollout, split_episode_key, split_step_key
from amodjax.policies.mpc import MPCConfig, mpc3_episode, mpc_episode
from amodjax.policies.trilevel import exact_trilevel, reachable_counts

STEPS = 5
KEYS = jax.random.split(jax.random.key(11), 8)


@pytest.fixture(scope="module")
def city():
    # 3 regions in a row (travel 1-2 steps), 2 vehicles each, demand heavy enough that moving pays
    return grid_city(1, 3, steps=STEPS, vehicles_per_region=2, base_rate=0.8, peak_rate=2.0)


@pytest.fixture(scope="module")
def bracket(city):
    """Per key: (mpc3 reward, exact optimum, MPC-standard reward) with the whole episode as window."""
    config = MPCConfig(horizon=STEPS)
    rows = []
    for key in KEYS:
        rows.append((mpc3_episode(city, key, config)["reward"].sum(), exact_trilevel(city, key),
                     mpc_episode(city, key, config)["reward"].sum()))
    return rows


def test_reachable_counts_are_the_floors_of_the_simplex():
    mask = np.array([True, True, False, True])
    counts = reachable_counts(3, mask)
    assert (counts[:, 2] == 0).all() and len(np.unique(counts, axis=0)) == len(counts)
    assert set(counts.sum(1)) == {1, 2, 3}  # 3 - 3 < sum <= 3
    # every floor of an action is in the set, and the set has nothing else: random actions reach
    # the sums below 3 (fractional parts summing to 1 or 2), the exact shares c / 3 the sums of 3
    rng = np.random.default_rng(0)
    actions = [np.insert(a, 2, 0.0) for a in rng.dirichlet(np.full(3, 0.5), 2000)]
    actions += [c / 3 for c in counts if c.sum() == 3]
    floors = {tuple(int(v) for v in desired_counts(a, np.array([1, 1, 0, 1]), mask)) for a in actions}
    assert floors == {tuple(int(v) for v in c) for c in counts}


def test_mpc3_lower_bound_exact_optimum_upper_bound(bracket):
    for mpc3, exact, standard in bracket:
        assert mpc3 <= exact.reward + 1e-3
        assert exact.reward <= standard + 1e-3
    # neither bound is trivial on these draws: mpc3 falls short of the optimum, which MPC-standard exceeds
    assert any(mpc3 < exact.reward - 1e-3 for mpc3, exact, _ in bracket)
    assert any(exact.reward < standard - 1e-3 for _, exact, standard in bracket)


def test_exact_optimum_beats_every_three_step_policy(city, bracket):
    branches = [policies.equal_distribution, policies.no_rebalancing, policies.random_distribution]

    @jax.jit
    def rewards(index, keys, scenario):
        def policy(*args):
            return jax.lax.switch(index, branches, *args)
        return batch_rollout(AMoDEnv(), policy, keys, scenario)["reward"].sum(-1)

    exact = np.array([optimum.reward for _, optimum, _ in bracket])
    for index in range(len(branches)):
        assert (np.asarray(rewards(index, KEYS, city)) <= exact + 1e-3).all()


def test_exact_plan_replays_to_its_reward(city, bracket):
    """The returned desired counts, stepped through the environment, earn the reported optimum."""
    env = AMoDEnv()
    reset, step = jax.jit(env.reset), jax.jit(env.step_to_counts)
    for key, (_, exact, _) in zip(KEYS, bracket, strict=True):
        reset_key, step_keys = split_episode_key(key, STEPS)
        _, state = reset(reset_key, city)
        total = 0.0
        for t in range(STEPS):
            _, state, reward, _, _, _ = step(split_step_key(step_keys[t])[1], state, exact.desired[t], city)
            total += float(reward)
        assert total == pytest.approx(exact.reward, abs=1e-3)
        assert int(state.idle.sum() + state.in_transit.sum()) == int(city.fleet_size)


def test_search_refuses_a_city_too_big(city):
    with pytest.raises(ValueError, match="too big for an exact search"):
        exact_trilevel(city, KEYS[0], EnvConfig(), max_transitions=10)
