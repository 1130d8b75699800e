"""A plain NumPy re-statement of the simulator: one episode, Python loops, HiGHS for both LPs.

It is written independently of the JAX code (no shared step logic) and serves as the test
oracle of :mod:`amodjax.core.env` and as the sequential baseline of the benchmarks.  Timing, reward
and the in-transit bookkeeping follow the reference simulator, except that arrivals of two
trips of one pair landing in the same step are added (the reference overwrites one of them).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from amodjax.solvers.exact import matching_lp, rebalancing_lp

# Tie-break weight: among trips of equal price the LP prefers the higher-profit one, as the
# ranked greedy matching of the JAX environment does (small next to cent-level price gaps).
TIE_BREAK = 1e-6

Policy = Callable[[int, np.ndarray], np.ndarray]  # (t, idle (N,)) -> action (N,)


def equal_distribution(t: int, idle: np.ndarray) -> np.ndarray:
    return np.full(idle.shape, 1.0 / idle.size)


def no_rebalancing(t: int, idle: np.ndarray) -> np.ndarray:
    total = idle.sum()
    return idle / total if total > 0 else np.full(idle.shape, 1.0 / idle.size)


def run_episode(
    scenario: dict[str, np.ndarray],
    requests: np.ndarray,
    policy: Policy | None,
    objective: str = "price",
    clip: bool = True,
) -> dict[str, np.ndarray]:
    """Simulate one episode with given requests.

    Args:
      scenario: host arrays as :func:`amodjax.core.scenario.to_numpy` returns them, plus ``steps``.
      requests: (H, N, N) integer requests per step (H >= T).
      policy:   action per step, or ``None`` for no rebalancing at all.
    Returns:
      per-step (T,) arrays ``served_demand``, ``revenue``, ``trip_cost``, ``matching_reward``,
      ``rebalancing_cost``, ``reward``, ``idle_after_matching``, ``fleet``.
    """
    steps = int(scenario["steps"])
    price = np.asarray(scenario["price"], np.float64)
    trip_time = np.asarray(scenario["trip_time"], np.int64)
    reb_time = np.asarray(scenario["rebalancing_time"], np.int64)
    c = float(scenario["cost_per_step"])
    n = reb_time.shape[0]
    idle = np.asarray(scenario["initial_idle"], np.int64).copy()
    arrivals: dict[int, np.ndarray] = {}  # absolute step -> vehicles arriving at its end
    out = {k: np.zeros(steps) for k in ("served_demand", "revenue", "trip_cost", "matching_reward",
                                        "rebalancing_cost", "reward", "idle_after_matching", "fleet")}
    for t in range(steps):
        profit = price[t] - c * trip_time[t]
        weight = price[t] if objective == "price" else profit
        tie = profit if objective == "price" else price[t]
        served, _ = matching_lp(requests[t], weight + TIE_BREAK * tie * (weight > 0), idle)
        served = np.round(served).astype(np.int64)
        for i in range(n):
            for j in range(n):
                if served[i, j]:
                    idle[i] -= served[i, j]
                    land = t + trip_time[t, i, j]
                    arrivals.setdefault(land, np.zeros(n, np.int64))[j] += served[i, j]
        revenue = float((served * price[t]).sum())
        trip_cost = float((served * c * trip_time[t]).sum())
        pax = revenue - trip_cost
        out["served_demand"][t] = served.sum()
        out["revenue"][t] = revenue
        out["trip_cost"][t] = trip_cost
        out["matching_reward"][t] = max(0.0, pax) if clip else pax
        out["idle_after_matching"][t] = idle.sum()

        reb_cost = 0.0
        if policy is not None:
            action = np.asarray(policy(t, idle.copy()), np.float64)
            desired = np.floor(action * idle.sum()).astype(np.int64)
            flow, _ = rebalancing_lp(idle, desired, reb_time)
            flow = flow.astype(np.int64)
            for i in range(n):
                for j in range(n):
                    if i != j and flow[i, j]:
                        idle[i] -= flow[i, j]
                        land = t + reb_time[i, j]
                        arrivals.setdefault(land, np.zeros(n, np.int64))[j] += flow[i, j]
                        reb_cost += c * reb_time[i, j] * flow[i, j]
        out["rebalancing_cost"][t] = reb_cost
        out["reward"][t] = out["matching_reward"][t] - reb_cost
        idle += arrivals.pop(t, np.zeros(n, np.int64))
        out["fleet"][t] = idle.sum() + sum(a.sum() for a in arrivals.values())
    return out
