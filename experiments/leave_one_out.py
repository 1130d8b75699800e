"""Leave-one-out over the ten real cities: one GCN policy trained on nine, run on the tenth it never saw.

    python experiments/leave_one_out.py [--data-dir ../shared/data] [--seeds 3] [--episodes 32000]
                                        [--batch 4] [--target-episodes 16000] [--features scale-free]
                                        [--left-out CITY ... | --left-out all] [--returns batch|ed]
                                        [--demand-spread S] [--report-only | --reuse]

The ten real cities are the calibrated presets with public data (``zero_shot.REAL_CITIES``; the NYC 4x4
stand-in is left out, being a reconstruction).  For each left-out city C, A2C-GNN is trained on the
other nine at once (``train.py --scenario ...``: padded to 18 regions and stacked, episodes
round-robin over the cities, ``--batch`` per update, ``--episodes`` per seed) with seeds 0 .. K-1,
and on C alone (the reference: "trained on the target", train.py's default batch and 16,000
episodes).  Every seed's best validated checkpoint runs on C on 50 held-out demand seeds
(train.py's final-evaluation seeds), paired with ED.  The features are scale-free by default: the
cities' fleets range from 78 to 2,716 vehicles, which the paper's absolute counts would present
on scales a policy never saw.

The budget.  A nine-city policy needs many updates: at 8,000 episodes (2,000 updates) it stayed at
ED's level on the cities it trained on and on the one left out; at 32,000 it was above ED on both,
on every seed, in a trial fold (``benchmarks/RESULTS.md`` §7).  With the target-trained runs that is
~5.3 minutes per left-out city on the 2-core machine, so the default leaves out four cities, chosen
before the runs: the three of the zero-shot pairs (nyc_brooklyn, shenzhen_downtown_west, chicago) and
the smallest fleet (rome, 78 vehicles, where features free of the fleet's scale matter most): 21.1
min on 2026-12-18.  ``--left-out all`` runs the ten (~55 min).  Two host devices share each update's
episodes (``XLA_FLAGS``, unless set already).

Writes ``experiments/results/leave_one_out.{md,json}``: per left-out city its demand imbalance, the
gain vs ED of the nine-city policy and of the target-trained one (mean ± std over seeds) and their
ratio; ``--left-out all`` (of the default ten) writes ``leave_one_out_all.{md,json}`` and other folds
``leave_one_out_<a>__<b>....{md,json}`` (:func:`results_name`); with another ``--returns`` than the
reference's (both policies' returns standardised over each update's batch, or with ED's rewards on the same
demand subtracted first: ``train.py --returns``) the name ends in ``_returns_<choice>``.  ``--demand-spread S``
trains the nine-city policies on reweighted demand (``train.py --demand-spread``: every training episode's
origins and destinations scaled by random log-normal factors), in ``without_<city>_demand_spread_<S>``; the
target-trained ones train on the city as it is; the name ends in ``_demand_spread_<S>``.  Training runs go
to ``runs/leave_one_out/`` (give another ``--runs`` for another ``--returns``); ``--reuse`` trains only the runs
not there yet (or of another budget or options), so the target-trained runs serve every ``--demand-spread``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

# before JAX starts: two host devices, each rolling out half of an update's episodes on its own core
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import numpy as np  # noqa: E402
from zero_shot import (  # noqa: E402
    EVAL_EPISODES,
    REAL_CITIES,
    RETURNS_TEXT,
    WITHIN_PCT,
    budget_difference,
    check_budget,
    check_demand_spread,
    command_options,
    evaluate_on,
    load_profiles,
    profile_lines,
    reuse_compilations,
    runtime_line,
    seeds_arg,
    spread,
    spread_tag,
    spread_text,
)
from zero_shot import gain as pct  # noqa: E402

from amodjax.agents.a2c import RETURNS  # noqa: E402
from amodjax.cli import train  # noqa: E402
from amodjax.cli.options import FEATURES_METAVAR, features_arg, positive_int  # noqa: E402
from amodjax.core.scenario import ScenarioError  # noqa: E402

LEFT_OUT = ("nyc_brooklyn", "shenzhen_downtown_west", "chicago", "rome")  # see the docstring: the budget
DEFAULTS = {"seeds": 3, "episodes": 32_000, "batch": 4, "target_episodes": 16_000, "features": "scale_free",
            "returns": "episode", "demand_spread": 0.0, "cities": list(REAL_CITIES), "left_out": list(LEFT_OUT)}

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"


def train_on(cities: list[str], out: Path, args, left_out: bool) -> Path:
    """Train on ``cities``: the others of a left-out city (``left_out``: --episodes at --batch) or the
    left-out city alone (the target-trained reference: --target-episodes at train.py's default batch).
    The nine-city policies train on demand reweighted with ``--demand-spread``, the target-trained ones on the
    city as it is.  With --report-only, check that the run in ``out`` was trained with that budget; with --reuse,
    train only if it was not."""
    episodes = args.episodes if left_out else args.target_episodes
    demand_spread = args.demand_spread if left_out else 0.0
    same = {"seeds": args.seeds, "features": args.features, "cities": cities,  # all that the tables label
            "batch": args.batch if left_out else None}
    if args.report_only:
        return check_budget(out, episodes, args.returns, demand_spread, **same)
    if args.reuse and budget_difference(out, episodes, args.returns, demand_spread, **same) is None:
        return out
    budget = ["--episodes", str(episodes)] + (["--batch", str(args.batch)] if left_out else [])
    rc = train.main(["--scenario", *cities, "--data-dir", str(args.data_dir), "--features", args.features,
                     "--returns", args.returns, "--demand-spread", str(demand_spread), *budget,
                     "--seeds", str(args.seeds), "--out", str(out), "--overwrite",
                     "--no-progress",
                     "--eval-episodes", "10"])  # train.py's own final check; the table's evaluation is below
    if rc != 0:
        raise SystemExit(f"training on {' '.join(cities)} failed with exit code {rc}")
    return out


def resolve_left_out(left_out: list[str], cities: list[str]) -> list[str]:
    """``--left-out``: the cities named (among ``cities``, each once), or ``all`` of them; ValueError otherwise."""
    if "all" in left_out:
        if left_out != ["all"]:
            raise ValueError("--left-out all stands alone (it means every city of --cities)")
        return list(cities)
    if unknown := [c for c in left_out if c not in cities]:
        raise ValueError(f"--left-out {' '.join(unknown)}: not among --cities ({' '.join(cities)})")
    if len(set(left_out)) < len(left_out):
        raise ValueError(f"--left-out names a city twice: {' '.join(left_out)}")
    return list(left_out)


def results_name(left_out: list[str], cities: list[str], returns: str = DEFAULTS["returns"],
                 demand_spread: float = 0.0, features: str = DEFAULTS["features"]) -> str:
    """``leave_one_out`` for the default four folds of the default ten cities, ``leave_one_out_all`` for all
    ten of them (``--left-out all``), else ``leave_one_out_<a>__<b>...`` (the left-out cities in the given
    order): other folds never overwrite the default table; ``_returns_<returns>`` is appended when the returns
    are not standardised as the reference's, then ``_demand_spread_<s>`` for nine-city policies trained on reweighted
    demand, then ``_<features>`` for features other than the default scale-free ones.  The name says only
    those: a run of the default folds with another budget, or of the same folds with other ``--cities``,
    writes over its namesake."""
    suffix = (("" if returns == DEFAULTS["returns"] else f"_returns_{returns}") + spread_tag(demand_spread)
              + ("" if features == DEFAULTS["features"] else f"_{features}"))
    if list(cities) == DEFAULTS["cities"]:
        if list(left_out) == DEFAULTS["left_out"]:
            return "leave_one_out" + suffix
        if list(left_out) == DEFAULTS["cities"]:
            return "leave_one_out_all" + suffix
    return "leave_one_out_" + "__".join(left_out) + suffix


def city_row(city: str, rewards: dict, imbalance: float) -> dict:
    """One table row from ``evaluate_on``'s ``rewards`` (``ed``; ``others``, ``target``: per seed) and the
    city's demand imbalance (``demand_profile``)."""
    return {"city": city, **rewards, "imbalance": imbalance,
            "relative_pct": float(pct(np.mean(rewards["others"]), np.mean(rewards["target"]))),
            "above_ed_every_seed": bool((pct(rewards["others"], rewards["ed"]) > 0).all())}


def report(rows: list[dict], args, runtime_s: float, train_s: float, profiles: dict[str, dict]) -> str:
    """The markdown table of ``rows`` (:func:`city_row`, one per left-out city), its summary, and every
    city's demand profile (``profiles``, from ``load_profiles``)."""
    others = len(args.cities) - 1  # cities per leave-one-out policy
    trained_on = "nine" if others == 9 else str(others)
    lines = [f"| left out | demand imbalance | ED reward | trained on the other {trained_on} vs ED | "
             f"trained on it vs ED | {trained_on}-city vs target-trained | above ED on every seed |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['city']} | {r['imbalance']:.2f} | {r['ed']:,.0f} | {spread(pct(r['others'], r['ed']))} | "
                     f"{spread(pct(r['target'], r['ed']))} | {r['relative_pct']:+.2f}% | "
                     f"{'yes' if r['above_ed_every_seed'] else 'no'} |")
    within = sum(r["relative_pct"] >= -WITHIN_PCT for r in rows)
    above = sum(r["above_ed_every_seed"] for r in rows)
    command = "python experiments/leave_one_out.py" + command_options(args, DEFAULTS)
    return "\n".join([
        f"Leave-one-out over {len(args.cities)} real cities, {len(rows)} of them left out in turn: A2C-GNN trained on "
        f"the other {trained_on} together (features {args.features}, returns standardised "
        f"{RETURNS_TEXT[args.returns]}, {spread_text(args.demand_spread)}"
        f"{args.seeds} seeds x {args.episodes} episodes, "
        f"batch {args.batch}, round-robin over the cities) vs trained on the left-out city alone "
        f"({args.target_episodes} episodes); {EVAL_EPISODES} held-out demand seeds, paired with ED; mean ± std over "
        "seeds.", "", *lines, "",
        f"{trained_on.capitalize()}-city policy within {WITHIN_PCT:g}% of the target-trained one on {within} of "
        f"{len(rows)} left-out cities; above ED on every seed on {above} of {len(rows)}.",
        "", *profile_lines(profiles), "", runtime_line(runtime_s, train_s, command, args.report_only,
                                                                                args.reuse), ""])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data")
    p.add_argument("--seeds", type=seeds_arg, default=DEFAULTS["seeds"])
    p.add_argument("--episodes", type=positive_int, default=DEFAULTS["episodes"],
                   help="training episodes per seed, nine-city runs")
    p.add_argument("--batch", type=positive_int, default=DEFAULTS["batch"],
                   help="episodes per update, nine-city runs (divides --episodes)")
    p.add_argument("--target-episodes", type=positive_int, default=DEFAULTS["target_episodes"],
                   help="training episodes per seed, one-city runs")
    p.add_argument("--features", default=DEFAULTS["features"], type=features_arg, metavar=FEATURES_METAVAR)
    p.add_argument("--returns", default=DEFAULTS["returns"], choices=RETURNS,
                   help="how both policies standardise their returns (train.py --returns; default: within each "
                        "episode, as the reference)")
    p.add_argument("--demand-spread", type=float, default=DEFAULTS["demand_spread"],
                   help="train the nine-city policies on demand reweighted with this spread (train.py "
                        "--demand-spread); the target-trained ones on the city as it is (default 0: unchanged)")
    p.add_argument("--cities", nargs="+", default=DEFAULTS["cities"], help="the cities (default: the ten)")
    p.add_argument("--left-out", nargs="+", default=DEFAULTS["left_out"], metavar="CITY",
                   help=f"the cities left out in turn, among --cities, or 'all' (default: {' '.join(LEFT_OUT)})")
    p.add_argument("--runs", type=Path, help="training runs (default runs/leave_one_out, runs/leave_one_out_paper with "
                   "the paper's features)")
    p.add_argument("--report-only", action="store_true", help="evaluate the runs already trained")
    p.add_argument("--reuse", action="store_true",
                   help="reuse the finished runs in --runs of this budget and these options instead of retraining "
                        "them")
    args = p.parse_args()
    args.runs = args.runs or ROOT / "runs" / ("leave_one_out" + ("" if args.features == DEFAULTS["features"]
                                                                 else f"_{args.features}"))
    check_demand_spread(p, args.demand_spread)
    if args.report_only and args.reuse:
        p.error("--report-only and --reuse: give one (--report-only trains nothing)")
    if len(set(args.cities)) < 3:
        p.error("--cities: at least three different cities (each left-out policy trains on two or more)")
    try:
        left_out = resolve_left_out(args.left_out, args.cities)
        profiles = load_profiles(args.cities, args.data_dir)
    except (ValueError, ScenarioError) as e:
        p.error(str(e))
    reuse_compilations(args.runs)
    t0 = time.perf_counter()
    tag = spread_tag(args.demand_spread)
    runs = {c: {"others": train_on([o for o in args.cities if o != c], args.runs / f"without_{c}{tag}", args, True),
                "target": train_on([c], args.runs / f"only_{c}", args, False)} for c in left_out}
    train_s = time.perf_counter() - t0
    if args.report_only or args.reuse:  # the trainings' own wall-clock times, as train.py recorded them
        train_s = sum(json.loads((run / "summary.json").read_text())["wall_s"]
                      for pair in runs.values() for run in pair.values())
    rows = [city_row(c, evaluate_on(c, runs[c], args.seeds, args.data_dir, args.runs / f"eval_{c}.json"),
                     profiles[c]["imbalance"]) for c in left_out]
    runtime = time.perf_counter() - t0
    text = report(rows, args, runtime, train_s, profiles)
    print("\n" + text)
    RESULTS.mkdir(parents=True, exist_ok=True)
    name = results_name(left_out, args.cities, args.returns, args.demand_spread, args.features)
    (RESULTS / f"{name}.md").write_text(text)
    doc = {"rows": rows, "args": {k: str(v) for k, v in vars(args).items()}, "runtime_s": runtime, "train_s": train_s}
    (RESULTS / f"{name}.json").write_text(json.dumps(doc, indent=2))
    print(f"written to {RESULTS / name}.md and .json")


if __name__ == "__main__":
    main()
