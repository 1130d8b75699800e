"""``pd``: an exact primal-dual min-cost flow for the transportation problem, one maximum flow per cost level.

The problem (``exact.rebalancing_lp``, in transportation form): ``x_ij >= 0`` vehicles of
region ``i`` end in region ``j`` (``x_ii`` stay, free), row sums ``= idle``, column sums
``>= desired``, cost ``sum c_ij x_ij``; triangle-inequality violations are allowed.

Start from ``x_ii = min(idle_i, desired_i)`` (optimal for its flow value with zero
potentials).  Then each *phase*:

1. shortest residual distances from every row with spare vehicles, in reduced costs
   ``c_ij + p_i - q_j >= 0`` (dense Bellman-Ford; backward arcs, where ``x_ij > 0``, have
   reduced cost 0), up to the nearest column with a deficit;
2. the potentials rise by ``min(distance, D)`` (``D``: that nearest distance; the primal-dual
   update: every residual arc keeps a reduced cost >= 0, and a path of zero reduced cost now
   leads from a spare row to a deficit);
3. a *maximum flow* from the spare rows to the deficits over the arcs of zero reduced cost
   (forward arcs uncapacitated, backward arcs capacitated by ``x``), found by augmenting
   along shortest paths in hops: rounds, each with hop labels from a breadth-first search from
   the deficits (on bit-packed arcs: dense, the searches made most of the loops' N x N passes)
   and flow routed through a forest on them (every row's parent the first column one hop
   down, every column's the first row one hop down over a backward arc; requests summed
   towards the deficits, capped by the backward arcs, grants passed back in index order: a
   maximum flow within the forest).  Once no spare row reaches a deficit, the level is done.

So a phase finishes its cost level: no zero-cost path is left, and the next phase's nearest
distance is positive.  The number of phases is the number of distinct levels (few with
integer travel times; measured: ``benchmarks/RESULTS.md``), not the number of augmentations.
The loop ends when every deficit is met (or on the ``iterations`` budget of phases, default
``4 N``, after which :func:`~amodjax.solvers.common.repair` completes the flow and the
certificate below fails).  Integral without rounding, deterministic, vmappable
(``while_loop``; a vmapped batch is solved one instance at a time, see :func:`solve`).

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

NO_LABEL = 1 << 20  # hop label of a node that reaches no deficit


class PrimalDualResult(NamedTuple):
    """flow (N, N) int32 off-diagonal; u, v (N,) LP duals; phases () int32; exhausted () bool
    (the phase budget ran out)."""

    flow: jax.Array
    u: jax.Array
    v: jax.Array
    phases: jax.Array
    exhausted: jax.Array


def _distances(rc, has_flow, spare, real, sink):
    """Shortest residual distances (d_row, d_col) (N,) from the rows with spare vehicles.

    Forward arcs row i -> column j cost ``rc_ij`` >= 0; backward arcs column j -> row i (where
    ``has_flow``) cost 0.  Only distances up to the nearest ``sink`` column (one with a deficit)
    are needed (a phase raises potentials by at most that), so labels beyond the best one found
    so far are not relaxed: fewer rounds; a distance beyond it is only an upper bound, or INF.
    Both reductions run over the leading axis (the backward arcs transposed), XLA CPU's faster.
    """
    n = spare.shape[0]
    back_t = jnp.where(has_flow.T, 0.0, INF)  # (col, row)

    def relax(carry):
        d_row, d_col, _ = carry
        best = (d_row[:, None] + rc).min(0)
        bound = jnp.min(jnp.where(sink, jnp.minimum(best, d_col), INF))  # nearest sink so far
        better_c = (best < d_col) & (best <= bound)
        d_col = jnp.where(better_c, best, d_col)
        best = (back_t + d_col[:, None]).min(0)
        better_r = (best < d_row) & (best <= bound)
        d_row = jnp.where(better_r, best, d_row)
        return d_row, d_col, jnp.any(better_c) | jnp.any(better_r)

    init = (jnp.where((spare > 0) & real, 0.0, INF), jnp.full(n, INF), jnp.bool_(True))
    d_row, d_col, _ = jax.lax.while_loop(lambda c: c[2], relax, init)
    return d_row, d_col


WORD = 32  # bits per word of a packed boolean matrix


def _pack(bits, axis):
    """Boolean (M, N) -> uint32 words along ``axis``: (W, N) for axis 0, (M, W) for axis 1 (W = ceil(size / 32)).

    ``jnp.packbits`` packs into bytes, four times the words per layer: 3-12% slower on heavy N=64 and N=100.
    """
    words = -(-bits.shape[axis] // WORD)
    pad = [(0, 0), (0, 0)]
    pad[axis] = (0, words * WORD - bits.shape[axis])
    bits = jnp.pad(bits, pad).astype(jnp.uint32)
    shift = jnp.arange(WORD, dtype=jnp.uint32)
    if axis == 0:
        return (bits.reshape(words, WORD, -1) << shift[:, None]).sum(1, dtype=jnp.uint32)  # distinct bits: the OR
    return (bits.reshape(-1, words, WORD) << shift).sum(2, dtype=jnp.uint32)


def _hop_labels(zero_rows, has_flow, deficit, spare):
    """Hops (h_row, h_col) (N,) int32 from each node to a column with a deficit, NO_LABEL if none.

    Over the zero-cost graph: forward arcs row -> column where ``zero_rows`` ((N, W) words: each row's
    columns, :func:`_pack` of the zero arcs along axis 1) holds, backward arcs column -> row where
    ``has_flow`` (row, col).  A breadth-first search from the deficits, one layer of rows and one of
    columns per step, on bits: a layer is N x W word operations, not N x N.  Stopped once every spare
    row has its label: the nodes it did not reach lie farther away than all of them, so no shortest
    path from a spare row passes through them.
    """
    flow_cols = _pack(has_flow, 0)  # (W, N): each column's rows

    def layer(carry):
        h_row, h_col, front_col, k, _ = carry
        reached_row = jnp.any(zero_rows & _pack(front_col[None], 1)[0], axis=1)
        front_row = reached_row & (h_row >= NO_LABEL)
        h_row = jnp.where(front_row, 2 * k + 1, h_row)
        reached_col = jnp.any(flow_cols & _pack(front_row[None], 1)[0][:, None], axis=0)
        front_col = reached_col & (h_col >= NO_LABEL)
        h_col = jnp.where(front_col, 2 * k + 2, h_col)
        grew = jnp.any(front_row) | jnp.any(front_col)
        return h_row, h_col, front_col, k + 1, grew & jnp.any((spare > 0) & (h_row >= NO_LABEL))

    front = deficit > 0
    init = (jnp.full(spare.shape, NO_LABEL), jnp.where(front, 0, NO_LABEL), front, jnp.int32(0), jnp.bool_(True))
    h_row, h_col, *_ = jax.lax.while_loop(lambda c: c[-1], layer, init)
    return h_row, h_col


def _sibling_prefix(parent, amount):
    """For each node, the total ``amount`` of its earlier siblings (same ``parent``, lower index).

    One masked (N, N) row sum.  (Cheaper than a cumulative sum, which XLA CPU lowers to an
    O(N^3) reduce-window, or a sort-based segmented scan.)
    """
    n = parent.shape[0]
    earlier = jnp.arange(n)[:, None] < jnp.arange(n)[None, :]  # (sibling, node), summed over the leading axis
    sibling = earlier & (parent[:, None] == parent[None, :])
    return jnp.where(sibling, amount[:, None], 0).sum(0)


def _children_sum(parent, amount):
    """(N,) per node, the total ``amount`` of the nodes whose ``parent`` it is (-1: none)."""
    return jnp.zeros_like(amount).at[jnp.maximum(parent, 0)].add(jnp.where(parent >= 0, amount, 0))


def _forest_grants(supply, cap_col, row_parent, col_parent):
    """Maximum flow within a forest from the rows' ``supply`` to its roots, deficit columns.

    ``row_parent`` (N,): each row's column (a forward arc, uncapacitated; -1: none);
    ``col_parent`` (N,): each column's row (a backward arc; -1: a root or a dead end);
    ``cap_col`` (N,): a column's backward arc's flow, at a root its deficit (0 at a dead end).
    Up: a row's total is its supply plus its child columns' totals; a column's is its child
    rows' totals, capped.  Down: a root takes its total; each node's grant serves a row's own
    supply first, then the children in index order.  Returns (sent_row, sent_col, used): what
    each row sends to its column, what each column sends over its arc (at a root: into its
    deficit), and how much of each row's supply is used.
    """
    root = col_parent < 0

    def up(carry):
        tot_row, _, _ = carry
        up_col = jnp.minimum(_children_sum(row_parent, tot_row), cap_col)
        new_row = supply + _children_sum(col_parent, up_col)
        return new_row, up_col, jnp.any(new_row != tot_row)

    init = (supply, jnp.minimum(_children_sum(row_parent, supply), cap_col), jnp.bool_(True))
    tot_row, up_col, _ = jax.lax.while_loop(lambda c: c[2], up, init)
    row_prefix = _sibling_prefix(row_parent, tot_row)  # among the rows of one column
    col_prefix = _sibling_prefix(col_parent, up_col)  # among the columns of one row

    def down(carry):
        sent_col, _, _ = carry
        got_row = jnp.where(row_parent >= 0, jnp.clip(sent_col[jnp.maximum(row_parent, 0)] - row_prefix, 0, tot_row), 0)
        left = got_row - jnp.minimum(supply, got_row)  # after the row's own supply
        new_col = jnp.where(root, up_col, jnp.clip(left[jnp.maximum(col_parent, 0)] - col_prefix, 0, up_col))
        return new_col, got_row, jnp.any(new_col != sent_col)

    init = (jnp.where(root, up_col, 0), jnp.zeros_like(supply), jnp.bool_(True))
    sent_col, sent_row, _ = jax.lax.while_loop(lambda c: c[2], down, init)
    return sent_row, sent_col, jnp.minimum(supply, sent_row)


def _augment(x, spare, deficit, zero_t, h_row, h_col):
    """One round of flow along a forest on fresh hop labels: returns the new (x, spare, deficit).

    Fresh, every labelled column leads on: a deficit (label 0), or a backward arc to a row one hop down
    (the search labelled it from one); so is every labelled row, over a zero-cost arc."""
    n = spare.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    down_arc = (x > 0) & (h_row[:, None] == h_col[None, :] - 1)  # (row, col): backward arcs one hop down
    col_parent = jnp.where(down_arc, idx[:, None], n).min(0)
    root = (h_col == 0) & (deficit > 0)
    row_parent = jnp.where(zero_t & (h_col[:, None] == h_row[None, :] - 1), idx[:, None], n).min(0)
    col_linked, row_linked = col_parent < n, row_parent < n
    col_parent, row_parent = jnp.minimum(col_parent, n - 1), jnp.minimum(row_parent, n - 1)
    cap_col = jnp.where(col_linked, x[col_parent, idx], jnp.where(root, deficit, 0))
    supply = jnp.where(row_linked, spare, 0)
    sent_row, sent_col, used = _forest_grants(supply, cap_col, jnp.where(row_linked, row_parent, -1),
                                              jnp.where(col_linked, col_parent, -1))
    new_x = x.at[idx, row_parent].add(jnp.where(row_linked, sent_row, 0))  # forward arcs
    new_x = new_x.at[col_parent, idx].add(-jnp.where(col_linked, sent_col, 0))  # backward arcs
    return new_x, spare - used, deficit - jnp.where(col_linked, 0, sent_col)


def _level_flow(x, spare, deficit, zero, max_rounds):
    """A maximum flow from the spare rows to the deficits over the zero-cost arcs ``zero`` (N, N)
    (and the backward arcs of ``x``): rounds of :func:`_augment`, each on new labels (on bits a search
    costs less than a round on labels gone stale: 1.1-1.3x, RESULTS.md §1b); done when no spare row
    reaches a deficit (or after ``max_rounds``: the next phase then finds this level again).  Returns
    the new (x, spare, deficit)."""
    zero_t, zero_rows = zero.T, _pack(zero, 1)

    def more(c):
        _, spare, deficit, k, go = c
        return go & (k < max_rounds) & jnp.any(spare > 0) & jnp.any(deficit > 0)

    def round_(c):
        x, spare, deficit, k, _ = c
        h_row, h_col = _hop_labels(zero_rows, x > 0, deficit, spare)
        reached = jnp.any((spare > 0) & (h_row < NO_LABEL))
        new = jax.lax.cond(reached, _augment, lambda x, s, d, *_: (x, s, d), x, spare, deficit, zero_t, h_row, h_col)
        return *new, k + 1, reached

    x, spare, deficit, *_ = jax.lax.while_loop(more, round_, (x, spare, deficit, jnp.int32(0), jnp.bool_(True)))
    return x, spare, deficit


def primal_dual(idle, desired, cost, mask, max_phases: int, max_rounds: int | None = None) -> PrimalDualResult:
    """Exact min-cost rebalancing on sanitised inputs (see the module docstring); vmappable.
    ``max_rounds``: augmenting rounds per phase (default ``4 N``)."""
    n = idle.shape[0]
    max_rounds = 4 * n if max_rounds is None else max_rounds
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
        d_row, d_col = _distances(cost + p[:, None] - q[None, :], x > 0, spare, mask, deficit > 0)
        nearest = jnp.min(jnp.where(deficit > 0, d_col, INF))
        level = jnp.where(nearest < INF, nearest, 0.0)  # always found, for sanitised inputs
        p = p + jnp.minimum(d_row, level)
        q = q + jnp.minimum(d_col, level)
        zero = (cost + p[:, None] - q[None, :] <= 0.0) & arcs
        # Only the deficits at this level's distance are reachable at zero cost, now and after any
        # flow over zero-cost arcs: the level is done once they are met.
        sink = (deficit > 0) & (d_col <= level)
        x, spare, want = _level_flow(x, spare, jnp.where(sink, deficit, 0), zero, max_rounds)
        new_deficit = jnp.where(sink, want, deficit)
        return k + 1, x, spare, new_deficit, p, q, jnp.any(new_deficit != deficit)

    init = (jnp.int32(0), x, idle - stay, desired - stay, p, q, jnp.bool_(True))
    k, x, _, deficit, p, q, _ = jax.lax.while_loop(more, phase, init)
    flow = jnp.where(eye, 0, x)
    return PrimalDualResult(flow, -p, q, k, jnp.any(deficit > 0))


def _solve_one(idle, desired, cost, mask, max_phases, repair_rounds):
    result = primal_dual(idle, desired, cost, mask, max_phases)
    # ``repair`` only completes a flow whose phase budget ran out (an exact flow is left as is).
    return jax.lax.cond(result.exhausted, lambda f: repair(f, idle, desired, cost, mask, None, repair_rounds),
                        lambda f: f, result.flow)


@functools.cache
def _one_at_a_time(max_phases: int, repair_rounds: int):
    """``_solve_one`` that a ``vmap`` runs as a sequential ``lax.map`` over the batch: under ``vmap``
    every instance would run as many phases, rounds and searches as the slowest one of the batch
    (1.5-2.5x slower from 8 regions on; ``benchmarks/RESULTS.md`` §1b)."""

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
    return _one_at_a_time(budget, solver.repair_rounds)(idle, desired, cost, mask)
