"""What every rebalancing backend shares: input sanitising, the objective, and integer repair.

Input handling (all backends, :func:`sanitize`): inputs are floored and negative values
clamp to 0; masked (padded) regions get ``idle = desired = 0`` and no flow; travel times
clamp to ``>= 0``; if ``sum(desired) > sum(idle)`` the desired counts are scaled down
proportionally, ``floor(desired * sum(idle) / sum(desired))`` (then trimmed in index order
if float rounding ever leaves the sum too large), so a feasible flow always exists.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from amodjax.core.sums import count_cumsum

INF = float("inf")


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


def min_and_first_argmin(a, axis):
    """``(a.min(axis), a.argmin(axis))`` (the first minimiser), as fast as XLA CPU allows.

    Along 64 or more entries two plain reductions are ~2.5x faster than XLA CPU's argmin (a
    variadic reduce); along fewer, in vmapped batches, its argmin is faster (measured).
    """
    best = a.min(axis)
    if a.shape[axis] < 64:
        return best, a.argmin(axis).astype(jnp.int32)
    index = jnp.arange(a.shape[axis], dtype=jnp.int32)
    index = index[:, None] if axis == 0 else index[None, :]
    first = jnp.where(a == jnp.expand_dims(best, axis), index, a.shape[axis]).min(axis)
    return best, jnp.minimum(first, a.shape[axis] - 1)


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
    return count_cumsum(a, axis) - a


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
        pick = jnp.argmin(jnp.where((spare > 0)[:, None], cost, INF), axis=0)  # (N,) per k
        claim = jnp.where(pick[None, :] == jnp.arange(n)[:, None], short[None, :], 0)
        give = jnp.clip(spare[:, None] - _exclusive_cumsum(claim, 1), 0, claim)
        give = jnp.where(eye, 0, give)
        flow = flow + give
        spare = spare - give.sum(1)
        short = short - give.sum(0)
    flow = flow + jnp.where(eye, 0, _northwest_corner(spare, short))
    return flow.astype(jnp.int32)


def perturbed_cost(cost, key, noise):
    if key is None:
        key = jax.random.PRNGKey(0)
    scale = noise * jnp.maximum(jnp.max(jnp.where(jnp.isfinite(cost), cost, 0)), 1.0)
    return cost + scale * jax.random.uniform(key, cost.shape)
