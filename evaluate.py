"""Evaluate a rebalancing policy on a city: many episodes, vmapped, compiled once.

    python evaluate.py --scenario grid4x4 --policy ed --episodes 100 --batch 50 --seed 0 --out ed.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from amodjax.a2c import policy_from_checkpoint
from amodjax.cli import add_scenario_args, env_config_from_args, scenario_from_args
from amodjax.env import AMoDEnv
from amodjax.evaluation import evaluate_policy, summarize
from amodjax.policies import BASELINES
from amodjax.scenario import ScenarioError


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def policy_name(text: str) -> str:
    if text in BASELINES or (text.startswith("checkpoint:") and len(text) > len("checkpoint:")):
        return text
    known = ", ".join(sorted(BASELINES))
    raise argparse.ArgumentTypeError(f"unknown policy {text!r} (choose {known} or checkpoint:PATH)")


def make_policy(name: str, env: AMoDEnv, scenario, action: str):
    """A policy function for a baseline name or ``checkpoint:PATH``."""
    if name in BASELINES:
        return BASELINES[name]
    return policy_from_checkpoint(name.removeprefix("checkpoint:"), env, scenario, action)[0]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_args(p)
    p.add_argument("--policy", default="ed", type=policy_name,
                   help="ed (equal distribution), none (no rebalancing), or checkpoint:PATH "
                        "(a run directory of train.py or a checkpoint file)")
    p.add_argument("--action", choices=("mean", "sample"), default="mean",
                   help="for checkpoint policies: Dirichlet mean (default) or sampled actions (the reference)")
    p.add_argument("--episodes", type=positive_int, default=100)
    p.add_argument("--batch", type=positive_int, default=100, help="episodes per vmapped batch")
    p.add_argument("--seed", type=int, default=0, help="seed of the demand draws (episode i uses fold_in(seed, i))")
    p.add_argument("--out", type=Path, help="write the results as JSON here")
    return p.parse_args(argv)


def format_table(result: dict) -> str:
    rows = [("KPI (per episode)", "mean", "std")]
    for k in ("reward", "served_demand", "requests", "revenue", "trip_cost", "rebalancing_cost"):
        rows.append((k, f"{result[k]['mean']:.1f}", f"{result[k]['std']:.1f}"))
    width = max(len(r[0]) for r in rows)
    r = result
    lines = [f"{r['scenario']} | policy {r['policy']} | {r['episodes']} episodes | seed {r['seed']}"]
    lines += [f"  {a:<{width}}  {b:>12}  {c:>10}" for a, b, c in rows]
    lines.append(f"  {r['episodes_per_s']:.1f} episodes/s (wall {r['wall_s']:.2f} s, compile {r['compile_s']:.1f} s)")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        scenario = scenario_from_args(args)
    except ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    env = AMoDEnv(env_config_from_args(args))
    try:
        policy = make_policy(args.policy, env, scenario, args.action)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    run = evaluate_policy(env, policy, scenario, args.episodes, args.batch, args.seed)
    result = {
        "scenario": args.scenario, "policy": args.policy, "episodes": args.episodes, "seed": args.seed,
        "batch": args.batch, "solver": args.solver, "steps": scenario.steps, "action": args.action,
        **summarize(run["per_episode"]),
        "wall_s": run["wall_s"], "compile_s": run["compile_s"], "episodes_per_s": run["episodes_per_s"],
        "per_episode": {k: v.tolist() for k, v in run["per_episode"].items()},
    }
    print(format_table(result))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
