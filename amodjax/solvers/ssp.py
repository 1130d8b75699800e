"""``ssp`` (the default backend below 32 regions): exact successive shortest paths on the transportation problem.

Start from ``x_ii = min(idle_i, desired_i)`` (optimal for its flow value), then augment, each
time along a shortest residual path from a region with spare vehicles to the nearest region
with a deficit, until every deficit is met (under ``vmap``: until the batch's last instance is
done); the path is added with a scatter-add.  Integral, no rounding, deterministic.

The paths are found by dense Bellman-Ford rounds (column <- row, row <- column).  Node
potentials (Johnson's reweighting) keep every residual arc's reduced cost >= 0, which lets a
search stop as soon as a round lowers no distance below the nearest deficit's: the paths are
exact however long they are, and most searches stop after the first few rounds.  A search runs
in chunks of ``CHUNK`` rounds, one chunk per iteration of the loop, so the rare search that
needs more costs its own instance another iteration rather than every instance a nested loop.
A budget of iterations (default ``4 N``) bounds the loop; a deficit left when it runs out would
be filled by :func:`~amodjax.solvers.common.repair` (none is, on the benchmark's instances).
Exact for integer travel times, the simulator's: the potentials are sums of them, exact in float32.
Cost grows like ``N^3`` per instance: fast at city size (~20-35 us per instance at N=16 in a
vmapped batch of 1024 on 2 CPU cores), slow beyond ``N ~ 100`` (``pd`` is the default there).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from amodjax.solvers.common import INF, min_and_first_argmin, repair
from amodjax.solvers.registry import RebalancingSolver, register

# Bellman-Ford rounds per iteration: a fresh search relaxes the columns, then CHUNK times the rows and the
# columns.  3 ran ED rollouts of the NYC stand-in fastest of 1-5 (ad hoc, 2026-12-21: 1, 2, 4 and 5 at 0.68x,
# 0.97-1.0x, 0.88-0.89x and 0.77x the episodes per second of 3).
CHUNK = 3


def _relax(d_from, arcs, d_to, p_to):
    """One Bellman-Ford half-round: ``d_to <- min(d_to, d_from + arcs)``, arcs indexed (to, from);
    the predecessor is the first minimiser and changes only on a strict improvement."""
    best, arg = min_and_first_argmin(d_from[None, :] + arcs, 1)
    better = best < d_to
    return jnp.where(better, best, d_to), jnp.where(better, arg, p_to), better


def _search(cost_t, back, spare, pot_col, to_sink, labels, fresh):
    """A chunk of Bellman-Ford rounds from the regions with spare vehicles.

    cost_t: (N, N) cost of the forward arc row i -> column j, indexed (j, i); back: (N, N) of
    the backward arc column j -> row i (``-cost`` where ``x_ij > 0``, else inf); pot_col: (N,)
    the columns' potentials; to_sink: (N,) reduced cost of the arc from a deficit column to the
    sink (inf elsewhere; :func:`_step`); labels: the distances and predecessors (rows, row predecessor columns,
    columns, column predecessor rows) the last chunk left, ignored where ``fresh``.  Returns the
    new labels, the column distances in reduced costs and whether the labels are final below the
    sink: every reduced cost is >= 0, so a shortest path to a node nearer than the sink runs
    through nodes no farther, and every node's successors were relaxed after its last change
    except a column lowered in the last half-round; once that half-round lowers no column below
    the sink's distance, the distances below it and the paths to them are exact.  (The
    rounds run in true costs: reduced costs shift every candidate of a node by the same amount,
    so the labels and predecessors are the same, ties included, and nothing is recomputed.)
    """
    n = spare.shape[0]
    start_row = jnp.where(spare > 0, 0.0, INF)
    d_col, pred_col, _ = _relax(start_row, cost_t, jnp.full(n, INF), jnp.full(n, -1))
    d_row, pred_row, old_col, old_pred_col = labels
    d_row = jnp.where(fresh, start_row, d_row)
    pred_row = jnp.where(fresh, -1, pred_row)
    d_col, pred_col = jnp.where(fresh, d_col, old_col), jnp.where(fresh, pred_col, old_pred_col)
    for _ in range(CHUNK):
        d_row, pred_row, _ = _relax(d_col, back, d_row, pred_row)
        d_col, pred_col, better = _relax(d_row, cost_t, d_col, pred_col)
    reduced_col = d_col + pot_col
    final = ~jnp.any(better & (reduced_col < (reduced_col + to_sink).min()))
    return (d_row, pred_row, d_col, pred_col), reduced_col, final


def _walk(x, spare, pred_col, pred_row, col, delta):
    """One arc pair back along the residual path from column ``col``: its row (forward arc row ->
    ``col``), the column before it (backward arc, unless the row is the path's start), the
    bottleneck so far and whether the row starts the path."""
    row = jnp.maximum(pred_col[col], 0)
    prev = pred_row[row]
    start = prev < 0
    prev = jnp.maximum(prev, 0)
    return row, prev, jnp.minimum(delta, jnp.where(start, spare[row], x[row, prev])), start


def _add_path(x, spare, pred_col, pred_row, sink, delta):
    """``x`` with the residual path to column ``sink`` (column <- row (forward arc) <- column
    (backward arc) ... <- a row with spare vehicles, through the predecessors) carrying its
    bottleneck (``delta`` at most); returns it, the amount and the source row.  Each node has one
    predecessor, so a walk that reaches a source within N rows is a simple path (each backward arc
    loses at most its flow, once); one that does not (possible only after a search cut short by
    ``rounds``) moves nothing.

    The first CHUNK + 1 arc pairs (every path of a one-chunk search) are unrolled and added by
    one scatter; a longer path's remainder by loops that run only when an instance of the batch
    has one.
    """
    n = spare.shape[0]
    col, done, source = sink, delta <= 0, jnp.int32(0)  # nothing to move: no walk (nor loop) at all
    rows, cols, signs = [], [], []
    for _ in range(min(CHUNK + 1, n)):
        active = ~done
        row, prev, walked, start = _walk(x, spare, pred_col, pred_row, col, delta)
        source = jnp.where(active & start, row, source)
        delta = jnp.where(active, walked, delta)
        rows += [row, row]
        cols += [col, prev]
        signs += [active.astype(jnp.int32), -(active & ~start).astype(jnp.int32)]
        done = done | start
        col = prev
    rest, unrolled_done = col, done  # where a longer path goes on

    def more(carry):
        s, _, done, *_ = carry
        return ~done & (s < n)

    def longer(carry):  # the bottleneck and source of the rest of a longer path
        s, col, _, delta, source = carry
        row, prev, delta, start = _walk(x, spare, pred_col, pred_row, col, delta)
        return s + 1, prev, start, delta, jnp.where(start, row, source)

    _, _, done, delta, source = jax.lax.while_loop(more, longer, (len(rows) // 2, col, done, delta, source))
    delta = jnp.where(done, delta, 0)
    # scatter-add is ~2x faster than a one-hot einsum on XLA CPU here
    new_x = x.at[jnp.stack(rows), jnp.stack(cols)].add(jnp.stack(signs) * delta)

    def add_longer(carry):
        s, col, ended, new_x = carry
        row, prev, _, start = _walk(x, spare, pred_col, pred_row, col, delta)
        new_x = new_x.at[row, col].add(delta).at[row, prev].add(jnp.where(start, 0, -delta))
        return s + 1, prev, start, new_x

    carry = (len(rows) // 2, rest, unrolled_done | (delta == 0), new_x)
    return jax.lax.while_loop(lambda c: ~c[2] & (c[0] < n), add_longer, carry)[3], delta, source


def _step(x, spare, deficit, potential, labels, fresh, rounds, cost, cost_t, max_rounds):
    """One iteration: a chunk of the current search; where it is final (or ran ``max_rounds``),
    the augmentation along the path to the nearest deficit and the new potentials.

    ``potential`` = (rows (N,), columns (N,), sink ()) keeps every residual arc's reduced cost
    ``c_ij - p_i + p_j`` >= 0 (zero potentials start it: the plan is then the diagonal, cost 0);
    when a search finds a path, each node's potential drops by its reduced distance, capped at
    the sink's.
    """
    n = spare.shape[0]
    pot_row, pot_col, pot_sink = potential
    to_sink = jnp.where(deficit > 0, pot_sink - pot_col, INF)
    labels, reduced_col, final = _search(cost_t, jnp.where(x > 0, -cost, INF), spare, pot_col, to_sink, labels, fresh)
    rounds = jnp.where(fresh, 1, rounds) + CHUNK
    # a search cut short by `rounds` runs that many rounds: its labels are not exact, nor are the potentials after it
    done_search = (final & (max_rounds > n)) | (rounds >= max_rounds)
    d_row, pred_row, d_col, pred_col = labels
    reach = jnp.where(deficit > 0, d_col, INF)  # the nearest deficit in true costs, as without potentials
    sink = jnp.argmin(reach).astype(jnp.int32)
    found = done_search & (reach[sink] < INF)
    x, delta, source = _add_path(x, spare, pred_col, pred_row, sink, jnp.where(found, deficit[sink], 0))
    step = reduced_col[sink] + to_sink[sink]  # the sink's reduced distance
    lowered = (pot_row - jnp.minimum(d_row + pot_row, step), pot_col - jnp.minimum(reduced_col, step), pot_sink - step)
    potential = jax.tree.map(lambda new, old: jnp.where(found, new, old), lowered, potential)
    idx = jnp.arange(n)
    spare, deficit = spare - delta * (idx == source), deficit - delta * (idx == sink)
    return x, spare, deficit, potential, labels, done_search, rounds, ~done_search | (delta > 0)


def _ssp_flow(idle, desired, cost, mask, iterations, max_rounds):
    """Successive shortest paths; returns the (N, N) int32 off-diagonal flow."""
    n = idle.shape[0]
    eye = jnp.eye(n, dtype=bool)
    arcs = (mask[:, None] & mask[None, :]) | eye
    cost = jnp.where(arcs, cost, INF)
    stay = jnp.minimum(idle, desired)
    x = jnp.where(eye, stay[:, None], 0).astype(jnp.int32)

    # Stop once every deficit is met, or a finished search found no path (a search after it finds none either).
    def more(carry):
        k, _, _, deficit, *_, going = carry
        return (k < iterations) & going & jnp.any(deficit > 0)

    def body(carry):
        k, *state, _ = carry
        return k + 1, *_step(*state, cost, cost_t, max_rounds)

    cost_t = cost.T
    zero = jnp.zeros(n, cost.dtype)
    labels = (zero, jnp.full(n, -1), zero, jnp.full(n, -1))
    carry = (jnp.int32(0), x, idle - stay, desired - stay, (zero, zero, zero[0]), labels, jnp.bool_(True),
             jnp.int32(0), jnp.bool_(True))
    _, x, *_ = jax.lax.while_loop(more, body, carry)
    return jnp.where(eye, 0, x)


@register("ssp")
def solve(idle, desired, cost, mask, key, solver: RebalancingSolver):
    """Exact integral flow (N, N) for sanitised inputs; ``key`` is unused (deterministic)."""
    n = idle.shape[0]
    budget = 4 * n if solver.iterations is None else solver.iterations
    # a simple residual path has at most n forward arcs: n + CHUNK rounds always end a search
    max_rounds = n + CHUNK if solver.rounds is None else solver.rounds
    proposal = _ssp_flow(idle, desired, cost, mask, budget, max(max_rounds, 1))
    return repair(proposal, idle, desired, cost, mask, None, solver.repair_rounds)
