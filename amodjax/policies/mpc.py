"""MPC-standard (Zhang, Rossi & Pavone 2016): the paper's perfect-foresight oracle upper bound.

At each step ``t`` one linear program over the receding window ``s = t .. t+K-1`` with
``K = min(horizon, T - t)`` (rewards past the episode end do not count) plans passenger flows
``x_ij^s`` (``0 <= x <= requests_ij^s``, the sampled future requests, known exactly) and
rebalancing flows ``y_ij^s`` (``i != j``, ``>= 0``) jointly on the time-expanded network.

Vehicle balance of region ``i`` at step ``s`` (the node ``(i, s)``), with ``h_i^s >= 0`` the
vehicles that stay idle at ``i`` through step ``s``:

    sum_j x_ij^s + sum_j y_ij^s + h_i^s = supply_i^s + h_i^{s-1} + sum (x, y that become idle at s)

``supply_i^t`` is the current idle fleet, ``supply_i^s`` (``s > t``) the vehicles of the env's
in-transit queue that arrive at the end of step ``s - 1`` (queue row ``s - 1 - t``).  A trip
dispatched at ``s`` with time ``tau`` is idle again at ``s + tau + arrival_delay`` exactly as in
the simulator (``s + tau + 1`` by default); flows that become idle after the window and the last
``h`` leave the network (no terminal value: the window end is the episode end or ``K`` steps on).
The objective is ``sum_s sum_ij (w_ij^s x_ij^s - c r_ij y_ij^s)`` with ``w = price - c tau``
(``objective="profit"``) or ``w = price`` (``"price"``), ``c`` the cost per vehicle-step.

Every variable leaves one node and enters at most one other: the constraint matrix is a network
matrix, totally unimodular, so the dual simplex's vertex is integral.  The first step's decisions
are checked anyway: a fractional answer is re-solved with the first step's variables integer
(``integral_first_step=True``) or floored and filled greedily by weight (``False``); a final pass
clips to feasibility.  The decisions are applied through the simulator's own sub-steps (a
matching step with a given ``served`` matrix, :func:`amodjax.core.env.apply_rebalancing`,
:func:`amodjax.core.env.arrival_step`), so the accounting is the environment's.

Shapes: ``N`` regions, ``K`` window steps, ``Q`` queue length, ``T`` episode steps, ``B`` episodes.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from amodjax.core.demand import episode_requests
from amodjax.core.env import (
    AMoDEnv,
    EnvConfig,
    apply_matching,
    apply_rebalancing,
    arrival_step,
    initial_state,
    step_info,
)
from amodjax.core.episode import split_episode_key, split_step_key
from amodjax.core.scenario import Scenario, to_numpy
from amodjax.policies.registry import PolicyContext, host_runner

INTEGRALITY_TOL = 1e-6
DEFAULT_ENV_CONFIG = EnvConfig()


@dataclass(frozen=True)
class MPCConfig:
    """Options of MPC-standard.

    ``horizon``: window length in steps (clipped at the episode end).  The default 30 is within
    0.5% of every longer window on the NYC 4x4 stand-in (``load_city(..., 0.5, 7, 3, 0.5, 60)``,
    4 episodes, mean reward: H=10 52817, 20 53063, 25 53209, 30 53262, 40 53336, 60 = whole
    episode 53415, i.e. 30 is 0.29% below the whole episode; 20 is 0.66% below).
    """

    horizon: int = 30
    objective: Literal["profit", "price"] = "profit"
    integral_first_step: bool = True  # re-solve fractional first steps as a MIP (else floor + greedy)

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.objective not in ("profit", "price"):
            raise ValueError(f"objective must be 'profit' or 'price', got {self.objective!r}")


@dataclass(frozen=True)
class Plan:
    """Optimal flows of one window: ``served`` (K, N, N), ``rebalancing`` (K, N, N), LP objective."""

    served: np.ndarray
    rebalancing: np.ndarray
    objective: float


# ------------------------------------------------------------------------------ the LP


def _window_lp(
    idle: np.ndarray,  # (N,) idle vehicles before the matching of step t
    in_transit: np.ndarray,  # (Q, N) row k arrives at the end of step t + k
    requests: np.ndarray,  # (K, N, N) requests of steps t .. t+K-1
    weight: np.ndarray,  # (K, N, N) objective weight of a served trip
    trip_time: np.ndarray,  # (K, N, N) trip times in steps
    rebalancing_time: np.ndarray,  # (N, N)
    cost_per_step: float,
    mask: np.ndarray,  # (N,) real regions
    delay: int,
):
    """Sparse arrays of the window LP (min form): ``(c, A_eq, b_eq, upper, x_index, y_index)``.

    Columns: served trips ``x`` (only where requests > 0), rebalancing ``y`` (real ``i != j``),
    hold-over ``h`` (real regions); rows: node ``(i, s)`` at ``s * N + i``.
    """
    k, n, _ = requests.shape
    xs, xi, xj = np.nonzero(requests > 0)
    ys, yi, yj = np.nonzero(np.broadcast_to(~np.eye(n, dtype=bool) & mask[:, None] & mask[None, :], (k, n, n)))
    hs, hi = np.nonzero(np.broadcast_to(mask, (k, n)))
    x_land = xs + trip_time[xs, xi, xj] + delay  # step at which the vehicle is idle again
    y_land = ys + rebalancing_time[yi, yj] + delay
    h_land = hs + 1
    origin = np.concatenate([xs * n + xi, ys * n + yi, hs * n + hi])
    land_step = np.concatenate([x_land, y_land, h_land])
    land_row = land_step * n + np.concatenate([xj, yj, hi])
    cols = np.arange(origin.size)
    inside = land_step < k
    rows = np.concatenate([origin, land_row[inside]])
    vals = np.concatenate([np.ones(origin.size), -np.ones(int(inside.sum()))])
    a_eq = sp.csc_matrix((vals, (rows, np.concatenate([cols, cols[inside]]))), shape=(k * n, origin.size))
    supply = np.zeros((k, n))
    supply[0] = idle
    rows_q = min(k - 1, in_transit.shape[0])
    supply[1 : 1 + rows_q] = in_transit[:rows_q]
    c = np.concatenate([
        -weight[xs, xi, xj],
        cost_per_step * rebalancing_time[yi, yj].astype(np.float64),
        np.zeros(hs.size),
    ])
    upper = np.concatenate([requests[xs, xi, xj].astype(np.float64), np.full(ys.size + hs.size, np.inf)])
    return c, a_eq, supply.reshape(-1), upper, (xs, xi, xj), (ys, yi, yj)


def solve_window(
    idle: np.ndarray,  # (N,)
    in_transit: np.ndarray,  # (Q, N)
    requests: np.ndarray,  # (K, N, N)
    weight: np.ndarray,  # (K, N, N)
    trip_time: np.ndarray,  # (K, N, N)
    rebalancing_time: np.ndarray,  # (N, N)
    cost_per_step: float,
    mask: np.ndarray,  # (N,)
    delay: int = 1,
    integral_first_step: bool = True,
    time_limit: float | None = None,
) -> Plan:
    """Solve the window LP with HiGHS' dual simplex (a vertex: integral by total unimodularity).

    If the first step's flows come back fractional and ``integral_first_step``, the LP is
    re-solved with that step's variables integer.  ``time_limit`` (seconds per HiGHS call):
    ``RuntimeError`` when it is reached.
    """
    options = {} if time_limit is None else {"time_limit": time_limit}
    k, n, _ = requests.shape
    c, a_eq, b_eq, upper, (xs, xi, xj), (ys, yi, yj) = _window_lp(
        idle, in_transit, requests, weight, trip_time, rebalancing_time, cost_per_step, mask, delay)
    bounds = np.stack([np.zeros(c.size), upper], 1)
    res = linprog(c, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs-ds", options=options)
    if res.status != 0:
        raise RuntimeError(f"HiGHS failed on the MPC window LP: {res.message}")
    first = np.concatenate([xs == 0, ys == 0, np.zeros(c.size - xs.size - ys.size, bool)])
    fractional = np.abs(res.x - np.round(res.x))[first].max(initial=0.0) > INTEGRALITY_TOL
    if fractional and integral_first_step:
        res = linprog(c, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs", integrality=first.astype(int),
                      options=options)
        if res.status != 0:
            raise RuntimeError(f"HiGHS failed on the MPC window MIP: {res.message}")
    served = np.zeros((k, n, n))
    served[xs, xi, xj] = res.x[: xs.size]
    rebalancing = np.zeros((k, n, n))
    rebalancing[ys, yi, yj] = res.x[xs.size : xs.size + ys.size]
    return Plan(served=served, rebalancing=rebalancing, objective=float(-res.fun))


# ------------------------------------------------------------------- integral first step


def integral_served(
    served: np.ndarray,  # (N, N) planned (possibly fractional) served trips of step t
    requests: np.ndarray,  # (N, N) requests of step t
    weight: np.ndarray,  # (N, N) objective weight per trip
    idle: np.ndarray,  # (N,) idle vehicles before matching
) -> np.ndarray:
    """A feasible integral matching (N, N) int: round near-integers, floor the rest, fill greedily.

    The fill serves more positive-weight requests, best weight first, with the vehicles the
    floor left idle; a final pass makes sure no origin sends more than it has.
    """
    near = np.abs(served - np.round(served)) <= INTEGRALITY_TOL
    out = np.where(near, np.round(served), np.floor(served)).astype(np.int64)
    out = np.clip(out, 0, requests.astype(np.int64))
    for i in range(out.shape[0]):
        excess = out[i].sum() - int(idle[i])
        for j in np.argsort(weight[i], kind="stable"):  # drop the worst trips first
            if excess <= 0:
                break
            drop = min(excess, out[i, j])
            out[i, j] -= drop
            excess -= drop
        left = int(idle[i]) - out[i].sum()
        if np.any(~near[i]):
            for j in np.argsort(-weight[i], kind="stable"):
                if left <= 0 or weight[i, j] <= 0:
                    break
                add = min(left, int(requests[i, j]) - out[i, j])
                out[i, j] += add
                left -= add
    return out


def integral_rebalancing(
    flow: np.ndarray,  # (N, N) planned (possibly fractional) rebalancing flow of step t
    idle_left: np.ndarray,  # (N,) idle vehicles after matching
    rebalancing_time: np.ndarray,  # (N, N)
) -> np.ndarray:
    """A feasible integral rebalancing flow (N, N) int: round near-integers, floor the rest, and
    cut the most expensive arcs of any region that would send more than it has."""
    near = np.abs(flow - np.round(flow)) <= INTEGRALITY_TOL
    out = np.maximum(np.where(near, np.round(flow), np.floor(flow)), 0).astype(np.int64)
    np.fill_diagonal(out, 0)
    for i in range(out.shape[0]):
        excess = out[i].sum() - int(idle_left[i])
        for j in np.argsort(-rebalancing_time[i], kind="stable"):
            if excess <= 0:
                break
            drop = min(excess, out[i, j])
            out[i, j] -= drop
            excess -= drop
    return out


# --------------------------------------------------------------- simulator with decisions


@dataclass(frozen=True)
class EpisodeData:
    """What the window LPs of one episode need, on the host: the episode's requests (2T, N, N),
    the LP's weight of a served trip and the trip times (2T, N, N), the rebalancing times
    (N, N), the cost per vehicle-step and the real regions (N,)."""

    requests: np.ndarray
    weight: np.ndarray
    trip_time: np.ndarray
    rebalancing_time: np.ndarray
    cost_per_step: float
    mask: np.ndarray

    @classmethod
    def of(cls, scenario: Scenario, reset_key: jax.Array, config: MPCConfig) -> EpisodeData:
        host = to_numpy(scenario)
        c = float(host["cost_per_step"])
        price = host["price"].astype(np.float64)
        trip_time = host["trip_time"].astype(np.int64)
        return cls(requests=np.asarray(episode_requests(reset_key, scenario.demand_rate, scenario.poisson)),
                   weight=price - c * trip_time if config.objective == "profit" else price, trip_time=trip_time,
                   rebalancing_time=host["rebalancing_time"].astype(np.int64), cost_per_step=c,
                   mask=host["node_mask"].astype(bool))


def _apply_step(state, served, flow, requests, scenario, config):
    """Matching, rebalancing and arrivals of one step with given decisions; (state, info)."""
    state = apply_matching(state, served, requests, scenario, config)
    info = step_info(state, flow, scenario, config)
    state = arrival_step(apply_rebalancing(state, flow, scenario, config))
    info["fleet"] = state.idle.sum() + state.in_transit.sum()
    return state, info


_apply_step_jit = jax.jit(_apply_step, static_argnums=(5,))


def mpc_episode(
    scenario: Scenario, key: jax.Array, config: MPCConfig = MPCConfig(), env_config: EnvConfig = DEFAULT_ENV_CONFIG
) -> dict[str, np.ndarray]:
    """One MPC-standard episode on the demand of ``amodjax.core.episode.rollout(env, policy, key, scenario)``.

    Returns per-step (T,) arrays with rollout's info keys (``reward``, ``served_demand``,
    ``revenue``, ``trip_cost``, ``rebalancing_cost``, ``rebalancing_vehicles``,
    ``matching_reward``, ``requests``, ``fleet``) plus ``plan_objective`` (T,) (the window LP's
    optimal value), ``idle`` (T, N) (idle vehicles before the matching of step t), ``served``
    (T, N, N) and ``rebalancing_flow`` (T, N, N) (the integral decisions applied).
    """
    reset_key, _ = split_episode_key(key, scenario.steps)  # rollout's split: the reset key is the demand key
    data = EpisodeData.of(scenario, reset_key, config)
    requests_all, weight, trip_time, reb_time = data.requests, data.weight, data.trip_time, data.rebalancing_time
    c, mask = data.cost_per_step, data.mask
    requests_dev = jnp.asarray(requests_all, jnp.int32)
    delay = env_config.arrival_delay
    steps = scenario.steps
    state = initial_state(reset_key, scenario)
    infos = []
    objectives = np.zeros(steps)
    n = scenario.num_regions
    idles = np.zeros((steps, n), np.int64)
    decisions = np.zeros((2, steps, n, n), np.int64)
    for t in range(steps):
        k = min(config.horizon, steps - t)
        idle = np.asarray(state.idle, np.int64)
        in_transit = np.asarray(state.in_transit, np.int64)
        window = slice(t, t + k)
        plan = solve_window(idle, in_transit, requests_all[window], weight[window], trip_time[window], reb_time,
                            c, mask, delay, config.integral_first_step)
        served = integral_served(plan.served[0], requests_all[t], weight[t], idle)
        flow = integral_rebalancing(plan.rebalancing[0], idle - served.sum(1), reb_time)
        objectives[t], idles[t], decisions[:, t] = plan.objective, idle, (served, flow)
        state, info = _apply_step_jit(state, jnp.asarray(served, jnp.int32), jnp.asarray(flow, jnp.int32),
                                      requests_dev[t], scenario, env_config)
        infos.append(info)
    out = {name: np.asarray([np.asarray(info[name]) for info in infos]) for name in infos[0]}
    out.update(plan_objective=objectives, idle=idles, served=decisions[0], rebalancing_flow=decisions[1])
    return out


def mpc_episodes(
    scenario: Scenario, keys: jax.Array, config: MPCConfig = MPCConfig(), env_config: EnvConfig = DEFAULT_ENV_CONFIG,
    workers: int | None = None,
) -> dict[str, np.ndarray]:
    """:func:`mpc_episode` for each key of ``keys`` (B,) on the host; per-step arrays (B, T)."""
    return run_episodes(mpc_episode, scenario, keys, config, env_config, workers)


MIN_EPISODES_PER_WORKER = 4  # below this, spawning a worker costs more than it saves


def default_workers() -> int:
    """Worker processes for host-run episodes: this process's share of the cores it may use."""
    return max(1, len(os.sched_getaffinity(0)) // jax.process_count())


def _run_one(job) -> dict[str, np.ndarray]:
    """One episode in a worker process (keys travel as their raw data)."""
    episode, scenario, key_data, config, env_config = job
    return episode(scenario, jax.random.wrap_key_data(key_data), config, env_config)


def run_episodes(episode, scenario: Scenario, keys: jax.Array, config: MPCConfig, env_config: EnvConfig,
                 workers: int | None = None) -> dict[str, np.ndarray]:
    """``episode(scenario, key, config, env_config)`` for each key of ``keys`` (B,); per-step arrays (B, T).

    Episodes are independent, so with ``workers > 1`` they run in that many spawned processes,
    each a fresh interpreter (a forked JAX is not safe) that pays a few seconds of start-up and
    compilation once; threads would share the GIL that the LP's construction holds.  The default,
    :func:`default_workers`, spawns only for at least ``MIN_EPISODES_PER_WORKER`` episodes per
    worker, where the start-up pays.  The result is the same, in the same order, for any number of
    workers: an episode depends on its key alone.
    """
    if workers is None:
        workers = min(default_workers(), len(keys) // MIN_EPISODES_PER_WORKER)
    workers = min(workers, len(keys))
    if workers <= 1:
        episodes = [episode(scenario, k, config, env_config) for k in keys]
    else:
        jobs = [(episode, scenario, np.asarray(jax.random.key_data(k)), config, env_config) for k in keys]
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            episodes = list(pool.map(_run_one, jobs))
    return {name: np.stack([e[name] for e in episodes]) for name in episodes[0]}


# ------------------------------------------------------- MPC-tri-level, lower bound (mpc3)


def planned_counts(flow: np.ndarray, idle: np.ndarray) -> np.ndarray:
    """Idle counts (N,) after a rebalancing ``flow`` (N, N) from ``idle`` (N,), as the environment's
    rebalancing constraint counts them (a vehicle sent to ``j`` counts at ``j``)."""
    return idle - flow.sum(1) + flow.sum(0)


def mpc3_episode(
    scenario: Scenario, key: jax.Array, config: MPCConfig = MPCConfig(), env_config: EnvConfig = DEFAULT_ENV_CONFIG
) -> dict[str, np.ndarray]:
    """One episode of ``mpc3``: the MPC-tri-level lower bound, a valid three-step policy.

    At each decision point (after the environment's own matching of step ``t``) the MPC-standard
    window LP is solved from the current state, with step ``t``'s requests already matched (so
    they are zero in the window), and the plan's post-rebalancing idle distribution is the
    action: desired counts executed by the environment's min-cost rebalancing (and the next
    step's greedy matching).  Perfect foresight, like MPC-standard; but the matching is the
    simulator's, not the LP's, so its reward is one a three-step policy reaches: a lower bound
    of the tri-level optimum, while MPC-standard (which also plans the matching) bounds it from
    above.  The desired counts go in through :meth:`AMoDEnv.step_to_counts` (the shares
    ``counts / idle.sum()`` without float rounding).  Per-step (T,) arrays with
    :func:`amodjax.core.episode.record_kpis`' keys plus ``plan_objective`` and ``desired`` (T, N).
    """
    reset_key, step_keys = split_episode_key(key, scenario.steps)  # rollout's keys: the same demand and ties
    data = EpisodeData.of(scenario, reset_key, config)
    requests_all, weight, trip_time, reb_time = data.requests, data.weight, data.trip_time, data.rebalancing_time
    c, mask = data.cost_per_step, data.mask
    steps, n = scenario.steps, scenario.num_regions
    _, state = _reset_jit(env_config, reset_key, scenario)
    infos, objectives, desired_all = [], np.zeros(steps), np.zeros((steps, n), np.int64)
    for t in range(steps):
        k = min(config.horizon, steps - t)
        idle = np.asarray(state.idle, np.int64)  # after step t's matching
        requests = requests_all[t : t + k].copy()
        requests[0] = 0  # matched already
        plan = solve_window(idle, np.asarray(state.in_transit, np.int64), requests, weight[t : t + k],
                            trip_time[t : t + k], reb_time, c, mask, env_config.arrival_delay,
                            config.integral_first_step)
        desired = planned_counts(integral_rebalancing(plan.rebalancing[0], idle, reb_time), idle)
        objectives[t], desired_all[t] = plan.objective, desired
        _, env_key = split_step_key(step_keys[t])
        _, next_state, _, _, info, _ = _step_to_counts_jit(env_config, env_key, state, jnp.asarray(desired, jnp.int32),
                                                           scenario)
        info["fleet"] = next_state.idle.sum() + next_state.in_transit.sum()
        infos.append(info)
        state = next_state
    out = {name: np.asarray([np.asarray(info[name]) for info in infos]) for name in infos[0]}
    out.update(plan_objective=objectives, desired=desired_all)
    return out


_reset_jit = jax.jit(lambda config, key, scenario: AMoDEnv(config).reset(key, scenario), static_argnums=0)
_step_to_counts_jit = jax.jit(
    lambda config, key, state, desired, scenario: AMoDEnv(config).step_to_counts(key, state, desired, scenario),
    static_argnums=0)


@host_runner("mpc3", argument="H")
def _mpc3(context: PolicyContext, arg: str | None, keys: jax.Array) -> dict[str, np.ndarray]:
    """MPC-tri-level lower bound: MPC-standard's planned idle distribution as the action; ``mpc3:H``."""
    config = MPCConfig() if arg is None else MPCConfig(horizon=int(arg))
    return run_episodes(mpc3_episode, context.scenario, keys, config, context.env.config)


@host_runner("mpc", argument="H")
def _mpc(context: PolicyContext, arg: str | None, keys: jax.Array) -> dict[str, np.ndarray]:
    """MPC-standard oracle (perfect foresight, HiGHS); ``mpc:H`` sets the horizon."""
    config = MPCConfig() if arg is None else MPCConfig(horizon=int(arg))
    return run_episodes(mpc_episode, context.scenario, keys, config, context.env.config)
