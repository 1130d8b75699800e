"""Inter-city zero-shot transfer (paper Tables I-II, last row): a GCN policy trained on one city, run on another.

    python experiments/zero_shot.py [--seeds 3] [--episodes 16000] [--data-dir ../shared/data]
                                    [--features paper scale-free] [--pairs A:B ...] [--returns batch|ed]
                                    [--demand-spread S] [--val-demand-spread S] [--val-held-out]
                                    [--report-only | --reuse]

For each pair of cities (both directions; default: nyc_brooklyn <-> shenzhen_downtown_west, two
real cities, and the NYC 4x4 stand-in <-> grid4x4, a reconstruction and a synthetic city), A2C-GNN is trained
on each city with seeds 0 .. K-1 (``train.py --seeds K``, the default settings) and each seed's
best validated checkpoint is evaluated, unchanged, on the other city: 50 held-out demand seeds
(train.py's final-evaluation seeds), paired with ED and with the policies trained on that city.
Both node-feature choices are run (``--features paper``: the reference's absolute counts and
revenues; ``scale-free``: per fleet share and per mean revenue).

Writes ``experiments/results/zero_shot.md`` and ``.json``: per direction and features, the
reward gain vs ED of the transferred and of the target-trained policy (mean ± std over seeds),
the transferred policy's reward relative to the target-trained one (mean over seeds), and whether
issue 9's target is met: the transferred policy above ED on every seed, and, between the two real
cities, within 3% of the target-trained policy (for other pairs the gap is reported only).  A second
table gives each city's demand profile (``amodjax.core.scenario.demand_profile``): how imbalanced its
demand is and the range of its revenue feature, which a policy trained on another city never saw.
Other ``--pairs`` write ``zero_shot_<a>-<b>[__<c>-<d>...].md`` and ``.json`` instead (:func:`results_name`);
another ``--returns`` than the reference's (``train.py --returns``: every policy's returns standardised
over each update's batch, or with ED's rewards on the same demand subtracted first) appends
``_returns_<choice>`` to the name (give it another ``--runs`` too).  ``--demand-spread S`` trains the
transferred policies on their city's demand reweighted at random, episode by episode (``train.py
--demand-spread``, :mod:`amodjax.core.augment`), in ``<city>__demand_spread_<S>``, beside the target-trained
ones, which train on the city as it is, and appends ``_demand_spread_<S>`` to the name; ``--val-demand-spread S``
has the transferred policies also validate on their city reweighted and keep the best checkpoint by the mean over both
(``train.py --val-demand-spread``), and appends ``_val_spread_<S>``.  ``--val-held-out`` has each transferred policy
also validate on every real city outside its pair and keep the checkpoint that does best on those alone
(``train.py --val-scenario ... --val-select held-out``: model selection by cities never trained on, never the
target), in ``<city>_..._val_held_out_<target>``, and appends ``_val_held_out``.
Training runs go to ``runs/zero_shot/<features>/<city>``, shared by every pair a city is in (a run of
other pairs retrains it, deterministically: the same checkpoints on the same machine and devices);
the evaluations to ``runs/zero_shot/<features>/on_<target>__<a>-<b>.json``.  ``--report-only``
re-evaluates what is there; ``--reuse`` trains only the runs that are not there yet (or are of another
budget or options).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from amodjax.agents.a2c import RETURNS
from amodjax.cities import base_city, load_scenario
from amodjax.cli import evaluate, train
from amodjax.cli.options import FEATURES_METAVAR, features_arg, positive_int
from amodjax.core.augment import check_spread
from amodjax.core.scenario import ScenarioError, demand_profile

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
PAIRS = [("nyc_brooklyn", "shenzhen_downtown_west"), ("nyc4x4", "grid4x4")]
# the calibrated presets with public data (nyc4x4 is a reconstruction; grid4x4 and the like are synthetic)
REAL_CITIES = ("chicago", "nyc_brooklyn", "nyc_man_north", "nyc_man_south", "rome", "san_francisco",
               "shenzhen_baoan", "shenzhen_downtown_east", "shenzhen_downtown_west", "washington_dc")
FEATURES = ["paper", "scale_free"]  # both node-feature choices, by default
DEFAULTS = {"seeds": 3, "episodes": 16_000, "features": FEATURES, "pairs": PAIRS,  # as typed when left out
            "returns": "episode", "demand_spread": 0.0, "val_demand_spread": 0.0, "val_held_out": False}
EVAL_SEED, EVAL_EPISODES = 1_000_000, 50  # train.py's held-out evaluation demand seeds
RETURNS_TEXT = {"episode": "within each episode", "batch": "over each update's batch",
                "ed": "over each update's batch, of the rewards minus ED's on the same demand"}
WITHIN_PCT = 3.0  # issue 9: zero-shot within 3% of the policy trained on the target


def budget_difference(out: Path, episodes: int, returns: str = "episode", demand_spread: float = 0.0,
                      val_spread: float = 0.0, *, seeds: int | None = None, features: str | None = None,
                      cities: list[str] | None = None, batch: int | None = None,
                      val_cities: list[str] | None = None) -> str | None:
    """What differs between the run in ``out`` and one of ``episodes`` per seed whose returns were standardised
    as ``returns`` says, whose demand was reweighted with ``demand_spread`` and whose validation also reweighted
    it with ``val_spread`` (``train.py --returns``, ``--demand-spread`` and ``--val-demand-spread``, in its seeds'
    configuration; runs from before an option have its default); and, where given, of ``seeds`` training seeds,
    ``features``, trained on ``cities`` at ``batch`` episodes per update, and whose checkpoint was kept by its gain on
    the held-out ``val_cities`` alone (``train.py --val-scenario ... --val-select held-out``; ``[]``: by the cities
    trained on).  None if nothing differs."""
    if not (out / "summary.json").exists():
        return f"{out} holds no finished run"
    summary = json.loads((out / "summary.json").read_text())
    if summary["episodes"] != episodes:
        return f"{out} was trained for {summary['episodes']} episodes, not the {episodes} this report would say"
    if seeds is not None and len(summary.get("seeds", [])) != seeds:
        return f"{out} holds {len(summary.get('seeds', [])) or 'one'} training seed(s), not {seeds}"
    for seed in sorted(out.glob("seed_*/summary.json")):
        recorded = json.loads(seed.read_text())
        config = recorded["config"]
        a2c = config["a2c"]
        if features is not None and (used := config["env"]["features"]) != features.replace("-", "_"):
            return f"{seed.parent} has {used!r} features, not {features!r}"
        if cities is not None and "cities" in recorded and (used := recorded["cities"]) != list(cities):
            return f"{seed.parent} was trained on {' '.join(used)}, not {' '.join(cities)}"
        if batch is not None and (used := a2c["batch"]) != batch:
            return f"{seed.parent} was trained at {used} episodes per update, not {batch}"
        if (used := a2c.get("returns", "episode")) != returns:
            return f"{seed.parent} standardised its returns by {used!r}, not {returns!r}"
        if (used := a2c.get("demand_spread", 0.0)) != demand_spread:
            return f"{seed.parent} was trained with a demand spread of {used:g}, not {demand_spread:g}"
        if (used := config.get("validation", {}).get("demand_spread", 0.0)) != val_spread:
            return f"{seed.parent} validated with a demand spread of {used:g}, not {val_spread:g}"
        validation = config.get("validation", {})
        used = list(validation.get("scenarios", [])), validation.get("select", "all")
        if val_cities is not None and used != (wanted := (list(val_cities), "held-out" if val_cities else "all")):
            if used[0] == wanted[0]:  # the same cities, averaged with the ones trained on
                return (f"{seed.parent} kept its checkpoint by the mean over its held-out cities and the cities "
                        "trained on, not by the held-out cities alone")
            return (f"{seed.parent} kept its checkpoint by {validation_choice(*used)}, "
                    f"not by {validation_choice(*wanted)}")
    return None


def validation_choice(scenarios: list[str], select: str) -> str:
    """How a run's checkpoint was kept, in words, from its held-out cities (``train.py --val-scenario``) and
    ``--val-select``: by the cities trained on (none held out), by the mean over those and the held-out ones, or by
    the held-out ones alone."""
    if not scenarios:
        return "the cities trained on"
    cities = " ".join(scenarios)
    return f"held-out cities {cities}" + ("" if select == "held-out" else " with the cities trained on")


def held_out_cities(source: str, target: str) -> tuple[str, ...]:
    """``--val-held-out``: the real cities a policy trained on ``source`` for ``target`` validates on, every one
    but the two."""
    pair = {base_city(source), base_city(target)}  # (a sub-city's own city is no held-out city)
    return tuple(c for c in REAL_CITIES if c not in pair)


def check_budget(out: Path, episodes: int, returns: str = "episode", demand_spread: float = 0.0,
                 val_spread: float = 0.0, **options) -> Path:
    """``out`` if its run is of this budget and these options (:func:`budget_difference`, ``options`` its
    keywords); SystemExit naming the difference if not, so that ``--report-only`` never reports runs of another
    budget or objective under this one's."""
    if difference := budget_difference(out, episodes, returns, demand_spread, val_spread, **options):
        raise SystemExit(f"{difference}: re-train it (run without --report-only) or pass its options")
    return out


def check_demand_spread(parser: argparse.ArgumentParser, demand_spread: float, option: str = "--demand-spread") -> None:
    """``--demand-spread`` (or ``option``): in ``[0, MAX_SPREAD]`` (:func:`amodjax.core.augment.check_spread`), or the
    parser's error (exit status 2)."""
    try:
        check_spread(option, demand_spread)
    except ValueError as e:
        parser.error(str(e))


def spread_tag(demand_spread: float, val_spread: float = 0.0) -> str:
    """``_demand_spread_<s>`` for runs and results of policies trained on reweighted demand, then ``_val_spread_<v>``
    for those also validated on it ("" for neither)."""
    train = f"_demand_spread_{demand_spread:g}" if demand_spread else ""
    return train + (f"_val_spread_{val_spread:g}" if val_spread else "")


def train_city(city: str, features: str, args, runs: Path, demand_spread: float = 0.0,
               val_spread: float = 0.0, target: str | None = None) -> Path:
    """``city``'s run (``--demand-spread``: on its reweighted demand; ``--val-demand-spread``: validated on it too;
    a ``target``: its checkpoint kept by the real cities other than the two, :func:`held_out_cities`): trained now,
    or, with ``--report-only`` or ``--reuse`` and a finished run of the same budget and options in ``runs``, that
    one."""
    val_cities = held_out_cities(city, target) if target else ()
    tag = spread_tag(demand_spread, val_spread) + (f"_val_held_out_{target}" if target else "")
    out = runs / features / (f"{city}_{tag}" if tag else city)  # <city>__demand_spread_<s>[_val_spread_<v>]...
    same = {"seeds": args.seeds, "features": features, "cities": [city],  # all that the tables label
            "val_cities": list(val_cities)}
    if args.report_only:
        return check_budget(out, args.episodes, args.returns, demand_spread, val_spread, **same)
    if args.reuse and budget_difference(out, args.episodes, args.returns, demand_spread, val_spread, **same) is None:
        return out
    rc = train.main(["--scenario", city, "--data-dir", str(args.data_dir), "--features", features,
                     "--returns", args.returns, "--demand-spread", str(demand_spread),
                     "--val-demand-spread", str(val_spread),
                     *(["--val-scenario", *val_cities, "--val-select", "held-out"] if val_cities else []),
                     "--episodes", str(args.episodes), "--seeds", str(args.seeds),
                     "--out", str(out), "--overwrite", "--no-progress"])
    if rc != 0:
        raise SystemExit(f"training {city} ({features}) failed with exit code {rc}")
    return out


def seeds_arg(text: str) -> int:
    """``--seeds``: at least 2, since the tables give the spread over training seeds (and train.py
    writes a run of several seeds as ``seed_<s>/``, where these scripts look for the checkpoints)."""
    n = int(text)
    if n < 2:
        raise argparse.ArgumentTypeError(f"must be >= 2 (the tables report the spread over training seeds), got {n}")
    return n


def reuse_compilations(runs: Path) -> None:
    """XLA's persistent compilation cache in ``runs/xla_cache`` (unless ``$JAX_COMPILATION_CACHE_DIR``
    names one): an experiment's trainings mostly share their static shapes, and so do its re-runs."""
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", str(runs / "xla_cache"))


def evaluate_on(target: str, runs: dict[str, Path], seeds: int, data_dir: Path, out: Path) -> dict[str, list]:
    """Mean reward on ``target`` of ED and of every seed's checkpoint of every run (one paired sweep)."""
    policies = ["ed"] + [f"checkpoint:{run / f'seed_{s}'}" for run in runs.values() for s in range(seeds)]
    rc = evaluate.main(["--scenario", target, "--data-dir", str(data_dir), "--policy", *policies,
                        "--episodes", str(EVAL_EPISODES), "--batch", str(EVAL_EPISODES), "--seed", str(EVAL_SEED),
                        "--out", str(out)])
    if rc != 0:
        raise SystemExit(f"evaluating on {target} failed with exit code {rc}")
    rewards = {r["policy"]: r["reward"]["mean"] for r in json.loads(out.read_text())["results"]}
    by_run = {city: [rewards[f"checkpoint:{run / f'seed_{s}'}"] for s in range(seeds)] for city, run in runs.items()}
    return {"ed": rewards["ed"], **by_run}


def pair_arg(text: str) -> tuple[str, str]:
    """``--pairs``: ``A:B``, two different cities."""
    a, sep, b = text.partition(":")
    if not sep or not a or not b or a == b or ":" in b:
        raise argparse.ArgumentTypeError(f"write a pair of two different cities as A:B, got {text!r}")
    if paths := [c for c in (a, b) if "/" in c or c.endswith(".json")]:  # they name the runs' directories
        raise argparse.ArgumentTypeError(f"{paths[0]}: the cities name the runs and the tables, so they are presets "
                                         "or synthetic names, not files (train.py and evaluate.py take files)")
    return a, b


def repeated_pairs(pairs) -> list[str]:
    """The pairs of ``pairs`` that repeat an earlier one, in either direction, as ``A:B``."""
    seen, repeated = set(), []
    for a, b in pairs:
        if frozenset((a, b)) in seen:
            repeated.append(f"{a}:{b}")
        seen.add(frozenset((a, b)))
    return repeated


def command_options(args, defaults: dict) -> str:
    """The options of ``args`` that differ from ``defaults``, as they would be typed (a pair as ``A:B``)."""
    options = ""
    for name, default in defaults.items():
        value = getattr(args, name)
        if value is True and default is False:  # a flag
            options += f" --{name.replace('_', '-')}"
        elif value != default:
            words = value if isinstance(value, list) else [value]
            options += f" --{name.replace('_', '-')} " + " ".join(":".join(w) if isinstance(w, tuple) else str(w)
                                                                  for w in words)
    return options


def results_name(pairs, returns: str = "episode", demand_spread: float = 0.0, val_spread: float = 0.0,
                 features=FEATURES, val_held_out: bool = False) -> str:
    """``zero_shot`` for the default pairs, else ``zero_shot_<a>-<b>[__<c>-<d>...]`` (pairs in the given order);
    ``_returns_<returns>`` appended when the returns are not standardised per episode, as the reference's,
    ``_demand_spread_<s>`` when the transferred policies trained on reweighted demand (``_val_spread_<v>``: and
    validated on it), ``_val_held_out`` when they kept their checkpoint by the real cities outside the pair, and
    ``_scale_free`` for the scale-free features alone, so that they never replace a table of the paper's features
    (a table of both, or of the paper's alone, has no suffix)."""
    name = "zero_shot" if list(pairs) == PAIRS else "zero_shot_" + "__".join(f"{a}-{b}" for a, b in pairs)
    name = name if returns == DEFAULTS["returns"] else f"{name}_returns_{returns}"
    return (name + spread_tag(demand_spread, val_spread) + ("_val_held_out" if val_held_out else "")
            + ("_scale_free" if list(features) == ["scale_free"] else ""))


def spread_text(demand_spread: float, val_spread: float = 0.0, val_held_out: bool = False) -> str:
    """How the transferred policies were trained and validated, for a table's caption."""
    text = ""
    if demand_spread:
        text = (f"the transferred policies trained on their training demand reweighted at random, episode by episode "
                f"(`train.py --demand-spread {demand_spread:g}`: random origin and destination factors, log-normal "
                f"with sd {demand_spread:g}), the target-trained ones on the city as it is; ")
    if val_spread:
        text += (f"the transferred policies' checkpoint kept by the mean validation gain over their city as it is and "
                 f"reweighted (`train.py --val-demand-spread {val_spread:g}`); ")
    if val_held_out:
        text += ("the transferred policies' checkpoint kept by the mean validation gain over the real cities outside "
                 "the pair, never trained on (`train.py --val-scenario ... --val-select held-out`; the target is never "
                 "among them); ")
    return text


def runtime_line(runtime_s: float, train_s: float, command: str, report_only: bool, reused: bool = False) -> str:
    """What the run of ``command`` took: in all, and, for ``--report-only`` (or ``--reuse``), the training its
    table rests on."""
    took = f"Runtime {runtime_s / 60:.1f} min"
    if reused and not report_only:
        return (f"{took} on the 2-core CPU machine (`{command} --reuse`, reusing any finished runs of earlier "
                f"invocations); the training of every run in the table took {train_s / 60:.1f} min (their "
                "`summary.json` wall_s).")
    if report_only:
        return (f"{took}: evaluation of the runs already trained (`{command} --report-only`), whose training took "
                f"{train_s / 60:.1f} min (their `summary.json` wall_s).")
    return f"{took} ({train_s / 60:.1f} min training) on the 2-core CPU machine (`{command}`)."


def load_profiles(cities, data_dir: Path) -> dict[str, dict]:
    """Each city's ``demand_profile`` (ScenarioError for a city that cannot be loaded)."""
    return {c: demand_profile(load_scenario(c, data_dir=data_dir)) for c in cities}


def profile_lines(profiles: dict[str, dict]) -> list[str]:
    """A caption and a markdown table of the ``profiles`` of :func:`load_profiles`."""
    return [
        "The cities' demand (expected rates over an episode): imbalance = the share of requested trips that would "
        "have to be driven back empty to keep every region's vehicles where they started, sum |out - in| / "
        "(2 sum out); revenue share = the largest region's expected revenue over an episode over the mean "
        "region's (close to the episode average of the largest scale-free revenue feature).", "",
        "| city | real | demand imbalance | largest region's revenue / mean |", "|---|---|---|---|",
        *[f"| {c} | {'yes' if c in REAL_CITIES else 'no'} | {q['imbalance']:.2f} | {q['max_revenue_share']:.2f} |"
          for c, q in profiles.items()]]


def gain(rewards, ed: float) -> np.ndarray:
    return 100 * (np.asarray(rewards) - ed) / abs(ed)


def spread(x: np.ndarray) -> str:
    return f"{x.mean():+.2f}% ± {x.std(ddof=1):.2f}" if x.size > 1 else f"{x.mean():+.2f}%"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data")
    p.add_argument("--seeds", type=seeds_arg, default=DEFAULTS["seeds"])
    p.add_argument("--episodes", type=positive_int, default=DEFAULTS["episodes"])
    p.add_argument("--features", nargs="+", default=DEFAULTS["features"], type=features_arg, metavar=FEATURES_METAVAR)
    p.add_argument("--pairs", nargs="+", type=pair_arg, default=DEFAULTS["pairs"], metavar="A:B",
                   help="pairs of cities, each run both ways (default: nyc_brooklyn:shenzhen_downtown_west "
                        "nyc4x4:grid4x4)")
    p.add_argument("--returns", default=DEFAULTS["returns"], choices=RETURNS,
                   help="how every policy standardises its returns (train.py --returns; default: within each "
                        "episode, as the reference)")
    p.add_argument("--demand-spread", type=float, default=DEFAULTS["demand_spread"],
                   help="train the transferred policies on their city's demand reweighted at random (train.py "
                        "--demand-spread); the target-trained ones stay trained on the city as it is (default 0: "
                        "every policy on its city as it is)")
    p.add_argument("--val-demand-spread", type=float, default=DEFAULTS["val_demand_spread"],
                   help="the transferred policies also validate on their city reweighted with this spread and keep "
                        "the checkpoint with the best mean gain over both (train.py --val-demand-spread; default 0)")
    p.add_argument("--val-held-out", action="store_true",
                   help="the transferred policies also validate on every real city outside their pair and keep the "
                        "checkpoint best on those alone (train.py --val-scenario ... --val-select held-out; needs "
                        "those cities in --data-dir)")
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "zero_shot")
    p.add_argument("--report-only", action="store_true", help="evaluate the runs already in --runs")
    p.add_argument("--reuse", action="store_true",
                   help="reuse the finished runs in --runs of this budget and these options instead of retraining "
                        "them (training is deterministic on one machine and number of devices)")
    args = p.parse_args()
    if args.report_only and args.reuse:
        p.error("--report-only and --reuse: give one (--report-only trains nothing)")
    check_demand_spread(p, args.demand_spread)
    check_demand_spread(p, args.val_demand_spread, "--val-demand-spread")
    if args.val_held_out and args.val_demand_spread:
        p.error("--val-held-out keeps the checkpoint by the held-out cities alone: --val-demand-spread would not "
                "count (give one of the two)")
    pairs = [tuple(pair) for pair in args.pairs]
    if repeated := repeated_pairs(pairs):
        p.error(f"--pairs {' '.join(repeated)}: a pair already given (each pair runs both ways)")
    cities = list(dict.fromkeys(c for pair in pairs for c in pair))
    try:  # before any training: an unknown city fails now, not after the others have trained
        profiles = load_profiles(cities, args.data_dir)
    except ScenarioError as e:
        p.error(f"--pairs: {e}")
    if args.val_held_out and not args.report_only:  # (--report-only validates nothing)
        try:
            for c in sorted({c for a, b in pairs for c in held_out_cities(a, b)}):
                load_scenario(c, data_dir=args.data_dir)
        except ScenarioError as e:
            p.error(f"--val-held-out validates on every real city outside a pair: {e}")
    reuse_compilations(args.runs)
    t0 = time.perf_counter()
    transfer = (args.demand_spread, args.val_demand_spread)  # how the transferred policies train and validate
    tag = spread_tag(*transfer)
    held = "_val_held_out" if args.val_held_out else ""
    rows, records, trained_runs = [], [], {}  # (features, city, spreads, for target) -> run directory: trained once

    def run_of(features: str, city: str, spreads: tuple, target: str | None = None) -> Path:
        if (features, city, spreads, target) not in trained_runs:
            trained_runs[features, city, spreads, target] = train_city(city, features, args, args.runs, *spreads,
                                                                       target=target)
        return trained_runs[features, city, spreads, target]

    for features in args.features:
        for a, b in pairs:
            for source, target in ((a, b), (b, a)):  # (with --val-held-out, a transferred run per direction)
                runs = {source: run_of(features, source, transfer, target if args.val_held_out else None),
                        target: run_of(features, target, (0.0, 0.0))}
                r = evaluate_on(target, runs, args.seeds, args.data_dir,
                                args.runs / features / f"on_{target}__{a}-{b}{tag}{held}.json")
                transferred, trained = gain(r[source], r["ed"]), gain(r[target], r["ed"])
                vs_target = float(100 * (np.mean(r[source]) - np.mean(r[target])) / abs(np.mean(r[target])))
                # issue 9: above ED on every pair; within 3% of the target-trained policy between two real cities
                above = bool(np.all(np.asarray(r[source]) > r["ed"]))  # (bool(): JSON-able)
                real = a in REAL_CITIES and b in REAL_CITIES
                within = vs_target >= -WITHIN_PCT
                ok = above and (within or not real)
                records.append({"features": features, "source": source, "target": target, "ed_reward": r["ed"],
                                "validation_cities": list(held_out_cities(source, target)) if args.val_held_out else [],
                                "transferred_rewards": r[source], "target_trained_rewards": r[target],
                                "transferred_vs_target_pct": vs_target, "above_ed_every_seed": above,
                                "real_pair": real, "within_pct": within, "target_met": ok})
                rows.append(f"| {features} | {source} -> {target} | {spread(transferred)} | {spread(trained)} | "
                            f"{vs_target:+.2f}%{'' if real else ' (not a target: not two real cities)'} | "
                            f"{'yes' if above else 'no'} | {'yes' if ok else 'no'} |")
                print(rows[-1], flush=True)
    runtime = time.perf_counter() - t0
    train_s = sum(json.loads((run / "summary.json").read_text())["wall_s"] for run in trained_runs.values())
    command = "python experiments/zero_shot.py" + command_options(args, DEFAULTS)
    table = "\n".join([
        f"Zero-shot transfer of A2C-GNN ({args.seeds} training seeds x {args.episodes} episodes per city, returns "
        f"standardised {RETURNS_TEXT[args.returns]}; {spread_text(*transfer, args.val_held_out)}"
        f"{EVAL_EPISODES} held-out demand seeds, paired; reward gain vs ED, mean ± std over seeds).",
        "",
        "| features | trained on -> run on | transferred vs ED | trained on the target vs ED | "
        "transferred vs target-trained | above ED on every seed | target met |",
        "|---|---|---|---|---|---|---|", *rows, "",
        f"Targets (issue 9): the transferred policy above ED on every seed, on every pair; between two real "
        f"cities also within {WITHIN_PCT:.0f}% of the policy trained on the target. "
        f"Met on {sum(r['target_met'] for r in records)} of {len(records)} directions.", "",
        *profile_lines(profiles), "", runtime_line(runtime, train_s, command, args.report_only, args.reuse), ""])
    print("\n" + table)
    RESULTS.mkdir(parents=True, exist_ok=True)
    name = results_name(pairs, args.returns, *transfer, features=args.features, val_held_out=args.val_held_out)
    (RESULTS / f"{name}.md").write_text(table)
    (RESULTS / f"{name}.json").write_text(json.dumps({"seeds": args.seeds, "episodes": args.episodes,
                                                      "returns": args.returns, "demand_spread": args.demand_spread,
                                                      "val_demand_spread": args.val_demand_spread,
                                                      "val_held_out": args.val_held_out,
                                                      "report_only": args.report_only, "runtime_s": runtime,
                                                      "train_s": train_s, "results": records,
                                                      "demand_profiles": profiles}, indent=2))


if __name__ == "__main__":
    main()
