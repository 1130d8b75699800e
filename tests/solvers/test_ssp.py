"""``ssp``: exact however long its augmenting paths, certified optimal on every instance solved."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_rebalancing import batch, random_instance

from amodjax.solvers import RebalancingSolver, flow_cost, rebalance, sanitize
from amodjax.solvers.certificate import certify
from amodjax.solvers.exact import rebalancing_lp
from amodjax.solvers.primal_dual import primal_dual
from amodjax.solvers.ssp import CHUNK


def solve_all(solver, idle, desired, t, mask=None):
    return jax.jit(jax.vmap(lambda i, d, tt, m: rebalance(i, d, tt, m, None, solver)))(
        idle, desired, t, jnp.ones(idle.shape, bool) if mask is None else mask)


def instance_of_stream(index, n=24, fleet=(20, 60)):
    rng = np.random.default_rng(1)
    return [random_instance(rng, n, k % 2 == 1, fleet) for k in range(index + 1)][index]


@pytest.mark.parametrize("index,cut_short", [
    (254, RebalancingSolver("ssp", rounds=CHUNK + 1)),  # one chunk of rounds does not find its shortest paths
    (7, RebalancingSolver("ssp", iterations=24 + 12)),  # N + N // 2 augmentations do not meet every deficit
])
def test_a_long_search_is_not_cut_short(index, cut_short):
    """Each instance needs more than a cut-short search gives (it then costs more than the optimum: as the
    fixed five rounds and N + N // 2 augmentations that ``ssp`` ran before 2026-12-21 did, 22 and 4 more);
    the default searches until its paths are exact and has room for the augmentations."""
    instance = instance_of_stream(index)
    optimum = rebalancing_lp(*instance)[1]
    idle, desired, t = batch([instance])
    short = solve_all(cut_short, idle, desired, t)
    exact = solve_all(RebalancingSolver("ssp"), idle, desired, t)
    assert float(flow_cost(short[0], t[0])) > optimum + 0.5
    assert float(flow_cost(exact[0], t[0])) == pytest.approx(optimum)


@pytest.mark.parametrize("n,fleet", [(16, (50, 100)), (16, (0, 12)), (24, (20, 60))])
def test_every_flow_is_certified_optimal(n, fleet):
    """The LP-duality certificate (duals from ``pd``: any optimal dual certifies any optimal flow) holds on
    every instance of a batch, half of them with triangle-inequality violations, a quarter padded."""
    rng = np.random.default_rng(1)
    inst = [random_instance(rng, n, k % 2 == 1, fleet) for k in range(96)]
    idle, desired, t = batch(inst)
    mask = jnp.asarray(np.arange(n)[None, :] < np.where(np.arange(96) % 4 == 3, n - 3, n)[:, None])
    flow = solve_all(RebalancingSolver("ssp"), idle, desired, t, mask)
    duals = jax.jit(jax.vmap(lambda i, d, tt, m: primal_dual(*sanitize(i, d, tt, m), 4 * n)))(idle, desired, t, mask)
    cert = jax.vmap(certify)(flow, idle, desired, t, mask, duals.u, duals.v)
    assert np.asarray(cert["optimal"]).all(), np.flatnonzero(~np.asarray(cert["optimal"]))
