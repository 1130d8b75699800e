"""CQL (cascaded tabular Q-learning) settings compared: why the defaults are what they are.

    python experiments/cql_study.py [--data-dir ../shared/data] [--scenario nyc4x4] [--only NAME ...]

Trains each setting below once (training seed 0 of the ``cql`` policy) and evaluates its greedy
policy on 20 held-out demand seeds (1,000,000+) paired with ED; reports the reward gain vs ED,
the share of the greedy node decisions (over the states it visits) that are not ED's split, and
the learning curve (training batches' mean episode reward, exploration included, in fifths of
the run).  Writes ``experiments/results/cql_study_<scenario>.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from amodjax.cities import load_scenario
from amodjax.core.env import AMoDEnv
from amodjax.eval.evaluation import evaluate_policy
from amodjax.policies.cql import TRAINING_SEED, CQLConfig, cql_policy, learn_cql, non_ed_share
from amodjax.policies.heuristics import equal_distribution

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = {
    "before (3k episodes, alpha 0.1, gamma 0.97)": CQLConfig(episodes=3000, alpha=0.1, gamma=0.97),
    "20k episodes, alpha 0.1, gamma 0.9": CQLConfig(episodes=20_000, alpha=0.1, gamma=0.9),
    "default (20k episodes, alpha 0.05, gamma 0.9)": CQLConfig(),
    "40k episodes, alpha 0.05, gamma 0.9": CQLConfig(episodes=40_000),
    "40k episodes, alpha 0.02, gamma 0.9": CQLConfig(episodes=40_000, alpha=0.02),
}
EVAL_EPISODES, EVAL_SEED = 20, 1_000_000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data")
    p.add_argument("--scenario", default="nyc4x4")
    p.add_argument("--only", nargs="*", choices=sorted(SETTINGS))
    args = p.parse_args()
    scenario = load_scenario(args.scenario, data_dir=args.data_dir)
    env = AMoDEnv()
    ed = evaluate_policy(env, equal_distribution, scenario, EVAL_EPISODES, EVAL_EPISODES, EVAL_SEED)
    ed_reward = float(np.mean(ed["per_episode"]["reward"]))
    rows = []
    for name, config in SETTINGS.items():
        if args.only and name not in args.only:
            continue
        t0 = time.perf_counter()
        table, curve = learn_cql(env, scenario, jax.random.fold_in(jax.random.key(TRAINING_SEED), 0), config)
        train_s = time.perf_counter() - t0
        run = evaluate_policy(env, cql_policy(table), scenario, EVAL_EPISODES, EVAL_EPISODES, EVAL_SEED)
        reward = float(np.mean(run["per_episode"]["reward"]))
        share = float(non_ed_share(env, table, scenario, jax.random.split(jax.random.key(EVAL_SEED), 8)))
        fifths = [float(c.mean()) for c in np.array_split(np.asarray(curve), 5)]
        rows.append({"setting": name, "config": config.__dict__, "train_s": train_s, "reward": reward,
                     "ed_reward": ed_reward, "gain_vs_ed_pct": 100 * (reward / ed_reward - 1),
                     "non_ed_share": share, "curve_fifths": fifths})
        print(f"{name}: {rows[-1]['gain_vs_ed_pct']:+.2f}% vs ED, non-ED decisions {share:.0%}, "
              f"{train_s:.0f} s", flush=True)
    lines = [f"CQL on {args.scenario}: greedy policy vs ED on {EVAL_EPISODES} held-out demand seeds "
             f"(ED {ed_reward:.0f}); training seed 0.", "",
             "| setting | train s | reward | vs ED | greedy decisions not ED's split | "
             "training reward by fifth of the run (exploring) |", "|---|---|---|---|---|---|"]
    for r in rows:
        curve = " / ".join(f"{c:.0f}" for c in r["curve_fifths"])
        lines.append(f"| {r['setting']} | {r['train_s']:.0f} | {r['reward']:.0f} | {r['gain_vs_ed_pct']:+.2f}% | "
                     f"{r['non_ed_share']:.0%} | {curve} |")
    out = ROOT / "experiments" / "results" / f"cql_study_{args.scenario}"
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1, default=list))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
