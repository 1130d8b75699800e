"""The paper-style tables (Tables I-II): every baseline over training seeds, bracketed by MPC-tri-level bounds.

    python experiments/paper_tables.py [--data-dir ../shared/data] [--seeds 3] [--cities ...] [--report-only]
    (or DATA=../shared/data bash experiments/paper_tables.sh)

Per city (default: the NYC 4x4 stand-in, nyc_brooklyn, and shenzhen_downtown_west standing in for
the paper's Chengdu, whose data is not public):

1. Trains, unless ``runs/paper/<city>_<kind>/summary.json`` exists, each learned policy with
   seeds 0 .. K-1 together (``train.py --seeds K``): A2C-GNN (the default settings, 16,000
   episodes); A2C-MLP (16,000 episodes, ED start, batch 8, validated every 50 updates: see
   RESULTS.md on why); A2C-CNN on grid cities only (the same, but 4,000 episodes: vmapped
   convolutions are slow on XLA CPU, ~12 min for 3 seeds).  The default (best-validated)
   checkpoint of each seed is evaluated.
2. Evaluates on the same 50 held-out demand seeds (1,000,000+, paired): ED, no rebalancing,
   CQL (``cql:EPISODES:SEED``, one table per training seed), the checkpoints, MPC-standard
   (the upper bound) and ``mpc3`` (MPC-tri-level lower bound), horizon 30 both.
3. Writes ``experiments/results/paper_table_<city>.{json,md,csv}`` (one row per policy and seed,
   from ``evaluate.py``) and ``experiments/results/paper_tables.{md,json}`` (``paper_tables_<a>__<b>...`` for
   other ``--cities``, so that a subset never replaces the combined table): per method the mean
   over training seeds with the standard deviation across them, against ED (the same
   episodes), against the MPC-tri-level lower bound and against MPC-standard.  CQL's learning
   curve and the share of its decisions that differ from ED's split: experiments/cql_study.py.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from zero_shot import seeds_arg

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from amodjax.cities import load_scenario  # noqa: E402
from amodjax.cli import evaluate, train  # noqa: E402
from amodjax.core.scenario import ScenarioError  # noqa: E402

RESULTS = ROOT / "experiments" / "results"
CITIES = ("nyc4x4", "nyc_brooklyn", "shenzhen_downtown_west")
GRID_CITIES = ("nyc4x4",)  # the CNN needs a full grid of regions
TRAINING = {  # kind: train.py options
    "gcn": ["--network", "gcn"],
    "mlp": ["--network", "mlp", "--batch", "8", "--val-every", "50"],
    "cnn": ["--network", "cnn", "--batch", "8", "--val-every", "25", "--updates-per-call", "25", "--episodes", "4000"],
}
LABELS = {"gcn": "A2C-GNN", "mlp": "A2C-MLP", "cnn": "A2C-CNN", "cql": "CQL"}
LEARNED = set(LABELS.values())  # rows with training seeds
CQL_EPISODES = 20_000  # CQLConfig's default, named in the policy so the table says it
HELD_OUT = ["--episodes", "50", "--batch", "50", "--seed", "1000000"]


def kinds(city: str) -> list[str]:
    return [k for k in TRAINING if k != "cnn" or city in GRID_CITIES]


def train_all(city: str, args) -> None:
    for kind in kinds(city):
        out = args.runs / f"{city}_{kind}"
        if (out / "summary.json").exists():
            print(f"{city} {kind}: trained already ({out})", flush=True)
            continue
        t0 = time.perf_counter()
        rc = train.main(["--scenario", city, "--data-dir", str(args.data_dir), *TRAINING[kind], "--seeds",
                         str(args.seeds), "--out", str(out), "--no-progress", "--overwrite"])
        if rc:
            sys.exit(f"training {city} {kind} failed ({rc})")
        print(f"{city} {kind}: trained in {time.perf_counter() - t0:.0f} s", flush=True)


def policies(city: str, args) -> dict[str, list[str]]:
    """method -> its policy names (one per training seed for the learned ones)."""
    out = {"ED": ["ed"], "no rebalancing": ["none"], "MPC-standard": ["mpc"], "MPC-tri-level (lower bound)": ["mpc3"],
           "CQL": [f"cql:{CQL_EPISODES}:{s}" for s in range(args.seeds)]}
    for kind in kinds(city):
        out[LABELS[kind]] = [f"checkpoint:{args.runs / f'{city}_{kind}'}/seed_{s}" for s in range(args.seeds)]
    return out


def evaluate_all(city: str, args) -> None:
    names = [n for group in policies(city, args).values() for n in group]
    base = RESULTS / f"paper_table_{city}"
    rc = evaluate.main(["--scenario", city, "--data-dir", str(args.data_dir), *HELD_OUT, "--policy", *names,
                        "--out", f"{base}.json", "--table", f"{base}.md", "--csv", f"{base}.csv"])
    if rc:
        sys.exit(f"evaluating {city} failed ({rc})")


def spread(values) -> str:
    v = np.asarray(values, float)
    return f"{v.mean():+.2f}% ± {v.std(ddof=1):.2f}" if v.size > 1 else f"{v.mean():+.2f}%"


def _sweep_key(policy: str) -> str:
    """A policy as the sweeps' rows are matched: a checkpoint by its run and seed (``<city>_<kind>/seed_<s>``), so
    that the committed sweeps, written with another checkout's absolute paths, are read in any checkout."""
    if not policy.startswith("checkpoint:"):
        return policy
    return "checkpoint:" + "/".join(Path(policy.removeprefix("checkpoint:")).parts[-2:])


def summarise(city: str, args) -> list[dict]:
    """One row per method: reward and gains (mean over its seeds, std across them)."""
    sweep = json.loads((RESULTS / f"paper_table_{city}.json").read_text())
    by_name = {_sweep_key(r["policy"]): r for r in sweep["results"]}

    def episodes(name):
        return np.asarray(by_name[name]["per_episode"]["reward"], float)

    ed, lower, upper = episodes("ed"), episodes("mpc3"), episodes("mpc")
    rows = []
    for method, names in policies(city, args).items():
        names = [_sweep_key(n) for n in names]
        if missing := [n for n in names if n not in by_name]:
            if method not in LEARNED and len(missing) == len(names):
                continue  # a sweep from before this baseline
            sys.exit(f"{RESULTS / f'paper_table_{city}.json'} has no row of {missing[0]} ({method}): its sweep "
                     "evaluated other policies; run without --report-only to evaluate these")
        per_seed = [episodes(n) for n in names]
        rewards = [r.mean() for r in per_seed]
        rows.append({
            "city": city, "method": method, "seeds": len(per_seed), "reward": float(np.mean(rewards)),
            "reward_std_over_seeds": float(np.std(rewards, ddof=1)) if len(rewards) > 1 else 0.0,
            "vs_ed_pct": [float(100 * (r.mean() / ed.mean() - 1)) for r in per_seed],
            "vs_mpc3_pct": [float(100 * (r.mean() / lower.mean() - 1)) for r in per_seed],
            "vs_mpc_pct": [float(100 * (r.mean() / upper.mean() - 1)) for r in per_seed],
            "served": float(np.mean([by_name[n]["served_demand"]["mean"] for n in names])),
            "rebalancing_cost": float(np.mean([by_name[n]["rebalancing_cost"]["mean"] for n in names])),
        })
    return rows


def markdown(rows: list[dict], bracket: dict) -> str:
    lines = []
    for city in dict.fromkeys(r["city"] for r in rows):
        b = bracket[city]
        lines += [f"### {city}", "",
                  f"Held-out: 50 demand seeds (1,000,000+), paired. MPC-tri-level is bracketed: "
                  f"lower bound `mpc3` {b['mpc3']:.0f} <= tri-level optimum <= MPC-standard {b['mpc']:.0f} "
                  f"(gap {b['gap_pct']:.2f}%).", "",
                  "| method | training seeds | reward (mean over seeds ± std across them) | vs ED | "
                  "vs MPC-tri-level (lower bound) | vs MPC-standard | served | rebalancing cost |", "|" + "---|" * 8]
        for r in (r for r in rows if r["city"] == city):
            reward = f"{r['reward']:.0f}" + (f" ± {r['reward_std_over_seeds']:.0f}" if r["seeds"] > 1 else "")
            lines.append(f"| {r['method']} | {r['seeds'] if r['method'] in LEARNED else '-'} | {reward} | "
                         f"{spread(r['vs_ed_pct'])} | {spread(r['vs_mpc3_pct'])} | {spread(r['vs_mpc_pct'])} | "
                         f"{r['served']:.0f} | {r['rebalancing_cost']:.0f} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data")
    p.add_argument("--seeds", type=seeds_arg, default=3)
    p.add_argument("--cities", nargs="+", default=list(CITIES))
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "paper", help="where the checkpoints go")
    p.add_argument("--report-only", action="store_true", help="no training or evaluation: rebuild the summary")
    args = p.parse_args()
    if len(set(args.cities)) < len(args.cities):
        p.error(f"--cities names a city twice: {' '.join(args.cities)}")
    for city in [] if args.report_only else args.cities:  # an unknown city fails now, not after others trained
        try:
            load_scenario(city, data_dir=args.data_dir)
        except ScenarioError as e:
            p.error(f"--cities: {e}")
    t0 = time.perf_counter()
    rows, bracket = [], {}
    for city in args.cities:
        if args.report_only:  # a table without its learned rows would replace the committed one
            missing = [args.runs / f"{city}_{kind}" for kind in kinds(city)
                       if not (args.runs / f"{city}_{kind}" / "summary.json").exists()]
            if missing:
                p.error(f"{missing[0]} holds no finished run: --report-only rebuilds the table from the runs in "
                        "--runs; run without it to train them")
        else:
            train_all(city, args)
            evaluate_all(city, args)
        city_rows = summarise(city, args)
        rows += city_rows
        reward = {r["method"]: r["reward"] for r in city_rows}
        bracket[city] = {"mpc3": reward["MPC-tri-level (lower bound)"], "mpc": reward["MPC-standard"],
                         "gap_pct": 100 * (reward["MPC-standard"] / reward["MPC-tri-level (lower bound)"] - 1)}
    text = markdown(rows, bracket)
    RESULTS.mkdir(parents=True, exist_ok=True)
    # other cities than the paper's three never replace the combined table
    name = "paper_tables" if args.cities == list(CITIES) else "paper_tables_" + "__".join(args.cities)
    (RESULTS / f"{name}.md").write_text(text)
    (RESULTS / f"{name}.json").write_text(json.dumps({"rows": rows, "bracket": bracket,
                                                      "wall_s": time.perf_counter() - t0}, indent=1))
    print(text)
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
