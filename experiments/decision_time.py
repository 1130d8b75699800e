"""Decision time vs stations (paper Fig. 4 right): one rebalancing decision of A2C-GNN vs MPC-standard.

    python experiments/decision_time.py [--stations 16 64 144 256 400] [--mpc-horizon 30] [--mpc-time-limit 120]

On ``gridGxG`` cities (10 vehicles per region, T = 40; a state after 3 ED steps and the step's
matching):

* A2C-GNN: the GCN actor's forward pass, the Dirichlet mean as desired distribution, desired
  counts and the integer min-cost rebalancing flow (the exact ``pd`` solver), one compiled call
  for one city state (batch 1); median of ``--repeats`` calls, compile excluded.  The network is
  the default actor at its initial parameters: the time does not depend on what it learned.
* MPC-standard: building and solving one window LP (HiGHS dual simplex, ``--mpc-horizon`` steps
  of perfect-foresight demand), as :func:`amodjax.policies.mpc.solve_window` does at every step;
  median of 3 solves up to 64 stations and one solve above, or "> limit" when HiGHS stops at
  ``--mpc-time-limit`` seconds.

Writes ``experiments/results/decision_time.{md,json,png}``; the paper's claim is that the
learned policy's decision is fast and grows slowly with the network, the LP's super-linearly.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

import amodjax
from amodjax.agents.a2c import A2C, A2CConfig
from amodjax.cli.options import positive_float, positive_int
from amodjax.core.actions import desired_counts
from amodjax.core.demand import episode_requests
from amodjax.core.env import matching_step, observe
from amodjax.core.scenario import to_numpy
from amodjax.policies import equal_distribution
from amodjax.policies.mpc import solve_window
from amodjax.solvers import rebalance

ROOT = Path(__file__).resolve().parents[1]
TARGET_MS = 100.0  # issue 9: a full decision at 400 stations within 100 ms on 2 cores
MPC_REPEATS, MPC_REPEATS_UP_TO = 3, 64  # MPC solves timed per size up to this many stations; one above (seconds each)
STEPS = 40  # episode length: long enough for MPC's default 30-step window from step 3


def city_state(g: int):
    """(env, scenario, key, state after step 3's matching, state before it, requests_of) on gridGxG."""
    env, scenario = amodjax.make(f"grid{g}x{g}", solver="pd", steps=STEPS)
    key = jax.random.key(1)
    obs, state = env.reset(key, scenario)
    step = jax.jit(lambda s, o: env.step(key, s, equal_distribution(key, o, s, scenario), scenario)[:2])
    for _ in range(3):
        obs, state = step(state, obs)
    requests_of = jax.jit(lambda s: episode_requests(s.demand_key, scenario.demand_rate, scenario.poisson))
    matched = jax.jit(lambda s, r: matching_step(s, r, scenario, env.config))(state, requests_of(state)[int(state.t)])
    return env, scenario, key, matched, state, requests_of


def a2c_decision_ms(env, scenario, key, matched, repeats: int) -> dict:
    agent = A2C(A2CConfig(), env)
    params = agent.init(jax.random.key(0), scenario).params["actor"]
    policy = agent.policy(params)
    mask = scenario.node_mask

    def forward(s):
        return policy(key, observe(s, scenario, env.config), s, scenario)

    def decision(s):  # what the three-step framework does after the matching
        desired = desired_counts(forward(s), s.idle, mask)
        return rebalance(s.idle, desired, scenario.rebalancing_time, mask, key, env.config.solver)

    def solve(s):
        desired = desired_counts(mask / mask.sum(), s.idle, mask)
        return rebalance(s.idle, desired, scenario.rebalancing_time, mask, key, env.config.solver)

    out = {}
    for name, fn in (("gcn_forward_ms", forward), ("pd_solve_ed_ms", solve), ("decision_ms", decision)):
        compiled = jax.jit(fn)
        jax.block_until_ready(compiled(matched))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(matched))
            times.append(time.perf_counter() - t0)
        out[name] = 1e3 * float(np.median(times))
    return out


def mpc_decision_ms(scenario, state, requests_of, horizon: int, time_limit: float, repeats: int) -> dict:
    host = to_numpy(scenario)
    t = int(state.t)
    k = min(horizon, scenario.steps - t)
    requests = np.asarray(requests_of(state))[t : t + k]
    c = float(host["cost_per_step"])
    trip_time = host["trip_time"].astype(np.int64)[t : t + k]
    weight = host["price"].astype(np.float64)[t : t + k] - c * trip_time
    args = (np.asarray(state.idle, np.int64), np.asarray(state.in_transit, np.int64), requests, weight, trip_time,
            host["rebalancing_time"].astype(np.int64), c, host["node_mask"].astype(bool))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        try:
            solve_window(*args, time_limit=time_limit)
        except RuntimeError:  # HiGHS stopped at the time limit
            return {"mpc_ms": None, "mpc_window": k, "mpc_timed_out_s": time_limit, "mpc_solves": 1}
        times.append(time.perf_counter() - t0)
        if times[-1] > 10:  # one slow solve is measurement enough
            break
    return {"mpc_ms": 1e3 * float(np.median(times)), "mpc_window": k, "mpc_timed_out_s": None,
            "mpc_solves": len(times)}


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    n = [r["stations"] for r in rows]
    ax.plot(n, [r["decision_ms"] for r in rows], "o-", label="A2C-GNN (GCN + pd solve)")
    solved = [r for r in rows if r["mpc_ms"] is not None]
    ax.plot([r["stations"] for r in solved], [r["mpc_ms"] for r in solved], "s-", label="MPC-standard (HiGHS)")
    for r in rows:
        if r["mpc_ms"] is None:
            ax.annotate(f"> {r['mpc_timed_out_s']:.0f} s", (r["stations"], 1e3 * r["mpc_timed_out_s"]),
                        ha="center", fontsize=8)
            ax.plot([r["stations"]], [1e3 * r["mpc_timed_out_s"]], "s", mfc="none", color="C1")
    ax.set_yscale("log")
    ax.set_xlabel("stations")
    ax.set_ylabel("time per decision (ms)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stations", type=positive_int, nargs="+", default=[16, 64, 144, 256, 400])
    p.add_argument("--mpc-horizon", type=positive_int, default=30)
    p.add_argument("--mpc-time-limit", type=positive_float, default=120.0, help="seconds per MPC-standard solve")
    p.add_argument("--repeats", type=positive_int, default=20)
    p.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "decision_time")
    args = p.parse_args()
    for stations in args.stations:  # all checked before the first measurement
        if round(stations ** 0.5) ** 2 != stations:
            p.error(f"--stations {stations} is not a square (gridGxG cities)")
    t_start = time.perf_counter()
    rows = []
    for stations in args.stations:
        g = int(round(stations ** 0.5))
        env, scenario, key, matched, state, requests_of = city_state(g)
        row = {"stations": stations, "city": f"grid{g}x{g}",
               **a2c_decision_ms(env, scenario, key, matched, args.repeats),
               **mpc_decision_ms(scenario, state, requests_of, args.mpc_horizon, args.mpc_time_limit,
                                 MPC_REPEATS if stations <= MPC_REPEATS_UP_TO else 1)}
        rows.append(row)
        print(row, flush=True)
    lines = ["| stations | GCN forward (ms) | pd solve (ms) | A2C-GNN decision (ms) | "
             f"MPC-standard, {args.mpc_horizon}-step window (ms) | MPC solves timed | MPC / A2C-GNN |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        mpc = f"{r['mpc_ms']:,.0f}" if r["mpc_ms"] is not None else f"> {r['mpc_timed_out_s'] * 1e3:,.0f} (time limit)"
        ratio = f"{r['mpc_ms'] / r['decision_ms']:,.0f}x" if r["mpc_ms"] is not None else "-"
        lines.append(f"| {r['stations']} | {r['gcn_forward_ms']:.2f} | {r['pd_solve_ed_ms']:.2f} | "
                     f"{r['decision_ms']:.2f} | {mpc} | {r['mpc_solves']} | {ratio} |")
    last = rows[-1]
    verdict = (f"A full A2C-GNN decision at {last['stations']} stations: {last['decision_ms']:.1f} ms "
               f"(target < {TARGET_MS:.0f} ms: {'met' if last['decision_ms'] < TARGET_MS else 'NOT met'}).")
    runtime = time.perf_counter() - t_start
    table = "\n".join(lines) + (f"\n\nA2C-GNN: the median of {args.repeats} calls. MPC-standard: the median of "
                                 f"the solves timed ({MPC_REPEATS} up to {MPC_REPEATS_UP_TO} stations, 1 above, "
                                 "where one solve takes seconds)."
                                 f"\n{verdict}\nRuntime {runtime:.0f} s on {jax.devices()[0].device_kind}.\n")
    print("\n" + table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(table)
    args.out.with_suffix(".json").write_text(json.dumps({"rows": rows, "mpc_horizon": args.mpc_horizon,
                                                          "runtime_s": runtime}, indent=2))
    plot(rows, args.out.with_suffix(".png"))


if __name__ == "__main__":
    main()
