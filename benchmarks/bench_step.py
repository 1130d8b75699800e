"""What one environment step costs at city scale, part by part (issue 8's "the rest of the step").

    python benchmarks/bench_step.py [--quick]

On ``gridNxN`` cities (N = 64, 100, 256, 400), vmapped over a batch of episode states taken after
a few ED steps: passenger matching, the observation, the GCN actor's forward pass, the
rebalancing solve (``pd``) and the whole step (ED action).  Microseconds per instance, compile
excluded, median of repeats.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import markdown_table  # noqa: E402

import amodjax  # noqa: E402
from amodjax.agents.a2c import A2C, A2CConfig  # noqa: E402
from amodjax.core.actions import desired_counts  # noqa: E402
from amodjax.core.demand import requests_at  # noqa: E402
from amodjax.core.env import matching_step, observe  # noqa: E402
from amodjax.policies import equal_distribution  # noqa: E402
from amodjax.solvers import rebalance  # noqa: E402


def median_us(fn, args, batch, repeats):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times)) / batch


def measure(city: str, batch: int) -> tuple[list, list[str]]:
    """One table row: microseconds per instance of each part of a step on ``city``."""
    env, scenario = amodjax.make(city, solver="pd")
    agent = A2C(A2CConfig(), env)
    params = agent.init(jax.random.key(0), scenario).params["actor"]
    gcn = agent.policy(params)
    keys = jax.random.split(jax.random.key(1), batch)

    def warm(key):  # a state after 3 ED steps, so that vehicles are in transit and idle unevenly
        obs, state = env.reset(key, scenario)
        for _ in range(3):
            obs, state, *_ = env.step(key, state, equal_distribution(key, obs, state, scenario), scenario)
        return obs, state

    obs, state = jax.jit(jax.vmap(warm))(keys)
    requests = jax.vmap(lambda s: requests_at(s.demand_key, scenario.demand_rate, s.t, scenario.poisson))(state)
    config = env.config
    parts = {
        "matching": jax.jit(jax.vmap(lambda s, r: matching_step(s, r, scenario, config))),
        "observation": jax.jit(jax.vmap(lambda s: observe(s, scenario, config))),
        "GCN forward": jax.jit(jax.vmap(lambda k, o, s: gcn(k, o, s, scenario))),
        "rebalancing (pd)": jax.jit(jax.vmap(lambda k, s: rebalance(
            s.idle, desired_counts(scenario.node_mask / scenario.node_mask.sum(), s.idle, scenario.node_mask),
            scenario.rebalancing_time, scenario.node_mask, k, config.solver))),
        "whole step (ED)": jax.jit(jax.vmap(lambda k, o, s: env.step(
            k, s, equal_distribution(k, o, s, scenario), scenario)[2])),
    }
    inputs = {"matching": (state, requests), "observation": (state,), "GCN forward": (keys, obs, state),
              "rebalancing (pd)": (keys, state), "whole step (ED)": (keys, obs, state)}
    times = {name: median_us(fn, inputs[name], batch, 3) for name, fn in parts.items()}
    return [city, scenario.num_regions, batch, *(f"{times[k]:,.0f}" for k in parts)], list(parts)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="N = 64 and 100 only")
    args = p.parse_args()
    cities = [("grid8x8", 64), ("grid10x10", 64)] if args.quick else \
        [("grid8x8", 64), ("grid10x10", 64), ("grid16x16", 8), ("grid20x20", 4)]
    rows = []
    for city, batch in cities:
        row, parts = measure(city, batch)
        rows.append(row)
        print(row, flush=True)
    print("\nmicroseconds per instance (vmapped batch, compile excluded, median of 3)")
    print(markdown_table(["city", "N", "batch", *parts], rows))


if __name__ == "__main__":
    main()
