"""``pd``: an exact primal-dual (Hungarian-style) min-cost flow for the transportation problem.

The problem (``exact.rebalancing_lp``, in transportation form): ``x_ij >= 0`` vehicles of
region ``i`` end in region ``j`` (``x_ii`` stay, free), row sums ``= idle``, column sums
``>= desired``, cost ``sum c_ij x_ij``; triangle-inequality violations are allowed.

Start from ``x_ii = min(idle_i, desired_i)`` (optimal for its flow value with zero
potentials).  Then each *phase*:

1. shortest residual distances from every row with spare vehicles, in reduced costs
   ``c_ij + p_i - q_j >= 0`` (dense Bellman-Ford; backward arcs, where ``x_ij > 0``, have
   reduced cost 0), with a shortest-path tree;
2. the potentials rise by ``min(distance, D)`` (``D``: the nearest distance of a column with
   a deficit; the primal-dual update: every residual arc keeps a reduced cost >= 0, the tree's
   and the nearest columns' direct arcs from spare rows become 0);
3. flow moves on those zero-cost arcs only: first a greedy fill of the direct arcs (many rows
   per column), then along the tree: every nearest column asks for what it still lacks,
   requests are summed up the tree (capped by backward-arc flows and the roots' spare
   vehicles) and grants are passed down in index order, a maximum flow *within the tree*. So
   one phase serves many columns at once, not one path per Bellman-Ford as ``ssp`` does.

Each phase moves at least one vehicle and saturates a source, a deficit or a backward arc;
with integer travel times the nearest distance takes few distinct values (measured phases:
``benchmarks/RESULTS.md``).  The loop ends when every deficit is met (or on the ``iterations``
budget of phases, default ``4 N``, after which :func:`~amodjax.solvers.common.repair`
completes the flow and the certificate below fails).  Integral without rounding,
deterministic, vmappable (``while_loop``).

The final potentials are LP duals: ``u = -p`` (rows), ``v = q`` (columns); with them
:func:`amodjax.solvers.certificate.certify` proves the flow optimal per instance by
complementary slackness.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from amodjax.solvers.common import INF, min_and_first_argmin, repair
from amodjax.solvers.registry import RebalancingSolver, register


class PrimalDualResult(NamedTuple):
    """flow (N, N) int32 off-diagonal; u, v (N,) LP duals; phases () int32; exhausted () bool
    (the phase budget ran out)."""

    flow: jax.Array
    u: jax.Array
    v: jax.Array
    phases: jax.Array
    exhausted: jax.Array


def _shortest_tree(rc, has_flow, spare, real):
    """Distances and a shortest-path tree in the residual graph (reduced costs ``rc`` >= 0).

    Rows with spare vehicles are the roots (distance 0).  Forward arcs row i -> column j cost
    ``rc_ij``; backward arcs column j -> row i (where ``has_flow``) cost 0.  Predecessors
    change only on a strict improvement, so they form a tree.  Returns (d_row, d_col, pred_row
    (column or -1 at a root / unreached), pred_col (row)).
    """
    n = spare.shape[0]
    d_row = jnp.where((spare > 0) & real, 0.0, INF)
    d_col = jnp.full(n, INF)
    pred_row = jnp.full(n, -1, jnp.int32)
    pred_col = jnp.full(n, -1, jnp.int32)
    back = jnp.where(has_flow, 0.0, INF)

    def relax(carry):
        d_row, d_col, pred_row, pred_col, _ = carry
        cand = d_row[:, None] + rc  # (row, col)
        best, arg = min_and_first_argmin(cand, 0)
        better_c = best < d_col
        d_col = jnp.where(better_c, best, d_col)
        pred_col = jnp.where(better_c, arg, pred_col)
        cand = back + d_col[None, :]  # (row, col): reach row i from column j
        best, arg = min_and_first_argmin(cand, 1)
        better_r = best < d_row
        d_row = jnp.where(better_r, best, d_row)
        pred_row = jnp.where(better_r, arg, pred_row)
        return d_row, d_col, pred_row, pred_col, jnp.any(better_c) | jnp.any(better_r)

    carry = jax.lax.while_loop(lambda c: c[4], relax, (d_row, d_col, pred_row, pred_col, jnp.bool_(True)))
    return carry[:4]


def _sibling_prefix(parent, amount):
    """For each node, the total ``amount`` of its earlier siblings (same ``parent``, lower index).

    One masked (N, N) row sum.  (Cheaper than a cumulative sum, which XLA CPU lowers to an
    O(N^3) reduce-window, ~2 ms at N = 400, or a sort-based segmented scan, ~0.2 ms.)
    """
    n = parent.shape[0]
    earlier = jnp.arange(n)[None, :] < jnp.arange(n)[:, None]
    sibling = earlier & (parent[:, None] == parent[None, :])
    return jnp.where(sibling, amount[None, :], 0).sum(1)


def _tree_grants(spare, own, cap_row, row_parent, col_parent):
    """Maximum flow within a shortest-path tree from its roots to the requesting columns.

    ``row_parent`` (N,): the column whose backward arc reaches each row (-1 at a root or an
    unreached row); ``col_parent`` (N,): the row whose forward arc reaches each column (-1:
    unreached); ``cap_row``: a root's spare vehicles, else its backward arc's flow; ``own``:
    each column's request.  Up: a column's total is its own request plus its child rows'
    capped totals, a row's is its child columns' totals, capped.  Down: each node serves its
    own request first, then its children in index order.  Returns (grant_row, grant_col,
    served): what each row passes on (at a root: sends), what each column receives, and what
    each column keeps.
    """
    n = spare.shape[0]
    root = row_parent < 0
    dtype = spare.dtype

    def up(carry):
        tot_col, _, _ = carry
        req_row = jnp.zeros(n, dtype).at[jnp.maximum(col_parent, 0)].add(jnp.where(col_parent >= 0, tot_col, 0))
        up_row = jnp.minimum(req_row, cap_row)
        new_col = own + jnp.zeros(n, dtype).at[jnp.maximum(row_parent, 0)].add(jnp.where(row_parent >= 0, up_row, 0))
        return new_col, up_row, jnp.any(new_col != tot_col)

    tot_col, up_row, _ = jax.lax.while_loop(lambda c: c[2], up, (own, jnp.zeros(n, dtype), jnp.bool_(True)))
    col_prefix = _sibling_prefix(col_parent, tot_col)  # among the columns of one row
    row_prefix = _sibling_prefix(row_parent, up_row)  # among the rows of one column

    def down(carry):
        grant_row, _, _ = carry
        g = grant_row[jnp.maximum(col_parent, 0)]
        grant_col = jnp.where(col_parent >= 0, jnp.clip(g - col_prefix, 0, tot_col), 0)
        left = grant_col - jnp.minimum(own, grant_col)  # after the column's own deficit
        from_col = jnp.clip(left[jnp.maximum(row_parent, 0)] - row_prefix, 0, up_row)
        new_row = jnp.where(root, up_row, jnp.where(row_parent >= 0, from_col, 0))
        return new_row, grant_col, jnp.any(new_row != grant_row)

    init = (jnp.where(root, up_row, 0), jnp.zeros(n, dtype), jnp.bool_(True))
    grant_row, grant_col, _ = jax.lax.while_loop(lambda c: c[2], down, init)
    return grant_row, grant_col, jnp.minimum(own, grant_col)


def _tree_flow(x, spare, own, pred_row, pred_col, reached_col):
    """:func:`_tree_grants` on the dense plan ``x`` (N, N); returns the new (x, spare, served)."""
    n = spare.shape[0]
    idx = jnp.arange(n)
    root = pred_row < 0
    cap_row = jnp.where(root, spare, x[idx, jnp.maximum(pred_row, 0)])
    col_parent = jnp.where(reached_col, pred_col, -1)
    row_parent = jnp.where(root, -1, pred_row)
    grant_row, grant_col, served = _tree_grants(spare, own, cap_row, row_parent, col_parent)
    x = x.at[jnp.maximum(col_parent, 0), idx].add(jnp.where(col_parent >= 0, grant_col, 0))  # forward arcs
    x = x.at[idx, jnp.maximum(row_parent, 0)].add(-jnp.where(row_parent >= 0, grant_row, 0))  # backward arcs
    return x, spare - jnp.where(root, grant_row, 0), served


def _direct_fill(x, spare, want, arcs, rounds):
    """Greedy flow on admissible direct arcs ``arcs`` (N, N) from rows' ``spare`` to columns' ``want``.

    Each round every row with spare vehicles offers them all to its first admissible column
    that still wants some, and each column takes its offers in row order up to its want (a
    segmented prefix sum, no (N, N) cumulative sum); a few rounds settle most of a level, the
    tree flow takes the rest.  Returns (x, spare, want left).
    """
    n = spare.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    for _ in range(rounds):
        ok = arcs & (want > 0)[None, :] & (spare > 0)[:, None]
        col = jnp.where(ok, idx[None, :], n).min(1)  # (N,) each row's first admissible column; n = none
        offer = jnp.where(col < n, spare, 0)
        col = jnp.minimum(col, n - 1)
        give = jnp.clip(want[col] - _sibling_prefix(jnp.where(offer > 0, col, -1), offer), 0, offer)
        x = x.at[idx, col].add(give)
        spare = spare - give
        want = want.at[col].add(-give)
    return x, spare, want


def primal_dual(idle, desired, cost, mask, max_phases: int, direct_rounds: int = 1) -> PrimalDualResult:
    """Exact min-cost rebalancing on sanitised inputs (see the module docstring); vmappable."""
    n = idle.shape[0]
    eye = jnp.eye(n, dtype=bool)
    arcs = mask[:, None] & mask[None, :]
    cost = jnp.where(arcs, jnp.where(eye, 0.0, cost), INF).astype(jnp.float32)
    stay = jnp.minimum(idle, desired)
    x = jnp.where(eye, stay[:, None], 0).astype(jnp.int32)
    p, q = jnp.zeros(n, jnp.float32), jnp.zeros(n, jnp.float32)

    def more(c):
        k, _, _, deficit, _, _, moved = c
        return (k < max_phases) & jnp.any(deficit > 0) & moved

    def phase(c):
        k, x, spare, deficit, p, q, _ = c
        rc = cost + p[:, None] - q[None, :]
        d_row, d_col, pred_row, pred_col = _shortest_tree(rc, x > 0, spare, mask)
        nearest = jnp.min(jnp.where(deficit > 0, d_col, INF))
        found = nearest < INF  # always, for sanitised inputs (sum(desired) <= sum(idle))
        sink = (deficit > 0) & (d_col <= nearest) & found
        level = jnp.where(found, nearest, 0.0)
        p = p + jnp.minimum(d_row, level)
        q = q + jnp.minimum(d_col, level)
        # Direct arcs spare row -> nearest sink are now admissible (reduced cost 0): fill them
        # greedily, many rows per sink, then route what is left along the tree.
        direct = (cost + p[:, None] - q[None, :] <= 0.0) & (spare > 0)[:, None] & sink[None, :]
        x, spare, left = _direct_fill(x, spare, jnp.where(sink, deficit, 0), direct, direct_rounds)
        x, spare, served = _tree_flow(x, spare, left, pred_row, pred_col, d_col < INF)
        new_deficit = deficit - (jnp.where(sink, deficit, 0) - left) - served
        return k + 1, x, spare, new_deficit, p, q, jnp.any(new_deficit != deficit)

    init = (jnp.int32(0), x, idle - stay, desired - stay, p, q, jnp.bool_(True))
    k, x, _, deficit, p, q, _ = jax.lax.while_loop(more, phase, init)
    flow = jnp.where(eye, 0, x)
    return PrimalDualResult(flow, -p, q, k, jnp.any(deficit > 0))


# From this many regions a vmapped batch is solved one instance after another (``lax.map``):
# under ``vmap`` every instance would run as many phases and Bellman-Ford rounds as the
# slowest one of the batch, ~2x the work at N = 64 (measured: ``benchmarks/RESULTS.md``).
SEQUENTIAL_FROM = 48


def _solve_one(idle, desired, cost, mask, max_phases, repair_rounds):
    result = primal_dual(idle, desired, cost, mask, max_phases)
    # ``repair`` only completes a flow whose phase budget ran out (an exact flow is left as is).
    return jax.lax.cond(result.exhausted, lambda f: repair(f, idle, desired, cost, mask, None, repair_rounds),
                        lambda f: f, result.flow)


@functools.cache
def _one_at_a_time(max_phases: int, repair_rounds: int):
    """``_solve_one`` that a ``vmap`` runs as a sequential ``lax.map`` over the batch."""

    @jax.custom_batching.custom_vmap
    def solve_one(idle, desired, cost, mask):
        return _solve_one(idle, desired, cost, mask, max_phases, repair_rounds)

    @solve_one.def_vmap
    def _batched(axis_size, in_batched, *args):
        args = tuple(a if batched else jnp.broadcast_to(a, (axis_size, *a.shape))
                     for a, batched in zip(args, in_batched, strict=True))
        return jax.lax.map(lambda one: solve_one(*one), args), True

    return solve_one


@register("pd")
def solve(idle, desired, cost, mask, key, solver: RebalancingSolver):
    """Exact integral flow (N, N) for sanitised inputs; ``key`` is unused (deterministic)."""
    n = idle.shape[0]
    budget = 4 * n if solver.iterations is None else solver.iterations
    if n >= SEQUENTIAL_FROM:
        return _one_at_a_time(budget, solver.repair_rounds)(idle, desired, cost, mask)
    return _solve_one(idle, desired, cost, mask, budget, solver.repair_rounds)
