"""From a policy's action (a distribution over regions) to desired idle-vehicle counts."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def sanitize_action(action: jax.Array, mask: jax.Array) -> jax.Array:
    """A valid distribution over the real regions, whatever the policy produced.

    The one documented rule for invalid actions: non-finite entries (NaN, +-inf) and negative
    entries count as 0, padded regions get 0, and the rest is renormalised to sum to 1; an
    action with no positive mass left becomes the uniform distribution over real regions.
    Entries are taken as float32: past 3.4e38 they are infinite (so 0), and below ~1.2e-38 (subnormal)
    they may count as 0 where the CPU flushes subnormals.

    Args:
      action: (N,) any float array.
      mask:   (N,) bool, True for real regions.
    Returns:
      (N,) float32, non-negative, sums to 1 over ``mask``.
    """
    a = jnp.asarray(action, jnp.float32)
    a = jnp.where(jnp.isfinite(a) & (a > 0) & mask, a, 0.0)
    # XLA divides by the sum as a product with its reciprocal, which is subnormal (flushed to 0) past ~1e38, or
    # the sum overflows: so huge shares are scaled down first, exactly (a power of two), and only they, so that
    # every other action is renormalised bit for bit as before
    a = jnp.where(a.sum() > 2.0**64, a * 2.0**-64, a)
    total = a.sum()
    uniform = mask / jnp.maximum(mask.sum(), 1)
    return jnp.where(total > 0, a / jnp.where(total > 0, total, 1.0), uniform)


def is_valid_action(action: jax.Array, mask: jax.Array, atol: float = 1e-4) -> jax.Array:
    """True when ``action`` already is a distribution over the real regions (no sanitising)."""
    a = jnp.asarray(action, jnp.float32)
    ok = jnp.all(jnp.isfinite(a)) & jnp.all(a >= 0) & jnp.all(jnp.where(mask, True, a == 0))
    return ok & (jnp.abs(a.sum() - 1.0) <= atol)


def desired_counts(action: jax.Array, idle: jax.Array, mask: jax.Array) -> jax.Array:
    """``floor(a_i * sum_k idle_k)`` (paper; so ``sum(desired) <= sum(idle)``), int32 (N,)."""
    a = sanitize_action(action, mask)
    total = idle.sum()
    share = a * total.astype(jnp.float32)
    # Four float32 ulps up before the floor: the renormalised action carries rounding, and an
    # exact share must floor to itself.  Without it equal distribution over 14 regions with 1,400
    # vehicles desires 99 per region when the action is computed at run time (1/14 renormalised
    # sums to just above 1), 100 when XLA folds it as a constant, and the reference's float64: 100.
    bump, tolerance = 4 * jnp.finfo(jnp.float32).eps, 0.5 / jnp.maximum(mask.sum(), 1)
    # Past ~2**20 / N vehicles per region four ulps exceed 1/N, how far below an integer ED's exact share
    # can sit (16,000,003 vehicles over 4 regions desired 3,999,997-4,000,002, not 4,000,000).  There a share
    # is taken as whole only within 0.5/N of it: ED's floors then stay within one vehicle of float64's up to
    # 2**24.  Below, the four ulps as before, bit for bit.
    whole = jnp.floor(share)
    near_whole = whole + (1 - (share - whole) <= tolerance)
    desired = jnp.where(bump * share <= tolerance, jnp.floor(share * (1 + bump)), near_whole).astype(jnp.int32)
    # float rounding can push the sum one over: take the excess from the largest entries
    excess = jnp.maximum(desired.sum() - total, 0)
    return desired - (jnp.arange(idle.shape[0]) == jnp.argmax(desired)) * excess
