"""``admm``: an OSQP-style matrix-free ADMM on the LP relaxation, then floor, tie-break and repair.

The structured linear system of each iteration is solved in closed form; the iteration
budget is fixed (vmappable) and :func:`admm_relaxation` can be warm-started.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from amodjax.core.sums import ordered_mean, ordered_sum
from amodjax.solvers.common import INF, perturbed_cost, repair, sanitize
from amodjax.solvers.registry import RebalancingSolver, register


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
    scale = jnp.maximum(jnp.sum(idle) / jnp.maximum(jnp.sum(mask), 1), 1.0)  # integer sums: exact.astype(jnp.float32)
    supply, demand = idle / scale, desired / scale
    cost = perturbed_cost(jnp.where(arcs, cost, 0.0), key, noise)
    q = cost / jnp.maximum(jnp.max(cost), 1e-6)
    upper = jnp.where(arcs, INF, 0.0)
    sigma, alpha = 1e-6, 1.6
    rho_r, rho_c, rho_x = 10.0 * rho, rho, rho  # rows are equalities (OSQP: larger rho)
    a, br, bc = sigma + rho_x, rho_r, rho_c

    def solve(b):  # (a I + br R'R + bc C'C)^-1 b, closed form
        # Ordered sums: the iterates, hence the rounded flow, must not depend on the batch size.
        mean = ordered_mean(b)
        dr, dc = ordered_mean(b, 1) - mean, ordered_mean(b, 0) - mean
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
        tr, tc, tx = ordered_sum(xt, 1), ordered_sum(xt, 0), xt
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


def split_tie_break_key(key):
    """(relaxation key, repair key) from the step's key (None stays None: deterministic noise)."""
    return (None, None) if key is None else tuple(jax.random.split(key))


@register("admm")
def solve(idle, desired, cost, mask, key, solver: RebalancingSolver):
    """Integer flow (N, N): ADMM relaxation, ``floor``, then :func:`repair` (always feasible)."""
    key, repair_key = split_tie_break_key(key)
    budget = 1000 if solver.iterations is None else solver.iterations
    plan, _ = admm_relaxation(idle, desired, cost, mask, budget, solver.rho, key, solver.noise)
    return repair(jnp.floor(plan + 1e-2), idle, desired, cost, mask, repair_key, solver.repair_rounds)
