"""Rebalancing of idle vehicles (paper Eq. 3), several backends, pure JAX and vmappable.

Problem per instance (``N`` regions)::

    min sum_{i != j} t_ij y_ij  s.t.  idle_i + sum_j (y_ji - y_ij) >= desired_i,
                                      sum_j y_ij <= idle_i,  y >= 0 integer.

It is exactly a transportation problem: every idle vehicle of region ``i`` either stays
(``x_ii``, cost 0) or moves once to ``j`` (``x_ij = y_ij``, cost ``t_ij``); row sums are
``idle``, column sums must reach ``desired``.  No shortest-path closure is used, so travel
times that violate the triangle inequality are handled exactly.

Backends (``RebalancingSolver.backend``):

* ``"ssp"`` (default): exact successive shortest paths on that transportation problem.
  Start from ``x_ii = min(idle_i, desired_i)`` (optimal for its flow value, zero
  potentials), then ``iterations`` augmentations (default ``N + N // 2``), each along a
  shortest residual path from a region with spare vehicles to the nearest region with a
  deficit, found by ``rounds`` dense Bellman-Ford rounds (row -> column -> row) and
  applied with a scatter-add.  Integral, no rounding; any deficit left when the fixed
  budget runs out is filled by :func:`repair`.  Deterministic.  Cost grows like
  ``N^3 rounds`` per instance, so it is fast for city-sized ``N`` (~40-65 us/instance at
  N=16 in a vmapped batch of 1024 on 2 shared CPU cores) and slow beyond ``N ~ 100``.
* ``"admm"``: an OSQP-style matrix-free ADMM on the LP relaxation (closed-form solve of
  the structured linear system), fixed iterations, optional warm start through
  :func:`admm_relaxation`; then floor, tie-break noise and :func:`repair`.
* ``"boxosqp"``: ``jaxopt.BoxOSQP`` on the same relaxation, then :func:`repair`.
* ``"highs"``: exact, ``jax.pure_callback`` to :func:`amodjax.exact.rebalancing_lp`.

Input handling (all backends, see :func:`sanitize`): inputs are floored and negative
values clamp to 0; masked (padded) regions get ``idle = desired = 0`` and no flow; travel
times clamp to ``>= 0``; if ``sum(desired) > sum(idle)`` the desired counts are scaled down
proportionally, ``floor(desired * sum(idle) / sum(desired))`` (then trimmed in index order
if float rounding ever leaves the sum too large), so a feasible flow always exists.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from amodjax.exact import rebalancing_lp

BACKENDS = ("ssp", "admm", "boxosqp", "highs")
_INF = float("inf")


@dataclass(frozen=True)
class RebalancingSolver:
    """Static solver configuration (hashable, safe as a ``jit`` static argument).

    backend:    ``"ssp"`` | ``"admm"`` | ``"boxosqp"`` | ``"highs"``.
    iterations: fixed budget; ``None`` = backend default (ssp: ``N + N // 2`` augmentations,
                admm: 1000 ADMM iterations, boxosqp: 4000 maximum iterations).
    rounds:     ssp only: Bellman-Ford rounds per augmentation (= longest augmenting path
                in forward arcs that is found exactly); ``None`` = 5 for ``N <= 32``, else
                ``ceil(log2 N) + 4``.
    rho:        admm only: ADMM penalty (on the scaled problem).
    noise:      admm/boxosqp: relative size of the random cost tie-break (needs ``key``).
    repair_rounds: greedy nearest-source rounds in :func:`repair` before its final
                always-feasible north-west-corner pass.
    tol:        boxosqp only: its stopping tolerance.
    """

    backend: str = "ssp"
    iterations: int | None = None
    rounds: int | None = None
    rho: float = 0.1
    noise: float = 1e-3
    repair_rounds: int = 2
    tol: float = 1e-4

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown rebalancing backend {self.backend!r}; use one of {BACKENDS}")


# ---------------------------------------------------------------------------------------
# Input handling and objective
# ---------------------------------------------------------------------------------------


def sanitize(idle, desired, travel_time, mask=None):
    """Clean inputs as documented in the module docstring.

    Args:
      idle:        (N,) idle vehicles per region.
      desired:     (N,) desired idle vehicles per region.
      travel_time: (N, N) rebalancing times (diagonal ignored).
      mask:        (N,) bool, False = padded region; ``None`` = all regions real.
    Returns:
      (idle (N,) int32, desired (N,) int32, cost (N, N) float32 with zero diagonal,
      mask (N,) bool).
    """
    idle = jnp.asarray(idle)
    n = idle.shape[0]
    mask = jnp.ones(n, bool) if mask is None else jnp.asarray(mask, bool)
    idle = jnp.where(mask, jnp.maximum(jnp.floor(idle.astype(jnp.float32)), 0), 0)
    idle = idle.astype(jnp.int32)
    desired = jnp.asarray(desired).astype(jnp.float32)
    desired = jnp.where(mask, jnp.maximum(jnp.floor(desired), 0), 0).astype(jnp.int32)
    total, want = idle.sum(), desired.sum()
    scaled = jnp.floor(desired * (total / jnp.maximum(want, 1)).astype(jnp.float32))
    desired = jnp.where(want > total, scaled.astype(jnp.int32), desired)
    before = jnp.cumsum(desired) - desired  # guard against float rounding
    desired = jnp.clip(total - before, 0, desired)
    cost = jnp.maximum(jnp.asarray(travel_time, jnp.float32), 0.0)
    cost = jnp.where(jnp.eye(n, dtype=bool), 0.0, cost)
    return idle, desired, cost, mask


def flow_cost(flow, travel_time):
    """Rebalancing cost ``sum_{i != j} t_ij y_ij``.

    Args:
      flow:        (..., N, N) rebalancing flow.
      travel_time: (..., N, N) travel times (diagonal ignored).
    """
    flow = jnp.asarray(flow)
    n = flow.shape[-1]
    off = ~jnp.eye(n, dtype=bool)
    return jnp.sum(jnp.where(off, flow * jnp.asarray(travel_time), 0), axis=(-2, -1))


# ---------------------------------------------------------------------------------------
# Integer rounding and repair
# ---------------------------------------------------------------------------------------


def _exclusive_cumsum(a, axis):
    return jnp.cumsum(a, axis=axis) - a


def _northwest_corner(supply, demand):
    """Integral transport plan meeting all of ``demand`` (N,) from ``supply`` (N,).

    Requires ``sum(supply) >= sum(demand)``; returns (N, N) ``plan[j, k]``, row sums
    ``<= supply``, column sums ``== demand``.  Closed form, no loop.
    """
    hi_s, hi_d = jnp.cumsum(supply), jnp.cumsum(demand)
    lo_s, lo_d = hi_s - supply, hi_d - demand
    top = jnp.minimum(hi_s[:, None], hi_d[None, :])
    bottom = jnp.maximum(lo_s[:, None], lo_d[None, :])
    return jnp.maximum(top - bottom, 0)


def repair(flow, idle, desired, travel_time, mask=None, key=None, rounds=2):
    """Integer rounding + repair: always returns a feasible integer rebalancing flow.

    Steps: floor and clamp to ``>= 0``, zero the diagonal and masked rows/columns; scale
    down rows that send more than ``idle``; cancel inflows a region does not need (beyond
    its own staying surplus); then send spare staying vehicles to regions short of
    ``desired``: ``rounds`` greedy nearest-source rounds (random tie-break with ``key``),
    and a final north-west-corner pass that meets every remaining shortfall.

    Args:
      flow:        (N, N) fractional or integer flow proposal.
      idle:        (N,) idle vehicles.
      desired:     (N,) desired vehicles.
      travel_time: (N, N) travel times.
      mask:        (N,) bool or None.
      key:         optional PRNG key for the tie-break.
      rounds:      greedy rounds before the final pass.
    Returns:
      (N, N) int32 flow, zero diagonal, feasible for the sanitized inputs.
    """
    idle, desired, cost, mask = sanitize(idle, desired, travel_time, mask)
    n = idle.shape[0]
    eye = jnp.eye(n, dtype=bool)
    arcs = mask[:, None] & mask[None, :] & ~eye
    flow = jnp.asarray(flow, jnp.float32)
    flow = jnp.where(jnp.isfinite(flow) & arcs, jnp.maximum(jnp.floor(flow), 0), 0)
    flow = jnp.minimum(flow, idle[:, None].astype(jnp.float32)).astype(jnp.int32)
    # Rows that send more than they have: scale down (floor keeps it feasible).
    out = flow.sum(1)
    scaled = flow * idle[:, None] // jnp.maximum(out, 1)[:, None]
    flow = jnp.where((out > idle)[:, None], scaled, flow)
    stay = idle - flow.sum(1)
    # Cancel inflows beyond need: afterwards every over-full region's excess <= stayers.
    recv = stay + flow.sum(0)
    cancel = jnp.maximum(recv - desired - stay, 0)
    cut = jnp.clip(cancel[None, :] - _exclusive_cumsum(flow, 0), 0, flow)
    flow = flow - cut
    stay = idle - flow.sum(1)
    recv = stay + flow.sum(0)
    spare = jnp.clip(recv - desired, 0, stay)
    short = jnp.maximum(desired - recv, 0)
    if key is not None:
        cost = cost + 1e-3 * jax.random.uniform(key, cost.shape)
    for _ in range(rounds):
        pick = jnp.argmin(jnp.where((spare > 0)[:, None], cost, _INF), axis=0)  # (N,) per k
        claim = jnp.where(pick[None, :] == jnp.arange(n)[:, None], short[None, :], 0)
        give = jnp.clip(spare[:, None] - _exclusive_cumsum(claim, 1), 0, claim)
        give = jnp.where(eye, 0, give)
        flow = flow + give
        spare = spare - give.sum(1)
        short = short - give.sum(0)
    flow = flow + jnp.where(eye, 0, _northwest_corner(spare, short))
    return flow.astype(jnp.int32)


# ---------------------------------------------------------------------------------------
# Default backend: successive shortest paths (exact, integral)
# ---------------------------------------------------------------------------------------


def _bellman_ford(cost, back, spare, rounds):
    """Shortest residual paths from regions with spare vehicles, ``rounds`` rounds.

    cost: (N, N) forward arc cost row i -> column j; back: (N, N) cost of the backward arc
    column j -> row i (``-cost`` where ``x_ij > 0``, else inf); spare: (N,) remaining
    supply.  Returns column distances/predecessor rows and row predecessor columns (-1 =
    path start).
    """
    n = spare.shape[0]
    d_row = jnp.where(spare > 0, 0.0, _INF)
    p_row = jnp.full(n, -1)
    d_col = jnp.full(n, _INF)
    p_col = jnp.full(n, -1)
    cost_t = cost.T
    for k in range(rounds):
        cand = d_row[None, :] + cost_t  # (col j, row i)
        best, arg = cand.min(1), cand.argmin(1)
        better = best < d_col
        d_col, p_col = jnp.where(better, best, d_col), jnp.where(better, arg, p_col)
        if k == rounds - 1:
            break
        cand = d_col[None, :] + back  # (row i, col j)
        best, arg = cand.min(1), cand.argmin(1)
        better = best < d_row
        d_row, p_row = jnp.where(better, best, d_row), jnp.where(better, arg, p_row)
    return d_col, p_col, p_row


def _augment(x, spare, deficit, cost, rounds):
    """One successive-shortest-path augmentation on the transportation plan ``x`` (N, N).

    The nearest deficit column (Bellman-Ford distance) receives ``min(deficit,
    bottleneck)`` along its shortest residual path, traced back through the predecessors.
    """
    n = spare.shape[0]
    back = jnp.where(x > 0, -cost, _INF)
    d_col, p_col, p_row = _bellman_ford(cost, back, spare, rounds)
    reach = jnp.where(deficit > 0, d_col, _INF)
    sink = jnp.argmin(reach)
    ok = reach[sink] < _INF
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
    cost = jnp.where(arcs, cost, _INF)
    stay = jnp.minimum(idle, desired)
    x = jnp.where(eye, stay[:, None], 0).astype(jnp.int32)

    def body(_, carry):
        return _augment(*carry, cost, rounds)

    x, _, _ = jax.lax.fori_loop(0, iterations, body, (x, idle - stay, desired - stay))
    return jnp.where(eye, 0, x)


# ---------------------------------------------------------------------------------------
# First-order relaxations
# ---------------------------------------------------------------------------------------


def _perturbed_cost(cost, key, noise):
    if key is None:
        key = jax.random.PRNGKey(0)
    scale = noise * jnp.maximum(jnp.max(jnp.where(jnp.isfinite(cost), cost, 0)), 1.0)
    return cost + scale * jax.random.uniform(key, cost.shape)


def admm_relaxation(idle, desired, travel_time, mask=None, iterations=1000, rho=0.1,
                    key=None, noise=1e-3, warm_start=None):
    """OSQP-style matrix-free ADMM on the transportation LP relaxation.

    Variables ``x`` (N, N) (diagonal = staying vehicles); constraints ``A x = (row sums,
    column sums, x)`` with bounds ``row sums == idle``, ``column sums >= desired``,
    ``0 <= x`` (``x = 0`` on masked arcs).  The ADMM linear system
    ``(sigma + rho) x + rho (R'R + C'C) x = b`` is solved in closed form (its eigenspaces
    are the grand mean, row and column means, and the rest).  The problem is scaled to
    unit mean idle and unit maximum cost.

    Args:
      idle, desired: (N,); travel_time: (N, N); mask: (N,) bool or None.
      iterations: fixed ADMM iterations; rho: penalty; key/noise: cost tie-break.
      warm_start: the state returned by a previous call (same shapes) or None.
    Returns:
      (x (N, N) float32 fractional plan in vehicles incl. diagonal, state pytree).
    """
    idle, desired, cost, mask = sanitize(idle, desired, travel_time, mask)
    n = idle.shape[0]
    arcs = mask[:, None] & mask[None, :]
    scale = jnp.maximum(jnp.sum(idle) / jnp.maximum(jnp.sum(mask), 1), 1.0).astype(jnp.float32)
    supply, demand = idle / scale, desired / scale
    cost = _perturbed_cost(jnp.where(arcs, cost, 0.0), key, noise)
    q = cost / jnp.maximum(jnp.max(cost), 1e-6)
    upper = jnp.where(arcs, _INF, 0.0)
    sigma, alpha = 1e-6, 1.6
    rho_r, rho_c, rho_x = 10.0 * rho, rho, rho  # rows are equalities (OSQP: larger rho)
    a, br, bc = sigma + rho_x, rho_r, rho_c

    def solve(b):  # (a I + br R'R + bc C'C)^-1 b, closed form
        mean = b.mean()
        dr, dc = b.mean(1) - mean, b.mean(0) - mean
        rest = b - mean - dr[:, None] - dc[None, :]
        return (rest / a + dr[:, None] / (a + br * n) + dc[None, :] / (a + bc * n)
                + mean / (a + (br + bc) * n))

    if warm_start is None:
        zero_n, zero_nn = jnp.zeros(n), jnp.zeros((n, n))
        warm_start = (zero_nn, supply, demand, zero_nn, zero_n, zero_n, zero_nn)

    def body(_, state):
        x, zr, zc, zx, yr, yc, yx = state
        b = (sigma * x - q + (rho_r * zr - yr)[:, None] + (rho_c * zc - yc)[None, :]
             + rho_x * zx - yx)
        xt = solve(b)
        tr, tc, tx = xt.sum(1), xt.sum(0), xt
        x = alpha * xt + (1 - alpha) * x
        hr = alpha * tr + (1 - alpha) * zr
        hc = alpha * tc + (1 - alpha) * zc
        hx = alpha * tx + (1 - alpha) * zx
        zr_new = supply
        zc_new = jnp.maximum(hc + yc / rho_c, demand)
        zx_new = jnp.clip(hx + yx / rho_x, 0.0, upper)
        yr = yr + rho_r * (hr - zr_new)
        yc = yc + rho_c * (hc - zc_new)
        yx = yx + rho_x * (hx - zx_new)
        return x, zr_new, zc_new, zx_new, yr, yc, yx

    state = jax.lax.fori_loop(0, iterations, body, warm_start)
    return state[3] * scale, state


def _boxosqp_relaxation(idle, desired, cost, mask, iterations, tol, key, noise):
    """``jaxopt.BoxOSQP`` on the same transportation relaxation; (N, N) fractional plan."""
    from jaxopt import BoxOSQP

    n = idle.shape[0]
    arcs = mask[:, None] & mask[None, :]
    scale = jnp.maximum(jnp.sum(idle) / jnp.maximum(jnp.sum(mask), 1), 1.0).astype(jnp.float32)
    cost = _perturbed_cost(jnp.where(arcs, cost, 0.0), key, noise)
    q = (cost / jnp.maximum(jnp.max(cost), 1e-6)).ravel()

    def matvec_a(_, v):
        x = v.reshape(n, n)
        return jnp.concatenate([x.sum(1), x.sum(0), v])

    lower = jnp.concatenate([idle / scale, desired / scale, jnp.zeros(n * n)])
    upper = jnp.concatenate([idle / scale, jnp.full(n, _INF), jnp.where(arcs, _INF, 0.0).ravel()])
    solver = BoxOSQP(matvec_Q=lambda _, v: jnp.zeros_like(v), matvec_A=matvec_a,
                     maxiter=iterations, tol=tol, check_primal_dual_infeasability=False,
                     implicit_diff=False)
    sol = solver.run(params_obj=(None, q), params_eq=None, params_ineq=(lower, upper)).params
    return sol.primal[0].reshape(n, n) * scale


# ---------------------------------------------------------------------------------------
# Exact host backend
# ---------------------------------------------------------------------------------------


def _highs_host(idle, desired, cost, mask):
    """Host callback: exact optimum on the real (unmasked) regions; (N, N) int32."""
    idle, desired = np.asarray(idle, np.float64), np.asarray(desired, np.float64)
    cost, mask = np.asarray(cost, np.float64), np.asarray(mask, bool)
    n = idle.shape[0]
    flow = np.zeros((n, n), np.int32)
    real = np.flatnonzero(mask)
    if real.size >= 2 and np.any(desired > idle):
        sub, _ = rebalancing_lp(idle[real], desired[real], cost[np.ix_(real, real)])
        flow[np.ix_(real, real)] = np.round(sub).astype(np.int32)
    return flow


def _highs_flow(idle, desired, cost, mask):
    n = idle.shape[0]
    shape = jax.ShapeDtypeStruct((n, n), jnp.int32)
    return jax.pure_callback(_highs_host, shape, idle, desired, cost, mask,
                             vmap_method="sequential")


# ---------------------------------------------------------------------------------------
# Public entry point
# ---------------------------------------------------------------------------------------


def rebalance(idle, desired, travel_time, mask=None, key=None, solver=RebalancingSolver()):
    """Integer rebalancing flow for one instance (``jax.vmap`` it for batches).

    Args:
      idle:        (N,) idle vehicles per region after matching.
      desired:     (N,) desired idle vehicles (``floor(action * sum(idle))``).
      travel_time: (N, N) rebalancing times, ``>= 1`` off the diagonal.
      mask:        (N,) bool, False = padded region (no flow to or from it); None = all.
      key:         PRNG key for the tie-break of the first-order backends (ssp/highs
                   ignore it; ssp is deterministic).
      solver:      a :class:`RebalancingSolver` (static).
    Returns:
      (N, N) int32 flow ``y_ij``, zero diagonal, feasible: ``y >= 0``, row sums ``<= idle``,
      ``idle - out + in >= desired`` for the sanitized inputs (see module docstring).
    """
    idle, desired, cost, mask = sanitize(idle, desired, travel_time, mask)
    n = idle.shape[0]
    if solver.backend == "ssp":
        budget = n + n // 2 if solver.iterations is None else solver.iterations
        rounds = solver.rounds
        if rounds is None:
            rounds = 5 if n <= 32 else int(np.ceil(np.log2(n))) + 4
        proposal = _ssp_flow(idle, desired, cost, mask, budget, max(rounds, 1))
        return repair(proposal, idle, desired, cost, mask, None, solver.repair_rounds)
    if solver.backend == "highs":
        proposal = _highs_flow(idle, desired, cost, mask)
        return repair(proposal, idle, desired, cost, mask, None, 0)
    if key is not None:
        key, rkey = jax.random.split(key)
    else:
        rkey = None
    if solver.backend == "admm":
        budget = 1000 if solver.iterations is None else solver.iterations
        plan, _ = admm_relaxation(idle, desired, cost, mask, budget, solver.rho, key,
                                  solver.noise)
    else:  # boxosqp
        budget = 4000 if solver.iterations is None else solver.iterations
        plan = _boxosqp_relaxation(idle, desired, cost, mask, budget, solver.tol, key,
                                   solver.noise)
    proposal = jnp.floor(plan + 1e-2)
    return repair(proposal, idle, desired, cost, mask, rkey, solver.repair_rounds)
