"""Policies trained by ``amodjax-train``: ``checkpoint:RUN_DIR`` or ``checkpoint:FILE``."""

from __future__ import annotations

from amodjax.core.env import EnvConfig
from amodjax.core.episode import Policy
from amodjax.policies.registry import PolicyContext, policy, split_name


@policy("checkpoint", argument="PATH", samples=True)
def _checkpoint(context: PolicyContext, arg: str | None) -> Policy:
    """A policy trained by train.py: ``checkpoint:RUN_DIR`` or ``checkpoint:FILE``."""
    from amodjax.agents.a2c import policy_from_checkpoint  # the agents need flax: import on use

    if not arg:
        raise ValueError("checkpoint policies need a path: checkpoint:PATH")
    return policy_from_checkpoint(arg, context.env, context.scenario, context.action)[0]


def trained_env_config(name: str) -> EnvConfig | None:
    """The environment the policy ``name`` was trained in (``checkpoint:PATH``); None for other policies.

    Raises ``FileNotFoundError`` / ``ValueError`` naming the file for a missing, unreadable or
    pre-configuration checkpoint.
    """
    from amodjax.agents import checkpoint

    base, arg = split_name(name)
    if base != "checkpoint":
        return None
    file = checkpoint.resolve(arg)
    meta = checkpoint.load_meta(file)
    if "env" not in meta:
        raise ValueError(f"{file} has no environment configuration (written by an older version): retrain it")
    try:
        return EnvConfig.from_dict(meta["env"])
    except (TypeError, ValueError) as e:  # a field this version does not know, or a value it refuses
        raise ValueError(f"{file}: its recorded configuration is not one this version runs ({e})") from None


def check_fits(name: str, env, scenario) -> None:
    """Raise ``ValueError`` / ``FileNotFoundError`` now, before any episode, if the policy ``name`` is a
    checkpoint that cannot run in ``env`` on ``scenario`` (another environment; an MLP or CNN sized to another
    city); nothing for other policies."""
    base, arg = split_name(name)
    if base != "checkpoint" or not arg:
        return
    from amodjax.agents import checkpoint
    from amodjax.agents.a2c import check_compatible

    file = checkpoint.resolve(arg)
    check_compatible(checkpoint.load_meta(file), env, scenario, str(file))


def per_seed(names: list[str]) -> list[str]:
    """``names`` with each ``checkpoint:DIR`` of a train.py ``--seeds K`` run replaced by its seeds'
    ``checkpoint:DIR/seed_<s>``, in seed order (one policy each); other names as they are."""
    from amodjax.agents import checkpoint

    out = []
    for name in names:
        base, arg = split_name(name)
        runs = checkpoint.seed_runs(arg) if base == "checkpoint" and arg else []
        out.extend([f"checkpoint:{run}" for run in runs] or [name])
    return out
