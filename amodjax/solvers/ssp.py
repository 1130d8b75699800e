"""``ssp`` (the default backend): exact successive shortest paths on the transportation problem.

Start from ``x_ii = min(idle_i, desired_i)`` (optimal for its flow value, zero potentials),
then at most a fixed budget of augmentations (default ``N + N // 2``; the loop stops as soon as
every deficit is met, which under ``vmap`` means when the batch's last instance is done), each along a shortest
residual path from a region with spare vehicles to the nearest region with a deficit,
found by ``rounds`` dense Bellman-Ford rounds (row -> column -> row) and applied with a
scatter-add.  Integral, no rounding; any deficit left when the budget runs out is filled
by :func:`~amodjax.solvers.common.repair`.  Deterministic.  Cost grows like ``N^3 rounds``
per instance: fast at city size (~34 us/instance at N=16 in a vmapped batch of 1024 on
2 CPU cores), slow beyond ``N ~ 100``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from amodjax.solvers.common import INF, min_and_first_argmin, repair
from amodjax.solvers.registry import RebalancingSolver, register


def _bellman_ford(cost, back, spare, rounds):
    """Shortest residual paths from regions with spare vehicles, ``rounds`` rounds.

    cost: (N, N) forward arc cost row i -> column j; back: (N, N) cost of the backward arc
    column j -> row i (``-cost`` where ``x_ij > 0``, else inf); spare: (N,) remaining
    supply.  Returns column distances/predecessor rows and row predecessor columns (-1 =
    path start).
    """
    n = spare.shape[0]
    d_row = jnp.where(spare > 0, 0.0, INF)
    p_row = jnp.full(n, -1)
    d_col = jnp.full(n, INF)
    p_col = jnp.full(n, -1)
    cost_t = cost.T
    for k in range(rounds):
        cand = d_row[None, :] + cost_t  # (col j, row i)
        best, arg = min_and_first_argmin(cand, 1)
        better = best < d_col
        d_col, p_col = jnp.where(better, best, d_col), jnp.where(better, arg, p_col)
        if k == rounds - 1:
            break
        cand = d_col[None, :] + back  # (row i, col j)
        best, arg = min_and_first_argmin(cand, 1)
        better = best < d_row
        d_row, p_row = jnp.where(better, best, d_row), jnp.where(better, arg, p_row)
    return d_col, p_col, p_row


def _augment(x, spare, deficit, cost, rounds):
    """One successive-shortest-path augmentation on the transportation plan ``x`` (N, N).

    The nearest deficit column (Bellman-Ford distance) receives ``min(deficit,
    bottleneck)`` along its shortest residual path, traced back through the predecessors.
    """
    n = spare.shape[0]
    back = jnp.where(x > 0, -cost, INF)
    d_col, p_col, p_row = _bellman_ford(cost, back, spare, rounds)
    reach = jnp.where(deficit > 0, d_col, INF)
    sink = jnp.argmin(reach)
    ok = reach[sink] < INF
    delta = deficit[sink]
    col, done, source = sink, jnp.bool_(False), jnp.int32(0)
    rows, cols, signs = [], [], []
    for _ in range(rounds):  # trace back: column <- row (forward) <- column (backward)
        active = ~done
        row = jnp.maximum(p_col[col], 0)
        prev = p_row[row]
        start = prev < 0
        prev = jnp.maximum(prev, 0)
        source = jnp.where(active & start, row, source)
        delta = jnp.where(active & start, jnp.minimum(delta, spare[row]), delta)
        backward = active & ~start
        delta = jnp.where(backward, jnp.minimum(delta, x[row, prev]), delta)
        rows += [row, row]
        cols += [col, prev]
        signs += [active.astype(jnp.int32), -backward.astype(jnp.int32)]
        done = done | start
        col = prev
    delta = jnp.where(ok & done, delta, 0)
    # scatter-add is ~2x faster than a one-hot einsum on XLA CPU here
    new_x = x.at[jnp.stack(rows), jnp.stack(cols)].add(jnp.stack(signs) * delta)
    delta = jnp.where(jnp.all(new_x >= 0), delta, 0)  # never apply a corrupt path
    x = jnp.where(delta > 0, new_x, x)
    idx = jnp.arange(n)
    return x, spare - delta * (idx == source), deficit - delta * (idx == sink)


def _ssp_flow(idle, desired, cost, mask, iterations, rounds):
    """Successive shortest paths; returns the (N, N) int32 off-diagonal flow."""
    n = idle.shape[0]
    eye = jnp.eye(n, dtype=bool)
    arcs = (mask[:, None] & mask[None, :]) | eye
    cost = jnp.where(arcs, cost, INF)
    stay = jnp.minimum(idle, desired)
    x = jnp.where(eye, stay[:, None], 0).astype(jnp.int32)

    # At most `iterations` augmentations; stop early once every deficit is met or an augmentation
    # found no path (later ones would be no-ops too), so the flow equals the fixed-budget one.
    def more(carry):
        k, _, _, deficit, moved = carry
        return (k < iterations) & moved & jnp.any(deficit > 0)

    def body(carry):
        k, x, spare, deficit, _ = carry
        x, spare, new_deficit = _augment(x, spare, deficit, cost, rounds)
        return k + 1, x, spare, new_deficit, jnp.any(new_deficit != deficit)

    carry = (jnp.int32(0), x, idle - stay, desired - stay, jnp.bool_(True))
    _, x, _, _, _ = jax.lax.while_loop(more, body, carry)
    return jnp.where(eye, 0, x)


@register("ssp")
def solve(idle, desired, cost, mask, key, solver: RebalancingSolver):
    """Exact integral flow (N, N) for sanitised inputs; ``key`` is unused (deterministic)."""
    n = idle.shape[0]
    budget = n + n // 2 if solver.iterations is None else solver.iterations
    rounds = solver.rounds
    if rounds is None:
        rounds = 5 if n <= 32 else int(np.ceil(np.log2(n))) + 4
    proposal = _ssp_flow(idle, desired, cost, mask, budget, max(rounds, 1))
    return repair(proposal, idle, desired, cost, mask, None, solver.repair_rounds)
