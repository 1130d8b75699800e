"""CQL (cascaded tabular Q-learning) settings compared: why the defaults are what they are.

    python experiments/cql_study.py [--data-dir ../shared/data] [--scenario nyc_brooklyn] [--only NAME ...]

(``experiments/results/cql_study_nyc4x4.md`` is ``--scenario nyc4x4 --only`` the first four
settings, the step size and horizon study; ``cql_study_nyc_brooklyn.md`` the last five.)

The settings differ in the step reward each node learns from (``CQLConfig.credit``: the
environment's global reward, the next step's, or each node's own regions' profit) and in which
table is the result (the last, or the best of 20 validations on separate demand seeds).

Trains each setting below with training seeds 0 .. K-1 (those of ``cql:EPISODES:SEED``) and
evaluates each greedy policy on 20 held-out demand seeds (1,000,000+) paired with ED; reports the
reward gain vs ED (mean ± std over the training seeds), the share of the greedy node decisions
(over the states it visits) that are not ED's split, and the learning curve (training batches'
mean episode reward, exploration included, in fifths of the run, mean over seeds).
Writes ``experiments/results/cql_study_<scenario>.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np
from zero_shot import seeds_arg

from amodjax.cities import load_scenario
from amodjax.core.env import AMoDEnv
from amodjax.core.scenario import ScenarioError
from amodjax.eval.evaluation import evaluate_policy
from amodjax.policies.cql import TRAINING_SEED, CQLConfig, cql_policy, learn_cql, non_ed_share
from amodjax.policies.heuristics import equal_distribution

ROOT = Path(__file__).resolve().parents[1]
OLD = dict(credit="global", validations=0)  # how every node learned before: the environment's reward, the last table
SETTINGS = {  # 20k episodes, alpha 0.05, gamma 0.9 (the defaults) unless named
    "before (3k episodes, alpha 0.1, gamma 0.97)": CQLConfig(episodes=3000, alpha=0.1, gamma=0.97, **OLD),
    "20k episodes, alpha 0.1, gamma 0.9": CQLConfig(alpha=0.1, **OLD),
    "20k episodes, alpha 0.02, gamma 0.9": CQLConfig(alpha=0.02, **OLD),
    "global reward, last table (the previous default)": CQLConfig(**OLD),
    "next-step reward, last table": CQLConfig(credit="next", validations=0),
    "local reward, last table": CQLConfig(credit="local", validations=0),
    "global reward, best of 20 validations": CQLConfig(credit="global"),
    "default (local reward, best of 20 validations)": CQLConfig(),
}
EVAL_EPISODES, EVAL_SEED = 20, 1_000_000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data")
    p.add_argument("--scenario", default="nyc_brooklyn")
    p.add_argument("--seeds", type=seeds_arg, default=3)
    p.add_argument("--only", nargs="+", choices=sorted(SETTINGS), help="these settings only (default: all)")
    args = p.parse_args()
    if "/" in args.scenario or args.scenario.endswith(".json"):  # it names the results file
        p.error(f"--scenario {args.scenario}: the results are named by the city, so a preset or synthetic name")
    try:
        scenario = load_scenario(args.scenario, data_dir=args.data_dir)
    except ScenarioError as e:
        p.error(f"--scenario: {e}")
    env = AMoDEnv()
    ed = evaluate_policy(env, equal_distribution, scenario, EVAL_EPISODES, EVAL_EPISODES, EVAL_SEED)
    ed_reward = float(np.mean(ed["per_episode"]["reward"]))
    rows = []
    for name, config in SETTINGS.items():
        if args.only and name not in args.only:
            continue
        gains, shares, curves, train_s = [], [], [], 0.0
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            table, curve = jax.block_until_ready(
                learn_cql(env, scenario, jax.random.fold_in(jax.random.key(TRAINING_SEED), seed), config))
            train_s += time.perf_counter() - t0
            run = evaluate_policy(env, cql_policy(table), scenario, EVAL_EPISODES, EVAL_EPISODES, EVAL_SEED)
            gains.append(100 * (float(np.mean(run["per_episode"]["reward"])) / ed_reward - 1))
            shares.append(float(non_ed_share(env, table, scenario, jax.random.split(jax.random.key(EVAL_SEED), 8))))
            curves.append([float(c.mean()) for c in np.array_split(np.asarray(curve), 5)])
            print(f"{name}, seed {seed}: {gains[-1]:+.2f}% vs ED, non-ED decisions {shares[-1]:.0%}", flush=True)
        rows.append({"setting": name, "config": config.__dict__, "train_s_per_seed": train_s / args.seeds,
                     "ed_reward": ed_reward, "gain_vs_ed_pct": gains, "non_ed_share": shares,
                     "curve_fifths": np.mean(curves, 0).tolist()})
    lines = [f"CQL on {args.scenario}: greedy policy vs ED (reward {ed_reward:.0f}) on {EVAL_EPISODES} held-out "
             f"demand seeds, paired; training seeds 0-{args.seeds - 1}.", "",
             "| setting | train s per seed | vs ED, mean ± std over seeds (each seed) | "
             "greedy decisions not ED's split | training reward by fifth of the run (exploring) |",
             "|---|---|---|---|---|"]
    for r in rows:
        g = np.asarray(r["gain_vs_ed_pct"])
        each = ", ".join(f"{x:+.1f}" for x in g)
        curve = " / ".join(f"{c:.0f}" for c in r["curve_fifths"])
        lines.append(f"| {r['setting']} | {r['train_s_per_seed']:.0f} | {g.mean():+.2f}% ± {g.std(ddof=1):.2f} "
                     f"({each}) | {np.mean(r['non_ed_share']):.0%} | {curve} |")
    out = ROOT / "experiments" / "results" / f"cql_study_{args.scenario}"
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1, default=list))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
