"""Train an A2C rebalancing policy (GCN, MLP or CNN actor-critic) on a city (``amodjax-train`` / ``train.py``).

    amodjax-train                                     # A2C-GNN on the built-in 4x4 grid city
    amodjax-train --scenario nyc4x4 --data-dir ../shared/data --episodes 16000 --out runs/nyc4
    amodjax-train --faithful ...                      # the paper's setting: batch 1, lr 1e-3

Writes into --out: ``checkpoint_last.msgpack`` and ``checkpoint_best.msgpack`` (atomic, with the
configuration), ``log.csv`` (one row per update), ``summary.json`` (timings and a final
evaluation of the trained policy against equal distribution on held-out demand seeds).
``--resume`` continues an interrupted run from its last checkpoint exactly as if it had not
been interrupted.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from amodjax.agents import checkpoint
from amodjax.agents.a2c import A2CConfig, grid_shape, make_train
from amodjax.agents.networks import KINDS
from amodjax.cli.options import add_scenario_args, env_config_from_args, scenario_from_args
from amodjax.core.env import AMoDEnv
from amodjax.core.episode import ACTION_MODES
from amodjax.core.scenario import Scenario, ScenarioError
from amodjax.eval.evaluation import evaluate_policy, summarize
from amodjax.policies.heuristics import equal_distribution

LOG_FIELDS = ["update", "episodes", "wall_s", "reward", "served_demand", "rebalancing_cost",
              "actor_loss", "critic_loss"]
FAITHFUL = dict(batch=1, actor_lr=1e-3, critic_lr=1e-3, episodes=16_000)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_args(p)
    t = p.add_argument_group("training")
    t.add_argument("--network", choices=KINDS, default=A2CConfig.network)
    t.add_argument("--episodes", type=int, help=f"training episodes (default {A2CConfig.episodes})")
    t.add_argument("--batch", type=int, help=f"episodes per update (default {A2CConfig.batch})")
    t.add_argument("--lr", type=float, help="learning rate of actor and critic")
    t.add_argument("--actor-lr", type=float)
    t.add_argument("--critic-lr", type=float)
    t.add_argument("--gamma", type=float, default=A2CConfig.gamma)
    t.add_argument("--updates-per-call", type=int, default=A2CConfig.updates_per_call,
                   help="updates per compiled call (one log/checkpoint tick)")
    t.add_argument("--faithful", action="store_true",
                   help="the paper's setting: batch 1, lr 1e-3, 16000 episodes (explicit options win)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", type=Path, default=Path("runs/a2c"), help="output directory")
    t.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint_last.msgpack")
    t.add_argument("--max-updates", type=int,
                   help="stop (with a checkpoint) after this many updates in this invocation; --resume later")
    t.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    e = p.add_argument_group("final evaluation")
    e.add_argument("--eval-episodes", type=int, default=50)
    e.add_argument("--eval-seed", type=int, default=1_000_000, help="demand seeds not used in training")
    e.add_argument("--action", choices=ACTION_MODES, default="mean",
                   help="evaluate the Dirichlet mean (default) or sampled actions (the reference)")
    return p.parse_args(argv)


def a2c_config(args: argparse.Namespace, scenario: Scenario) -> A2CConfig:
    if args.network == "cnn" and grid_shape(scenario) is None:
        raise ValueError(f"--network cnn needs a grid city; {args.scenario} is not one (use gcn or mlp)")
    base = A2CConfig(**FAITHFUL) if args.faithful else A2CConfig()
    lr = dict(actor_lr=args.lr, critic_lr=args.lr) if args.lr is not None else {}
    explicit = dict(episodes=args.episodes, batch=args.batch, actor_lr=args.actor_lr, critic_lr=args.critic_lr)
    overrides = {**lr, **{k: v for k, v in explicit.items() if v is not None}}
    return replace(base, network=args.network, gamma=args.gamma, updates_per_call=args.updates_per_call,
                   grid_shape=grid_shape(scenario) if args.network == "cnn" else None, **overrides)


def scenario_meta(args: argparse.Namespace) -> dict:
    keys = ("scenario", "data_dir", "demand_ratio", "json_hr", "json_tstep", "beta", "steps", "city_seed")
    return {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k in keys}


def _read_log(path: Path, upto: int) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return [row for row in csv.DictReader(f) if int(row["update"]) <= upto]


def _write_log(path: Path, rows: list[dict]) -> None:
    lines = [",".join(LOG_FIELDS)] + [",".join(str(r[k]) for k in LOG_FIELDS) for r in rows]
    checkpoint.atomic_write_text(path, "\n".join(lines) + "\n")


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        scenario = scenario_from_args(args)
        config = a2c_config(args, scenario)
    except (ScenarioError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    env = AMoDEnv(env_config_from_args(args))
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    meta = {"a2c": config.to_dict(), "env": env.config.to_dict(), "scenario": scenario_meta(args),
            "num_regions": scenario.num_regions, "seed": args.seed}

    agent, init, train_chunk = make_train(config, env)
    state = init(jax.random.key(args.seed), scenario)
    log_rows, best, prior_wall = [], -math.inf, 0.0
    if args.resume:
        try:
            state, saved = checkpoint.load(checkpoint.resolve(out), state)
        except FileNotFoundError as e:
            print(f"error: cannot resume: {e}", file=sys.stderr)
            return 2
        if A2CConfig.from_dict(saved["a2c"]) != config or saved["seed"] != args.seed:
            print("error: --resume with a different configuration than the checkpoint's "
                  f"({saved['a2c']}, seed {saved['seed']})", file=sys.stderr)
            return 2
        best, prior_wall = saved.get("best_reward", -math.inf), saved.get("wall_s", 0.0)
        log_rows = _read_log(out / "log.csv", int(state.update))
        print(f"resuming from update {int(state.update)} of {config.updates}")

    done = int(state.update)
    stop_at = config.updates if args.max_updates is None else min(config.updates, done + args.max_updates)
    bar = tqdm(total=config.updates, initial=done, unit="upd", disable=not args.progress, dynamic_ncols=True)
    t_start = time.perf_counter()
    first_call_s = None
    try:
        while done < stop_at:
            n = min(config.updates_per_call, stop_at - done)
            t0 = time.perf_counter()
            state, metrics = train_chunk(state, scenario, n)
            metrics = jax.tree.map(np.asarray, jax.block_until_ready(metrics))
            if first_call_s is None:  # includes the compilation
                first_call_s = time.perf_counter() - t0
            wall = prior_wall + time.perf_counter() - t_start
            for i in range(n):
                log_rows.append({"update": done + i + 1, "episodes": (done + i + 1) * config.batch,
                                 "wall_s": f"{wall:.3f}", **{k: f"{float(metrics[k][i]):.6g}" for k in LOG_FIELDS[3:]}})
            done += n
            chunk_reward = float(metrics["reward"].mean())
            meta_now = {**meta, "wall_s": wall, "best_reward": max(best, chunk_reward)}
            if chunk_reward > best:
                best = chunk_reward
                checkpoint.save(out / checkpoint.BEST, state, meta_now)
            checkpoint.save(out / checkpoint.LAST, state, meta_now)
            _write_log(out / "log.csv", log_rows)
            bar.update(n)
            bar.set_postfix(reward=f"{chunk_reward:.0f}", served=f"{float(metrics['served_demand'].mean()):.0f}",
                            reb_cost=f"{float(metrics['rebalancing_cost'].mean()):.0f}")
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted after update {done}; resume with --resume (checkpoint in {out})")
        return 130
    bar.close()
    train_wall = prior_wall + time.perf_counter() - t_start
    if done < config.updates:
        print(f"stopped after update {done} of {config.updates}; continue with --resume")
        return 0

    trained = agent.policy(state.params["actor"], args.action)
    eval_batch = min(args.eval_episodes, 50)
    ours = evaluate_policy(env, trained, scenario, args.eval_episodes, eval_batch, args.eval_seed)
    ed = evaluate_policy(env, equal_distribution, scenario, args.eval_episodes, eval_batch, args.eval_seed)
    s_ours, s_ed = summarize(ours["per_episode"]), summarize(ed["per_episode"])
    gain = 100 * (s_ours["reward"]["mean"] - s_ed["reward"]["mean"]) / abs(s_ed["reward"]["mean"])
    summary = {
        "episodes": config.episodes, "updates": config.updates, "wall_s": train_wall,
        "first_call_s": first_call_s, "episodes_per_s": config.episodes / max(train_wall, 1e-9),
        "config": meta, "final_eval": {"policy": s_ours, "ed": s_ed, "reward_gain_vs_ed_pct": gain,
                                       "episodes": args.eval_episodes, "seed": args.eval_seed,
                                       "action": args.action},
    }
    checkpoint.atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    print(f"trained {config.episodes} episodes in {train_wall:.1f} s ({summary['episodes_per_s']:.1f} episodes/s)")
    print(f"held-out evaluation ({args.eval_episodes} episodes, {args.action} action):")
    for name, s in (("A2C-" + config.network.upper(), s_ours), ("ED", s_ed)):
        print(f"  {name:<8} reward {s['reward']['mean']:10.1f}  served {s['served_demand']['mean']:8.1f}"
              f"  rebalancing cost {s['rebalancing_cost']['mean']:8.1f}")
    print(f"  reward vs ED: {gain:+.2f}%   (written to {out / 'summary.json'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
