"""``pd``: an exact primal-dual (Hungarian-style) min-cost flow for the transportation problem.

The problem (``exact.rebalancing_lp``, in transportation form): ``x_ij >= 0`` vehicles of
region ``i`` end in region ``j`` (``x_ii`` stay, free), row sums ``= idle``, column sums
``>= desired``, cost ``sum c_ij x_ij``; triangle-inequality violations are allowed.

Start from ``x_ii = min(idle_i, desired_i)`` (optimal for its flow value with zero
potentials).  Then each *phase*:

1. shortest residual distances from every row with spare vehicles, in reduced costs
   ``c_ij + p_i - q_j >= 0`` (dense Bellman-Ford; backward arcs, where ``x_ij > 0``, have
   reduced cost 0), with a shortest-path tree, up to the nearest column with a deficit;
2. the potentials rise by ``min(distance, D)`` (``D``: the nearest distance of a column with
   a deficit; the primal-dual update: every residual arc keeps a reduced cost >= 0, the tree's
   arcs and the direct arcs from rows on the level to the nearest columns become 0);
3. flow moves on those zero-cost arcs only: first a greedy fill of the direct arcs from
   spare rows (many rows per column), then along the tree: every row on the level offers its
   tree path's bottleneck to a nearest column it reaches directly, each such column takes the
   offers in row order and asks for the rest along its own tree path; requests are summed up
   the tree (capped by backward-arc flows and the roots' spare vehicles) and grants are
   passed down in index order, a maximum flow *within the tree*.  So one phase serves many
   columns, and a column through many rows, not one path per Bellman-Ford as ``ssp`` does.

Each phase moves at least one vehicle and saturates a source, a deficit or a backward arc;
with integer travel times the nearest distance takes few distinct values (measured phases:
``benchmarks/RESULTS.md``).  The loop ends when every deficit is met (or on the ``iterations``
budget of phases, default ``4 N``, after which :func:`~amodjax.solvers.common.repair`
completes the flow and the certificate below fails).  Integral without rounding,
deterministic, vmappable (``while_loop``; from ``SEQUENTIAL_FROM`` regions a vmapped batch is
solved one instance at a time, see :func:`solve`).

The final potentials are LP duals: ``u = -p`` (rows), ``v = q`` (columns); with them
:func:`amodjax.solvers.certificate.certify` proves the flow optimal per instance by
complementary slackness.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from amodjax.solvers.common import INF, repair
from amodjax.solvers.registry import RebalancingSolver, register


class PrimalDualResult(NamedTuple):
    """flow (N, N) int32 off-diagonal; u, v (N,) LP duals; phases () int32; exhausted () bool
    (the phase budget ran out)."""

    flow: jax.Array
    u: jax.Array
    v: jax.Array
    phases: jax.Array
    exhausted: jax.Array


def _first_tight(tight):
    """(N,) per column of ``tight`` (N, N), the first row where it holds; -1 where none does."""
    n = tight.shape[0]
    first = jnp.where(tight, jnp.arange(n, dtype=jnp.int32)[:, None], n).min(0)
    return jnp.where(first < n, first, -1)


def _shortest_tree(rc, has_flow, spare, real, sink):
    """Distances and a shortest-path tree in the residual graph (reduced costs ``rc`` >= 0).

    Rows with spare vehicles are the roots (distance 0).  Forward arcs row i -> column j cost
    ``rc_ij``; backward arcs column j -> row i (where ``has_flow``) cost 0.  Only distances up
    to the nearest ``sink`` column (one with a deficit) are needed (a phase raises potentials by
    at most that), so labels beyond the best one found so far are not relaxed: fewer rounds.

    The rounds carry distances only (a fused add-and-min per arc, much cheaper on XLA CPU than
    tracking the minimiser too) and the half-round ``step`` at which each label last improved.
    The tree comes after: each node's predecessor is its first tight arc from a node labelled
    at an earlier step; the predecessor that set a final label had its final label by then, so
    one exists, and steps fall strictly along the tree: no cycle, even over zero-cost arcs.
    Both reductions run over the leading axis (the backward arcs transposed), XLA CPU's faster.

    Returns (d_row, d_col, pred_row (column or -1 at a root / unreached), pred_col (row or -1));
    a distance beyond the nearest sink's is only an upper bound (and may have no predecessor),
    or INF.
    """
    n = spare.shape[0]
    d_row = jnp.where((spare > 0) & real, 0.0, INF)
    back_t = jnp.where(has_flow.T, 0.0, INF)  # (col, row)
    zeros = jnp.zeros(n, jnp.int32)

    def relax(carry):
        d_row, d_col, step_row, step_col, k, _ = carry
        best = (d_row[:, None] + rc).min(0)
        bound = jnp.min(jnp.where(sink, jnp.minimum(best, d_col), INF))  # nearest sink so far
        better_c = (best < d_col) & (best <= bound)
        d_col = jnp.where(better_c, best, d_col)
        step_col = jnp.where(better_c, 2 * k + 1, step_col)
        best = (back_t + d_col[:, None]).min(0)
        better_r = (best < d_row) & (best <= bound)
        d_row = jnp.where(better_r, best, d_row)
        step_row = jnp.where(better_r, 2 * k + 2, step_row)
        return d_row, d_col, step_row, step_col, k + 1, jnp.any(better_c) | jnp.any(better_r)

    init = (d_row, jnp.full(n, INF), zeros, zeros, jnp.int32(0), jnp.bool_(True))
    d_row, d_col, step_row, step_col, _, _ = jax.lax.while_loop(lambda c: c[5], relax, init)
    tight_c = (d_row[:, None] + rc == d_col[None, :]) & (step_row[:, None] < step_col[None, :])  # (row, col)
    pred_col = jnp.where(d_col < INF, _first_tight(tight_c), -1)
    tight_r = (back_t + d_col[:, None] == d_row[None, :]) & (step_col[:, None] < step_row[None, :])  # (col, row)
    pred_row = jnp.where((d_row < INF) & (step_row > 0), _first_tight(tight_r), -1)
    return d_row, d_col, pred_row, pred_col


def _sibling_prefix(parent, amount):
    """For each node, the total ``amount`` of its earlier siblings (same ``parent``, lower index).

    One masked (N, N) row sum.  (Cheaper than a cumulative sum, which XLA CPU lowers to an
    O(N^3) reduce-window, or a sort-based segmented scan.)
    """
    n = parent.shape[0]
    earlier = jnp.arange(n)[None, :] < jnp.arange(n)[:, None]
    sibling = earlier & (parent[:, None] == parent[None, :])
    return jnp.where(sibling, amount[None, :], 0).sum(1)


def _offer_to_first(arcs, offer, want):
    """Each row offers its ``offer`` (N,) to its first column over ``arcs`` (N, N) that still
    ``want``s (N,) some; each column takes its offers in row order up to its want.

    Returns (col, take) (N,): each row's column (any index where it takes nothing) and what it
    gives there.
    """
    n = offer.shape[0]
    ok = arcs & (want > 0)[None, :] & (offer > 0)[:, None]
    col = jnp.where(ok, jnp.arange(n, dtype=jnp.int32)[None, :], n).min(1)  # n: no such column
    offer = jnp.where(col < n, offer, 0)
    col = jnp.minimum(col, n - 1)
    return col, jnp.clip(want[col] - _sibling_prefix(jnp.where(offer > 0, col, -1), offer), 0, offer)


def _children_sum(parent, amount):
    """(N,) per node, the total ``amount`` of the nodes whose ``parent`` it is (-1: none)."""
    return jnp.zeros_like(amount).at[jnp.maximum(parent, 0)].add(jnp.where(parent >= 0, amount, 0))


def _tree_grants(own_row, own_col, cap_row, row_parent, col_parent):
    """Maximum flow within a shortest-path tree from its roots to the requesting nodes.

    ``row_parent`` (N,): the column whose backward arc reaches each row (-1 at a root or an
    unreached row); ``col_parent`` (N,): the row whose forward arc reaches each column (-1:
    unreached); ``cap_row``: a root's spare vehicles, else its backward arc's flow; ``own_row``,
    ``own_col``: each node's own request (a row's: vehicles for a sink it sends to directly).
    Up: a node's total is its own request plus its children's totals, capped at a row.  Down:
    each node serves its own request first, then its children in index order.  Returns
    (grant_row, grant_col, kept_row, kept_col): what each row receives (at a root: sends),
    what each column receives, and what each node keeps for its own request.
    """
    n = own_row.shape[0]
    root = row_parent < 0
    dtype = own_row.dtype

    def up(carry):
        tot_col, _, _ = carry
        req_row = own_row + _children_sum(col_parent, tot_col)
        up_row = jnp.minimum(req_row, cap_row)
        new_col = own_col + _children_sum(row_parent, up_row)
        return new_col, up_row, jnp.any(new_col != tot_col)

    init = (own_col, jnp.minimum(own_row, cap_row), jnp.bool_(True))
    tot_col, up_row, _ = jax.lax.while_loop(lambda c: c[2], up, init)
    col_prefix = _sibling_prefix(col_parent, tot_col)  # among the columns of one row
    row_prefix = _sibling_prefix(row_parent, up_row)  # among the rows of one column

    def down(carry):
        grant_row, _, _ = carry
        left_row = grant_row - jnp.minimum(own_row, grant_row)  # after the row's own request
        from_row = left_row[jnp.maximum(col_parent, 0)] - col_prefix
        grant_col = jnp.where(col_parent >= 0, jnp.clip(from_row, 0, tot_col), 0)
        left_col = grant_col - jnp.minimum(own_col, grant_col)  # after the column's own deficit
        from_col = jnp.clip(left_col[jnp.maximum(row_parent, 0)] - row_prefix, 0, up_row)
        new_row = jnp.where(root, up_row, jnp.where(row_parent >= 0, from_col, 0))
        return new_row, grant_col, jnp.any(new_row != grant_row)

    init = (jnp.where(root, up_row, 0), jnp.zeros(n, dtype), jnp.bool_(True))
    grant_row, grant_col, _ = jax.lax.while_loop(lambda c: c[2], down, init)
    return grant_row, grant_col, jnp.minimum(own_row, grant_row), jnp.minimum(own_col, grant_col)


def _path_capacity(cap_row, row_parent, col_parent):
    """The bottleneck of ``cap_row`` on the tree path from the root to each row."""

    def down(carry):
        cap, _ = carry
        above = cap[jnp.maximum(col_parent[jnp.maximum(row_parent, 0)], 0)]  # the row above the parent column
        new = jnp.where(row_parent >= 0, jnp.minimum(cap_row, above), cap_row)
        return new, jnp.any(new != cap)

    return jax.lax.while_loop(lambda c: c[1], down, (cap_row, jnp.bool_(True)))[0]


def _tree_flow(x, spare, want, admissible, on_level, pred_row, pred_col, reached_col):
    """Flow along the shortest-path tree to the sinks' ``want`` (N,), on the dense plan ``x`` (N, N).

    Every row on the level (``on_level``: its tree path is admissible) offers its path's
    bottleneck to its first sink with an admissible arc (``admissible`` (N, N)), the sink takes
    the offers in row order up to its want; what the offers leave, each sink asks along its own
    tree path.  So a sink is fed through many rows in one phase, not one path.  Returns the
    new (x, spare, want).
    """
    n = spare.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    root = pred_row < 0
    cap_row = jnp.where(root, spare, x[idx, jnp.maximum(pred_row, 0)])
    col_parent = jnp.where(reached_col, pred_col, -1)
    row_parent = jnp.where(root, -1, pred_row)
    offer = jnp.where(on_level, _path_capacity(cap_row, row_parent, col_parent), 0)
    sink, claim = _offer_to_first(admissible & (idx[None, :] != row_parent[:, None]), offer, want)
    claimed = jnp.zeros(n, want.dtype).at[sink].add(claim)
    grant_row, grant_col, sent, served = _tree_grants(claim, want - claimed, cap_row, row_parent, col_parent)
    x = x.at[idx, sink].add(sent)  # rows' direct arcs to their sinks
    x = x.at[jnp.maximum(col_parent, 0), idx].add(jnp.where(col_parent >= 0, grant_col, 0))  # forward arcs
    x = x.at[idx, jnp.maximum(row_parent, 0)].add(-jnp.where(row_parent >= 0, grant_row, 0))  # backward arcs
    want = want - served - jnp.zeros(n, want.dtype).at[sink].add(sent)
    return x, spare - jnp.where(root, grant_row, 0), want


def _direct_fill(x, spare, want, arcs, rounds):
    """Greedy flow on admissible direct arcs ``arcs`` (N, N) from rows' ``spare`` to columns' ``want``.

    Each round every row with spare vehicles offers them all to its first admissible column
    that still wants some, and each column takes its offers in row order up to its want (a
    segmented prefix sum, no (N, N) cumulative sum); a few rounds settle most of a level, the
    tree flow takes the rest.  Returns (x, spare, want left).
    """
    idx = jnp.arange(spare.shape[0], dtype=jnp.int32)
    for _ in range(rounds):
        col, give = _offer_to_first(arcs, spare, want)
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
        d_row, d_col, pred_row, pred_col = _shortest_tree(rc, x > 0, spare, mask, deficit > 0)
        nearest = jnp.min(jnp.where(deficit > 0, d_col, INF))
        found = nearest < INF  # always, for sanitised inputs (sum(desired) <= sum(idle))
        sink = (deficit > 0) & (d_col <= nearest) & found
        level = jnp.where(found, nearest, 0.0)
        p = p + jnp.minimum(d_row, level)
        q = q + jnp.minimum(d_col, level)
        # Arcs to the nearest sinks from rows on the level are now admissible (reduced cost 0):
        # fill those from spare rows greedily, then route what is left along the tree.
        admissible = (cost + p[:, None] - q[None, :] <= 0.0) & sink[None, :]
        want = jnp.where(sink, deficit, 0)
        # Most phases of heavy instances repeat a level the tree did not finish; their spare rows
        # then have no direct admissible arc left, and the fill is skipped (one instance at a time
        # from SEQUENTIAL_FROM regions, so this ``cond`` is a real branch there).
        direct = admissible & (spare > 0)[:, None]
        x, spare, want = jax.lax.cond(direct.any(), lambda: _direct_fill(x, spare, want, direct, direct_rounds),
                                      lambda: (x, spare, want))
        x, spare, want = jax.lax.cond(  # a level the direct fill finished needs no tree
            want.any(), lambda: _tree_flow(x, spare, want, admissible, d_row <= level, pred_row, pred_col, d_col < INF),
            lambda: (x, spare, want))
        new_deficit = jnp.where(sink, want, deficit)
        return k + 1, x, spare, new_deficit, p, q, jnp.any(new_deficit != deficit)

    init = (jnp.int32(0), x, idle - stay, desired - stay, p, q, jnp.bool_(True))
    k, x, _, deficit, p, q, _ = jax.lax.while_loop(more, phase, init)
    flow = jnp.where(eye, 0, x)
    return PrimalDualResult(flow, -p, q, k, jnp.any(deficit > 0))


# From this many regions a vmapped batch is solved one instance after another (``lax.map``):
# under ``vmap`` every instance would run as many phases and Bellman-Ford rounds as the
# slowest one of the batch (see ``benchmarks/RESULTS.md`` §1b).
SEQUENTIAL_FROM = 32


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
