"""A Dirichlet policy over the real regions of a (possibly padded) scenario.

``MaskedDirichlet(concentration (N,), mask (N,))`` is the Dirichlet distribution of the
sub-composition on the regions where ``mask`` is True; padded regions (mask False) get
exactly zero mass, and their concentrations (whatever their values, even NaN) enter
neither the log-probability, the entropy nor any gradient.

Note that sampling a full-N Dirichlet and dropping the padded entries gives the right
sample distribution, but the full-N ``log_prob`` is not the log-density of the
sub-composition, hence this class.

float32 zeros (the one documented treatment).  With small concentrations the Gamma
variates underflow: a plain ``gamma / sum(gamma)`` sampler returns exact zeros (1.6 % of
the samples at concentration 0.1, all of them at <= 0.03, and 0/0 = NaN when every
variate underflows), and ``log_prob`` of such a sample is -inf or NaN.  Here

1. concentrations are floored at ``CONCENTRATION_FLOOR = 1e-20`` (the actors'
   ``softplus + 1e-20`` output floor, so a no-op for them; ``jax.random.loggamma``
   still works there, it breaks down near 1e-38),
2. samples are drawn in log-space, ``log x = loggamma - logsumexp(loggamma)`` over the
   real regions, so the composition is always well defined and sums to one (entries of
   ``x`` may still be exactly 0.0 after ``exp``), and
3. ``log_prob`` clips the real entries of the action to ``>= finfo(float32).tiny``
   (~1.2e-38, log = -87.3) before taking logs.

So ``log_prob`` of any own sample is finite; for an action with exact zeros it is the
density at the nearest representable interior point, a value that is consistent between
sampling time and the later A2C update (both use ``log_prob(action)``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.special import digamma, gammaln

CONCENTRATION_FLOOR = 1e-20


@jax.tree_util.register_pytree_node_class
class MaskedDirichlet:
    """Dirichlet over the regions where ``mask`` is True; zero mass on padded regions.

    Works on (..., N) arrays (the region axis last) and under jit / vmap / grad; it is a
    pytree, so it can be returned from or passed into jitted functions.
    """

    def __init__(self, concentration: jax.Array, mask: jax.Array):
        """concentration: (..., N) float > 0 on real regions; mask: (..., N) bool real regions."""
        self.concentration = concentration  # (..., N)
        self.mask = mask  # (..., N) bool

    # -- pytree --------------------------------------------------------------------------
    def tree_flatten(self):
        return (self.concentration, self.mask), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        del aux
        return cls(*children)

    # -- helpers -------------------------------------------------------------------------
    @property
    def _mask(self) -> jax.Array:
        """(..., N) bool, broadcast to the concentration's shape."""
        return jnp.broadcast_to(jnp.asarray(self.mask, bool), jnp.shape(self.concentration))

    @property
    def _alpha(self) -> jax.Array:
        """(..., N) concentrations floored at ``CONCENTRATION_FLOOR``, 1 on padded regions.

        The ``where`` cuts padded entries (and their gradients) out entirely.
        """
        alpha = jnp.asarray(self.concentration)
        alpha = jnp.where(self._mask, alpha, 1.0)
        return jnp.maximum(alpha, jnp.asarray(CONCENTRATION_FLOOR, alpha.dtype))

    def _log_normalizer(self, alpha: jax.Array) -> jax.Array:
        """(...,) log B(alpha) over the real regions."""
        mask = self._mask
        alpha0 = jnp.sum(jnp.where(mask, alpha, 0.0), axis=-1)
        return jnp.sum(jnp.where(mask, gammaln(alpha), 0.0), axis=-1) - gammaln(alpha0)

    # -- distribution API ----------------------------------------------------------------
    def sample(self, *, seed: jax.Array, sample_shape: tuple[int, ...] = ()) -> jax.Array:
        """Draw (*sample_shape, ..., N) compositions: on the simplex, exactly 0 on padded regions."""
        alpha = self._alpha
        shape = tuple(sample_shape) + alpha.shape
        log_gamma = jax.random.loggamma(seed, jnp.broadcast_to(alpha, shape), shape=shape, dtype=alpha.dtype)
        mask = jnp.broadcast_to(self._mask, shape)
        log_gamma = jnp.where(mask, log_gamma, -jnp.inf)
        log_x = log_gamma - jax.scipy.special.logsumexp(log_gamma, axis=-1, keepdims=True)
        x = jnp.where(mask, jnp.exp(log_x), 0.0)
        return x / jnp.sum(x, axis=-1, keepdims=True)  # the largest entry is ~1: no 0/0

    def log_prob(self, value: jax.Array) -> jax.Array:
        """(...,) log-density of the sub-composition ``value`` (..., N) on the real regions.

        Real entries are clipped to ``>= finfo.tiny`` (see the module docstring); padded
        entries of ``value`` are ignored.
        """
        alpha = self._alpha
        mask = self._mask
        value = jnp.asarray(value, alpha.dtype)
        tiny = jnp.finfo(alpha.dtype).tiny
        safe = jnp.where(mask, jnp.clip(value, tiny, 1.0), 1.0)
        log_kernel = jnp.sum(jnp.where(mask, (alpha - 1.0) * jnp.log(safe), 0.0), axis=-1)
        return log_kernel - self._log_normalizer(alpha)

    def sample_and_log_prob(self, *, seed: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(sample (..., N), log_prob(sample) (...,))."""
        x = self.sample(seed=seed)
        return x, self.log_prob(x)

    def mean(self) -> jax.Array:
        """(..., N) alpha_i / sum_real alpha; 0 on padded regions."""
        alpha = self._alpha
        mask = self._mask
        real = jnp.where(mask, alpha, 0.0)
        return real / jnp.sum(real, axis=-1, keepdims=True)

    def entropy(self) -> jax.Array:
        """(...,) differential entropy of the K-real-region Dirichlet."""
        alpha = self._alpha
        mask = self._mask
        k = jnp.sum(mask, axis=-1).astype(alpha.dtype)
        alpha0 = jnp.sum(jnp.where(mask, alpha, 0.0), axis=-1)
        cross = jnp.sum(jnp.where(mask, (alpha - 1.0) * digamma(alpha), 0.0), axis=-1)
        return self._log_normalizer(alpha) + (alpha0 - k) * digamma(alpha0) - cross
