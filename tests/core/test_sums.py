"""The fast running sum of counts equals ``jnp.cumsum`` exactly, on every axis and size."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amodjax.core.sums import count_cumsum


@pytest.mark.parametrize("shape,axis", [((7,), 0), ((16, 16), 1), ((16, 16), 0), ((3, 17, 40), 1),
                                        ((2, 400, 33), -1), ((1,), 0), ((5, 0), 1)])
def test_count_cumsum_is_cumsum(shape, axis):
    rng = np.random.default_rng(len(shape) + sum(shape))
    counts = rng.integers(-50, 5000, shape).astype(np.int32)
    got = jax.jit(lambda c: count_cumsum(c, axis))(jnp.asarray(counts))
    assert got.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(got), np.cumsum(counts, axis))


def test_count_cumsum_is_exact_up_to_2_pow_24_and_batch_independent():
    counts = np.full((4, 400), (2**24 - 1) // 400, np.int32)
    np.testing.assert_array_equal(np.asarray(count_cumsum(jnp.asarray(counts))), np.cumsum(counts, -1))
    batched = jax.vmap(count_cumsum)(jnp.asarray(counts))
    np.testing.assert_array_equal(np.asarray(batched), np.cumsum(counts, -1))
