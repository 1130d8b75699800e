"""Rebalancing solver (paper Eq. 3): feasibility of every backend, accuracy of the default."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amodjax.solvers import RebalancingSolver, flow_cost, rebalance, repair, sanitize
from amodjax.solvers.exact import rebalancing_lp

FAST = {
    "auto": RebalancingSolver(),
    "ssp": RebalancingSolver("ssp"),
    "pd": RebalancingSolver("pd"),
    "admm": RebalancingSolver("admm", iterations=300),
    "boxosqp": RebalancingSolver("boxosqp", iterations=200),
    "highs": RebalancingSolver("highs"),
}


def random_instance(rng, n, violate=False, fleet=(50, 100)):
    """Realistic instance: Poisson idle, floor(dirichlet * total) desired, euclidean times."""
    pts = rng.uniform(0, 1, (n, 2))
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    t = np.maximum(1, np.round(dist * rng.uniform(6, 15)))
    if violate:  # break the triangle inequality on some arcs
        t = t + (rng.random((n, n)) < 0.1) * rng.integers(1, 6, (n, n))
    np.fill_diagonal(t, 0)
    idle = rng.poisson(rng.uniform(*fleet), n)
    alpha = rng.choice([0.3, 1.0, 5.0])
    desired = np.floor(rng.dirichlet(np.full(n, alpha)) * idle.sum()).astype(int)
    return idle, desired, t.astype(int)


def adversarial_instances(rng, n):
    """Corner cases: concentrated fleets, exact totals, zero idle, desired == idle."""
    t = np.maximum(1, rng.integers(1, 6, (n, n)))
    np.fill_diagonal(t, 0)
    total = 60
    one = np.zeros(n, int)
    one[0] = total
    last = np.zeros(n, int)
    last[-1] = total
    even = np.full(n, total // n)
    out = [
        (one, last, t),  # all vehicles in one region, all desired in another
        (one, one.copy(), t),  # desired == idle
        (even, one[:] * 0 + np.bincount([n - 1], minlength=n) * even.sum(), t),
        (rng.multinomial(total, np.ones(n) / n), rng.multinomial(total, np.ones(n) / n), t),
        (np.zeros(n, int), np.zeros(n, int), t),  # nothing to do
        (one, np.full(n, total // n), t),  # one region feeds everybody
    ]
    return out


def check_feasible(flow, idle, desired, mask=None):
    """Assert integrality and every constraint of Eq. 3 (on sanitized inputs)."""
    idle_s, desired_s, _, mask_s = (np.asarray(a) for a in sanitize(idle, desired,
                                                                     np.ones_like(flow), mask))
    flow = np.asarray(flow)
    assert flow.dtype == np.int32
    assert (flow >= 0).all()
    assert (np.diag(flow) == 0).all()
    out, inn = flow.sum(1), flow.sum(0)
    assert (out <= idle_s).all()
    assert (idle_s - out + inn >= desired_s).all()
    assert (flow[~mask_s].sum() == 0) and (flow[:, ~mask_s].sum() == 0)
    assert (idle_s - out + inn).sum() == idle_s.sum()


def batch(instances):
    return tuple(jnp.asarray(np.stack(a)) for a in zip(*instances, strict=True))


@pytest.fixture(scope="module")
def solvers():
    """Jitted, vmapped rebalance per backend (compiled once per shape)."""
    return {name: jax.jit(jax.vmap(lambda i, d, t, m, k, s=s: rebalance(i, d, t, m, k, s)))
            for name, s in FAST.items()}


def pad(idle, desired, t, n):
    """Embed a small instance in ``n`` regions; padded regions carry garbage, masked out."""
    k = len(idle)
    mask = np.arange(n) < k
    idle_p, desired_p = np.full(n, 7), np.full(n, 3)
    t_p = np.full((n, n), 2)
    idle_p[:k], desired_p[:k], t_p[:k, :k] = idle, desired, t
    return idle_p, desired_p, t_p, mask


def feasibility_batch(n=6):
    """Adversarial, random, invalid and padded (N=1, N=2, N=4) instances at one shape."""
    rng = np.random.default_rng(5)
    full = np.ones(n, bool)
    inst = [(*p, full) for p in adversarial_instances(rng, n)]
    inst += [(*random_instance(rng, n, k % 2 == 1, (0, 20)), full) for k in range(4)]
    inst.append(pad([5, -3, 2, 0], [10, 4, -1, 6], np.full((4, 4), 2), n))  # invalid inputs
    inst += [pad(*random_instance(rng, k, True, (0, 30)), n) for k in (1, 2, 4, 4, 5)]
    return tuple(jnp.asarray(np.stack(a)) for a in zip(*inst, strict=True))


def exact_on_real(idle, desired, t, mask):
    """HiGHS optimum on the real regions of one (sanitized) instance."""
    idle_s, desired_s, _, mask_s = (np.asarray(a) for a in sanitize(idle, desired, t, mask))
    real = np.flatnonzero(mask_s)
    if real.size < 2:
        return 0.0
    sub = np.ix_(real, real)
    return rebalancing_lp(idle_s[real], desired_s[real], np.asarray(t)[sub])[1]


@pytest.mark.parametrize("backend", list(FAST))
def test_every_backend_feasible(solvers, backend):
    idle, desired, t, mask = feasibility_batch()
    keys = jax.random.split(jax.random.PRNGKey(0), idle.shape[0])
    flow = solvers[backend](idle, desired, t, mask, keys)
    for b in range(idle.shape[0]):
        check_feasible(flow[b], idle[b], desired[b], mask[b])
        if backend in ("auto", "ssp", "pd", "highs"):  # exact backends: also optimal
            opt = exact_on_real(idle[b], desired[b], t[b], mask[b])
            assert float(flow_cost(flow[b], t[b])) == pytest.approx(opt)


@pytest.mark.parametrize("backend", ["ssp", "pd", "highs"])
@pytest.mark.parametrize("n", [1, 2])
def test_tiny_shapes(solvers, backend, n):
    rng = np.random.default_rng(n)
    inst = adversarial_instances(rng, n)[:4]
    idle, desired, t = batch(inst)
    keys = jax.random.split(jax.random.PRNGKey(0), idle.shape[0])
    flow = solvers[backend](idle, desired, t, jnp.ones(idle.shape, bool), keys)
    for b in range(idle.shape[0]):
        check_feasible(flow[b], idle[b], desired[b])


def test_invalid_inputs_are_sanitized():
    idle_s, desired_s, cost, mask = sanitize(jnp.array([5, -3, 2, 0]),
                                             jnp.array([10, 4, -1, 6]), jnp.full((4, 4), 2))
    assert int(desired_s.sum()) <= int(idle_s.sum())
    assert (np.asarray(desired_s) >= 0).all() and (np.asarray(idle_s) >= 0).all()
    assert (np.diag(np.asarray(cost)) == 0).all() and bool(mask.all())


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_repair_always_feasible(real, seed):
    n = 6  # fixed shape (one compile); padded regions are masked out
    rng = np.random.default_rng(seed)
    idle = rng.integers(0, 12, n) * (rng.random(n) < 0.7)
    desired = rng.integers(0, 15, n)
    t = rng.integers(1, 5, (n, n))
    mask = (np.arange(n) < real) & (rng.random(n) < 0.9)
    junk = rng.normal(3, 5, (n, n)) * (rng.random((n, n)) < 0.6)
    flow = _repair_jit(junk, idle, desired, t, mask, jax.random.PRNGKey(seed % 1000))
    check_feasible(flow, idle, desired, mask)


_repair_jit = jax.jit(repair)


def test_highs_backend_equals_exact():
    rng = np.random.default_rng(7)
    solve = jax.jit(lambda i, d, t: rebalance(i, d, t, None, solver=FAST["highs"]))
    for k in range(3):
        idle, desired, t = random_instance(rng, 10, k == 1)
        flow = solve(idle, desired, t)
        ref, opt = rebalancing_lp(idle, desired, t)
        np.testing.assert_array_equal(np.asarray(flow), ref.astype(np.int32))
        assert float(flow_cost(flow, t)) == pytest.approx(opt)


_default = jax.jit(jax.vmap(lambda i, d, t, k: rebalance(i, d, t, None, k)))


def run_default(idle, desired, t, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), idle.shape[0])
    return _default(idle, desired, t, keys)


def test_default_is_deterministic_and_jittable():
    rng = np.random.default_rng(11)
    idle, desired, t = batch([random_instance(rng, 16, True) for _ in range(60)])
    a, b = run_default(idle, desired, t, 0), run_default(idle, desired, t, 0)
    c = run_default(idle, desired, t, 1)  # ssp ignores the key
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(c))


@pytest.mark.parametrize("n", [16, 32])
def test_the_default_is_ssp_on_small_cities_and_pd_from_32_regions(n):
    from amodjax.solvers.auto import PD_FROM

    expected = "ssp" if n < PD_FROM else "pd"
    rng = np.random.default_rng(n)
    idle, desired, t = batch([random_instance(rng, n, True, (1, 30)) for _ in range(6)])
    keys = jax.random.split(jax.random.PRNGKey(0), idle.shape[0])
    chosen = RebalancingSolver(expected)
    direct = jax.jit(jax.vmap(lambda i, d, tt, k: rebalance(i, d, tt, None, k, chosen)))(idle, desired, t, keys)
    np.testing.assert_array_equal(np.asarray(run_default(idle, desired, t)), np.asarray(direct))


def relative_gaps(flow, travel_time, optimum):
    obj = np.asarray(flow_cost(flow, travel_time), np.float64)
    return (obj - optimum) / np.maximum(optimum, 1)


def load_logged(data_dir):
    """The 60 logged NYC 4x4 rebalancing problems: (idle, desired, t, cplex objective)."""
    steps = json.loads((data_dir / "nyc4_cplex_vectors.json").read_text())["steps"]
    out = []
    for step in steps:
        rb = step["rebalancing"]
        n = 1 + max(max(i, j) for i, j, _ in rb["edges"])
        t = np.ones((n, n), int)
        for i, j, c in rb["edges"]:
            t[i, j] = c
        np.fill_diagonal(t, 0)
        idle, desired = np.zeros(n, int), np.zeros(n, int)
        for i, v in rb["acc"]:
            idle[i] = v
        for i, v in rb["desired"]:
            desired[i] = v
        out.append((idle, desired, t, float(rb["cplex_log_objective"])))
    return out


def test_default_accuracy_on_logged_problems(data_dir):
    logged = load_logged(data_dir)
    idle, desired, t = batch([p[:3] for p in logged])
    optimum = np.array([p[3] for p in logged])
    flow = run_default(idle, desired, t)
    for b in range(idle.shape[0]):
        check_feasible(flow[b], idle[b], desired[b])
    gaps = relative_gaps(flow, t, optimum)
    assert np.median(gaps) <= 0.002 and gaps.max() <= 0.02, gaps


@pytest.mark.parametrize("n,count", [(16, 60), (64, 4), (100, 2)])
def test_default_accuracy_on_random(n, count):
    rng = np.random.default_rng(100 + n)
    inst = [random_instance(rng, n, k % 2 == 1) for k in range(count)]
    optimum = np.array([rebalancing_lp(*p)[1] for p in inst])
    idle, desired, t = batch(inst)
    flow = run_default(idle, desired, t)
    for b in range(count):
        check_feasible(flow[b], idle[b], desired[b])
    gaps = relative_gaps(flow, t, optimum)
    assert np.median(gaps) <= 0.002 and gaps.max() <= 0.02, gaps


def test_a_new_backend_is_one_registered_function():
    """A backend registers itself; the environment, the configuration and the CLI then accept its name."""
    from amodjax import solvers
    from amodjax.cli.options import add_scenario_args

    @solvers.register("nearest_first")
    def solve(idle, desired, cost, mask, key, solver):  # everything through the always-feasible repair
        return repair(jnp.zeros_like(cost), idle, desired, cost, mask, None, solver.repair_rounds)

    try:
        flow = rebalance(jnp.array([4, 0, 0]), jnp.array([0, 2, 2]), jnp.ones((3, 3)),
                         solver=RebalancingSolver("nearest_first"))
        assert np.asarray(flow).sum(0).tolist() == [0, 2, 2]
        import argparse

        parser = argparse.ArgumentParser()
        add_scenario_args(parser)
        assert parser.parse_args(["--solver", "nearest_first"]).solver == "nearest_first"
    finally:
        solvers.BACKENDS.pop("nearest_first")
    with pytest.raises(ValueError, match="unknown rebalancing backend 'nearest_first'"):
        RebalancingSolver("nearest_first")



# XLA's CPU reductions change order from a batch of 16 on (measured: a (B, 16, 16) mean is
# bitwise equal to the unbatched one for B <= 12 only), so the batches below are 16.
@pytest.mark.parametrize("backend", ["ssp", "admm"])
def test_an_episode_does_not_depend_on_how_many_run_beside_it(backend):
    """Per-episode results are bitwise the same at batch 1 and batch 16 (were 16 of 32 apart for admm)."""
    import amodjax

    env, scenario = amodjax.make("grid4x4", steps=8, solver=backend)
    apart = amodjax.evaluate("ed", env, scenario, episodes=16, batch=1, seed=0)["per_episode"]
    together = amodjax.evaluate("ed", env, scenario, episodes=16, batch=16, seed=0)["per_episode"]
    for kpi in ("reward", "served_demand", "rebalancing_cost", "revenue"):
        np.testing.assert_array_equal(apart[kpi], together[kpi], err_msg=kpi)


@pytest.mark.parametrize("backend", ["admm", "boxosqp"])
def test_a_relaxed_flow_does_not_depend_on_the_batch(backend):
    rng = np.random.default_rng(0)
    b, n = 16, 16
    idle = jnp.asarray(rng.integers(0, 20, (b, n)))
    desired = jnp.asarray(rng.integers(0, 20, (b, n)))
    travel = jnp.asarray(rng.integers(1, 6, (n, n)))
    keys = jax.random.split(jax.random.key(0), b)
    solver = RebalancingSolver(backend)
    solve = jax.jit(jax.vmap(lambda i, d, k: rebalance(i, d, travel, None, k, solver)))
    together = np.asarray(solve(idle, desired, keys))
    apart = np.concatenate([np.asarray(solve(idle[i : i + 1], desired[i : i + 1], keys[i : i + 1])) for i in range(b)])
    np.testing.assert_array_equal(together, apart)
