"""``highs``: the exact LP optimum from HiGHS on the host (``jax.pure_callback``), one instance at a time."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from amodjax.solvers.common import repair
from amodjax.solvers.exact import rebalancing_lp
from amodjax.solvers.registry import RebalancingSolver, register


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


@register("highs")
def solve(idle, desired, cost, mask, key, solver: RebalancingSolver):
    """Exact integral flow (N, N) (the dual-simplex vertex is integral: total unimodularity)."""
    return repair(_highs_flow(idle, desired, cost, mask), idle, desired, cost, mask, None, 0)
