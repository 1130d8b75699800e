"""Sums that are fast and reproducible on XLA's CPU backend.

Float sums whose result does not depend on how many episodes are batched together
(:func:`ordered_sum`), and a fast exact running sum of counts (:func:`count_cumsum`).

XLA's CPU reductions vectorise differently for different batch shapes, so ``x.sum()`` of the
same episode's numbers can differ in the last bit between ``vmap`` over 1 and over 32
episodes; an iterative solver amplifies that into different integer decisions.  A pairwise
sum written as elementwise adds of slices has one accumulation order, fixed by the summed
axis's length alone, so every episode gets bitwise the same result at any batch size.
Integer sums are exact in any order and need none of this.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp


def _pairwise(x: jax.Array, axis: int) -> jax.Array:
    """Sum over ``axis`` (non-negative) by halving: ``x[:h] + x[h:2h]``, an odd last entry carried."""
    while x.shape[axis] > 1:
        n = x.shape[axis]
        half = n // 2
        head = jax.lax.slice_in_dim(x, 0, half, axis=axis)
        tail = jax.lax.slice_in_dim(x, half, 2 * half, axis=axis)
        rest = jax.lax.slice_in_dim(x, 2 * half, n, axis=axis)
        x = jnp.concatenate([head + tail, rest], axis=axis)
    return jnp.squeeze(x, axis) if x.shape[axis] == 1 else jnp.sum(x, axis)  # empty axis: 0


def ordered_sum(x: jax.Array, axis: int | Sequence[int] | None = None) -> jax.Array:
    """``x.sum(axis)`` with a batch-independent accumulation order (see the module docstring)."""
    x = jnp.asarray(x)
    axes = range(x.ndim) if axis is None else [axis] if isinstance(axis, int) else axis
    for a in sorted((a % x.ndim for a in axes), reverse=True):  # the last axis first keeps the others' indices
        x = _pairwise(x, a)
    return x


def ordered_mean(x: jax.Array, axis: int | Sequence[int] | None = None) -> jax.Array:
    """``x.mean(axis)`` with the order of :func:`ordered_sum`."""
    x = jnp.asarray(x)
    axes = range(x.ndim) if axis is None else [axis] if isinstance(axis, int) else axis
    count = 1
    for a in axes:
        count *= x.shape[a]
    return ordered_sum(x, axis) / count


_BLOCK = 16  # entries per block of count_cumsum's two-level scan


def count_cumsum(counts: jax.Array, axis: int = -1) -> jax.Array:
    """``jnp.cumsum(counts, axis)`` for integer counts (vehicles, requests), as two small matmuls.

    XLA's CPU backend lowers ``cumsum`` to a reduce-window that costs O(N) per entry; here a
    running sum inside blocks of 16 entries and one across the blocks' totals, each a float32
    matmul with a triangular 0/1 matrix.  Exact while every partial sum stays below 2**24 (16.7
    million) in magnitude, far above any fleet or demand count here; returns ``counts``' dtype.
    """
    counts = jnp.asarray(counts)
    x = jnp.moveaxis(counts, axis, -1).astype(jnp.float32)
    n = x.shape[-1]
    if n <= _BLOCK:
        out = x @ jnp.triu(jnp.ones((n, n), jnp.float32))
    else:
        blocks = -(-n // _BLOCK)
        padded = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, blocks * _BLOCK - n)])
        inner = padded.reshape(*x.shape[:-1], blocks, _BLOCK) @ jnp.triu(jnp.ones((_BLOCK, _BLOCK), jnp.float32))
        before = inner[..., -1] @ jnp.triu(jnp.ones((blocks, blocks), jnp.float32), 1)  # earlier blocks' totals
        out = (inner + before[..., None]).reshape(*x.shape[:-1], blocks * _BLOCK)[..., :n]
    return jnp.moveaxis(out.astype(counts.dtype), -1, axis)
