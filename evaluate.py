"""Evaluate rebalancing policies on cities: many episodes, vmapped, compiled once per pair.

Single run (the stable contract):

    python evaluate.py --scenario grid4x4 --policy ed --episodes 100 --batch 50 --seed 0 --out ed.json

Sweep (several policies x several scenarios, paired on the same demand draws per seed), with a
paper-style table (reward with % deviation from the oracle, served demand, rebalancing cost):

    python evaluate.py --scenario nyc4x4 nyc_brooklyn --data-dir DIR --policy ed none mpc checkpoint:runs/x \\
        --episodes 50 --out sweep.json --table sweep.md --csv sweep.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

from amodjax import registry
from amodjax.cli import add_scenario_args, env_config_from_args, scenario_from_args
from amodjax.env import AMoDEnv
from amodjax.evaluation import summarize
from amodjax.scenario import ScenarioError

TABLE_KPIS = ("reward", "served_demand", "rebalancing_cost")


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def policy_name(text: str) -> str:
    if registry.known(text) and (not text.startswith("checkpoint") or len(text) > len("checkpoint:")):
        return text
    known = ", ".join(registry.names())
    raise argparse.ArgumentTypeError(f"unknown policy {text!r} (choose {known} or checkpoint:PATH)")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_args(p)
    p.set_defaults(scenario=["grid4x4"])
    for action in p._actions:  # --scenario takes one or more names here
        if action.dest == "scenario":
            action.nargs = "+"
    p.add_argument("--policy", nargs="+", default=["ed"], type=policy_name,
                   help=f"one or more of {', '.join(registry.names())}, checkpoint:PATH (a train.py run "
                        "directory or checkpoint file); mpc:H sets the MPC horizon")
    p.add_argument("--action", choices=("mean", "sample"), default="mean",
                   help="for checkpoint policies: Dirichlet mean (default) or sampled actions (the reference)")
    p.add_argument("--episodes", type=positive_int, default=100, help="episodes (= demand seeds) per policy")
    p.add_argument("--batch", type=positive_int, default=100, help="episodes per vmapped batch")
    p.add_argument("--seed", type=int, default=0, help="seed of the demand draws (episode i uses fold_in(seed, i))")
    p.add_argument("--devices", type=int, default=None,
                   help="shard each batch over this many JAX devices (default: all that JAX sees)")
    p.add_argument("--out", type=Path, help="write the results as JSON here")
    p.add_argument("--table", type=Path, help="write the markdown table here")
    p.add_argument("--csv", type=Path, help="write one CSV row per (scenario, policy) here")
    return p.parse_args(argv)


def format_run(result: dict) -> str:
    rows = [("KPI (per episode)", "mean", "std")]
    for k in ("reward", "served_demand", "requests", "revenue", "trip_cost", "rebalancing_cost"):
        rows.append((k, f"{result[k]['mean']:.1f}", f"{result[k]['std']:.1f}"))
    width = max(len(r[0]) for r in rows)
    r = result
    lines = [f"{r['scenario']} | policy {r['policy']} | {r['episodes']} episodes | seed {r['seed']}"]
    lines += [f"  {a:<{width}}  {b:>12}  {c:>10}" for a, b, c in rows]
    lines.append(f"  {r['episodes_per_s']:.1f} episodes/s (wall {r['wall_s']:.2f} s, compile {r['compile_s']:.1f} s)")
    return "\n".join(lines)


def oracle_of(results: list[dict]) -> dict[str, float]:
    """Mean reward of the MPC oracle per scenario (if it was evaluated)."""
    return {r["scenario"]: r["reward"]["mean"] for r in results if registry.split_name(r["policy"])[0] == "mpc"}


def format_table(results: list[dict]) -> str:
    """Paper-style markdown table, one block of rows per scenario."""
    oracle = oracle_of(results)
    lines = ["| scenario | policy | reward | vs oracle | served demand | rebalancing cost | episodes/s |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        ref = oracle.get(r["scenario"])
        dev = f"{100 * (r['reward']['mean'] - ref) / abs(ref):+.1f}%" if ref else "-"
        cells = [f"{r[k]['mean']:.0f} ± {r[k]['std']:.0f}" for k in TABLE_KPIS]
        lines.append(f"| {r['scenario']} | {r['policy']} | {cells[0]} | {dev} | {cells[1]} | {cells[2]} | "
                     f"{r['episodes_per_s']:.1f} |")
    return "\n".join(lines)


def write_csv(path: Path, results: list[dict]) -> None:
    oracle = oracle_of(results)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "policy", "episodes", *[f"{k}_{s}" for k in TABLE_KPIS for s in ("mean", "std")],
                    "reward_vs_oracle_pct", "wall_s", "compile_s"])
        for r in results:
            ref = oracle.get(r["scenario"])
            dev = 100 * (r["reward"]["mean"] - ref) / abs(ref) if ref else ""
            w.writerow([r["scenario"], r["policy"], r["episodes"],
                        *[r[k][s] for k in TABLE_KPIS for s in ("mean", "std")], dev, r["wall_s"], r["compile_s"]])


def main(argv=None) -> int:
    args = parse_args(argv)
    env = AMoDEnv(env_config_from_args(args))
    results, t0 = [], time.perf_counter()
    for name in args.scenario:
        try:
            scenario = scenario_from_args(args, name)
        except ScenarioError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        context = registry.PolicyContext(env, scenario, args.action)
        for policy in args.policy:
            try:
                run = registry.evaluate(policy, context, args.episodes, args.batch, args.seed, args.devices)
            except (FileNotFoundError, ValueError) as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            result = {
                "scenario": name, "policy": policy, "episodes": args.episodes, "seed": args.seed,
                "batch": args.batch, "solver": args.solver, "steps": scenario.steps, "action": args.action,
                **summarize(run["per_episode"]),
                "wall_s": run["wall_s"], "compile_s": run["compile_s"], "episodes_per_s": run["episodes_per_s"],
                "per_episode": {k: v.tolist() for k, v in run["per_episode"].items()},
            }
            print(format_run(result), flush=True)
            results.append(result)
    sweep_s = time.perf_counter() - t0
    table = format_table(results)
    if len(results) > 1:
        print(f"\n{table}\n\nsweep wall-clock {sweep_s:.1f} s (compilation included)")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        doc = results[0] if len(results) == 1 else {"results": results, "table": table, "sweep_s": sweep_s}
        args.out.write_text(json.dumps(doc, indent=2))
    if args.table:
        args.table.parent.mkdir(parents=True, exist_ok=True)
        args.table.write_text(table + "\n")
    if args.csv:
        write_csv(args.csv, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
