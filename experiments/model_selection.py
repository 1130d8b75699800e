"""Which validated checkpoint to keep for a policy meant to transfer: selection rules compared on a target city.

    python experiments/model_selection.py --run RUN --target CITY [--target-run RUN2] [--data-dir DIR]

``RUN`` is a ``train.py --seeds K --keep-validated`` run (``seed_<s>/validated/checkpoint_<update>.msgpack``:
every validated policy of every seed, with ``validation.csv`` holding each validation set's gain vs ED).
Every kept policy is evaluated, unchanged, on ``CITY``, never trained on: the 50 held-out demand seeds of
the zero-shot tables (``zero_shot.EVAL_SEED``), paired with ED.  Then each selection rule picks, per
training seed, the update with the best mean validation gain over its sets:

* the cities trained on, as they are (``train.py``'s choice when it validates on nothing else);
* those and the cities reweighted (``train.py --val-demand-spread``), where the run validated on them;
* the held-out validation cities (``train.py --val-scenario``), where there are some (``train.py --val-select
  held-out`` keeps this rule's choice as ``checkpoint_best``);
* every validation set (``train.py``'s choice by default when there are several);
* the last policy;
* the target itself, an upper bound for any rule (the target's demand seeds pick the policy: not a method).

For each rule: the updates chosen, the target's gain vs ED per seed and over the seeds, and, with
``--target-run`` (policies trained on the target: their best checkpoints on the same demand), the gain
relative to them; and the rank correlation over every kept policy between the rule's validation score and
the gain on the target.  Writes ``experiments/results/model_selection_<run>_on_<target>.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import rankdata
from zero_shot import EVAL_EPISODES, EVAL_SEED, RESULTS, evaluate_on, gain, spread

from amodjax.agents import checkpoint
from amodjax.agents.a2c import A2C, check_compatible
from amodjax.cities import load_scenario
from amodjax.cli.train import VALIDATED, make_rollouts
from amodjax.core.env import AMoDEnv, EnvConfig
from amodjax.core.episode import episode_keys
from amodjax.core.scenario import ScenarioError

RULES = {  # name -> how the tables describe it
    "trained": "the cities trained on, as they are (default without other sets)",
    "reweighted": "the cities trained on, as they are and reweighted (`--val-demand-spread`)",
    "held_out": "the held-out validation cities (`--val-scenario`; `--val-select held-out`)",
    "all": "every validation set (default with several)",
    "last": "the last policy",
    "oracle": "the target itself (an upper bound, not a method)",
}


def kept_policies(seed_dir: Path) -> tuple[list[int], dict[str, np.ndarray]]:
    """(updates, {validation set: gain vs ED per update}) of one seed's validations, each with its kept policy."""
    with (seed_dir / "validation.csv").open() as f:
        rows = list(csv.DictReader(f))
    updates = [int(r["update"]) for r in rows]
    missing = [u for u in updates if not (seed_dir / VALIDATED / f"checkpoint_{u}.msgpack").exists()]
    if missing:
        raise FileNotFoundError(f"{seed_dir} has no kept policy of update {missing[0]}: train with --keep-validated")
    sets = [c.split(":", 1)[1] for c in rows[0] if c.startswith("gain_vs_ed_pct:")]
    if not sets:  # one validation set: the city trained on
        return updates, {"": np.array([float(r["gain_vs_ed_pct"]) for r in rows])}
    return updates, {s: np.array([float(r[f"gain_vs_ed_pct:{s}"]) for r in rows]) for s in sets}


def rule_sets(meta: dict, sets: list[str]) -> dict[str, list[str]]:
    """The validation sets each rule averages, for the rules this run can apply."""
    held_out = meta["validation"].get("scenarios", [])
    trained = [s for s in sets if s not in held_out and not s.endswith("~reweighted")]
    rules = {"trained": trained}
    if any(s.endswith("~reweighted") for s in sets):
        rules["reweighted"] = [s for s in sets if s not in held_out]
    if held_out:
        rules["held_out"] = held_out
    if all(sorted(sets) != sorted(chosen) for chosen in rules.values()):
        rules["all"] = sets
    return rules


def on_target(file: Path, target):
    """``gains(files) -> (K,)``: the gain vs ED (%) on ``target`` of checkpoints of ``file``'s run (one
    configuration), on the zero-shot tables' demand seeds, K policies in one batch; one compilation for all."""
    meta = checkpoint.load_meta(file)
    env = AMoDEnv(EnvConfig.from_dict(meta["env"]))
    agent = A2C(check_compatible(meta, env, target, str(file)), env)
    template = agent.init(jax.random.key(0), target).params
    policies, ed = make_rollouts(agent, env)
    keys = episode_keys(EVAL_SEED, EVAL_EPISODES)
    ed_reward = float(np.asarray(ed(keys, target)["reward"]).mean())

    def gains(files: list[Path]) -> np.ndarray:
        actors = [checkpoint.load_params(f, template)["actor"] for f in files]
        rewards = policies(jax.tree.map(lambda *x: jnp.stack(x), *actors), keys, target, "mean")["reward"]
        return gain(np.asarray(rewards).mean(1), ed_reward)

    return gains, ed_reward


def rank_correlation(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rho, tied values sharing their mean rank; NaN where either side is constant (every validation
    score tied: no ranking to correlate)."""
    rx, ry = rankdata(x), rankdata(y)
    if np.ptp(rx) == 0 or np.ptp(ry) == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a train.py --seeds K --keep-validated run")
    p.add_argument("--target", required=True, help="the city the policies are applied to (never trained on)")
    p.add_argument("--target-run", type=Path, help="policies trained on the target (seed_<s>/), for the gap to them")
    p.add_argument("--data-dir", type=Path, default=Path("../shared/data"))
    p.add_argument("--name", help="results file name (default model_selection_<run>_on_<target>)")
    p.add_argument("--results-dir", type=Path, default=RESULTS, help="where the .md and .json go")
    args = p.parse_args()
    start = time.perf_counter()
    if not args.run.is_dir():
        p.error(f"--run {args.run} is not a directory")
    seed_dirs = checkpoint.seed_runs(args.run)
    if len(seed_dirs) < 2:
        p.error(f"{args.run} holds no run of several seeds (seed_<s>/): train with --seeds K >= 2")
    if unfinished := [d for d in seed_dirs if not (d / "summary.json").is_file()]:
        p.error(f"{unfinished[0]} has no summary.json: the run is not finished (train.py --resume finishes it)")
    summary = json.loads((seed_dirs[0] / "summary.json").read_text())
    if args.target in summary["cities"] or args.target in summary["config"]["validation"].get("scenarios", []):
        p.error(f"--target {args.target} was trained or validated on: pick a city the run never saw")
    if args.target_run is not None:  # before the evaluations, not after them
        target_seeds = checkpoint.seed_runs(args.target_run)
        if not target_seeds or any(not (d / "summary.json").is_file() for d in target_seeds):
            p.error(f"--target-run {args.target_run} holds no finished run of seeds (seed_<s>/summary.json)")
        trained_on = json.loads((target_seeds[0] / "summary.json").read_text()).get("cities")
        if trained_on is not None and trained_on != [args.target]:
            p.error(f"--target-run {args.target_run} was trained on {' '.join(trained_on)}, not on the target "
                    f"{args.target}")
    try:
        target = load_scenario(args.target, data_dir=args.data_dir)
    except ScenarioError as e:
        p.error(f"--target: {e}")
    try:
        kept = [(d, *kept_policies(d)) for d in seed_dirs]
    except FileNotFoundError as e:
        p.error(str(e))
    gains, ed_reward = on_target(seed_dirs[0] / VALIDATED / f"checkpoint_{kept[0][1][0]}.msgpack", target)
    per_seed = [{"seed": int(d.name.split("_")[1]), "updates": updates, "validation": val,
                 "target_gain": gains([d / VALIDATED / f"checkpoint_{u}.msgpack" for u in updates])}
                for d, updates, val in kept]
    meta = summary["config"]
    rules = rule_sets(meta, list(per_seed[0]["validation"]))
    scores = {}  # rule -> per seed (updates,) score
    for rule, sets in rules.items():
        scores[rule] = [np.mean([s["validation"][v] for v in sets], 0) for s in per_seed]
    reference = None
    if args.target_run is not None:
        seeds = len(target_seeds)  # as many as that run has
        got = evaluate_on(args.target, {"target": args.target_run}, seeds, args.data_dir,
                          args.run / f"target_run_on_{args.target}.json")
        reference = float(gain(got["target"], got["ed"]).mean())

    table = {}
    for rule in RULES:
        if rule in scores:
            picks = [int(np.argmax(sc)) for sc in scores[rule]]
        elif rule == "last":
            picks = [len(s["updates"]) - 1 for s in per_seed]
        elif rule == "oracle":
            picks = [int(np.argmax(s["target_gain"])) for s in per_seed]
        else:
            continue
        g = np.array([s["target_gain"][i] for s, i in zip(per_seed, picks, strict=True)])
        row = {"updates": [s["updates"][i] for s, i in zip(per_seed, picks, strict=True)],
               "target_gain_pct": g.tolist(), "mean": float(g.mean()), "std": float(g.std(ddof=1))}
        if rule in scores:
            rho = rank_correlation(np.concatenate(scores[rule]), np.concatenate([s["target_gain"] for s in per_seed]))
            row["rank_correlation"] = None if np.isnan(rho) else rho  # (None: tied scores, no ranking)
            row["sets"] = rules[rule]
        if reference is not None:
            row["vs_target_trained_pct"] = float(100 * ((1 + g.mean() / 100) / (1 + reference / 100) - 1))
        table[rule] = row

    name = args.name or f"model_selection_{args.run.name}_on_{args.target}"
    runtime = time.perf_counter() - start
    out = {"run": str(args.run), "target": args.target, "ed_reward": ed_reward, "episodes": EVAL_EPISODES,
           "seed": EVAL_SEED, "target_trained_gain_pct": reference, "rules": table, "runtime_s": runtime,
           "per_seed": [{"seed": s["seed"], "updates": s["updates"], "target_gain_pct": s["target_gain"].tolist(),
                         "validation_gain_pct": {k: v.tolist() for k, v in s["validation"].items()}}
                        for s in per_seed]}
    args.results_dir.mkdir(parents=True, exist_ok=True)
    (args.results_dir / f"{name}.json").write_text(json.dumps(out, indent=2))
    trained = ", ".join(summary["cities"])
    lines = [f"# Model selection for transfer: {trained} -> {args.target}", "",
             f"Every validated policy of `{args.run}` ({len(seed_dirs)} training seeds, {len(per_seed[0]['updates'])} "
             f"validations each) on {args.target}, never trained on: {EVAL_EPISODES} held-out demand seeds "
             f"(seed {EVAL_SEED}), paired with ED (reward {ed_reward:.1f}). Each rule picks, per training seed, the "
             "update with the best mean validation gain vs ED over its validation sets."
             + (f" Policies trained on {args.target} (`{args.target_run}`): {reference:+.2f}% vs ED." if reference
                is not None else ""), "",
             "| rule | updates picked | on the target vs ED (per seed) | over the seeds | "
             + ("vs target-trained | " if reference is not None else "") + "rank correlation, validation vs target |",
             "|---|---|---|---|" + ("---|" if reference is not None else "") + "---|"]
    for rule, row in table.items():
        lines.append(f"| {RULES[rule]} | {', '.join(map(str, row['updates']))} | "
                     f"{', '.join(f'{x:+.2f}' for x in row['target_gain_pct'])} | "
                     f"{spread(np.array(row['target_gain_pct']))} | "
                     + (f"{row['vs_target_trained_pct']:+.2f}% | " if reference is not None else "")
                     + (f"{row['rank_correlation']:+.2f} |" if row.get("rank_correlation") is not None else "- |"))
    a2c, validation = meta["a2c"], meta["validation"]
    lines += ["", f"The run: {summary['episodes']:,} episodes per seed on {trained}, features "
              f"`{meta['env']['features']}`, returns `{a2c['returns']}`, demand spread {a2c['demand_spread']:g}; "
              "validated every "
              f"{validation['every']} updates on {validation['episodes']} demand seeds per set. Validation sets: "
              f"{', '.join(per_seed[0]['validation']) or 'the city trained on'}.", "",
              f"Runtime {runtime / 60:.1f} min on the 2-core CPU machine (`python experiments/model_selection.py "
              f"--run {args.run} --target {args.target}"
              + (f" --target-run {args.target_run}" if args.target_run else "") + "`)."]
    (args.results_dir / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
