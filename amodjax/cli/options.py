"""Command-line options shared by ``amodjax-train`` and ``amodjax-evaluate``: which city, which environment."""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

from amodjax import solvers
from amodjax.cities import DATA_DIR_ENV, PRESETS, default_data_dir, load_scenario
from amodjax.core.env import FEATURES, MATCHING_OBJECTIVES, EnvConfig
from amodjax.core.scenario import Scenario
from amodjax.solvers import RebalancingSolver


def seed_arg(text: str) -> int:
    """An argparse type: a seed in [0, 2**63) (what ``jax.random.key`` and NumPy both accept)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a seed must be an integer, got {text!r}") from None
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"a seed must be in [0, 2**63), got {value}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1 (a count: episodes, repeats, a horizon, stations)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value


FEATURES_METAVAR = "{" + ",".join(f.replace("_", "-") for f in FEATURES) + "}"  # as --help spells them


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0 (a time limit, a rate)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def features_arg(text: str) -> str:
    """An argparse type: a node-feature choice, spelt as the help spells it (``scale-free``) or as the code does."""
    name = text.replace("-", "_")
    if name not in FEATURES:
        spelt = ", ".join(repr(f.replace("_", "-")) for f in FEATURES)
        raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {spelt})")
    return name


SCENARIO_KNOBS = ("data_dir", "demand_ratio", "json_hr", "json_tstep", "beta", "steps", "city_seed")


def add_scenario_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("scenario")
    g.add_argument("--scenario", default="grid4x4",
                   help="built-in synthetic city gridNxM (default grid4x4), starN (star-to-complete), "
                        "fieldGxG (one demand field at granularity G) or metroGxG (the same with a dense core), "
                        f"a preset ({', '.join(sorted(PRESETS))}) read from --data-dir, a path to a "
                        "reference-format JSON file (one not named after a preset also needs --demand-ratio and "
                        "--json-hr), or a sub-city of any of them: NAME[REGIONS] (e.g. "
                        "metro8x8[18-21,26-29,34-37,42-45], the inner 4x4) or "
                        "NAME[REGIONS;knn=K] (graph: each region's K nearest by travel time)")
    g.add_argument("--data-dir", type=Path, default=default_data_dir(),
                   help=f"directory holding scenario_<city>.json files for presets (default ${DATA_DIR_ENV} "
                        "or ./data)")
    g.add_argument("--demand-ratio", type=float, help="multiplier of the JSON demand rates")
    g.add_argument("--json-hr", type=int, help="hour of the day the episode starts (JSON cities)")
    g.add_argument("--json-tstep", type=int, help="minutes per step (JSON cities)")
    g.add_argument("--beta", type=float, help="operating cost per vehicle-minute ($)")
    g.add_argument("--steps", type=int, help="episode length T in steps")
    g.add_argument("--city-seed", type=seed_arg, default=0, help="seed of the synthetic city's prices/demand jitter")
    e = parser.add_argument_group("environment (evaluating a checkpoint, these options left out are the "
                                  "checkpoint's; the scenario options, --steps included, are not)")
    e.add_argument("--solver", choices=solvers.available(), default=None,
                   help=f"rebalancing solver backend (default {EnvConfig().solver.backend})")
    e.add_argument("--matching-objective", choices=MATCHING_OBJECTIVES, default=None,
                   help="matching LP objective: price (reference code, the default) or profit (paper)")
    e.add_argument("--features", default=None, type=features_arg, metavar=FEATURES_METAVAR,
                   help="node features: paper (the reference's, times 0.01; the default) or scale-free (vehicles "
                        "per even share of the fleet, revenue per the city's mean: for policies that move "
                        "between cities)")
    e.add_argument("--demand-balance", action=argparse.BooleanOptionalAction, default=None,
                   help="add to each region's features its expected requests in less out over the look-ahead, "
                        "scaled as the vehicle counts (default: no; the reference has none)")
    clip = e.add_mutually_exclusive_group()
    clip.add_argument("--no-clip", dest="clip", action="store_const", const=False, default=None,
                      help="do not clip the per-step matching reward at 0 (the reference clips)")
    clip.add_argument("--clip", dest="clip", action="store_const", const=True,
                      help="clip the per-step matching reward at 0 (the default)")


def scenario_from_args(args: argparse.Namespace, name: str | None = None) -> Scenario:
    """Build the scenario ``name`` (default ``args.scenario``) with the options' knobs.

    Raises ScenarioError with a clear message for an unknown or malformed scenario.
    """
    return load_scenario(args.scenario if name is None else name, **{k: getattr(args, k) for k in SCENARIO_KNOBS})


def explicit_env_options(args: argparse.Namespace) -> dict:
    """The environment fields the command line sets, as ``EnvConfig`` keyword arguments."""
    given = {"matching_objective": args.matching_objective, "clip_matching_reward": args.clip,
             "features": args.features, "demand_balance": args.demand_balance,
             "solver": None if args.solver is None else RebalancingSolver(backend=args.solver)}
    return {k: v for k, v in given.items() if v is not None}


def env_config_from_args(args: argparse.Namespace, base: EnvConfig | None = None) -> EnvConfig:
    """``base`` (default: the defaults) with the options the command line sets."""
    return dataclasses.replace(EnvConfig() if base is None else base, **explicit_env_options(args))
