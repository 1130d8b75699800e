"""The rebalancing problem (paper Eq. 3), its solver configuration and the backend registry.

Problem per instance (``N`` regions)::

    min sum_{i != j} t_ij y_ij  s.t.  idle_i + sum_j (y_ji - y_ij) >= desired_i,
                                      sum_j y_ij <= idle_i,  y >= 0 integer.

It is exactly a transportation problem: every idle vehicle of region ``i`` either stays
(``x_ii``, cost 0) or moves once to ``j`` (``x_ij = y_ij``, cost ``t_ij``); row sums are
``idle``, column sums must reach ``desired``.  No shortest-path closure is used, so travel
times that violate the triangle inequality are handled exactly.

A backend is one module with a function ``solve(idle, desired, cost, mask, key, solver) ->
flow (N, N) int32`` on sanitised inputs, registered with ``@register("name")``; the
package imports the built-ins (``auto``, ``ssp``, ``pd``, ``admm``, ``boxosqp``, ``highs``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax

from amodjax.solvers.common import sanitize

Backend = Callable[..., jax.Array]
BACKENDS: dict[str, Backend] = {}


def register(name: str):
    """Decorator: make ``solve`` available as ``RebalancingSolver(backend=name)`` and ``--solver name``."""

    def add(solve: Backend) -> Backend:
        BACKENDS[name] = solve
        return solve

    return add


def available() -> list[str]:
    """Names of the registered backends."""
    return sorted(BACKENDS)


@dataclass(frozen=True)
class RebalancingSolver:
    """Static solver configuration (hashable, safe as a ``jit`` static argument).

    backend:    a registered backend: ``"auto"`` (default: ``ssp`` below 32 regions, ``pd`` from
                there on) | ``"ssp"`` | ``"pd"`` (exact, certified) | ``"admm"`` | ``"boxosqp"``
                | ``"highs"``.
    iterations: fixed budget; ``None`` = backend default (ssp: ``4 N`` iterations of its loop,
                pd: ``4 N`` phases, admm: 1000 ADMM iterations, boxosqp: 4000 maximum iterations).
    rounds:     ssp only: ``None`` (default) = each search runs as many Bellman-Ford rounds as
                it needs, so every path is a shortest one; a number R <= N cuts every search
                to R rounds (rounded up to ``1 + k ssp.CHUNK``), which finds the shortest paths
                of at most that many forward arcs and can cost more than the optimum.
    rho:        admm only: ADMM penalty (on the scaled problem).
    noise:      admm/boxosqp: relative size of the random cost tie-break (needs ``key``).
    repair_rounds: greedy nearest-source rounds in :func:`repair` before its final
                always-feasible north-west-corner pass.
    tol:        boxosqp only: its stopping tolerance.
    """

    backend: str = "auto"
    iterations: int | None = None
    rounds: int | None = None
    rho: float = 0.1
    noise: float = 1e-3
    repair_rounds: int = 2
    tol: float = 1e-4

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown rebalancing backend {self.backend!r}; use one of {tuple(available())}")


def rebalance(idle, desired, travel_time, mask=None, key=None, solver: RebalancingSolver | None = None):
    """Integer rebalancing flow for one instance (``jax.vmap`` it for batches).

    Args:
      idle:        (N,) idle vehicles per region after matching.
      desired:     (N,) desired idle vehicles (``floor(action * sum(idle))``).
      travel_time: (N, N) rebalancing times, ``>= 1`` off the diagonal.
      mask:        (N,) bool, False = padded region (no flow to or from it); None = all.
      key:         PRNG key for the tie-break of the first-order backends (ssp/highs
                   ignore it; ssp is deterministic).
      solver:      a :class:`RebalancingSolver` (static); ``None`` = the default (``auto``).
    Returns:
      (N, N) int32 flow ``y_ij``, zero diagonal, feasible: ``y >= 0``, row sums ``<= idle``,
      ``idle - out + in >= desired`` for the sanitised inputs (see :mod:`amodjax.solvers.common`).
    """
    solver = RebalancingSolver() if solver is None else solver
    idle, desired, cost, mask = sanitize(idle, desired, travel_time, mask)
    return BACKENDS[solver.backend](idle, desired, cost, mask, key, solver)
