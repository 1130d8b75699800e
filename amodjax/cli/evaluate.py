"""Evaluate rebalancing policies on cities (``amodjax-evaluate`` / ``evaluate.py``): many episodes, vmapped.

Each (policy, scenario) pair is compiled once.  Single run (the stable contract):

    python evaluate.py --scenario grid4x4 --policy ed --episodes 100 --batch 50 --seed 0 --out ed.json

Sweep (several policies x several scenarios, paired on the same demand draws per seed), with a
paper-style table (reward with % deviation from the oracle, served demand, rebalancing cost):

    python evaluate.py --scenario nyc4x4 nyc_brooklyn --data-dir DIR --policy ed none mpc checkpoint:runs/x \\
        --episodes 50 --out sweep.json --table sweep.md --csv sweep.csv
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from amodjax import distributed
from amodjax.cli.options import (
    add_scenario_args,
    env_config_from_args,
    explicit_env_options,
    positive_int,
    scenario_from_args,
    seed_arg,
)
from amodjax.configs import differences
from amodjax.core.env import AMoDEnv, EnvConfig
from amodjax.core.episode import ACTION_MODES
from amodjax.core.scenario import ScenarioError
from amodjax.eval.evaluation import episode_sharding, summarize
from amodjax.eval.tables import csv_text, format_run, format_table
from amodjax.io import atomic_write_text, check_writable
from amodjax.policies import registry, trained
from amodjax.policies.trained import trained_env_config


def policy_name(text: str) -> str:
    try:
        return registry.check_name(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_args(p)
    p.set_defaults(scenario=["grid4x4"])
    for action in p._actions:  # --scenario takes one or more names here
        if action.dest == "scenario":
            action.nargs = "+"
    p.add_argument("--policy", nargs="+", default=["ed"], type=policy_name,
                   help=f"one or more of {', '.join(n for n in registry.names() if n != 'checkpoint')}, "
                        "checkpoint:PATH (a train.py run directory or checkpoint file; a run of several seeds gives "
                        "one policy per seed); mpc:H sets the MPC horizon")
    p.add_argument("--action", choices=ACTION_MODES, default="mean",
                   help="for checkpoint policies: Dirichlet mean (default) or sampled actions (the reference)")
    p.add_argument("--episodes", type=positive_int, default=100, help="episodes (= demand seeds) per policy")
    p.add_argument("--batch", type=positive_int, default=100, help="episodes per vmapped batch")
    p.add_argument("--seed", type=seed_arg, default=0,
                   help="seed of the demand draws (episode i uses fold_in(seed, i))")
    p.add_argument("--devices", type=int, default=None,
                   help="shard each batch over this many JAX devices (default: all that JAX sees)")
    p.add_argument("--no-progress", dest="progress", action="store_false",
                   help="as train.py's, for scripts that pass both the same options: evaluate.py draws no progress "
                        "bar (it prints one line per evaluation)")
    p.add_argument("--out", type=Path, help="write the results as JSON here")
    p.add_argument("--table", type=Path, help="write the markdown table here")
    p.add_argument("--csv", type=Path, help="write one CSV row per (scenario, policy) here")
    distributed.add_args(p)
    return p.parse_args(argv)


def sweep_env_config(args: argparse.Namespace) -> EnvConfig:
    """The environment every policy of the sweep runs in (so that their rows are paired).

    With checkpoints in the sweep it is theirs (they must agree): a policy is evaluated in the
    environment it was trained in, and an option given on the command line that contradicts
    it is an error naming the field.  ``--solver`` is the exception: the policy's networks do not
    depend on how its desired counts are reached, so any backend may evaluate it (the exact ones
    reach the same costs; ties between equally cheap flows may differ).  Without checkpoints, it
    is the defaults plus the options given.
    """
    trained = {p: c for p in args.policy if (c := trained_env_config(p)) is not None}
    if not trained:
        return env_config_from_args(args)
    (first, base), *others = trained.items()
    for name, config in others:
        diff = [d for d in base.differences(config) if args.solver is None or not d.startswith("solver.")]
        if diff:
            raise ValueError(f"{first} and {name} were trained in different environments ({'; '.join(diff)}): "
                             "evaluate them in separate runs" + ("" if args.solver else " (or name a --solver)"))
    explicit = [k for k in explicit_env_options(args) if k != "solver"]
    asked = env_config_from_args(args, base)
    conflicts = differences({k: base.to_dict()[k] for k in explicit}, {k: asked.to_dict()[k] for k in explicit})
    if conflicts:
        raise ValueError(f"{first} was trained in another environment than the options ask for (trained vs asked): "
                         f"{'; '.join(conflicts)}; leave the option out to evaluate in the checkpoint's environment")
    return asked  # the checkpoints' environment, with the --solver asked for


def main(argv=None) -> int:
    args = distributed.parse_args_together(parse_args, argv)
    try:  # the environment, every scenario and output path are checked before the first episode
        distributed.initialize(args)
        distributed.check_same_options(args, unread=("out", "table", "csv"))  # process 0 alone writes
        episode_sharding(args.devices)  # a count of devices JAX does not see is refused before any work
        args.policy = trained.per_seed(args.policy)  # checkpoint:RUN of a --seeds K run: each seed's policy
        for what, names in (("--policy", args.policy), ("--scenario", args.scenario)):
            names = [os.path.normpath(n) for n in names]  # checkpoint:RUN and checkpoint:RUN/ are one policy
            twice = sorted({n for n in names if names.count(n) > 1})
            if twice:
                raise ValueError(f"{what} lists {', '.join(twice)} more than once")
        if args.action == "sample" and not any(registry.follows_action(p) for p in args.policy):
            raise ValueError(f"--action {args.action} changes only checkpoint policies (their Dirichlet draws); "
                             f"none of --policy {' '.join(args.policy)} is one")
        env = AMoDEnv(sweep_env_config(args))
        scenarios = {name: scenario_from_args(args, name) for name in args.scenario}
        for scenario in scenarios.values():  # a checkpoint that fits the first city but not a later one
            for policy in args.policy:
                trained.check_fits(policy, env, scenario)
        for path, what in ((args.out, "--out"), (args.table, "--table"), (args.csv, "--csv")):
            if path is not None and distributed.is_main():
                check_writable(path, what)
        error = None
    except distributed.RefusedElsewhere as e:  # nothing more to agree on
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (ScenarioError, ValueError, FileNotFoundError) as e:
        error = e
    if not distributed.all_agree(error is None):  # in a multi-process run, all processes start or none
        print(f"error: {error}" if error else "error: another process refused the run (see its output)",
              file=sys.stderr)
        return 2
    main_process = distributed.is_main()  # the others compute their share and print or write nothing
    if env.config != env_config_from_args(args) and main_process:
        print(f"environment of the checkpoint(s): {'; '.join(EnvConfig().differences(env.config))} "
              "(default vs used)", flush=True)
    results, t0 = [], time.perf_counter()
    for name, scenario in scenarios.items():
        context = registry.PolicyContext(env, scenario, args.action)
        for policy in args.policy:
            try:
                run = registry.evaluate(policy, context, args.episodes, args.batch, args.seed, args.devices)
            except (FileNotFoundError, ValueError) as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            except KeyboardInterrupt:  # Ctrl-C: what finished is printed above; no file is written
                print(f"\ninterrupted at {policy} on {name} ({len(results)} of "
                      f"{len(scenarios) * len(args.policy)} evaluations done): nothing written", file=sys.stderr)
                return 130
            result = {
                "scenario": name, "policy": policy, "episodes": args.episodes, "seed": args.seed,
                "batch": run["batch"], "solver": env.config.solver.backend, "steps": scenario.steps,
                "action": args.action if registry.follows_action(policy) else None, "env": env.config.to_dict(),
                **summarize(run["per_episode"]),
                "wall_s": run["wall_s"], "compile_s": run["compile_s"], "episodes_per_s": run["episodes_per_s"],
                "per_episode": {k: v.tolist() for k, v in run["per_episode"].items()},
            }
            if main_process:
                print(format_run(result), flush=True)
            results.append(result)
    sweep_s = time.perf_counter() - t0
    if not main_process:
        return 0
    table = format_table(results)
    if len(results) > 1:
        print(f"\n{table}\n\nsweep wall-clock {sweep_s:.1f} s (compilation included)")
    if args.out:
        doc = results[0] if len(results) == 1 else {"results": results, "table": table, "sweep_s": sweep_s}
        atomic_write_text(args.out, json.dumps(doc, indent=2))
    if args.table:
        atomic_write_text(args.table, table + "\n")
    if args.csv:
        atomic_write_text(args.csv, csv_text(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
