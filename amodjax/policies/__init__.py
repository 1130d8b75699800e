"""Rebalancing policies and their registry: heuristics (ED, none, random), CQL, the MPC oracle, trained checkpoints.

Adding a policy: a new module with a ``@policy("name")`` factory (or ``@host_runner`` for a
host-side planner) and one import line below; every command then knows ``name``.
"""

from amodjax.core.episode import Policy
from amodjax.policies.registry import HOST_RUNNERS, POLICIES, PolicyContext, evaluate, host_runner, known, names, policy

# the built-in policies register themselves on import
from amodjax.policies import heuristics, cql, mpc, trained  # noqa: E402,F401  isort: skip
from amodjax.policies.heuristics import equal_distribution, no_rebalancing, random_distribution  # noqa: E402

__all__ = ["HOST_RUNNERS", "POLICIES", "Policy", "PolicyContext", "equal_distribution", "evaluate", "host_runner",
           "known", "names", "no_rebalancing", "policy", "random_distribution"]
