"""Rebalancing solvers: one module per backend, each registering itself; exact LPs for checks.

Adding a backend is one new module with a ``@register("name")`` function plus one import
line below; it is then a valid ``RebalancingSolver(backend="name")`` and ``--solver name``.
"""

from amodjax.solvers.common import flow_cost, repair, sanitize
from amodjax.solvers.registry import BACKENDS, RebalancingSolver, available, rebalance, register

# the built-in backends register themselves on import
from amodjax.solvers import admm, auto, boxosqp, highs, primal_dual, ssp  # noqa: E402,F401  isort: skip
from amodjax.solvers.admm import admm_relaxation  # noqa: E402

__all__ = ["BACKENDS", "RebalancingSolver", "admm_relaxation", "available", "flow_cost", "rebalance",
           "register", "repair", "sanitize"]
