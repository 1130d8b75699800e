"""The exact ``pd`` backend: every instance it solves carries a proof of optimality, checked here."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_rebalancing import adversarial_instances, check_feasible, pad, random_instance

from amodjax.solvers import flow_cost, sanitize
from amodjax.solvers.certificate import certify
from amodjax.solvers.exact import rebalancing_lp
from amodjax.solvers.primal_dual import NO_LABEL, _hop_labels, _pack, primal_dual

_solve = jax.jit(jax.vmap(lambda i, d, t, m: primal_dual(*sanitize(i, d, t, m), 4 * i.shape[0])))
_certify = jax.jit(jax.vmap(certify))


def _instances(n):
    rng = np.random.default_rng(n)
    full = np.ones(n, bool)
    inst = [(*p, full) for p in adversarial_instances(rng, n)]
    inst += [(*random_instance(rng, n, k % 2 == 1, fleet), full) for k in range(6) for fleet in ((50, 100), (1, 6))]
    inst.append(pad([5, -3, 2, 0], [10, 4, -1, 6], np.full((4, 4), 2), n))  # invalid inputs, padding
    inst += [pad(*random_instance(rng, k, True, (0, 30)), n) for k in (1, 2, 5)]
    return tuple(jnp.asarray(np.stack(a)) for a in zip(*inst, strict=True))


@pytest.mark.parametrize("n", [6, 16, 40])
def test_every_flow_is_certified_optimal_and_matches_highs(n):
    """Adversarial, heavy and light fleets, triangle-inequality violations, padding, invalid inputs."""
    idle, desired, t, mask = _instances(n)
    result = _solve(idle, desired, t, mask)
    cert = _certify(result.flow, idle, desired, t, mask, result.u, result.v)
    assert bool(cert["optimal"].all()), {k: np.asarray(v) for k, v in cert.items()}
    assert not bool(result.exhausted.any())
    for b in range(idle.shape[0]):
        check_feasible(result.flow[b], idle[b], desired[b], mask[b])
        i_s, d_s, _, m_s = (np.asarray(a) for a in sanitize(idle[b], desired[b], t[b], mask[b]))
        real = np.flatnonzero(m_s)
        if real.size >= 2:
            sub = np.ix_(real, real)
            optimum = rebalancing_lp(i_s[real], d_s[real], np.asarray(t[b])[sub])[1]
            assert float(flow_cost(result.flow[b], t[b])) == pytest.approx(optimum, abs=1e-6)


def test_the_certificate_rejects_what_is_not_optimal():
    idle, desired, t, mask = _instances(16)
    result = _solve(idle, desired, t, mask)
    b = 7  # a heavy random instance
    args = (idle[b], desired[b], t[b], mask[b], result.u[b], result.v[b])
    assert bool(certify(result.flow[b], *args)["optimal"])
    out, inn = np.flatnonzero(np.asarray(result.flow[b]).sum(1)), np.flatnonzero(np.asarray(result.flow[b]).sum(0))
    i, j = int(out[0]), int(np.setdiff1d(np.arange(16), [out[0]])[0])
    detour = result.flow[b].at[i, j].add(1).at[j, i].add(1)  # feasible, but a costly round trip
    assert not bool(certify(detour, *args)["optimal"])
    short = result.flow[b].at[int(np.flatnonzero(np.asarray(result.flow[b]))[0] // 16), int(inn[0])].add(-1)
    cert = certify(short, *args)  # one vehicle fewer where one is needed: infeasible
    assert not bool(cert["optimal"]) and float(cert["primal"]) > 0
    wrong_duals = certify(result.flow[b], *args[:4], result.u[b] + 1.0, result.v[b])
    assert not bool(wrong_duals["optimal"])


def test_deterministic_and_independent_of_the_batch():
    idle, desired, t, mask = _instances(16)
    together = _solve(idle, desired, t, mask)
    apart = [_solve(idle[b : b + 1], desired[b : b + 1], t[b : b + 1], mask[b : b + 1]) for b in range(idle.shape[0])]
    np.testing.assert_array_equal(np.asarray(together.flow), np.concatenate([np.asarray(a.flow) for a in apart]))
    np.testing.assert_array_equal(np.asarray(together.flow), np.asarray(_solve(idle, desired, t, mask).flow))


def test_large_batches_are_solved_one_at_a_time_with_the_same_flows():
    """A vmapped ``pd`` runs a ``lax.map``: nested vmaps, unbatched arguments and single calls all
    give the same certified flows."""
    from amodjax.solvers import RebalancingSolver, rebalance

    n = 32
    rng = np.random.default_rng(3)
    inst = [random_instance(rng, n, k % 2 == 1, (1, 8)) for k in range(4)]
    idle, desired, t = (jnp.asarray(np.stack(a)) for a in zip(*inst, strict=True))
    solver = RebalancingSolver("pd")
    one = lambda i, d, tt: rebalance(i, d, tt, None, None, solver)  # noqa: E731
    flat = jax.jit(jax.vmap(one))(idle, desired, t)
    nested = jax.jit(jax.vmap(jax.vmap(one)))(*(a.reshape(2, 2, *a.shape[1:]) for a in (idle, desired, t)))
    shared_times = jax.jit(jax.vmap(one, in_axes=(0, 0, None)))(idle, desired, t[0])
    np.testing.assert_array_equal(np.asarray(nested).reshape(flat.shape), np.asarray(flat))
    mask = jnp.ones(idle.shape, bool)
    for b in range(4):
        np.testing.assert_array_equal(np.asarray(one(idle[b], desired[b], t[b])), np.asarray(flat[b]))
        np.testing.assert_array_equal(np.asarray(one(idle[b], desired[b], t[0])), np.asarray(shared_times[b]))
    duals = _solve(idle, desired, t, mask)
    assert bool(_certify(flat, idle, desired, t, mask, duals.u, duals.v)["optimal"].all())


def _reaches_a_deficit(x, spare, deficit, zero):
    """Breadth-first search (NumPy) from the spare rows over zero-cost forward arcs and backward arcs."""
    rows, cols = spare > 0, np.zeros_like(spare, bool)
    while True:
        new_cols = cols | zero[rows].any(0)
        new_rows = rows | (x[:, new_cols] > 0).any(1)
        if (new_cols == cols).all() and (new_rows == rows).all():
            return bool((cols & (deficit > 0)).any())
        rows, cols = new_rows, new_cols


@pytest.mark.parametrize("n", [16, 40])
def test_each_phase_leaves_no_zero_cost_path_to_a_deficit(n):
    """A phase's flow is a maximum flow over its level's arcs of zero reduced cost: afterwards no spare
    vehicle reaches a deficit at that cost (so the next phase's level is higher), and every vehicle
    is accounted for."""
    from amodjax.solvers.common import INF
    from amodjax.solvers.primal_dual import _distances, _level_flow

    idle, desired, t, mask = _instances(n)
    level_flow = jax.jit(_level_flow, static_argnums=4)
    checked = 0
    for b in range(idle.shape[0]):
        i, d, c, m = sanitize(idle[b], desired[b], t[b], mask[b])
        cost = jnp.where(m[:, None] & m[None, :], jnp.where(jnp.eye(n, dtype=bool), 0.0, c), INF)
        stay = jnp.minimum(i, d)
        x, spare, deficit = jnp.diag(stay).astype(jnp.int32), i - stay, d - stay
        p = q = jnp.zeros(n)
        for _ in range(3):  # the first phases of the instance
            if not bool((deficit > 0).any()):
                break
            d_row, d_col = _distances(cost + p[:, None] - q[None, :], x > 0, spare, m, deficit > 0)
            level = jnp.min(jnp.where(deficit > 0, d_col, INF))
            p, q = p + jnp.minimum(d_row, level), q + jnp.minimum(d_col, level)
            zero = (cost + p[:, None] - q[None, :] <= 0) & m[:, None] & m[None, :]
            x, spare, deficit = level_flow(x, spare, deficit, zero, 4 * n)
            xs, ss, ds = (np.asarray(a) for a in (x, spare, deficit))
            assert not _reaches_a_deficit(xs, ss, ds, np.asarray(zero))
            assert (xs >= 0).all() and (ss >= 0).all() and (ds >= 0).all()
            np.testing.assert_array_equal(xs.sum(1) + ss, np.asarray(i))
            np.testing.assert_array_equal(xs.sum(0) + ds, np.asarray(d))
            assert not (xs[~np.asarray(zero)] > 0).any()  # flow only on arcs of zero reduced cost
            checked += 1
    assert checked >= idle.shape[0]


def _bfs(zero, has_flow, sinks):
    """Plain breadth-first hops to a sink column: rows -> columns over ``zero``, columns -> rows over ``has_flow``."""
    n = zero.shape[0]
    h_row, h_col = np.full(n, NO_LABEL), np.where(sinks, 0, NO_LABEL)
    for hop in range(1, 2 * n + 2):
        if hop % 2:  # a row reaches a column labelled hop - 1 over a zero-cost arc
            h_row = np.where((h_row == NO_LABEL) & (zero & (h_col == hop - 1)[None, :]).any(1), hop, h_row)
        else:  # a column reaches a row labelled hop - 1 over a backward arc
            h_col = np.where((h_col == NO_LABEL) & (has_flow & (h_row == hop - 1)[:, None]).any(0), hop, h_col)
    return h_row, h_col


@pytest.mark.parametrize("n", [5, 32, 33, 70])
def test_hop_labels_on_packed_bits_are_a_breadth_first_search_up_to_the_farthest_spare_row(n):
    """Every node is labelled as a plain search labels it, up to the farthest spare row's layer (the search stops
    there); farther nodes may stay unlabelled.  Sizes around a word of 32 bits."""
    rng = np.random.default_rng(n)
    for density in (0.03, 0.1, 0.4):
        zero, has_flow = rng.random((n, n)) < density, rng.random((n, n)) < density
        sinks, spare = rng.random(n) < 0.2, rng.integers(0, 3, n) * (rng.random(n) < 0.5)
        h_row, h_col = map(np.asarray, jax.jit(_hop_labels)(_pack(jnp.asarray(zero), 1), jnp.asarray(has_flow),
                                                           jnp.asarray(sinks.astype(np.int32)), jnp.asarray(spare)))
        ref_row, ref_col = _bfs(zero, has_flow, sinks)
        reached = ref_row[(spare > 0) & (ref_row < NO_LABEL)]
        last = reached.max() + 1 if reached.size and (ref_row[spare > 0] < NO_LABEL).all() else 2 * n + 2
        for ours, ref in ((h_row, ref_row), (h_col, ref_col)):
            np.testing.assert_array_equal(ours[ref <= last], ref[ref <= last])
            assert np.all((ours == ref) | (ours == NO_LABEL))
