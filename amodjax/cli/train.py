"""Train an A2C rebalancing policy (GCN, MLP or CNN actor-critic) on a city (``amodjax-train`` / ``train.py``).

    amodjax-train                                     # A2C-GNN on the built-in 4x4 grid city
    amodjax-train --scenario nyc4x4 --data-dir ../shared/data --episodes 16000 --out runs/nyc4
    amodjax-train --seeds 5 ...                       # seeds 0-4 trained together in one compiled run
    amodjax-train --faithful ...                      # the paper's algorithm: batch 1, lr 1e-3, no stabilisers
    amodjax-train --scenario nyc_brooklyn chicago grid4x4 --data-dir DIR --features scale-free --batch 6 ...
                                                      # one policy on several cities at once

Writes into --out (with several seeds: into ``--out/seed_<s>/`` each, plus an across-seed
``summary.json`` in --out): ``checkpoint_last.msgpack`` and ``checkpoint_best.msgpack`` (atomic,
with the whole configuration), ``log.csv`` (one row per update: reward, losses, gradient norms,
concentration statistics, entropy, advantage scale, share of sanitised actions),
``validation.csv`` and ``summary.json`` (timings, the validation history and a final evaluation
of the best and the last checkpoint against equal distribution on held-out demand seeds).

Several cities (``--scenario A B ...``: presets, files and synthetic cities, mixed; one
episode length): they are padded to a common number of regions and stacked, and episode ``i``
of update ``u`` runs on city ``(u * batch + i) mod C`` (round-robin: equal shares), all under one
compiled function.  ``log.csv`` gains a ``reward:<city>`` column per city (``nan`` in an update with
no episode of that city, when ``--batch`` is smaller than the number of cities), ``validation.csv`` a
``gain_vs_ed_pct:<city>`` column; validations are scored by the mean over the cities of the
reward gain vs ED, and ``summary.json``'s ``final_eval.by_city`` holds each city's evaluation.

Model selection: every ``--val-every`` updates the policy's mean action is evaluated on fixed
validation demand seeds (disjoint from training and from the final evaluation), paired with ED;
``checkpoint_best`` is the best validated policy, and ``checkpoint:RUN_DIR`` loads it.
``--val-demand-spread S`` adds each city with its demand reweighted (fixed factors per validation
episode, :func:`amodjax.core.augment.reweight_demand`) to the validation sets the gain is averaged over,
``--val-scenario C ...`` cities that are not trained on (``--val-select held-out``: the best checkpoint is
the best on those cities alone, for a policy meant to run on cities it never saw); ``--keep-validated`` keeps
every validated policy (``validated/checkpoint_<update>.msgpack``), to compare selection rules afterwards.
``--resume`` continues an interrupted run from its last checkpoint exactly as if it had not
been interrupted (log, validations and best checkpoint included).  Ctrl-C stops a run at its next
checkpoint and names its update (a second Ctrl-C stops it at once; :mod:`amodjax.cli.interrupt`).
``--init CHECKPOINT`` starts from a trained policy's networks instead of random ones (fine-tuning, or a
curriculum: a policy trained on a small city continued on larger ones); the run's checkpoints record
where it started.

Devices and hosts: an update's episodes are spread over every device JAX sees (``--devices``
limits them) and, with ``--coordinator/--num-processes/--process-id`` (or ``JAX_*`` variables, or
``srun``), over several processes; process 0 alone writes files (README: "Many devices, many hosts").
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from amodjax import distributed
from amodjax.agents import checkpoint
from amodjax.agents.a2c import A2C, DEMAND_STREAM, RETURNS, A2CConfig, grid_shape, make_train
from amodjax.agents.networks import KINDS
from amodjax.cli.interrupt import StopRequest
from amodjax.cli.options import add_scenario_args, env_config_from_args, scenario_from_args, seed_arg
from amodjax.configs import differences
from amodjax.core.augment import check_spread, reweight_demand, with_headroom
from amodjax.core.env import AMoDEnv, EnvConfig
from amodjax.core.episode import ACTION_MODES, batch_rollout, episode_keys, episode_totals, seed_key
from amodjax.core.scenario import Scenario, ScenarioError, city, stack
from amodjax.eval.evaluation import episode_sharding, summarize
from amodjax.io import atomic_write_text, check_directory_writable
from amodjax.policies.heuristics import equal_distribution

LOG_FIELDS = ["update", "episodes", "wall_s", "reward", "served_demand", "rebalancing_cost", "actor_loss",
              "critic_loss", "actor_grad_norm", "critic_grad_norm", "conc_min", "conc_max", "conc_sum", "entropy",
              "adv_std", "adv_absmax", "log_prob_min", "sanitised_share"]
VAL_FIELDS = ["update", "episodes", "reward", "ed_reward", "gain_vs_ed_pct"]
VAL_SELECT = ("all", "held-out")  # --val-select: the validation sets that score a checkpoint
VALIDATIONS_PER_RUN = 20  # default --val-every: about this many validations over a run


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_args(p)
    for action in p._actions:  # --scenario takes one or more cities: one policy trained on all of them
        if action.dest == "scenario":
            action.nargs, action.default = "+", ["grid4x4"]
    t = p.add_argument_group("training")
    t.add_argument("--network", choices=KINDS, default=A2CConfig.network)
    t.add_argument("--episodes", type=int, help=f"training episodes per seed (default {A2CConfig.episodes})")
    t.add_argument("--batch", type=int, help=f"episodes per update (default {A2CConfig.batch})")
    t.add_argument("--lr", type=float, help="learning rate of actor and critic")
    t.add_argument("--actor-lr", type=float)
    t.add_argument("--critic-lr", type=float)
    t.add_argument("--gamma", type=float, default=A2CConfig.gamma)
    t.add_argument("--min-concentration", type=float,
                   help=f"added to the actor's concentrations (default {A2CConfig.min_concentration}; faithful 0)")
    t.add_argument("--max-grad-norm", type=float, help="clip each network's global gradient norm (default: no clip)")
    t.add_argument("--entropy-coef", type=float, help="entropy bonus of the actor loss (default 0)")
    t.add_argument("--final-lr-fraction", type=float,
                   help="actor and critic learning rates fall linearly from their set values (--lr, --actor-lr, "
                        "--critic-lr) to this fraction of them at the run's last update; in [0, 1] (default 1: "
                        "constant)")
    t.add_argument("--returns", choices=RETURNS,
                   help="standardise the discounted returns (the critic's targets) within each episode, as the "
                        "reference (default), or over every step of the update's batch; 'ed': as 'batch', of the "
                        "rewards minus ED's on the same demand draw (an extra ED rollout per episode)")
    t.add_argument("--demand-spread", type=float,
                   help="reweight each training episode's demand by random origin and destination factors, "
                        "log-normal with this sd (amodjax.core.augment; validation and evaluation see the "
                        "city itself). Default 0: the city as it is")
    t.add_argument("--demand-volume", type=float,
                   help="scale each training episode's whole demand by a random log-normal factor with this sd "
                        "(clipped at 2 sd; with or without --demand-spread), so the fleet meets more or fewer "
                        "requests than in its city. Default 0")
    t.add_argument("--ed-start", action=argparse.BooleanOptionalAction,
                   help="MLP/CNN actors start at equal distribution's mean action (default; faithful: no; "
                        "ignored by gcn)")
    t.add_argument("--updates-per-call", type=int, default=A2CConfig.updates_per_call,
                   help="updates per compiled call (one log/checkpoint tick)")
    t.add_argument("--faithful", action="store_true",
                   help="the paper's algorithm: batch 1, lr 1e-3, 16000 episodes, none of the default's "
                        "stabilisers (explicit options win)")
    t.add_argument("--seed", type=seed_arg, nargs="+",
                   help="training seed(s) (default 0); several seeds train together in one compiled, vmapped run")
    t.add_argument("--seeds", type=int, help="train seeds 0 .. K-1 together (instead of --seed)")
    t.add_argument("--devices", type=int, default=None,
                   help="spread each update's episodes over this many JAX devices (default: all that JAX sees "
                        "if the batch splits evenly over them, else 1)")
    t.add_argument("--out", type=Path, default=Path("runs/a2c"), help="output directory")
    t.add_argument("--init", type=Path, metavar="CHECKPOINT",
                   help="start from this checkpoint's networks (fine-tuning; the optimiser starts afresh): a "
                        "checkpoint file or a run directory (its best); a run of several seeds gives seed s its "
                        "seed_<s>. The GCN's parameters fit any city; features must match")
    t.add_argument("--resume", action="store_true",
                   help="continue from the last checkpoint(s) in OUT; give the run's other options again, as first "
                        "typed (a different configuration is refused, naming what differs)")
    t.add_argument("--overwrite", action="store_true", help="start afresh in an OUT that holds a run (deletes it)")
    t.add_argument("--max-updates", type=int,
                   help="stop (with a checkpoint) after this many updates in this invocation; --resume later")
    t.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    v = p.add_argument_group("validation (picks checkpoint_best)")
    v.add_argument("--val-every", type=int,
                   help=f"updates between validations, a multiple of --updates-per-call (default: about "
                        f"{VALIDATIONS_PER_RUN} per run)")
    v.add_argument("--val-episodes", type=int, default=16, help="validation episodes (fixed demand seeds)")
    v.add_argument("--val-seed", type=seed_arg, default=2_000_000, help="validation demand seeds (not trained on)")
    v.add_argument("--val-demand-spread", type=float, default=0.0,
                   help="also validate on each city with its demand reweighted as --demand-spread does, once per "
                        "validation episode (fixed factors), and pick the best checkpoint by the mean gain vs ED "
                        "over the cities as they are and reweighted (a policy robust to the pattern of demand). "
                        "Default 0: the cities as they are")
    v.add_argument("--keep-validated", action="store_true",
                   help=f"keep every validated policy as {VALIDATED}/checkpoint_<update>.msgpack in each seed's "
                        "directory (for studies of model selection; about 20 per run)")
    v.add_argument("--val-scenario", nargs="+", default=[], metavar="CITY",
                   help="also validate on these cities, never trained on (presets, files or synthetic names, any "
                        "size), and pick the best checkpoint by the mean gain vs ED over every validation set: "
                        "model selection for a policy meant to transfer, without the city it will be used on")
    v.add_argument("--val-select", choices=VAL_SELECT, default="all",
                   help="which validation sets pick checkpoint_best: all of them (default; the mean gain vs ED over "
                        "every set), or held-out: the --val-scenario cities alone, so that the policy kept is the one "
                        "that does best on cities it does not train on (validation.csv's reward, ed_reward and "
                        "gain_vs_ed_pct, and summary.json's validation, are then the held-out cities' means; each "
                        "set's gain has its own column; the final evaluation stays on the cities trained on)")
    e = p.add_argument_group("final evaluation")
    e.add_argument("--eval-episodes", type=int, default=50)
    e.add_argument("--eval-seed", type=seed_arg, default=1_000_000, help="demand seeds not used in training")
    e.add_argument("--action", choices=ACTION_MODES, default="mean",
                   help="evaluate the Dirichlet mean (default) or sampled actions (the reference)")
    distributed.add_args(p)
    return p.parse_args(argv)


def a2c_config(args: argparse.Namespace, scenario: Scenario) -> A2CConfig:
    if args.network == "cnn" and len(args.scenario) > 1:
        raise ValueError("--network cnn runs on one grid: train it on one city (or use gcn or mlp)")
    if args.network == "cnn" and grid_shape(scenario) is None:
        raise ValueError(f"--network cnn needs a grid city; {args.scenario[0]} is not one (use gcn or mlp)")
    base = A2CConfig.faithful() if args.faithful else A2CConfig()
    lr = dict(actor_lr=args.lr, critic_lr=args.lr) if args.lr is not None else {}
    explicit = dict(episodes=args.episodes, batch=args.batch, actor_lr=args.actor_lr, critic_lr=args.critic_lr,
                    min_concentration=args.min_concentration, max_grad_norm=args.max_grad_norm,
                    entropy_coef=args.entropy_coef, final_lr_fraction=args.final_lr_fraction,
                    returns=args.returns, demand_spread=args.demand_spread,
                    demand_volume=args.demand_volume, ed_start=args.ed_start)
    overrides = {**lr, **{k: v for k, v in explicit.items() if v is not None}}
    return replace(base, network=args.network, gamma=args.gamma, updates_per_call=args.updates_per_call,
                   grid_shape=grid_shape(scenario) if args.network == "cnn" else None, **overrides)


def training_seeds(args: argparse.Namespace) -> list[int]:
    if args.seeds is not None and args.seed is not None:
        raise ValueError(f"--seed {' '.join(map(str, args.seed))} and --seeds {args.seeds}: give one (--seeds K "
                         "trains seeds 0 .. K-1)")
    seeds = list(range(args.seeds)) if args.seeds is not None else list(args.seed or [0])
    if not seeds or (args.seeds is not None and args.seeds < 1):
        raise ValueError("--seeds must be >= 1")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seed lists a seed twice: {seeds}")
    return seeds


def validation_interval(args: argparse.Namespace, config: A2CConfig) -> int:
    per_call = config.updates_per_call
    every = args.val_every
    if every is None:
        every = per_call * max(1, round(config.updates / VALIDATIONS_PER_RUN / per_call))
    if every < 1 or every % per_call:
        raise ValueError(f"--val-every ({every}) must be a positive multiple of --updates-per-call ({per_call})")
    return every


def scenario_meta(args: argparse.Namespace) -> dict:
    keys = ("data_dir", "demand_ratio", "json_hr", "json_tstep", "beta", "steps", "city_seed")
    meta = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k in keys}
    return {"scenario": args.scenario[0] if len(args.scenario) == 1 else list(args.scenario), **meta}


def training_cities(args: argparse.Namespace) -> tuple[list[str], Scenario]:
    """The cities' names and the training scenario: the one city, or all of them stacked (padded to one N)."""
    names = list(args.scenario)
    if len(set(names)) != len(names):
        raise ValueError(f"--scenario lists a city twice: {names}")
    cities = [scenario_from_args(args, name) for name in names]
    return names, cities[0] if len(cities) == 1 else stack(cities)


# Environment fields that set what the networks see: a policy only continues in an environment equal in these.
OBSERVATION_FIELDS = ("features", "demand_balance", "lookahead", "feature_scale")


def init_checkpoints(init: Path, seeds: list[int]) -> list[Path]:
    """The checkpoint each training seed starts from: ``init`` (a file, or a run directory's best) for
    every seed, or, where ``init`` holds the runs of several seeds, seed ``s``'s own ``seed_<s>``."""
    if checkpoint.seed_runs(init):
        missing = [s for s in seeds if not (init / f"seed_{s}").is_dir()]
        if missing:
            raise ValueError(f"--init {init} holds no run of seed {missing[0]} (no seed_{missing[0]}/): "
                             "train the same seeds, or name one checkpoint for all")
        init_dirs = [init / f"seed_{s}" for s in seeds]
    else:
        init_dirs = [init] * len(seeds)
    try:
        return [checkpoint.resolve(d) for d in init_dirs]
    except FileNotFoundError as e:
        raise ValueError(f"--init: {e}") from None


def warm_start(state, paths: list[Path], config: A2CConfig, env: AMoDEnv):
    """``state`` (leading axis: seeds) with seed ``i``'s networks from checkpoint ``paths[i]``; the
    optimiser state, update counter and run key stay fresh.  ``ValueError`` naming the field where a
    checkpoint's network or observation differs from this run's."""
    seeded = []
    for i, path in enumerate(paths):
        meta = checkpoint.load_meta(path)
        saved = EnvConfig.from_dict(meta.get("env", {}))  # a field an older checkpoint lacks: its default
        theirs = {"a2c": {"network": meta.get("a2c", {}).get("network")},
                  "env": {k: getattr(saved, k) for k in OBSERVATION_FIELDS}}
        ours = {"a2c": {"network": config.network}, "env": {k: getattr(env.config, k) for k in OBSERVATION_FIELDS}}
        diff = differences(theirs, ours)
        if diff:
            raise ValueError(f"--init {path} was trained with another network or observation (checkpoint vs "
                             f"now): {'; '.join(diff)}")
        fresh = _seed_slice(state, i)
        try:
            seeded.append(fresh.replace(params=checkpoint.load_params(path, fresh.params)))
        except ValueError as e:
            if config.network == "gcn":
                raise
            trained_n = meta.get("num_regions")
            raise ValueError(f"--init: {e}: an {config.network}'s weights are sized to its city (this checkpoint's "
                             f"has {trained_n} regions); only a gcn's fit any city") from None
    return _stack(seeded)


def _read_csv(path: Path, upto: int) -> list[dict]:
    """Rows of a run's CSV up to update ``upto`` (a resumed run drops what its checkpoint had not seen)."""
    if not path.exists():
        return []
    with path.open() as f:
        return [row for row in csv.DictReader(f) if int(row["update"]) <= upto]


def _write_csv(path: Path, fields: list[str], rows: list[dict]) -> None:
    lines = [",".join(fields)] + [",".join(str(r[k]) for k in fields) for r in rows]
    atomic_write_text(path, "\n".join(lines) + "\n")


VALIDATED = "validated"  # --keep-validated: every validated policy, checkpoint_<update>.msgpack
RUN_FILES = (checkpoint.LAST, checkpoint.BEST, "log.csv", "validation.csv", "summary.json")


def _seed_slice(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def training_sharding(devices: int | None, batch: int):
    """The sharding of an update's ``batch`` episodes over ``devices`` devices (None: all), or None for one."""
    available = jax.device_count()
    episode_sharding(devices)  # refuses a count of devices JAX does not see
    if devices is None:  # all devices, if the batch splits over them (the paper's batch of 1 does not)
        devices = available if batch % available == 0 else 1
        if devices < available:
            print(f"note: training on 1 of {available} devices: a batch of {batch} does not split over "
                  f"{available} (use --batch or --devices)")
    if batch % devices:
        raise ValueError(f"--batch {batch} does not split evenly over {devices} devices: use a multiple of "
                         f"{devices} or --devices")
    return episode_sharding(devices)


def make_rollouts(agent, env: AMoDEnv):
    """Per-episode KPIs on given demand seeds, one compiled function each for validation and the final evaluation:

    ``policies(actor_params (S, ...), keys (E,), scenario, mode) -> {kpi: (S, E)}`` (each seed's policy) and
    ``ed(keys, scenario) -> {kpi: (E,)}``.  The keys and the scenario are arguments, so validations and the
    evaluation share the compilation where their episode counts (and action modes) agree, and cities of one
    shape share it too.
    """

    @functools.partial(jax.jit, static_argnums=3)
    def policies(actor_params, keys, scenario, mode):
        return jax.vmap(lambda p: episode_totals(batch_rollout(env, agent.policy(p, mode), keys, scenario)))(
            actor_params)

    @jax.jit
    def ed(keys, scenario):
        return episode_totals(batch_rollout(env, equal_distribution, keys, scenario))

    return policies, ed


def divergence(metrics: dict, first_update: int, seeds: list[int]) -> str | None:
    """What went non-finite first in a chunk's ``metrics`` ((S, n) each, updates ``first_update + 1 ..``), or None.

    A NaN loss makes NaN parameters, whose actions the environment sanitises into ED's: the run would go on
    and report ED's reward as the policy's.  So the run stops there instead."""
    for name in ("actor_loss", "critic_loss"):
        bad = ~np.isfinite(np.asarray(metrics[name]))
        if bad.any():
            i, j = np.argwhere(bad)[0]
            return f"training diverged: {name} is {float(metrics[name][i, j])} at update {first_update + j + 1} " \
                   f"of seed {seeds[i]}"
    return None


def progress_postfix(metrics: dict, names: list[str]) -> dict[str, str]:
    """The progress bar's figures for the last chunk of updates, means over seeds and updates: reward, served
    trips and rebalancing cost, and with several cities each city's reward (``metrics['reward_by_city']``:
    (seeds, updates, cities))."""
    means = {label: float(np.mean(metrics[key])) for label, key in
             (("reward", "reward"), ("served", "served_demand"), ("reb_cost", "rebalancing_cost"))}
    if len(names) > 1:
        by_city = np.asarray(metrics["reward_by_city"]).mean((0, 1))
        means.update({name: float(r) for name, r in zip(names, by_city, strict=True)})
    return {label: f"{v:.0f}" for label, v in means.items()}


def _gain(reward: float, ed_reward: float) -> float:
    return 100 * (reward - ed_reward) / abs(ed_reward)


def gain_pct(policy: dict, ed: dict) -> float:
    return _gain(policy["reward"]["mean"], ed["reward"]["mean"])


def _spread(values: list[float]) -> dict:
    v = np.asarray(values, float)
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max())}


@dataclass
class Run:
    """Everything a training run starts from, checked before any episode (identical on every process)."""

    names: list[str]  # the cities trained on
    scenario: Scenario  # the one city, or the cities stacked
    config: A2CConfig
    env: AMoDEnv
    seeds: list[int]
    dirs: list[Path]
    val_every: int
    sharding: object
    base_meta: dict
    stale: list[Path]  # files of an earlier run that --overwrite deletes
    state: object  # TrainState of all seeds (leading axis S), on this process's default device
    logs: list[list[dict]]
    vals: list[list[dict]]
    best: list[dict]
    best_actor: list  # actor parameters (host) of each seed's best validated policy, None before any
    prior_wall: float
    held_out: list  # (name, scenario) of the --val-scenario cities

    def cities(self) -> list[tuple[str, Scenario]]:
        """(name, scenario) of every city trained on (stacked cities keep their common padding)."""
        if len(self.names) == 1:
            return [(self.names[0], self.scenario)]
        return [(name, city(self.scenario, c)) for c, name in enumerate(self.names)]


def validation_sets(run: Run, keys: jax.Array, spread: float) -> list[tuple[str, Scenario]]:
    """(label, scenario) of every validation set: each city trained on as it is; with a ``spread``, each of
    them reweighted (``<name>~reweighted``): validation episode ``i`` gets the factors of ``fold_in(keys[i],
    DEMAND_STREAM)``, the same at every validation (a stacked scenario: one city per episode); then the
    held-out cities (``--val-scenario``) as they are."""
    sets = run.cities()
    if spread:
        demand_keys = jax.vmap(lambda k: jax.random.fold_in(k, DEMAND_STREAM))(keys)
        reweight = jax.jit(jax.vmap(reweight_demand, in_axes=(0, None, None)), static_argnums=2)
        sets += [(f"{name}~reweighted", reweight(demand_keys, with_headroom(sc), spread)) for name, sc in sets]
    return sets + run.held_out


def prepare(args: argparse.Namespace) -> Run:
    """Check every option, the output directory and (``--resume``) the run to continue; raise ``ValueError``."""
    names, scenario = training_cities(args)
    config = a2c_config(args, scenario)
    if config.reweights_demand:
        scenario = with_headroom(scenario)  # the reweighted rates reach FACTOR_MAX times the largest
    seeds = training_seeds(args)
    val_every = validation_interval(args, config)
    sharding = training_sharding(args.devices, config.batch)
    check_directory_writable(args.out, "--out")  # (new or holding a run)
    for name in ("val_episodes", "eval_episodes", "max_updates"):
        if getattr(args, name) is not None and getattr(args, name) < 1:  # (--max-updates 0 would save nothing)
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    check_spread("--val-demand-spread", args.val_demand_spread)
    trained_on = set(names) & set(args.val_scenario)
    if trained_on or len(set(args.val_scenario)) != len(args.val_scenario):
        raise ValueError(f"--val-scenario must list other cities than --scenario, each once: "
                         f"{sorted(trained_on) or args.val_scenario}")
    if args.val_scenario and config.network != "gcn":
        raise ValueError(f"--val-scenario needs --network gcn (an {config.network} is sized to the cities trained on)")
    if args.val_select == "held-out" and not args.val_scenario:
        raise ValueError("--val-select held-out needs --val-scenario (the held-out cities that pick the checkpoint)")
    if args.val_select == "held-out" and args.val_demand_spread:
        raise ValueError("--val-select held-out picks the checkpoint by the --val-scenario cities alone, so "
                         "--val-demand-spread's reweighted sets would not count: give one of the two")
    held_out = [(name, scenario_from_args(args, name)) for name in args.val_scenario]
    env = AMoDEnv(env_config_from_args(args))
    out: Path = args.out
    dirs = [out] if len(seeds) == 1 else [out / f"seed_{s}" for s in seeds]
    inits = None if args.init is None else init_checkpoints(args.init, seeds)
    base_meta = {"a2c": config.to_dict(), "env": env.config.to_dict(), "scenario": scenario_meta(args),
                 "num_regions": scenario.num_regions,
                 "init": None if args.init is None else str(Path(args.init).resolve()),
                 "validation": {"every": val_every, "episodes": args.val_episodes, "seed": args.val_seed,
                                # only when set: runs from before the option resume unchanged
                                **({"demand_spread": args.val_demand_spread} if args.val_demand_spread else {}),
                                **({"scenarios": list(args.val_scenario)} if args.val_scenario else {}),
                                **({"select": args.val_select} if args.val_select != "all" else {})}}
    existing = [d / f for d in dict.fromkeys([out, *dirs]) for f in RUN_FILES if (d / f).exists()]
    existing += [f for d in dirs for f in sorted((d / VALIDATED).glob("checkpoint_*.msgpack"))]
    if args.resume and args.overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    if args.resume:
        check_resumed_seeds(out, seeds)
    if existing and not args.resume and not args.overwrite:
        raise ValueError(f"{out} already holds a run ({existing[0].name}, ...): --resume to continue it, "
                         "--overwrite to start afresh, or another --out")
    agent = A2C(config, env)
    # initialised on this process alone (placed on the devices of the run once every process agrees)
    state = jax.jit(jax.vmap(agent.init, in_axes=(0, None)))(jnp.stack([seed_key(s) for s in seeds]),
                                                             scenario)
    if inits is not None and not args.resume:  # a resumed run continues from its own checkpoints
        state = warm_start(state, inits, config, env)
    run = Run(names, scenario, config, env, seeds, dirs, val_every, sharding, base_meta,
              [] if args.resume else existing, state, [[] for _ in seeds], [[] for _ in seeds],
              [{"reward": -np.inf, "gain_vs_ed_pct": -np.inf, "update": 0} for _ in seeds], [None for _ in seeds],
              0.0, held_out)
    return resume(run) if args.resume else run


def check_resumed_seeds(out: Path, seeds: list[int]) -> None:
    """``ValueError`` with the options that resume ``out`` when ``seeds`` are not the seeds it holds."""
    held = sorted(int(d.name[5:]) for d in out.glob("seed_*")
                  if d.name[5:].isdigit() and (d / checkpoint.LAST).exists())
    if held and held != seeds:
        again = f"--seeds {len(held)}" if held == list(range(len(held))) else f"--seed {' '.join(map(str, held))}"
        raise ValueError(f"cannot resume: {out} holds the runs of seed(s) {', '.join(map(str, held))}, "
                         f"not of {', '.join(map(str, seeds))}: resume them together with {again}, "
                         f"or one alone with --out {out / 'seed_S'} --seed S")
    if not held and len(seeds) > 1 and (out / checkpoint.LAST).exists():
        raise ValueError(f"cannot resume: {out} holds the run of one seed ({checkpoint.LAST}): "
                         "resume it with its --seed, not several")


def resume(run: Run) -> Run:
    """``run`` continued from the last checkpoint of each seed, after checking it is the same run."""
    try:
        saved = [checkpoint.load_meta(checkpoint.resolve(d, checkpoint.LAST)) for d in run.dirs]
    except (FileNotFoundError, ValueError) as e:
        raise ValueError(f"cannot resume: {e}") from None
    for s, d, meta in zip(run.seeds, run.dirs, saved, strict=True):
        keep = {k: meta.get(k) for k in (*run.base_meta, "seed")}
        if keep.get("init") is not None:  # one file however it was spelt (runs from before recorded it as given)
            keep["init"] = str(Path(keep["init"]).resolve())
        diff = differences(keep, {**run.base_meta, "seed": s})
        if diff:
            longer = all(k.split(":")[0] in ("a2c.episodes", "a2c.updates") for k in diff)
            raise ValueError(f"--resume with a different configuration than {d / checkpoint.LAST} "
                             f"(checkpoint vs now): {'; '.join(diff)}"
                             + (f" (to train it for another number of episodes, start a new run from it: --init "
                                f"{d.parent if len(run.dirs) > 1 else d})" if longer else ""))
    try:
        states = [checkpoint.load(d / checkpoint.LAST, _seed_slice(run.state, i))[0] for i, d in enumerate(run.dirs)]
        best_actor = [_host(checkpoint.load_params(d / checkpoint.BEST, _seed_slice(run.state, i).params)["actor"])
                      if m["best"]["update"] > 0 else None
                      for i, (d, m) in enumerate(zip(run.dirs, saved, strict=True))]
    except (FileNotFoundError, ValueError) as e:
        raise ValueError(f"cannot resume: {e}") from None
    if len({int(st.update) for st in states}) != 1:
        raise ValueError("cannot resume: the seeds' checkpoints are at different updates")
    done = int(states[0].update)
    return replace(run, state=_stack(states), prior_wall=saved[0].get("wall_s", 0.0), best=[m["best"] for m in saved],
                   best_actor=best_actor, logs=[_read_csv(d / "log.csv", done) for d in run.dirs],
                   vals=[_read_csv(d / "validation.csv", done) for d in run.dirs])


def _host(tree):
    """``tree`` as NumPy arrays (PRNG keys as key data), whole, on every process."""
    return distributed.fetch(checkpoint.keys_to_data(tree))


def main(argv=None) -> int:
    args = distributed.parse_args_together(parse_args, argv)
    try:
        distributed.initialize(args)
        distributed.check_same_options(args)
        run, error = prepare(args), None
    except distributed.RefusedElsewhere as e:  # nothing more to agree on
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (ScenarioError, ValueError) as e:
        run, error = None, e
    if not distributed.all_agree(error is None):  # in a multi-process run, every process starts or none
        print(f"error: {error}" if error else "error: another process of the run refused it (see its output)",
              file=sys.stderr)
        return 2
    return train(args, run)


def train(args: argparse.Namespace, run: Run) -> int:
    """Train ``run`` to the end (or ``--max-updates``), validate, evaluate; process 0 writes every file."""
    scenario, config, env, seeds, dirs, val_every = (run.scenario, run.config, run.env, run.seeds, run.dirs,
                                                     run.val_every)
    writer = distributed.is_main()
    if writer:
        for f in run.stale:
            f.unlink()
        for d in dirs:
            d.mkdir(parents=True, exist_ok=True)
    finished = int(run.state.update[0]) == config.updates
    summaries = [d / "summary.json" for d in dirs] + ([args.out / "summary.json"] if len(seeds) > 1 else [])
    if args.resume and finished and all(f.exists() for f in summaries):  # (a kill between them: evaluate again)
        if writer:
            print(f"{args.out}: the run is finished (update {config.updates} of {config.updates}) and evaluated; "
                  f"nothing to do (to train on, start a new run from it with --init {args.out})")
        return 0
    if args.resume and writer:
        print(f"training finished at update {config.updates}; running the final evaluation" if finished else
              f"resuming from update {int(run.state.update[0])} of {config.updates}")
    agent, _, train_chunk = make_train(config, env, run.sharding)
    chunk_seeds = jax.jit(jax.vmap(train_chunk, in_axes=(0, None, None)), static_argnums=2)
    policies, ed = make_rollouts(agent, env)
    state = agent.place(run.state)
    logs, vals, best, best_actor, prior_wall = run.logs, run.vals, run.best, run.best_actor, run.prior_wall
    val_keys = episode_keys(args.val_seed, args.val_episodes)
    val_sets = validation_sets(run, val_keys, args.val_demand_spread)
    ed_val = {name: float(np.mean(distributed.fetch(ed(val_keys, sc)["reward"]))) for name, sc in val_sets}
    scoring = [name for name, _ in (run.held_out if args.val_select == "held-out" else val_sets)]
    for b in best:  # a run written before validations were scored by their gain vs ED (one city)
        if "gain_vs_ed_pct" not in b:
            b["gain_vs_ed_pct"] = _gain(b["reward"], ed_val[run.names[0]]) if b["update"] else -np.inf
    log_fields = LOG_FIELDS + ([f"reward:{name}" for name in run.names] if len(run.names) > 1 else [])
    val_fields = VAL_FIELDS + ([f"gain_vs_ed_pct:{name}" for name in ed_val] if len(ed_val) > 1 else [])
    done = int(run.state.update[0])
    stop_at = config.updates if args.max_updates is None else min(config.updates, done + args.max_updates)
    bar = tqdm(total=config.updates, initial=done, unit="upd", disable=not (args.progress and writer),
               dynamic_ncols=True)
    t_start = time.perf_counter()
    first_call_s = None
    saved = done if args.resume else None  # the update of the last checkpoint this run can resume from
    stop = StopRequest("\nstopping at the next checkpoint (Ctrl-C again to stop now)",
                       enabled=jax.process_count() == 1)
    try:
        with stop:
            while done < stop_at and not stop.requested:
                n = min(config.updates_per_call, stop_at - done, val_every - done % val_every)
                t0 = time.perf_counter()
                state, metrics = chunk_seeds(state, scenario, n)
                metrics = distributed.fetch(jax.block_until_ready(metrics))  # (S, n) each
                if diverged := divergence(metrics, done, seeds):
                    bar.close()
                    kept = "nothing was saved" if saved is None else f"the checkpoint of update {saved} is unchanged"
                    print(f"error: {diverged}; stopped ({kept})", file=sys.stderr)
                    return 1
                host = _host(state)
                if first_call_s is None:  # includes the compilation
                    first_call_s = time.perf_counter() - t0
                wall = prior_wall + time.perf_counter() - t_start
                for i in range(len(seeds)):
                    for j in range(n):
                        u = done + j + 1
                        by_city = {f"reward:{name}": f"{float(metrics['reward_by_city'][i, j, c]):.6g}"
                                   for c, name in enumerate(run.names) if len(run.names) > 1}
                        logs[i].append({"update": u, "episodes": u * config.batch, "wall_s": f"{wall:.3f}",
                                        **{k: f"{float(metrics[k][i, j]):.6g}" for k in LOG_FIELDS[3:]}, **by_city})
                done += n
                if done % val_every == 0 or done == config.updates:
                    # every validation set's reward, scored by the mean gain vs ED over the sets that select
                    actor = state.params["actor"]
                    rewards = {name: distributed.fetch(policies(actor, val_keys, sc, "mean")["reward"]).mean(1)
                               for name, sc in val_sets}
                    for i, d in enumerate(dirs):
                        gains = {name: _gain(float(r[i]), ed_val[name]) for name, r in rewards.items()}
                        g = float(np.mean([gains[name] for name in scoring]))
                        r = float(np.mean([float(rewards[name][i]) for name in scoring]))
                        vals[i].append({"update": done, "episodes": done * config.batch, "reward": f"{r:.6g}",
                                        "ed_reward": f"{np.mean([ed_val[name] for name in scoring]):.6g}",
                                        "gain_vs_ed_pct": f"{g:.4g}",
                                        **({f"gain_vs_ed_pct:{k}": f"{v:.4g}" for k, v in gains.items()}
                                           if len(gains) > 1 else {})})
                        if g > best[i]["gain_vs_ed_pct"]:
                            best[i] = {"reward": r, "gain_vs_ed_pct": g, "update": done}
                            best_actor[i] = _seed_slice(host.params["actor"], i)
                            if writer:
                                checkpoint.save(d / checkpoint.BEST, _seed_slice(host, i),
                                                {**run.base_meta, "seed": seeds[i], "wall_s": wall, "best": best[i]})
                        if writer and args.keep_validated:
                            checkpoint.save(d / VALIDATED / f"checkpoint_{done}.msgpack", _seed_slice(host, i),
                                            {**run.base_meta, "seed": seeds[i], "wall_s": wall, "best": best[i]})
                # the log first, then the checkpoint: a resumed run truncates the log to its checkpoint
                wall = prior_wall + time.perf_counter() - t_start  # with the validation, as a finished run counts
                for i, d in enumerate(dirs if writer else []):
                    _write_csv(d / "log.csv", log_fields, logs[i])
                    _write_csv(d / "validation.csv", val_fields, vals[i])
                    checkpoint.save(d / checkpoint.LAST, _seed_slice(host, i),
                                    {**run.base_meta, "seed": seeds[i], "wall_s": wall, "best": best[i]})
                saved = done
                bar.update(n)
                bar.set_postfix(progress_postfix(metrics, run.names))
    except KeyboardInterrupt:
        bar.close()
        return interrupted(args, saved)
    bar.close()
    if stop.requested:
        return interrupted(args, saved)
    train_wall = prior_wall + time.perf_counter() - t_start
    if done < config.updates:
        if writer:
            print(f"stopped after update {done} of {config.updates}; continue with --resume")
        return 0
    if not writer:  # the held-out evaluation runs on process 0's devices alone
        return 0
    try:
        return report(args, run, (policies, ed), _host(state).params["actor"], best_actor, train_wall, first_call_s,
                      ed_val)
    except KeyboardInterrupt:
        print(f"\ninterrupted in the final evaluation; --resume runs it (checkpoints in {args.out})", file=sys.stderr)
        return 130


def interrupted(args: argparse.Namespace, saved: int | None) -> int:
    """Say where an interrupted run stands (``saved``: the update of its last checkpoint, None if none); exit
    status 130, as a shell gives a command stopped by Ctrl-C."""
    if saved is None:
        print("\ninterrupted before the first checkpoint: nothing was saved; run the same command again",
              file=sys.stderr)
    else:
        print(f"\ninterrupted after update {saved}; resume with --resume (checkpoints in {args.out})",
              file=sys.stderr)
    return 130


def report(args, run: Run, rollouts, last_actor, best_actor, train_wall: float, first_call_s, ed_val: dict) -> int:
    """Evaluate each seed's best and last policy against ED on held-out demand, per city; write the summaries.
    ``rollouts``: :func:`make_rollouts`'s pair, the validations' compilation."""
    config, seeds, dirs, vals, best = run.config, run.seeds, run.dirs, run.vals, run.best
    policies, ed_kpis = rollouts
    keys = episode_keys(args.eval_seed, args.eval_episodes)
    best_actor = jax.tree.map(lambda *xs: jnp.stack(xs), *best_actor)  # (S, ...), as the validations' parameters
    by_city = {}  # name -> per seed {"policy", "last", "ed", gains}
    for name, scenario in run.cities():
        per_best, per_last = (jax.tree.map(np.asarray, policies(actor, keys, scenario, args.action))
                              for actor in (best_actor, last_actor))
        ed = summarize(jax.tree.map(np.asarray, ed_kpis(keys, scenario)))
        by_city[name] = []
        for i in range(len(seeds)):
            s_best, s_last = (summarize({k: v[i] for k, v in kpis.items()}) for kpis in (per_best, per_last))
            by_city[name].append({"policy": s_best, "last": s_last, "ed": ed,
                                  "reward_gain_vs_ed_pct": gain_pct(s_best, ed),
                                  "last_reward_gain_vs_ed_pct": gain_pct(s_last, ed)})
    common = {"checkpoint": checkpoint.BEST, "episodes": args.eval_episodes, "seed": args.eval_seed,
              "action": args.action}
    summaries = []
    for i, (s, d) in enumerate(zip(seeds, dirs, strict=True)):
        history = [(int(r["update"]), float(r["reward"])) for r in vals[i]]
        # the best as validation.csv rounds it, as the history: a last policy that is the best is 0% from it
        best_reward = dict(history).get(best[i]["update"], best[i]["reward"])
        if len(run.names) == 1:
            final = {**by_city[run.names[0]][i], **common}
        else:  # the mean gain over the cities, and each city's evaluation
            final = {key: float(np.mean([by_city[name][i][key] for name in run.names]))
                     for key in ("reward_gain_vs_ed_pct", "last_reward_gain_vs_ed_pct")}
            final = {**final, **common, "by_city": {name: by_city[name][i] for name in run.names}}
        summary = {
            "seed": s, "episodes": config.episodes, "updates": config.updates, "wall_s": train_wall,
            "seeds_trained_together": len(seeds), "first_call_s": first_call_s, "cities": run.names,
            "devices": 1 if run.sharding is None else run.sharding.num_devices, "processes": jax.process_count(),
            "episodes_per_s": len(seeds) * config.episodes / max(train_wall, 1e-9),
            "config": {**run.base_meta, "seed": s},
            "validation": {"every": run.val_every, "episodes": args.val_episodes, "seed": args.val_seed,
                           "ed": ed_val[run.names[0]] if len(ed_val) == 1 else ed_val,
                           "best_update": best[i]["update"], "best_reward": best[i]["reward"],
                           "best_gain_vs_ed_pct": best[i]["gain_vs_ed_pct"],
                           "last_reward": history[-1][1],
                           "last_within_pct_of_best":
                               100 * (history[-1][1] - best_reward) / abs(best_reward),
                           "history": history},
            "final_eval": final,
        }
        atomic_write_text(d / "summary.json", json.dumps(summary, indent=2))
        summaries.append(summary)
    name = "A2C-" + config.network.upper()
    print(f"trained {len(seeds)} seed(s) x {config.episodes} episodes in {train_wall:.1f} s "
          f"({summaries[0]['episodes_per_s']:.1f} episodes/s)"
          + (", as its checkpoints record (this run only evaluated)" if first_call_s is None else ""))
    for city_name in run.names:
        s_ed = by_city[city_name][0]["ed"]
        where = f" on {city_name}" if len(run.names) > 1 else ""
        print(f"held-out evaluation{where} ({args.eval_episodes} episodes, {args.action} action); ED reward "
              f"{s_ed['reward']['mean']:.1f}, served {s_ed['served_demand']['mean']:.1f}, "
              f"rebalancing cost {s_ed['rebalancing_cost']['mean']:.1f}")
        for i, sm in enumerate(summaries):
            e = by_city[city_name][i]
            b, la = e["policy"], e["last"]
            print(f"  {name} seed {sm['seed']}: best (update {sm['validation']['best_update']}) reward "
                  f"{b['reward']['mean']:.1f} ({e['reward_gain_vs_ed_pct']:+.2f}% vs ED), served "
                  f"{b['served_demand']['mean']:.1f}, rebalancing cost {b['rebalancing_cost']['mean']:.1f}; last "
                  f"{la['reward']['mean']:.1f} ({e['last_reward_gain_vs_ed_pct']:+.2f}%)")
    out = args.out
    if len(seeds) > 1:
        rewards = {c: _spread([e["policy"]["reward"]["mean"] for e in by_city[c]]) for c in run.names}
        eds = {c: by_city[c][0]["ed"]["reward"]["mean"] for c in run.names}
        across = {
            "seeds": seeds, "episodes": config.episodes, "wall_s": train_wall, "runs": [str(d) for d in dirs],
            "reward_gain_vs_ed_pct": _spread([sm["final_eval"]["reward_gain_vs_ed_pct"] for sm in summaries]),
            "last_reward_gain_vs_ed_pct": _spread([sm["final_eval"]["last_reward_gain_vs_ed_pct"]
                                                   for sm in summaries]),
            "reward": rewards[run.names[0]] if len(run.names) == 1 else rewards,
            "ed_reward": eds[run.names[0]] if len(run.names) == 1 else eds,
            "last_validation_within_pct_of_best": _spread([sm["validation"]["last_within_pct_of_best"]
                                                           for sm in summaries]),
        }
        if len(run.names) > 1:
            across["reward_gain_vs_ed_pct_by_city"] = {
                c: _spread([e["reward_gain_vs_ed_pct"] for e in by_city[c]]) for c in run.names}
        atomic_write_text(out / "summary.json", json.dumps(across, indent=2))
        g = across["reward_gain_vs_ed_pct"]
        print(f"  across {len(seeds)} seeds: {g['mean']:+.2f}% +- {g['std']:.2f} vs ED (min {g['min']:+.2f}%, "
              f"max {g['max']:+.2f}%)   (written to {out / 'summary.json'})")
    else:
        mean = " (mean over the cities)" if len(run.names) > 1 else ""
        print(f"  reward vs ED{mean}: {summaries[0]['final_eval']['reward_gain_vs_ed_pct']:+.2f}%   "
              f"(written to {dirs[0] / 'summary.json'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
