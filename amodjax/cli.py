"""Command-line options shared by ``train.py`` and ``evaluate.py``: which city, which solver."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from amodjax.env import EnvConfig
from amodjax.presets import PRESETS, preset
from amodjax.rebalancing import BACKENDS, RebalancingSolver
from amodjax.scenario import Scenario, ScenarioError
from amodjax.synthetic import grid_city, star_to_complete

GRID = re.compile(r"^grid(\d+)x(\d+)$")
STAR = re.compile(r"^star(\d+)$")


def add_scenario_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("scenario")
    g.add_argument("--scenario", default="grid4x4",
                   help="built-in synthetic city gridNxM (default grid4x4) or starN (star-to-complete), "
                        f"a preset ({', '.join(sorted(PRESETS))}) read from --data-dir, or a path to a "
                        "reference-format JSON file")
    g.add_argument("--data-dir", type=Path, default=Path("data"),
                   help="directory holding scenario_<city>.json files for presets (default ./data)")
    g.add_argument("--demand-ratio", type=float, help="multiplier of the JSON demand rates")
    g.add_argument("--json-hr", type=int, help="hour of the day the episode starts (JSON cities)")
    g.add_argument("--json-tstep", type=int, help="minutes per step (JSON cities)")
    g.add_argument("--beta", type=float, help="operating cost per vehicle-minute ($)")
    g.add_argument("--steps", type=int, help="episode length T in steps")
    g.add_argument("--city-seed", type=int, default=0, help="seed of the synthetic city's prices/demand jitter")
    e = parser.add_argument_group("environment")
    e.add_argument("--solver", choices=BACKENDS, default=RebalancingSolver().backend,
                   help="rebalancing solver backend")
    e.add_argument("--matching-objective", choices=("price", "profit"), default="price",
                   help="matching LP objective: price (reference code) or profit (paper)")
    e.add_argument("--no-clip", dest="clip", action="store_false",
                   help="do not clip the per-step matching reward at 0 (the reference clips)")


def scenario_from_args(args: argparse.Namespace, name: str | None = None) -> Scenario:
    """Build the scenario ``name`` (default ``args.scenario``) with the options' knobs.

    Raises ScenarioError with a clear message for an unknown or malformed scenario.
    """
    name = args.scenario if name is None else name
    if m := GRID.match(name):
        overrides = {"steps": args.steps} if args.steps else {}
        if args.beta is not None:
            overrides["beta"] = args.beta
        return grid_city(int(m[1]), int(m[2]), seed=args.city_seed, **overrides)
    if m := STAR.match(name):
        overrides = {"steps": args.steps} if args.steps else {}
        return star_to_complete(int(m[1]), seed=args.city_seed, **overrides)
    knobs = dict(demand_ratio=args.demand_ratio, json_hr=args.json_hr, json_tstep=args.json_tstep,
                 beta=args.beta, steps=args.steps)
    if name in PRESETS:
        return preset(name, **knobs).load(args.data_dir)
    path = Path(name)
    if path.suffix == ".json" or path.exists():
        stem = path.stem.removeprefix("scenario_").removesuffix("_reconstructed")
        defaults = PRESETS.get(stem)
        if defaults is None and (args.demand_ratio is None or args.json_hr is None):
            raise ScenarioError(f"{path}: not a known city, so --demand-ratio and --json-hr are required")
        base = preset(stem) if defaults else None
        from amodjax.city_json import load_city

        pick = lambda v, d: d if v is None else v  # noqa: E731
        return load_city(
            path,
            pick(args.demand_ratio, base and base.demand_ratio),
            pick(args.json_hr, base and base.json_hr),
            pick(args.json_tstep, base.json_tstep if base else 3),
            pick(args.beta, base.beta if base else 0.5),
            pick(args.steps, base.steps if base else 20),
        )
    raise ScenarioError(f"unknown scenario '{name}': not gridNxM, starN, a preset, or an existing JSON file")


def env_config_from_args(args: argparse.Namespace) -> EnvConfig:
    return EnvConfig(matching_objective=args.matching_objective, clip_matching_reward=args.clip,
                     solver=RebalancingSolver(backend=args.solver))
