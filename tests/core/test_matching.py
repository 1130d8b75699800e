"""Exact passenger matching: the ranked greedy fill equals the LP optimum (HiGHS)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from amodjax.core.matching import match
from amodjax.core.scenario import _positions, _rank_desc
from amodjax.solvers.exact import matching_lp

match_jit = jax.jit(match)


def _greedy(idle, requests, weight, tie):
    rank = _rank_desc(weight[None], tie[None])
    return np.asarray(match_jit(idle.astype(np.int32), requests.astype(np.int32), weight.astype(np.float32),
                                rank[0], _positions(rank)[0]))


def _check(idle, requests, weight, tie):
    served = _greedy(idle, requests, weight, tie)
    _, optimum = matching_lp(requests, weight, idle)
    assert served.dtype == np.int32 and (served >= 0).all() and (served <= requests).all()
    assert (served.sum(1) <= idle).all()
    assert (served * weight).sum() == pytest.approx(optimum, rel=1e-5, abs=1e-3)


@pytest.mark.parametrize("seed", range(40))
def test_matching_equals_highs_on_random_instances(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 25))
    requests = rng.poisson(rng.uniform(0, 4), (n, n)) * (rng.random((n, n)) < 0.6)
    idle = rng.integers(0, 3 * max(1, requests.sum() // n), n)
    trip = rng.integers(1, 8, (n, n))
    price = np.round(rng.uniform(2, 30, (n, n)), 1) * (rng.random() < 0.8 or 1) + (seed % 3 == 0) * 5.0
    if seed % 4 == 0:  # many ties in price
        price = np.round(price / 5) * 5
    profit = price - 1.5 * trip  # some negative: never served under the profit objective
    _check(idle, requests, price, profit)
    _check(idle, requests, profit, price)


def test_matching_equals_cplex_on_all_logged_lps(data_dir):
    steps = json.loads((data_dir / "nyc4_cplex_vectors.json").read_text())["steps"]
    n = 16
    for s in steps:
        m = s["matching"]
        requests, price, idle = np.zeros((n, n)), np.zeros((n, n)), np.zeros(n)
        for i, j, d, p in m["demand"]:
            requests[i, j], price[i, j] = d, p
        for i, v in m["acc"]:
            idle[i] = v
        cplex = sum(f * price[i, j] for i, j, f in m["cplex_flow"])
        served = _greedy(idle, requests, price, np.zeros_like(price))
        assert (served * price).sum() == pytest.approx(cplex, rel=1e-6), f"t={s['t']}"


def test_scenario_positions_invert_its_rankings():
    """The matching gathers served trips back by ``*_position``: it must be each ranking's inverse."""
    from amodjax.cities import load_scenario
    from amodjax.core.scenario import index_dtype

    scenario = load_scenario("grid4x4")
    n = scenario.num_regions
    identity = np.broadcast_to(np.arange(n), scenario.price_rank.shape)
    for rank, position in ((scenario.price_rank, scenario.price_position),
                           (scenario.profit_rank, scenario.profit_position)):
        rank, position = np.asarray(rank), np.asarray(position)
        assert rank.dtype == position.dtype == np.int16
        np.testing.assert_array_equal(np.take_along_axis(rank, position, -1), identity)
        np.testing.assert_array_equal(np.take_along_axis(position, rank, -1), identity)
    assert index_dtype(32_767) == np.int16 and index_dtype(32_768) == np.int32
