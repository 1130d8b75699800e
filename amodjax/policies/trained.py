"""Policies trained by ``amodjax-train``: ``checkpoint:RUN_DIR`` or ``checkpoint:FILE``."""

from __future__ import annotations

from amodjax.core.episode import Policy
from amodjax.policies.registry import PolicyContext, policy


@policy("checkpoint", argument="PATH")
def _checkpoint(context: PolicyContext, arg: str | None) -> Policy:
    """A policy trained by train.py: ``checkpoint:RUN_DIR`` or ``checkpoint:FILE``."""
    from amodjax.agents.a2c import policy_from_checkpoint  # the agents need flax: import on use

    if not arg:
        raise ValueError("checkpoint policies need a path: checkpoint:PATH")
    return policy_from_checkpoint(arg, context.env, context.scenario, context.action)[0]
