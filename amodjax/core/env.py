"""The AMoD environment: pure functions of (key, state, action, scenario), vmappable.

One step ``t`` has three sub-steps (paper Sec. III-A), each exposed on its own:

1. :func:`matching_step` — this step's requests are matched to idle vehicles
   (:mod:`amodjax.core.matching`); served trips join the in-transit queue.
2. :func:`rebalancing_step` — the policy's action (desired shares of the idle vehicles) is
   turned into desired counts and a min-cost integer rebalancing flow
   (:mod:`amodjax.solvers`); rebalancing vehicles join the queue.
3. :func:`arrival_step` — vehicles arriving at the end of step ``t`` become idle; ``t += 1``.

``reset`` runs the matching of step 0 and returns the observation the policy acts on;
``step`` runs rebalancing and arrivals of step ``t`` and the matching of step ``t + 1``.  The
reward of ``step`` is the reference's reward of step ``t``:
``max(0, matching profit of t) - rebalancing cost of t`` (clipping optional).

Timing as the reference: a vehicle dispatched at ``t`` on a trip of ``tau`` steps is idle again
for the matching of step ``t + tau + 1`` (``arrival_delay=1``; ``0`` gives ``t + tau``).

Demand: the requests of step ``t`` are drawn when the step is matched, from
``fold_in(demand_key, t)`` (:mod:`amodjax.core.demand`), instead of for all ``2T`` steps at reset as
the reference does: the same distribution, memory independent of ``T``, and an episode's
requests depend on its reset key only, so all policies see the same demand under one key.

Vehicles are conserved exactly: ``idle.sum() + in_transit.sum() == fleet`` at every step (the
reference loses vehicles when two trips of one pair arrive in the same step; we do not).
"""

from __future__ import annotations

import numbers
from dataclasses import asdict, dataclass, field, fields
from typing import Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from amodjax.configs import differences, is_integer
from amodjax.core.actions import desired_counts, is_valid_action
from amodjax.core.demand import requests_at
from amodjax.core.matching import match
from amodjax.core.scenario import MAX_TIME_STEPS, Scenario, check_one_city
from amodjax.core.sums import ordered_sum
from amodjax.solvers import RebalancingSolver, rebalance

MatchingObjective = Literal["price", "profit"]  # reference CPLEX model (price) / paper (price - cost)
MATCHING_OBJECTIVES: tuple[str, ...] = get_args(MatchingObjective)
Features = Literal["paper", "scale_free"]  # node features: the reference's, or free of fleet and price scales
FEATURES: tuple[str, ...] = get_args(Features)


FLOAT32_TINY, FLOAT32_MAX = float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).max)


@dataclass(frozen=True)
class EnvConfig:
    """Static options of the environment (hashable: a ``jit`` static argument)."""

    matching_objective: MatchingObjective = "price"
    clip_matching_reward: bool = True  # reference: max(0, matching profit) per step
    arrival_delay: Literal[0, 1] = 1  # reference: idle again at t + tau + 1
    lookahead: int = 10  # observation look-ahead L (21 features per region for L = 10)
    feature_scale: float = 0.01  # reference scales every feature by 0.01 ("paper" features only)
    features: Features = "paper"  # see observe(); "scale_free" for policies that move between cities
    demand_balance: bool = False  # observe() adds each region's expected requests in minus out, L steps ahead
    solver: RebalancingSolver = field(default_factory=RebalancingSolver)

    def __post_init__(self):
        if self.matching_objective not in MATCHING_OBJECTIVES:
            raise ValueError(f"matching_objective must be one of {MATCHING_OBJECTIVES}, "
                             f"got {self.matching_objective!r}")
        for name in ("clip_matching_reward", "demand_balance"):  # "no" or "false" would count as true
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
            object.__setattr__(self, name, bool(getattr(self, name)))
        if not is_integer(self.arrival_delay) or self.arrival_delay not in (0, 1):
            raise ValueError(f"arrival_delay must be 0 or 1, got {self.arrival_delay!r}")
        if not is_integer(self.lookahead) or not 0 <= self.lookahead <= MAX_TIME_STEPS:  # (N, 1 + 2L) features
            raise ValueError(f"lookahead must be an integer in [0, {MAX_TIME_STEPS}], got {self.lookahead!r}")
        if (isinstance(self.feature_scale, bool) or not isinstance(self.feature_scale, numbers.Real)
                or not FLOAT32_TINY <= self.feature_scale <= FLOAT32_MAX):  # (float32 features: inf or 0 past them)
            raise ValueError(f"feature_scale must be a number in float32's normal range [{FLOAT32_TINY:.3g}, "
                             f"{FLOAT32_MAX:.3g}], got {self.feature_scale!r}")
        for name, kind in (("arrival_delay", int), ("lookahead", int), ("feature_scale", float)):  # NumPy scalars:
            object.__setattr__(self, name, kind(getattr(self, name)))  # as Python's, for checkpoints' JSON
        if self.features not in FEATURES:
            raise ValueError(f"features must be one of {FEATURES}, got {self.features!r}")

    def to_dict(self) -> dict:
        """JSON-able form (saved in checkpoints)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> EnvConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown environment option(s) {sorted(unknown)}")
        d = dict(d)
        if isinstance(d.get("solver"), dict):
            d["solver"] = RebalancingSolver(**d["solver"])
        return cls(**d)

    def differences(self, other: EnvConfig) -> list[str]:
        """``field: ours vs theirs`` for each field (solver options flattened) that differs."""
        return differences(self.to_dict(), other.to_dict())


@struct.dataclass
class EnvState:
    """State at the policy's decision point of step ``t`` (after matching).

    Attributes:
      t:           () int32 step index.
      idle:        (N,) int32 idle vehicles per region.
      in_transit:  (Q, N) int32; row k = vehicles that arrive at the end of step t + k.
      demand_key:  PRNG key of the episode's demand.
      requests, served_demand, revenue, trip_cost: () this step's matching totals.
      served:      (N,) int32 requests served per origin this step.
    """

    t: jax.Array
    idle: jax.Array
    in_transit: jax.Array
    demand_key: jax.Array
    requests: jax.Array
    served: jax.Array
    served_demand: jax.Array
    revenue: jax.Array
    trip_cost: jax.Array


def initial_state(key: jax.Array, scenario: Scenario) -> EnvState:
    """State at the start of step 0, before its matching."""
    n = scenario.num_regions
    zero_i = jnp.zeros((), jnp.int32)
    zero_f = jnp.zeros((), scenario.price.dtype)
    return EnvState(
        t=zero_i, idle=scenario.initial_idle,
        in_transit=jnp.zeros((scenario.queue_length, n), jnp.int32), demand_key=key,
        requests=zero_i, served=jnp.zeros(n, jnp.int32), served_demand=zero_i,
        revenue=zero_f, trip_cost=zero_f,
    )


def dispatch(in_transit: jax.Array, flow: jax.Array, travel_time: jax.Array, delay: int) -> jax.Array:
    """Add ``flow`` (N, N) to the queue (Q, N): ``flow_ij`` arrives in ``j`` after ``t_ij`` steps."""
    q = in_transit.shape[0]
    slot = jnp.clip(travel_time - 1 + delay, 0, q - 1)
    dest = jnp.broadcast_to(jnp.arange(flow.shape[1]), flow.shape)
    return in_transit.at[slot, dest].add(flow)


def matching_step(state: EnvState, requests: jax.Array, scenario: Scenario, config: EnvConfig) -> EnvState:
    """Sub-step 1: match ``requests`` (N, N) of step ``state.t`` to idle vehicles."""
    t = state.t
    if config.matching_objective == "price":
        weight, rank, position = scenario.price[t], scenario.price_rank[t], scenario.price_position[t]
    else:
        weight = scenario.price[t] - scenario.cost_per_step * scenario.trip_time[t]
        rank, position = scenario.profit_rank[t], scenario.profit_position[t]
    served = match(state.idle, requests.astype(jnp.int32), weight, rank, position)
    return apply_matching(state, served, requests, scenario, config)


def apply_matching(state: EnvState, served: jax.Array, requests: jax.Array, scenario: Scenario,
                   config: EnvConfig) -> EnvState:
    """Dispatch a given feasible matching ``served`` (N, N) of ``requests`` (N, N) at step t.

    Used by :func:`matching_step` and by planners that decide the matching themselves (MPC).
    """
    t = state.t
    price = scenario.price[t]
    trip_time = scenario.trip_time[t]
    trip_cost = scenario.cost_per_step * trip_time
    per_origin = served.sum(1, dtype=jnp.int32)
    return state.replace(
        idle=state.idle - per_origin,
        in_transit=dispatch(state.in_transit, served, trip_time, config.arrival_delay),
        requests=requests.sum(dtype=jnp.int32), served=per_origin,
        served_demand=per_origin.sum(dtype=jnp.int32),
        # Ordered float sums: an episode's KPIs are bitwise the same at any batch size.
        revenue=ordered_sum(served * price), trip_cost=ordered_sum(served * trip_cost),
    )


def matching_reward(state: EnvState, config: EnvConfig) -> jax.Array:
    """Matching part of the reward of the current step (clipped at 0 as the reference)."""
    profit = state.revenue - state.trip_cost
    return jnp.maximum(profit, 0.0) if config.clip_matching_reward else profit


def rebalancing_step(
    key: jax.Array, state: EnvState, action: jax.Array, scenario: Scenario, config: EnvConfig
) -> tuple[EnvState, jax.Array]:
    """Sub-step 2: action (N,) -> desired counts -> integer rebalancing flow (N, N)."""
    return rebalancing_to_counts(key, state, desired_counts(action, state.idle, scenario.node_mask), scenario, config)


def rebalancing_to_counts(
    key: jax.Array, state: EnvState, desired: jax.Array, scenario: Scenario, config: EnvConfig
) -> tuple[EnvState, jax.Array]:
    """Sub-step 2 from desired counts (N,) int (``sum <= idle.sum()``): the min-cost flow that meets them."""
    flow = rebalance(state.idle, desired, scenario.rebalancing_time, scenario.node_mask, key,
                     solver=config.solver)
    return apply_rebalancing(state, flow, scenario, config), flow


def apply_rebalancing(state: EnvState, flow: jax.Array, scenario: Scenario, config: EnvConfig) -> EnvState:
    """Send a given feasible flow (N, N) of empty vehicles (used by oracles that plan flows)."""
    return state.replace(
        idle=state.idle - flow.sum(1, dtype=jnp.int32),
        in_transit=dispatch(state.in_transit, flow, scenario.rebalancing_time, config.arrival_delay),
    )


def arrival_step(state: EnvState) -> EnvState:
    """Sub-step 3: vehicles arriving at the end of step t become idle; advance to t + 1."""
    q = state.in_transit
    return state.replace(
        t=state.t + 1,
        idle=state.idle + q[0],
        in_transit=jnp.concatenate([q[1:], jnp.zeros_like(q[:1])]),
    )


def observe(state: EnvState, scenario: Scenario, config: EnvConfig) -> jax.Array:
    """Node features (N, 1 + 2L) at the decision point, as the reference's GNN parser.

    Per region i: ``m_i``; for t' = t+1..t+L: ``m_i + arrivals_i(t')`` (vehicles arriving at
    the end of step t', not cumulative, as the reference); for t' = t+1..t+L: expected revenue
    ``sum_j lambda_ij^t' p_ij^t'`` (rates, not sampled demand).  With ``config.demand_balance``
    (N, 1 + 3L): also, for t' = t+1..t+L, the expected requests that end in i less those that
    start there, ``sum_j lambda_ji^t' - lambda_ij^t'``, scaled as vehicle counts: where the fleet
    drifts to unless it is rebalanced, which the revenues (by origin) do not show.

    ``config.features == "paper"``: all times ``feature_scale`` (the reference: 0.01), so a
    city of 4,000 vehicles looks ten times a city of 400.  ``"scale_free"``: vehicle counts per
    even share of the fleet (``fleet / real regions``: 1 = an even spread) and expected revenue
    per the city's mean expected revenue of a region and step; O(1) in any city, unchanged when
    the fleet, the demand or the prices of a city are scaled together.
    """
    lookahead = config.lookahead
    n = scenario.num_regions
    real = scenario.expected_revenue.dtype
    idle = state.idle.astype(real)
    q = state.in_transit.astype(real)
    q = jnp.concatenate([q, jnp.zeros((max(lookahead + 1 - q.shape[0], 0), n), real)])[1 : lookahead + 1]
    revenue = jnp.concatenate([scenario.expected_revenue, jnp.zeros((lookahead + 1, n), real)])
    ahead = jax.lax.dynamic_slice_in_dim(revenue, state.t + 1, lookahead)
    balance = net_requests(scenario, state.t, lookahead) if config.demand_balance else jnp.zeros((0, n), real)
    if config.features == "scale_free":
        regions = scenario.node_mask.sum()
        share = scenario.fleet_size / regions  # vehicle counts, and the balance as they are
        mean_revenue = scenario.expected_revenue.sum() / (regions * scenario.expected_revenue.shape[0])
        idle, q, balance, ahead = idle / share, q / share, balance / share, ahead / jnp.maximum(mean_revenue, 1e-30)
    features = jnp.concatenate([idle[None], idle[None] + q, ahead, balance]).T
    return features if config.features == "scale_free" else features * config.feature_scale


def net_requests(scenario: Scenario, t: jax.Array, lookahead: int) -> jax.Array:
    """(L, N) expected requests ending in each region less those starting there, at steps t+1..t+L
    (0 past the rates' horizon)."""
    steps = t + 1 + jnp.arange(lookahead)
    horizon = scenario.demand_rate.shape[0]
    ahead = scenario.demand_rate[jnp.minimum(steps, horizon - 1)]  # (L, N origin, N destination): L N^2, not H N^2
    return jnp.where((steps < horizon)[:, None], ahead.sum(1) - ahead.sum(2), 0.0)


class AMoDEnv:
    """gymnax-style environment: holds only static configuration; all methods are pure."""

    def __init__(self, config: EnvConfig | None = None):
        self.config = config or EnvConfig()

    # equal by configuration (all it holds): a jit static argument, shared by equal environments
    def __eq__(self, other) -> bool:
        return type(other) is type(self) and self.config == other.config

    def __hash__(self) -> int:
        return hash(self.config)

    def reset(self, key: jax.Array, scenario: Scenario) -> tuple[jax.Array, EnvState]:
        """Start an episode whose demand is drawn from ``key``; returns (obs (N, F), state)."""
        check_one_city(scenario, "reset")  # (inside vmap over cities, each is one)
        state = initial_state(key, scenario)
        requests = requests_at(key, scenario.demand_rate, state.t, scenario.poisson)
        state = matching_step(state, requests, scenario, self.config)
        return observe(state, scenario, self.config), state

    def step(self, key: jax.Array, state: EnvState, action: jax.Array, scenario: Scenario):
        """Apply ``action`` (N,) at step t; returns (obs, state, reward, done, info).

        ``key`` only breaks ties inside the rebalancing solver; demand comes from the state.
        ``info`` holds the KPIs of step t (served demand, revenue, costs, reward, requests).
        ``action``: any array-like of N shares (a list too, also under ``jit``).  The episode ends with
        ``done`` at t = T; a step after it is not part of the episode (it runs on the look-ahead demand past T)
        and the rollouts never take one.
        """
        obs, state, reward, done, info, _ = self.step_with_flow(key, state, action, scenario)
        return obs, state, reward, done, info

    def step_with_flow(self, key: jax.Array, state: EnvState, action: jax.Array, scenario: Scenario):
        """:meth:`step` that also returns the rebalancing flow (N, N) it applied."""
        check_one_city(scenario, "step")
        action = jnp.asarray(action)  # a list of traced shares under jit, too
        if jnp.shape(action) != (scenario.num_regions,):  # at trace time: never broadcast a wrong shape
            raise ValueError(f"action must have shape ({scenario.num_regions},), one share per region; "
                             f"got shape {jnp.shape(action)}")
        if jnp.iscomplexobj(action):  # casting to float would silently drop the imaginary parts
            raise ValueError(f"action must be real shares, got dtype {action.dtype}")
        desired = desired_counts(action, state.idle, scenario.node_mask)
        obs, state, reward, done, info, flow = self.step_to_counts(key, state, desired, scenario)
        info["action_sanitised"] = ~is_valid_action(action, scenario.node_mask)
        return obs, state, reward, done, info, flow

    def step_to_counts(self, key: jax.Array, state: EnvState, desired: jax.Array, scenario: Scenario):
        """:meth:`step_with_flow` from desired idle counts (N,) int32 instead of shares.

        What the action's ``floor(a_i * idle.sum())`` (:func:`desired_counts`) would give, without
        float rounding between: planners that choose counts (``mpc3``, the exact tri-level search)
        step through this.  ``info`` has no ``action_sanitised``.
        """
        config = self.config
        state_after_matching = state
        state, flow = rebalancing_to_counts(key, state, desired, scenario, config)
        info = step_info(state_after_matching, flow, scenario, config)
        state = arrival_step(state)
        done = state.t >= scenario.steps
        requests = requests_at(state.demand_key, scenario.demand_rate, state.t, scenario.poisson)
        state = matching_step(state, requests, scenario, config)
        return observe(state, scenario, config), state, info["reward"], done, info, flow


def step_info(state: EnvState, flow: jax.Array, scenario: Scenario, config: EnvConfig) -> dict[str, jax.Array]:
    """KPIs of step t from the state after its matching and its rebalancing ``flow`` (N, N)."""
    pax_reward = matching_reward(state, config)
    rebalancing_cost = scenario.cost_per_step * (flow * scenario.rebalancing_time).sum()
    return {
        "served_demand": state.served_demand,
        "requests": state.requests,
        "revenue": state.revenue,
        "trip_cost": state.trip_cost,
        "rebalancing_cost": rebalancing_cost,
        "rebalancing_vehicles": flow.sum(),
        "matching_reward": pax_reward,
        "reward": pax_reward - rebalancing_cost,
    }
