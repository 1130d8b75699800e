"""MPC-standard: an upper bound of three-step policies, checked against brute force, feasible."""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amodjax import policies
from amodjax.cities.synthetic import grid_city
from amodjax.core.demand import episode_requests
from amodjax.core.env import AMoDEnv, EnvConfig
from amodjax.core.episode import batch_rollout
from amodjax.policies.mpc import (
    MPCConfig,
    integral_rebalancing,
    integral_served,
    mpc_episode,
    mpc_episodes,
    solve_window,
)
from amodjax.solvers import RebalancingSolver

STEPS = 5


@pytest.fixture(scope="module")
def city():
    return grid_city(2, 2, steps=STEPS, vehicles_per_region=3)


def dirichlet_policy(concentration: float) -> policies.Policy:
    def policy(key, obs, state, scenario):
        return jax.random.dirichlet(key, jnp.full(scenario.num_regions, concentration))

    return policy


THREE_STEP_POLICIES = {"ed": policies.equal_distribution, "none": policies.no_rebalancing,
                       "dirichlet1": dirichlet_policy(1.0), "dirichlet0.3": dirichlet_policy(0.3)}


@pytest.fixture(scope="module")
def three_step_rollout():
    """``(keys (B,), policy index) -> infos (B, T)`` for the three-step policies, compiled once,
    with the exact HiGHS rebalancing backend."""
    env = AMoDEnv(EnvConfig(solver=RebalancingSolver(backend="highs")))
    branches = list(THREE_STEP_POLICIES.values())

    def run(keys, index, scenario):
        def policy(key, obs, state, scenario):
            return jax.lax.switch(index, branches, key, obs, state, scenario)

        return batch_rollout(env, policy, keys, scenario)

    return jax.jit(run)


@pytest.fixture(scope="module")
def episodes(city):
    keys = jax.random.split(jax.random.key(7), 4)
    return keys, mpc_episodes(city, keys, MPCConfig(horizon=STEPS))


def test_mpc_bounds_three_step_policies(city, episodes, three_step_rollout):
    keys, mpc = episodes
    for index, name in enumerate(THREE_STEP_POLICIES):
        info = three_step_rollout(keys, index, city)
        np.testing.assert_array_equal(np.asarray(info["requests"]), mpc["requests"])  # the same demand
        assert (mpc["reward"].sum(-1) >= np.asarray(info["reward"]).sum(-1) - 1e-3).all(), name


def test_realised_profit_equals_full_horizon_plan(episodes):
    """With the window covering the episode and integral vertices, the receding plan is kept:
    the unclipped realised profit equals the first LP's optimum (principle of optimality)."""
    _, mpc = episodes
    realised = (mpc["revenue"] - mpc["trip_cost"] - mpc["rebalancing_cost"]).sum(-1)
    np.testing.assert_allclose(realised, mpc["plan_objective"][:, 0], rtol=1e-5)


def test_vehicles_conserved_and_decisions_feasible(city, episodes):
    keys, mpc = episodes
    fleet = int(city.fleet_size)
    reb_time = np.asarray(city.rebalancing_time)
    for b, key in enumerate(keys):
        requests = np.asarray(episode_requests(jax.random.split(key)[0], city.demand_rate, city.poisson))
        assert (mpc["fleet"][b] == fleet).all()
        served, flow, idle = mpc["served"][b], mpc["rebalancing_flow"][b], mpc["idle"][b]
        assert served.dtype.kind == flow.dtype.kind == "i"
        assert (served >= 0).all() and (served <= requests[:STEPS]).all()
        left = idle - served.sum(-1)
        assert (left >= 0).all()
        assert (flow >= 0).all() and (np.diagonal(flow, axis1=1, axis2=2) == 0).all()
        assert (flow.sum(-1) <= left).all()
        np.testing.assert_array_equal(mpc["served_demand"][b], served.sum((1, 2)))
        np.testing.assert_array_equal(mpc["rebalancing_vehicles"][b], flow.sum((1, 2)))
        cost = float(city.cost_per_step)
        np.testing.assert_allclose(mpc["rebalancing_cost"][b], cost * (flow * reb_time).sum((1, 2)), rtol=1e-5)


def test_same_key_same_result(city):
    config = MPCConfig(horizon=3)
    a = mpc_episode(city, jax.random.key(3), config)
    b = mpc_episode(city, jax.random.key(3), config)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])


# ------------------------------------------------ brute force over integer decisions


def brute_force_value(idle, in_transit, requests, weight, trip_time, reb_time, cost, delay):
    """Best total of ``weight * served - cost * r * flow`` over all integer decisions, by dynamic
    programming over (step, idle, vehicles on the road); written without the LP's layout."""
    k, n, _ = requests.shape
    pairs = [(i, j) for i in range(n) for j in range(n)]
    moves = [(i, j) for i in range(n) for j in range(n) if i != j]
    # pending[m]: vehicles that become idle at step s + 1 + m (queue row q: idle at step q + 1)
    pending0 = tuple(tuple(int(v) for v in in_transit[m]) if m < len(in_transit) else (0,) * n
                     for m in range(k - 1))

    @functools.cache
    def value(s, idle, pending):
        if s == k:
            return 0.0
        best = -np.inf
        for counts in itertools.product(*[range(int(requests[s, i, j]) + 1) for i, j in pairs]):
            x = dict(zip(pairs, counts, strict=True))
            left = [idle[i] - sum(x[i, j] for j in range(n)) for i in range(n)]
            if min(left) < 0:
                continue
            gain = sum(weight[s, i, j] * x[i, j] for i, j in pairs)
            for sends in itertools.product(*[range(left[i] + 1) for i, _ in moves]):
                y = dict(zip(moves, sends, strict=True))
                stay = [left[i] - sum(y[i, j] for j in range(n) if j != i) for i in range(n)]
                if min(stay) < 0:
                    continue
                arriving = np.zeros((k + 10, n), int)  # absolute step at which they are idle
                for (i, j), v in x.items():
                    arriving[s + int(trip_time[s, i, j]) + delay, j] += v
                for (i, j), v in y.items():
                    arriving[s + int(reb_time[i, j]) + delay, j] += v
                if s + 1 == k:
                    future = 0.0
                else:
                    idle_next = tuple(stay[i] + pending[0][i] + int(arriving[s + 1, i]) for i in range(n))
                    pending_next = tuple(tuple(pending[m + 1][i] + int(arriving[s + 2 + m, i]) for i in range(n))
                                         for m in range(k - s - 2))
                    future = value(s + 1, idle_next, pending_next)
                total = gain - cost * sum(reb_time[i, j] * y[i, j] for i, j in moves) + future
                best = max(best, total)
        return best

    return value(0, tuple(int(v) for v in idle), pending0)


@pytest.mark.parametrize("seed", range(6))
def test_window_lp_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n, k, q = 2, 4, 3
    delay = int(seed % 2)
    requests = rng.integers(0, 3, (k, n, n))
    trip_time = rng.integers(1, 3, (k, n, n))
    reb_time = np.array([[0, 1], [2, 0]]) if seed < 3 else np.array([[0, 2], [1, 0]])
    price = rng.uniform(0.0, 6.0, (k, n, n)).round(2)
    cost = 0.5
    weight = price - cost * trip_time
    idle = rng.integers(0, 3, n)
    in_transit = rng.integers(0, 2, (q, n))
    plan = solve_window(idle, in_transit, requests, weight, trip_time, reb_time, cost, np.ones(n, bool), delay)
    expected = brute_force_value(idle, in_transit, requests, weight, trip_time, reb_time, cost, delay)
    assert plan.objective == pytest.approx(expected, abs=1e-6)
    for flows in (plan.served, plan.rebalancing):  # a vertex of a network LP: integral
        np.testing.assert_allclose(flows, np.round(flows), atol=1e-6)


# ----------------------------------------------------------- rounding of fractional plans


def test_integral_served_is_feasible_and_fills_greedily():
    requests = np.array([[2, 3], [1, 0]])
    weight = np.array([[4.0, 1.0], [2.0, -1.0]])
    served = integral_served(np.array([[1.5, 1.5], [0.5, 0.0]]), requests, weight, np.array([4, 1]))
    np.testing.assert_array_equal(served, [[2, 2], [1, 0]])  # floor (1, 1 / 0) then best weight first
    served = integral_served(np.array([[2.0, 3.0], [1.0, 0.0]]), requests, weight, np.array([3, 0]))
    np.testing.assert_array_equal(served, [[2, 1], [0, 0]])  # too many for the idle fleet: worst dropped


def test_integral_rebalancing_is_feasible():
    reb_time = np.array([[0, 1, 3], [1, 0, 1], [3, 1, 0]])
    flow = integral_rebalancing(np.array([[0.0, 1.7, 2.2], [0.0, 0.0, 0.4], [0.0, 0.0, 0.0]]),
                                np.array([2, 0, 0]), reb_time)
    np.testing.assert_array_equal(flow, [[0, 1, 1], [0, 0, 0], [0, 0, 0]])  # 1 + 2 > 2: cut the far arc


def test_config_validation():
    with pytest.raises(ValueError):
        MPCConfig(horizon=0)
    with pytest.raises(ValueError):
        MPCConfig(objective="revenue")


def test_episodes_in_worker_processes_equal_episodes_in_this_one(city):
    keys = jax.random.split(jax.random.key(5), 3)
    config = MPCConfig(horizon=3)
    here = mpc_episodes(city, keys, config, workers=1)
    spawned = mpc_episodes(city, keys, config, workers=2)
    assert here.keys() == spawned.keys()
    for name in here:
        np.testing.assert_array_equal(here[name], spawned[name])
