"""A per-instance proof that a rebalancing flow is optimal: LP duality, checked exactly.

The transportation LP (``exact.rebalancing_lp`` in transportation form; ``x_ii`` = vehicles
that stay): ``min sum c_ij x_ij`` s.t. ``sum_j x_ij = idle_i`` (dual ``u_i`` free),
``sum_i x_ij >= desired_j`` (dual ``v_j >= 0``), ``x >= 0``.  A flow with duals ``(u, v)`` is
optimal iff it is feasible, ``u_i + v_j <= c_ij`` on every real arc (dual feasibility), and
complementary slackness holds: ``u_i + v_j = c_ij`` where ``x_ij > 0``, and a column with
``v_j > 0`` receives exactly ``desired_j``.  :func:`certify` checks all of it for one instance
(vmap it for batches); the ``pd`` backend returns such duals.
"""

from __future__ import annotations

import jax.numpy as jnp

from amodjax.solvers.common import sanitize


def certify(flow, idle, desired, travel_time, mask, u, v, tol: float = 1e-4) -> dict:
    """Check that ``flow`` (N, N) (off-diagonal, as backends return it) is optimal, with duals ``u, v`` (N,).

    Inputs are sanitised as the solvers sanitise them.  Returns () arrays: ``optimal`` (bool)
    and the largest ``primal``, ``dual`` and ``slackness`` violations (in vehicles and cost
    units; ``tol`` is relative to the largest travel time).
    """
    idle, desired, cost, mask = sanitize(idle, desired, travel_time, mask)
    n = idle.shape[0]
    eye = jnp.eye(n, dtype=bool)
    arcs = mask[:, None] & mask[None, :]
    flow = jnp.asarray(flow)
    x = jnp.where(eye, (idle - jnp.where(eye, 0, flow).sum(1))[:, None], flow)  # staying vehicles on the diagonal
    received = x.sum(0)
    primal = jnp.max(jnp.stack([
        jnp.max(jnp.where(arcs | eye, -x, jnp.abs(x))),  # x >= 0 on real arcs, 0 elsewhere
        jnp.max(jnp.abs(flow - jnp.round(flow))),  # integral
        jnp.max(jnp.where(mask, desired - received, 0)),  # every desired count met
    ]).astype(jnp.float32))
    cost = jnp.where(eye, 0.0, cost)
    scale = tol * jnp.maximum(1.0, jnp.max(jnp.where(arcs, cost, 0.0)))
    slack = jnp.where(arcs, cost - u[:, None] - v[None, :], 0.0)  # reduced costs, >= 0
    dual = jnp.maximum(jnp.max(-slack), jnp.max(jnp.where(mask, -v, 0.0)))
    slackness = jnp.maximum(
        jnp.max(jnp.where(arcs & (x > 0), jnp.abs(slack), 0.0)),
        jnp.max(jnp.where(mask & (v > scale) & (received > desired), v, 0.0)),
    )
    return {"optimal": (primal <= 0) & (dual <= scale) & (slackness <= scale),
            "primal": primal, "dual": dual, "slackness": slackness}
