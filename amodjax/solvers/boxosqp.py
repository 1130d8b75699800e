"""``boxosqp``: ``jaxopt.BoxOSQP`` on the LP relaxation of the transportation problem, then repair.

Batched, the relaxation runs one instance at a time (``jax.custom_batching.sequential_vmap``):
BoxOSQP's conjugate-gradient and residual reductions would otherwise vectorise differently
at different batch sizes and round to different flows, and an episode's result must not
depend on how many episodes run beside it.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
from jax.custom_batching import sequential_vmap

from amodjax.solvers.admm import split_tie_break_key
from amodjax.solvers.common import INF, perturbed_cost, repair
from amodjax.solvers.registry import RebalancingSolver, register


def _boxosqp_relaxation(idle, desired, cost, mask, key, *, iterations, tol, noise):
    """``jaxopt.BoxOSQP`` on the same transportation relaxation; (N, N) fractional plan."""
    from jaxopt import BoxOSQP

    n = idle.shape[0]
    arcs = mask[:, None] & mask[None, :]
    scale = jnp.maximum(jnp.sum(idle) / jnp.maximum(jnp.sum(mask), 1), 1.0).astype(jnp.float32)
    cost = perturbed_cost(jnp.where(arcs, cost, 0.0), key, noise)
    q = (cost / jnp.maximum(jnp.max(cost), 1e-6)).ravel()

    def matvec_a(_, v):
        x = v.reshape(n, n)
        return jnp.concatenate([x.sum(1), x.sum(0), v])

    lower = jnp.concatenate([idle / scale, desired / scale, jnp.zeros(n * n)])
    upper = jnp.concatenate([idle / scale, jnp.full(n, INF), jnp.where(arcs, INF, 0.0).ravel()])
    solver = BoxOSQP(matvec_Q=lambda _, v: jnp.zeros_like(v), matvec_A=matvec_a,
                     maxiter=iterations, tol=tol, check_primal_dual_infeasability=False,
                     implicit_diff=False)
    sol = solver.run(params_obj=(None, q), params_eq=None, params_ineq=(lower, upper)).params
    return sol.primal[0].reshape(n, n) * scale


@register("boxosqp")
def solve(idle, desired, cost, mask, key, solver: RebalancingSolver):
    """Integer flow (N, N): BoxOSQP relaxation, ``floor``, then :func:`repair`."""
    key, repair_key = split_tie_break_key(key)
    budget = 4000 if solver.iterations is None else solver.iterations
    relaxation = functools.partial(_boxosqp_relaxation, iterations=budget, tol=solver.tol, noise=solver.noise)
    plan = sequential_vmap(relaxation)(idle, desired, cost, mask, key)
    return repair(jnp.floor(plan + 1e-2), idle, desired, cost, mask, repair_key, solver.repair_rounds)
