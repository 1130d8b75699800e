"""amodjax: a JAX simulator of autonomous mobility-on-demand fleets and an A2C-GNN rebalancing agent.

Modules: ``scenario`` / ``city_json`` / ``presets`` / ``synthetic`` (cities), ``env`` (the
environment), ``matching`` / ``rebalancing`` / ``demand`` / ``actions`` (its parts), ``rollout`` /
``evaluation`` / ``registry`` (running policies), ``networks`` / ``distributions`` / ``a2c``
(learning), ``mpc`` / ``cql`` / ``policies`` (baselines), ``exact`` / ``reference`` (oracles),
``plot`` (pictures).
"""

__version__ = "0.1.0"
