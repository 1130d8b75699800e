"""Service-area expansion (paper Table III): a GCN policy trained on the inner 4x4 of an 8x8 city, run on all 8x8.

    python experiments/service_area.py [--seeds 3] [--episodes 16000] [--full-episodes 12000]
                                       [--features paper scale-free] [--report-only]

The city is ``metro8x8`` (:mod:`amodjax.cities.field` with the homes near the centre): a dense
core, whose inner 4x4 regions (``metro8x8[18-21,26-29,34-37,42-45]``, the induced sub-city: trips
to or from the outer ring dropped) hold ~44% of the demand and ~67% of the fleet, and a sparse
outer ring that the expansion adds.  For each node-feature choice, A2C-GNN is trained with seeds
0 .. K-1 (``train.py --seeds K``, the default settings but the exact ``pd`` solver, much faster than
``ssp`` at 64 regions; everything here, baselines included, runs with it):

* on the inner 4x4 alone (``--episodes`` per seed): applied to the 8x8 with no fine-tuning
  ("A2C-GNN-0Shot");
* on the 8x8 itself (``--full-episodes`` per seed: fewer, since every step is a 64-region step;
  not too few: at 4,000 one seed of three, scale-free, had not left its random start, a plateau
  of ~2,500 updates at concentrations ~1 that it leaves by update ~3,000 and ends +20.8% vs ED).

Each seed's best validated checkpoint runs on the 8x8 on 50 held-out demand seeds (train.py's
final-evaluation seeds), paired with ED, no rebalancing and MPC-standard (perfect foresight,
HiGHS) on the same demand.  Writes ``experiments/results/service_area.{md,json}``: the paper's
table (reward with % deviation from MPC-standard, served demand, rebalancing cost; learned rows
averaged over seeds) and, per seed, the gain vs ED and the 0-shot policy's reward relative to the
8x8-trained one.  Training runs go to ``runs/service_area/``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from zero_shot import EVAL_EPISODES, EVAL_SEED, WITHIN_PCT, check_budget, reuse_compilations, seeds_arg, spread
from zero_shot import gain as pct

from amodjax.cli import evaluate, train
from amodjax.cli.options import FEATURES_METAVAR, features_arg, positive_int

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
CITY = "metro8x8"
INNER = "metro8x8[18-21,26-29,34-37,42-45]"  # rows 2-5, columns 2-5 of the 8x8
ABOVE_ED_PCT = 10.0  # issue 9: 0-shot within 3% of the 8x8-trained policy, both >= 10% above ED
METRICS = ("reward", "served_demand", "rebalancing_cost")
SOLVER = "pd"  # exact, and ~2.5x faster than the default ssp at 64 regions (RESULTS.md §1b)


def train_run(city: str, out: Path, features: str, episodes: int, args) -> Path:
    """A2C-GNN on ``city`` with seeds 0 .. args.seeds - 1 into ``out`` (``--report-only``: the run already there)."""
    if args.report_only:  # the tables label the runs with these options: the runs must have them
        return check_budget(out, episodes, seeds=args.seeds, features=features, cities=[city])
    rc = train.main(["--scenario", city, "--solver", SOLVER, "--features", features, "--episodes", str(episodes),
                     "--seeds", str(args.seeds), "--out", str(out), "--overwrite", "--no-progress"])
    if rc != 0:
        raise SystemExit(f"training on {city} ({features}) failed with exit code {rc}")
    return out


def sweep(city: str, policies: list[str], out: Path) -> dict[str, dict[str, float]]:
    """Mean reward, served demand and rebalancing cost on ``city`` of each policy (one paired sweep)."""
    rc = evaluate.main(["--scenario", city, "--solver", SOLVER, "--policy", *policies, "--episodes", str(EVAL_EPISODES),
                        "--batch", str(EVAL_EPISODES), "--seed", str(EVAL_SEED), "--out", str(out)])
    if rc != 0:
        raise SystemExit(f"evaluating on {city} failed with exit code {rc}")
    return {r["policy"]: {m: r[m]["mean"] for m in METRICS} for r in json.loads(out.read_text())["results"]}


def write_results(name: str, header: str, text: list[str], doc: dict, args, t0: float, train_s: float,
                  results: Path = RESULTS) -> None:
    """Print and write ``results/<name>.md`` (header, text, runtime) and ``<name>.json`` (``doc``, args, times)."""
    runtime = time.perf_counter() - t0
    footer = (f"Runtime {runtime / 60:.1f} min ({train_s / 60:.1f} min training) on the 2-core CPU machine "
              f"(`python experiments/{name}.py`).")
    out = "\n".join([header, "", *text, footer, ""])
    print("\n" + out)
    results.mkdir(parents=True, exist_ok=True)
    (results / f"{name}.md").write_text(out)
    doc = {**doc, "args": {k: str(v) for k, v in vars(args).items()}, "runtime_s": runtime, "train_s": train_s}
    (results / f"{name}.json").write_text(json.dumps(doc, indent=2))


def report(features: str, baselines: dict, runs: dict[str, list[dict]], seeds: int, args) -> tuple[list[str], dict]:
    """The paper-style table and the per-seed comparison for one feature choice."""
    mpc, ed = baselines["mpc"]["reward"], baselines["ed"]["reward"]
    rows = {"ED": [baselines["ed"]], "no rebalancing": [baselines["none"]],
            f"A2C-GNN-0Shot (trained on the inner 4x4, {args.episodes} episodes)": runs["inner"],
            f"A2C-GNN (trained on the 8x8, {args.full_episodes} episodes)": runs["full"],
            "MPC-standard": [baselines["mpc"]]}
    lines = [f"**Features {features}** ({seeds} training seeds; learned rows: mean over seeds)", "",
             "| policy | reward (% dev. MPC-standard) | vs ED (mean ± std over seeds) | served demand | "
             "rebalancing cost ($) |", "|---|---|---|---|---|"]
    for name, results in rows.items():
        reward = np.array([r["reward"] for r in results])
        lines.append(f"| {name} | {reward.mean():,.0f} ({pct(reward.mean(), mpc):+.1f}%) | {spread(pct(reward, ed))} | "
                     f"{np.mean([r['served_demand'] for r in results]):,.0f} | "
                     f"{np.mean([r['rebalancing_cost'] for r in results]):,.0f} |")
    zero, full = (np.array([r["reward"] for r in runs[k]]) for k in ("inner", "full"))
    relative = pct(zero.mean(), full.mean())
    above = min(pct(zero, ed).mean(), pct(full, ed).mean())
    met = bool(relative >= -WITHIN_PCT and above >= ABOVE_ED_PCT)
    lines += ["", f"0-shot vs 8x8-trained: {relative:+.2f}% (mean rewards over seeds); per seed 0-shot vs ED "
              f"{', '.join(f'{g:+.2f}%' for g in pct(zero, ed))}, 8x8-trained vs ED "
              f"{', '.join(f'{g:+.2f}%' for g in pct(full, ed))}.",
              f"Target (0-shot within {WITHIN_PCT:g}% of the 8x8-trained policy, both at least {ABOVE_ED_PCT:g}% "
              f"above ED): **{'met' if met else 'NOT met'}**.", ""]
    summary = {"zero_shot_vs_ed_pct": pct(zero, ed).tolist(), "full_vs_ed_pct": pct(full, ed).tolist(),
               "zero_shot_vs_full_pct": float(relative), "target_met": met}
    return lines, summary


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=seeds_arg, default=3)
    p.add_argument("--episodes", type=positive_int, default=16_000, help="training episodes per seed on the inner 4x4")
    p.add_argument("--full-episodes", type=positive_int, default=12_000, help="training episodes per seed on the 8x8")
    p.add_argument("--features", nargs="+", default=["paper", "scale_free"], type=features_arg,
                   metavar=FEATURES_METAVAR)
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "service_area")
    p.add_argument("--report-only", action="store_true", help="evaluate the runs already trained")
    args = p.parse_args()
    reuse_compilations(args.runs)
    t0 = time.perf_counter()
    trained = {f: {"inner": train_run(INNER, args.runs / f / "inner4x4", f, args.episodes, args),
                   "full": train_run(CITY, args.runs / f / "full8x8", f, args.full_episodes, args)}
               for f in args.features}
    train_s = time.perf_counter() - t0
    args.runs.mkdir(parents=True, exist_ok=True)
    baselines = sweep(CITY, ["ed", "none", "mpc"], args.runs / "eval_baselines.json")
    text, doc = [], {"baselines": baselines, "features": {}}
    for f, dirs in trained.items():
        ckpts = {k: [f"checkpoint:{d / f'seed_{s}'}" for s in range(args.seeds)] for k, d in dirs.items()}
        results = sweep(CITY, ["ed", *ckpts["inner"], *ckpts["full"]], args.runs / f"eval_{f}.json")
        if results["ed"] != baselines["ed"]:  # the same demand draws, the same dynamics: must be identical
            raise SystemExit(f"ED differs between the sweeps ({results['ed']} vs {baselines['ed']}): not paired")
        runs = {k: [results[c] for c in v] for k, v in ckpts.items()}
        lines, summary = report(f, baselines, runs, args.seeds, args)
        text += lines
        doc["features"][f] = {"runs": runs, **summary}
    write_results("service_area", f"Service-area expansion on {CITY} (paper Table III): A2C-GNN trained on the "
                  f"inner 4x4 (`{INNER}`) and run on the 8x8 with no fine-tuning, vs trained on the 8x8; "
                  f"{EVAL_EPISODES} held-out demand seeds, paired.", text, doc, args, t0, train_s)

if __name__ == "__main__":
    main()
