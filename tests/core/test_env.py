"""The JAX environment: reference semantics, conservation, determinism, tracing, batching."""

from __future__ import annotations

import json
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amodjax.cities.city_json import load_city
from amodjax.cities.synthetic import grid_city
from amodjax.core import env as E
from amodjax.core.actions import desired_counts, sanitize_action
from amodjax.core.demand import episode_requests
from amodjax.core.episode import batch_rollout, rollout
from amodjax.core.scenario import to_numpy
from amodjax.policies import equal_distribution, no_rebalancing
from amodjax.solvers import RebalancingSolver
from amodjax.testing.reference import equal_distribution as ref_ed
from amodjax.testing.reference import no_rebalancing as ref_none
from amodjax.testing.reference import run_episode

CITY = grid_city(3, 3, steps=8, vehicles_per_region=6, seed=1)


def _matching_only_episode(scenario, demand, config):
    """Matching and arrivals only (no rebalancing sub-step), fed explicit demand (H, N, N)."""

    def body(state, requests):
        state = E.matching_step(state, requests, scenario, config)
        out = (state.served_demand, E.matching_reward(state, config),
               state.revenue - state.trip_cost, state.idle.sum())
        return E.arrival_step(state), out

    state = E.initial_state(jax.random.key(0), scenario)
    return jax.lax.scan(body, state, demand[: scenario.steps])[1]


def test_no_rebalancing_reproduces_the_golden_reference_episodes(data_dir):
    golden = np.load(data_dir / "golden" / "nyc4_noreb.npz")
    with jax.enable_x64(True):  # the reference computes in float64
        scenario = load_city(data_dir / "scenario_nyc4x4_reconstructed.json", 0.5, 7, 3, 0.5, 60)
        run = jax.jit(jax.vmap(lambda d: _matching_only_episode(scenario, d, E.EnvConfig())))
        served, reward, unclipped, idle = map(np.asarray, run(jnp.asarray(golden["demand"])))
    assert served.shape == (10, 60)
    np.testing.assert_allclose(served, golden["step_served"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(reward, golden["step_pax_reward"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(unclipped, golden["step_pax_reward_unclipped"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(idle, golden["step_idle_after_matching"], atol=1e-6, rtol=0)


def test_float32_golden_episodes_agree_to_float32_precision(data_dir):
    golden = np.load(data_dir / "golden" / "nyc4_noreb.npz")
    scenario = load_city(data_dir / "scenario_nyc4x4_reconstructed.json", 0.5, 7, 3, 0.5, 60)
    run = jax.jit(jax.vmap(lambda d: _matching_only_episode(scenario, d, E.EnvConfig())))
    served, reward, _, _ = map(np.asarray, run(jnp.asarray(golden["demand"])))
    np.testing.assert_array_equal(served, golden["step_served"])
    np.testing.assert_allclose(reward, golden["step_pax_reward"], rtol=1e-6, atol=1e-3)


ADVERSARIAL = {
    "nan": lambda key, n: jnp.full(n, jnp.nan),
    "negative": lambda key, n: -jnp.ones(n),
    "inf": lambda key, n: jnp.zeros(n).at[0].set(jnp.inf),
    "zeros": lambda key, n: jnp.zeros(n),
    "huge": lambda key, n: jnp.full(n, 1e30),
    "one_region": lambda key, n: jnp.zeros(n).at[n - 1].set(1.0),
    "random": lambda key, n: jax.random.uniform(key, (n,), minval=-1.0, maxval=2.0),
    "dirichlet": lambda key, n: jax.random.dirichlet(key, jnp.full(n, 0.3)),
}


@pytest.mark.parametrize("kind", sorted(ADVERSARIAL))
def test_vehicles_are_conserved_under_any_action(kind):
    make = ADVERSARIAL[kind]
    env = E.AMoDEnv()
    n = CITY.num_regions
    fleet = int(CITY.fleet_size)

    def policy(key, obs, state, scenario):
        return make(key, n)

    def record(tr):  # the state after every step
        return tr.next_state.idle, tr.next_state.in_transit, tr.reward, tr.info["action_sanitised"]

    def trajectory(key):  # the shared episode loop
        return rollout(env, policy, key, CITY, record)

    idle, transit, reward, sanitised = jax.jit(jax.vmap(trajectory))(jax.random.split(jax.random.key(3), 4))
    assert (np.asarray(idle) >= 0).all() and (np.asarray(transit) >= 0).all()
    np.testing.assert_array_equal(np.asarray(idle).sum(-1) + np.asarray(transit).sum((-2, -1)), fleet)
    assert np.isfinite(np.asarray(reward)).all()
    if kind in ("nan", "negative", "inf", "zeros", "huge", "random"):
        assert np.asarray(sanitised).all()
    if kind == "dirichlet":
        assert not np.asarray(sanitised).any()


@pytest.mark.parametrize("action, expected", [
    ([1e38, 1e38, 0, 0], [0.5, 0.5, 0, 0]),  # the sum overflows float32: scaled first, not all zero
    ([3e38, 1, 0, 0], [1, 0, 0, 0]),
    ([3e38, 3e38, 3e38, 3e38], [0.25] * 4),
])
def test_shares_whose_sum_overflows_are_still_renormalised(action, expected):
    mask = jnp.ones(4, bool)
    a = jax.jit(sanitize_action)(jnp.asarray(action, jnp.float32), mask)
    np.testing.assert_allclose(a, expected, atol=1e-7)


def test_same_key_same_trajectory_and_different_key_differs():
    env = E.AMoDEnv()
    run = jax.jit(lambda k: rollout(env, equal_distribution, k, CITY))
    a, b = run(jax.random.key(7)), run(jax.random.key(7))
    c = run(jax.random.key(8))
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    assert not np.array_equal(np.asarray(a["requests"]), np.asarray(c["requests"]))


def test_demand_is_independent_of_the_policy():
    env = E.AMoDEnv()
    key = jax.random.key(11)
    ed = rollout(env, equal_distribution, key, CITY)
    none = rollout(env, no_rebalancing, key, CITY)
    np.testing.assert_array_equal(np.asarray(ed["requests"]), np.asarray(none["requests"]))
    np.testing.assert_array_equal(np.asarray(none["rebalancing_vehicles"]), 0)


def test_jit_equals_disable_jit():
    env = E.AMoDEnv()
    city = grid_city(2, 2, steps=3, vehicles_per_region=4, seed=2)
    key = jax.random.key(5)
    jitted = jax.jit(lambda k: rollout(env, equal_distribution, k, city))(key)
    with jax.disable_jit():
        eager = rollout(env, equal_distribution, key, city)
    for k in jitted:
        np.testing.assert_allclose(np.asarray(jitted[k]), np.asarray(eager[k]), rtol=1e-6, err_msg=k)


def test_reset_and_step_trace_once():
    env = E.AMoDEnv()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def reset(key, scenario):
        return env.reset(key, scenario)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(key, state, action, scenario):
        return env.step(key, state, action, scenario)

    obs, state = reset(jax.random.key(0), CITY)
    for i in range(4):
        action = jax.random.dirichlet(jax.random.key(i), jnp.ones(CITY.num_regions))
        obs, state, *_ = step(jax.random.key(i), state, action, CITY)
        obs, state = reset(jax.random.key(i + 1), CITY)
    chex.clear_trace_counter()


def test_batch_equals_per_episode():
    env = E.AMoDEnv()
    keys = jax.random.split(jax.random.key(2), 3)
    batch = jax.jit(lambda k: batch_rollout(env, equal_distribution, k, CITY))(keys)
    single = jax.jit(lambda k: rollout(env, equal_distribution, k, CITY))
    for b in range(3):
        one = single(keys[b])
        for k in one:
            np.testing.assert_allclose(np.asarray(batch[k][b]), np.asarray(one[k]), rtol=1e-6, err_msg=k)


def test_a_stacked_scenario_gives_each_episode_of_a_batch_its_own_city():
    from amodjax.core.scenario import stack

    env = E.AMoDEnv()
    cities = [grid_city(3, 3, steps=8, vehicles_per_region=v, seed=s) for v, s in ((6, 1), (3, 2))]
    keys = jax.random.split(jax.random.key(5), 2)
    batch = jax.jit(lambda k, sc: batch_rollout(env, equal_distribution, k, sc))(keys, stack(cities))
    for b, c in enumerate(cities):
        one = rollout(env, equal_distribution, keys[b], c)
        for k in one:
            np.testing.assert_allclose(np.asarray(batch[k][b]), np.asarray(one[k]), rtol=1e-6, err_msg=k)
    assert not np.allclose(np.asarray(batch["fleet"][0]), np.asarray(batch["fleet"][1]))


def test_episode_ends_after_T_steps():
    env = E.AMoDEnv()
    obs, state = env.reset(jax.random.key(0), CITY)
    dones = []
    for i in range(CITY.steps):
        obs, state, _, done, _ = env.step(jax.random.key(i), state, equal_distribution(None, obs, state, CITY), CITY)
        dones.append(bool(done))
    assert dones == [False] * (CITY.steps - 1) + [True]
    assert obs.shape == (CITY.num_regions, 21)


def test_arrival_timing_reference_and_option():
    """A trip of tau steps dispatched at t is idle for the matching of t + tau + 1 (or t + tau)."""
    scenario = grid_city(1, 2, steps=6, vehicles_per_region=1, seed=0)
    tau = int(scenario.trip_time[0, 0, 1])
    requests = jnp.zeros((2, 2), jnp.int32).at[0, 1].set(1)
    for delay, back in [(1, tau + 1), (0, tau)]:
        config = E.EnvConfig(arrival_delay=delay)
        state = E.matching_step(E.initial_state(jax.random.key(0), scenario), requests, scenario, config)
        assert int(state.idle[0]) == 0
        idle_at = []
        for _ in range(tau + 2):
            state = E.arrival_step(state)
            idle_at.append(int(state.idle[1]))
        assert idle_at.index(2) + 1 == back  # region 1 had one vehicle; the trip adds one


def test_unclipped_option_reports_negative_matching_profit():
    scenario = grid_city(2, 2, steps=4, vehicles_per_region=5, base_fare=0.0, fare_per_step=0.5, seed=0)
    requests = jnp.ones((4, 4), jnp.int32)
    state = E.initial_state(jax.random.key(0), scenario)
    for clip, check in [(True, lambda r: r == 0.0), (False, lambda r: r < 0.0)]:
        config = E.EnvConfig(clip_matching_reward=clip, matching_objective="price")
        after = E.matching_step(state, requests, scenario, config)
        assert check(float(E.matching_reward(after, config)))


@pytest.mark.parametrize("policy_name", ["ed", "none"])
def test_jax_env_agrees_with_numpy_reference_on_kpis(policy_name, data_dir):
    scenario = load_city(data_dir / "scenario_nyc4x4_reconstructed.json", 0.5, 7, 3, 0.5, 60)
    scenario = scenario.replace(steps=12)
    policy, ref_policy = {"ed": (equal_distribution, ref_ed), "none": (no_rebalancing, ref_none)}[policy_name]
    env = E.AMoDEnv(E.EnvConfig(solver=RebalancingSolver(backend="highs")))
    key = jax.random.key(4)
    infos = jax.jit(lambda k: rollout(env, policy, k, scenario))(key)
    demand = np.asarray(episode_requests(jax.random.split(key)[0], scenario.demand_rate, scenario.poisson))
    host = dict(to_numpy(scenario), steps=scenario.steps)
    ref = run_episode(host, demand, ref_policy)
    for k in ("served_demand", "revenue", "trip_cost", "matching_reward", "rebalancing_cost", "reward"):
        np.testing.assert_allclose(np.asarray(infos[k]), ref[k], rtol=1e-5, atol=1e-2, err_msg=k)
    np.testing.assert_array_equal(ref["fleet"], int(scenario.fleet_size))


def test_padded_regions_change_nothing():
    """The same city padded with masked regions: same requests, same trajectory, same KPIs."""
    from amodjax.core.scenario import pad

    padded = pad(CITY, CITY.num_regions + 3)
    env = E.AMoDEnv()
    for policy in (no_rebalancing, equal_distribution):
        a = jax.jit(lambda k, p=policy: rollout(env, p, k, CITY))(jax.random.key(6))
        b = jax.jit(lambda k, p=policy: rollout(env, p, k, padded))(jax.random.key(6))
        for k in ("requests", "served_demand", "revenue", "rebalancing_cost", "reward"):
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), rtol=1e-5, err_msg=k)


def test_scale_free_features_ignore_the_scale_of_fleet_and_prices():
    """The same city with ten times the vehicles and three times the prices: the same scale-free
    observation (the paper's differs by those factors); an even spread reads as 1 per region."""
    from amodjax.core.scenario import pad

    bigger = CITY.replace(initial_idle=CITY.initial_idle * 10, price=CITY.price * 3,
                          expected_revenue=CITY.expected_revenue * 3)
    scale_free, paper = E.EnvConfig(features="scale_free"), E.EnvConfig()
    state = E.initial_state(jax.random.key(0), CITY)
    big_state = E.initial_state(jax.random.key(0), bigger)
    a, b = E.observe(state, CITY, scale_free), E.observe(big_state, bigger, scale_free)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(E.observe(big_state, bigger, paper))[:, 0],
                               10 * np.asarray(E.observe(state, CITY, paper))[:, 0], rtol=1e-6)
    assert float(a[:, 0].mean()) == pytest.approx(1.0, rel=1e-6)  # idle per even share, sums to the fleet
    assert float(a[:, 1 + E.EnvConfig().lookahead:].mean()) == pytest.approx(1.0, rel=0.5)  # revenue O(1)
    padded = pad(CITY, CITY.num_regions + 3)  # padding changes neither the shares nor the mean revenue
    c = E.observe(E.initial_state(jax.random.key(0), padded), padded, scale_free)
    np.testing.assert_allclose(np.asarray(c)[: CITY.num_regions], np.asarray(a), rtol=1e-6)
    with pytest.raises(ValueError, match="features must be one of"):
        E.EnvConfig(features="relative")


@pytest.mark.parametrize("features", ["paper", "scale_free"])
def test_demand_balance_adds_each_regions_expected_requests_in_less_out_scaled_as_vehicles(features):
    """The extra L columns are sum_j rate[t', j, i] - rate[t', i, j] for t' = t+1..t+L (0 past the rates'
    horizon), scaled as the idle counts; the other columns are the observation without them."""
    plain, balanced = E.EnvConfig(features=features), E.EnvConfig(features=features, demand_balance=True)
    lookahead, rate = plain.lookahead, np.asarray(CITY.demand_rate, np.float64)
    state = E.initial_state(jax.random.key(0), CITY)
    for t in (0, rate.shape[0] - 3):  # the look-ahead inside the horizon, and past it
        state = state.replace(t=jnp.int32(t))
        a, b = np.asarray(E.observe(state, CITY, plain)), np.asarray(E.observe(state, CITY, balanced))
        assert b.shape == (CITY.num_regions, 1 + 3 * lookahead)
        np.testing.assert_array_equal(b[:, : 1 + 2 * lookahead], a)
        scale = a[:, 0] / np.asarray(state.idle)  # the idle counts' scale: 0.01, or 1 per even share
        expected = np.zeros((lookahead, CITY.num_regions))
        for k, step in enumerate(range(t + 1, min(t + 1 + lookahead, rate.shape[0]))):
            expected[k] = rate[step].sum(0) - rate[step].sum(1)
        np.testing.assert_allclose(b[:, 1 + 2 * lookahead :], (expected * scale).T, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b[:, 1 + 2 * lookahead :].sum(0), 0.0, atol=1e-4)  # every request ends somewhere


@pytest.mark.parametrize("shape", [(), (1,), (3,), (4, 1)])
def test_an_action_of_the_wrong_shape_is_rejected_not_broadcast(shape):
    scenario = grid_city(2, 2, steps=3)
    obs, state = E.AMoDEnv().reset(jax.random.key(0), scenario)
    with pytest.raises(ValueError, match=r"action must have shape \(4,\)"):
        E.AMoDEnv().step(jax.random.key(1), state, jnp.ones(shape) / 4, scenario)


def test_a_complex_action_is_rejected_not_cast_to_its_real_part():
    scenario = grid_city(2, 2, steps=3)
    obs, state = E.AMoDEnv().reset(jax.random.key(0), scenario)
    with pytest.raises(ValueError, match="action must be real shares, got dtype complex64"):
        E.AMoDEnv().step(jax.random.key(1), state, jnp.full(4, 0.25 + 1j, jnp.complex64), scenario)


def test_an_action_given_as_a_list_steps_as_its_array_also_under_jit():
    scenario = grid_city(2, 2, steps=3)
    env = E.AMoDEnv()
    _, state = env.reset(jax.random.key(0), scenario)
    shares = [0.1, 0.2, 0.3, 0.4]
    as_list = jax.jit(env.step)(jax.random.key(1), state, shares, scenario)
    as_array = jax.jit(env.step)(jax.random.key(1), state, jnp.asarray(shares), scenario)
    chex.assert_trees_all_equal(as_list, as_array)


def test_stepping_to_counts_equals_stepping_to_the_action_that_gives_them():
    """step_to_counts(floor(a * idle)) is step_with_flow(a): the same state, KPIs and flow."""
    scenario = grid_city(3, 3, steps=4)
    env = E.AMoDEnv()
    _, state = jax.jit(env.reset)(jax.random.key(0), scenario)
    action = jax.random.dirichlet(jax.random.key(1), jnp.ones(9))
    by_action = jax.jit(env.step_with_flow)(jax.random.key(2), state, action, scenario)
    counts = desired_counts(action, state.idle, scenario.node_mask)
    by_counts = jax.jit(env.step_to_counts)(jax.random.key(2), state, counts, scenario)
    info = {k: v for k, v in by_action[4].items() if k != "action_sanitised"}
    chex.assert_trees_all_equal((by_action[:4], info, by_action[5]), (by_counts[:4], by_counts[4], by_counts[5]))


@pytest.mark.parametrize("regions", [10, 12, 13, 14, 15, 17, 18])
def test_an_exact_share_of_the_fleet_floors_to_itself_however_it_is_compiled(regions):
    """ED desires total / N per region when N divides the fleet (the reference's float64 floor),
    whether the action is computed at run time or folded as a constant by XLA."""
    mask = np.ones(regions, bool)
    for total in (regions * 7, regions * 100, regions * 194):
        idle = np.zeros(regions, np.int32)
        idle[0] = total
        at_run_time = jax.jit(lambda m, i: desired_counts(m.astype(np.float32) / m.sum(), i, m))(mask, idle)
        folded = jax.jit(lambda idle=idle: desired_counts(np.ones(regions, np.float32) / regions, idle, mask))()
        np.testing.assert_array_equal(at_run_time, total // regions)
        np.testing.assert_array_equal(folded, total // regions)
        assert int((1 / regions) * total) == total // regions  # the reference's arithmetic


@pytest.mark.parametrize("regions", [2, 3, 4, 10, 14, 17])
def test_ed_floors_stay_within_a_vehicle_of_float64_up_to_the_largest_fleet(regions):
    """Past ~2**20 / N vehicles per region four float32 ulps exceed 1/N: ED's desired counts (the reference's
    ``int((1 / N) * total)``) must still be right within one vehicle, and never sum above the fleet."""
    mask = np.ones(regions, bool)
    ed = jax.jit(lambda m, i: desired_counts(m.astype(np.float32) / m.sum(), i, m))
    totals = np.random.default_rng(regions).integers(2**20, 2**24, 40).tolist() + [2**24 - 1, 16_000_003]
    for total in totals:
        idle = np.zeros(regions, np.int32)
        idle[0] = total
        desired = np.asarray(ed(mask, idle))
        assert np.abs(desired - int((1 / regions) * total)).max() <= 1, (total, desired)
        assert desired.sum() <= total
    idle = np.array([4_000_000, 4_000_000, 4_000_000, 4_000_003], np.int32)
    np.testing.assert_array_equal(desired_counts(np.full(4, 0.25, np.float32), idle, np.ones(4, bool)), 4_000_000)


@pytest.mark.parametrize("option, message", [
    ({"feature_scale": float("nan")}, "feature_scale must be a number in float32's normal range"),  # all NaN
    ({"feature_scale": 0}, "feature_scale must be a number in float32's normal range [1.18e-38, 3.4e+38], got 0"),
    ({"feature_scale": 1e300}, "normal range [1.18e-38, 3.4e+38], got 1e+300"),  # every feature inf, then NaN
    ({"lookahead": 2.5}, "lookahead must be an integer in [0, 16384], got 2.5"),
    ({"lookahead": "3"}, "lookahead must be an integer in [0, 16384], got '3'"),
    ({"lookahead": 10**9}, "lookahead must be an integer in [0, 16384], got 1000000000"),  # killed for memory
    ({"arrival_delay": 1.0}, "arrival_delay must be 0 or 1, got 1.0"),
    ({"clip_matching_reward": "no"}, "clip_matching_reward must be True or False, got 'no'"),  # was taken as True
    ({"demand_balance": "false"}, "demand_balance must be True or False, got 'false'"),
])
def test_environment_options_of_the_wrong_kind_are_refused_naming_them(option, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        E.EnvConfig(**option)


def test_numpy_scalars_are_kept_as_python_numbers_so_checkpoints_stay_json():
    config = E.EnvConfig(lookahead=np.int64(3), arrival_delay=np.int32(0), feature_scale=np.float64(0.5))
    assert json.loads(json.dumps(config.to_dict()))["lookahead"] == 3 and config == E.EnvConfig(
        lookahead=3, arrival_delay=0, feature_scale=0.5)


def test_seeds_past_32_bits_give_their_own_episodes_and_smaller_ones_keep_theirs():
    """``jax.random.key`` keeps a seed's low 32 bits: --seed 2**32 repeated --seed 0's demand, so a "held-out" seed
    could reuse another's."""
    from amodjax.core.episode import episode_keys, seed_key

    data = {s: np.asarray(jax.random.key_data(episode_keys(s, 3))) for s in (0, 5, 2**32, 2**32 + 5, 2**62)}
    assert len({d.tobytes() for d in data.values()}) == len(data)
    np.testing.assert_array_equal(jax.random.key_data(seed_key(5)), jax.random.key_data(jax.random.key(5)))
    for bad in (-1, 2**63, 1.5, True):
        with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\*\*63\)"):
            seed_key(bad)


def test_rollout_names_an_argument_it_does_not_take():
    """A policy name, a city name, an int seed or keys of the wrong rank gave errors from deep inside JAX."""
    from amodjax.core.episode import batch_rollout, episode_keys, rollout
    from amodjax.policies import equal_distribution

    env, scenario, key = E.AMoDEnv(), grid_city(2, 2, steps=3), jax.random.key(0)
    for call, error, message in [
        (lambda: rollout(env, "ed", key, scenario), TypeError, "rollout takes a policy function"),
        (lambda: rollout(env, equal_distribution, key, "grid2x2"), TypeError, "rollout takes a Scenario"),
        (lambda: rollout(env, equal_distribution, 0, scenario), TypeError, r"rollout takes PRNG keys \(jax.random"),
        (lambda: rollout(env, equal_distribution, episode_keys(0, 2), scenario), ValueError,
         r"rollout takes one key, got keys of shape \(2,\) \(batch_rollout runs several\)"),
        (lambda: batch_rollout(env, equal_distribution, key, scenario), ValueError,
         r"batch_rollout takes a \(B,\) array of keys, got keys of shape \(\)")]:
        with pytest.raises(error, match=message):
            call()
    # the old-style raw keys still run, as the same episode as the new-style key of the seed
    chex.assert_trees_all_equal(rollout(env, equal_distribution, jax.random.PRNGKey(0), scenario),
                                rollout(env, equal_distribution, key, scenario))
