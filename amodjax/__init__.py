"""amodjax: a JAX simulator of autonomous mobility-on-demand fleets and an A2C-GNN rebalancing agent.

The front door (everything a user needs to start)::

    import amodjax
    env, scenario = amodjax.make("grid4x4")            # or "nyc_brooklyn", data_dir=..., or a JSON path
    infos = amodjax.rollout(env, amodjax.policies.equal_distribution, jax.random.key(0), scenario)
    result = amodjax.evaluate("ed", env, scenario, episodes=100)

Where each concern lives (``docs/ARCHITECTURE.md``): ``core`` (scenario, environment, demand,
matching, actions, the episode loop), ``cities`` (JSON loader, presets, synthetic cities),
``solvers`` (rebalancing backends, exact LPs), ``policies`` (heuristics, CQL, MPC, trained
checkpoints, the registry), ``agents`` (networks, Dirichlet policy, A2C, checkpoints), ``eval``
(batched evaluation, tables), ``viz`` (plots), ``testing`` (the NumPy reference simulator),
``cli`` (the ``amodjax-train`` and ``amodjax-evaluate`` programs).
"""

from __future__ import annotations

import dataclasses
import inspect

from amodjax import policies, solvers
from amodjax.cities import available_scenarios, load_scenario
from amodjax.core.env import AMoDEnv, EnvConfig
from amodjax.core.episode import batch_rollout, episode_keys, episode_totals, rollout
from amodjax.core.scenario import Scenario, ScenarioError
from amodjax.eval.evaluation import summarize
from amodjax.solvers import RebalancingSolver

__version__ = "0.1.0"

ENV_OPTIONS = tuple(f.name for f in dataclasses.fields(EnvConfig) if f.name != "solver")  # make()'s, by name
SCENARIO_OPTIONS = tuple(p for p in inspect.signature(load_scenario).parameters if p != "name")


def make(name: str = "grid4x4", *, solver: str | RebalancingSolver = "auto", **options) -> tuple[AMoDEnv, Scenario]:
    """``(env, scenario)`` for a synthetic city (``gridNxM``, ``starN``), a preset or a JSON file.

    ``options`` are the scenario's knobs (``data_dir``, ``demand_ratio``, ``json_hr``,
    ``json_tstep``, ``beta``, ``steps``, ``city_seed``; see :func:`amodjax.cities.load_scenario`) and
    the environment's (every field of :class:`EnvConfig` but the solver: ``matching_objective``,
    ``features``, ``lookahead``, ...); ``solver`` is a backend name or a :class:`RebalancingSolver`.
    """
    unknown = sorted(set(options) - set(ENV_OPTIONS) - set(SCENARIO_OPTIONS))
    if unknown:
        raise TypeError(f"make() got unknown option(s) {unknown}: the scenario's are {list(SCENARIO_OPTIONS)}, "
                        f"the environment's {list(ENV_OPTIONS)}")
    env_options = {k: options.pop(k) for k in ENV_OPTIONS if k in options}
    if isinstance(env_options.get("features"), str):  # also as the command line spells it ("scale-free")
        env_options["features"] = env_options["features"].replace("-", "_")
    solver = RebalancingSolver(backend=solver) if isinstance(solver, str) else solver
    scenario = load_scenario(name, **options)
    return AMoDEnv(EnvConfig(solver=solver, **env_options)), scenario


def available_policies() -> list[str]:
    """Policy names :func:`evaluate` and ``amodjax-evaluate --policy`` accept (``checkpoint:PATH`` takes a path)."""
    return policies.names()


def evaluate(policy: str, env: AMoDEnv, scenario: Scenario, episodes: int = 100, batch: int = 100, seed: int = 0,
             action: str = "mean") -> dict:
    """Evaluate the registered policy ``policy`` (e.g. ``"ed"``, ``"mpc:20"``, ``"checkpoint:runs/x"``).

    Episode ``i`` uses the demand key ``fold_in(key(seed), i)``, so policies evaluated with one
    seed are compared on the same requests.  Returns ``{"summary": {kpi: {"mean", "std"}},
    "per_episode": {kpi: (episodes,)}, "episodes_per_s", "compile_s", "wall_s"}``.
    """
    if action == "sample" and policies.registry.known(str(policy)) and not policies.registry.follows_action(policy):
        raise ValueError(f"action={action!r} changes only checkpoint policies (their Dirichlet draws), "
                         f"not {policy!r}")
    run = policies.evaluate(policy, policies.PolicyContext(env, scenario, action), episodes, batch, seed)
    return {"summary": summarize(run["per_episode"]), **run}


__all__ = ["AMoDEnv", "EnvConfig", "RebalancingSolver", "Scenario", "ScenarioError", "available_policies",
           "available_scenarios", "batch_rollout", "episode_keys", "episode_totals", "evaluate", "load_scenario",
           "make", "policies", "rollout", "solvers"]
