"""Leave-one-out over the ten real cities: one GCN policy trained on nine, run on the tenth it never saw.

    python experiments/leave_one_out.py [--data-dir ../shared/data] [--seeds 3] [--episodes 8000]
                                        [--batch 4] [--features scale-free] [--report-only]

The ten real cities are the calibrated presets with public data (``zero_shot.REAL_CITIES``; the NYC 4x4
stand-in is left out, being a reconstruction).  For each city C, A2C-GNN is trained on the other
nine at once (``train.py --scenario ...``: padded to 18 regions and stacked, episodes round-robin
over the cities, ``--batch`` per update) with seeds 0 .. K-1, and on C alone (the reference:
"trained on the target").  Every seed's best validated checkpoint runs on C on 50 held-out demand
seeds (train.py's final-evaluation seeds), paired with ED.  The features are scale-free by
default: the cities' fleets range from 78 to 2,716 vehicles, which the paper's absolute counts
would present on scales a policy never saw.

Writes ``experiments/results/leave_one_out.{md,json}``: per left-out city the gain vs ED of the
nine-city policy and of the target-trained one (mean ± std over seeds) and their ratio; the
budget (``--episodes`` per seed, half the default 16,000) holds the 20 trainings to ~30 minutes
on the 2-core machine (30.0 min on 2026-12-18; the whole run, evaluation included, 36 min).
Training runs go to ``runs/leave_one_out/``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from zero_shot import EVAL_EPISODES, REAL_CITIES, WITHIN_PCT, evaluate_on, reuse_compilations, seeds_arg, spread
from zero_shot import gain as pct

from amodjax.cli import train

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"


def train_on(cities: list[str], out: Path, args) -> Path:
    if not args.report_only:
        rc = train.main(["--scenario", *cities, "--data-dir", str(args.data_dir), "--features", args.features,
                         "--episodes", str(args.episodes), "--batch", str(args.batch if len(cities) > 1 else 2),
                         "--seeds", str(args.seeds), "--out", str(out), "--overwrite", "--no-progress",
                         "--eval-episodes", "10"])  # train.py's own final check; the table's evaluation is below
        if rc != 0:
            raise SystemExit(f"training on {' '.join(cities)} failed with exit code {rc}")
    return out


def city_row(city: str, rewards: dict) -> dict:
    """One table row from ``evaluate_on``'s ``rewards`` (``ed``; ``others``, ``target``: per seed)."""
    return {"city": city, **rewards,
            "relative_pct": float(pct(np.mean(rewards["others"]), np.mean(rewards["target"]))),
            "above_ed_every_seed": bool((pct(rewards["others"], rewards["ed"]) > 0).all())}


def report(rows: list[dict], args, runtime_s: float, train_s: float) -> str:
    """The markdown table of ``rows`` (:func:`city_row`, one per left-out city) and its summary."""
    trained_on = "nine" if len(rows) == 10 else str(len(rows) - 1)  # cities per leave-one-out policy
    lines = [f"| left out | ED reward | trained on the other {trained_on} vs ED | trained on it vs ED | "
             f"{trained_on}-city vs target-trained | above ED on every seed |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['city']} | {r['ed']:,.0f} | {spread(pct(r['others'], r['ed']))} | "
                     f"{spread(pct(r['target'], r['ed']))} | {r['relative_pct']:+.2f}% | "
                     f"{'yes' if r['above_ed_every_seed'] else 'no'} |")
    within = sum(r["relative_pct"] >= -WITHIN_PCT for r in rows)
    above = sum(r["above_ed_every_seed"] for r in rows)
    command = "python experiments/leave_one_out.py"
    runtime = (f"Runtime {runtime_s / 60:.1f} min: evaluation of the runs already trained (`{command} --report-only`), "
               f"whose training took {train_s / 60:.1f} min (their `summary.json` wall_s)." if args.report_only else
               f"Runtime {runtime_s / 60:.1f} min ({train_s / 60:.1f} min training) on the 2-core CPU machine "
               f"(`{command}`).")
    return "\n".join([
        f"Leave-one-out over {len(rows)} real cities: A2C-GNN trained on the others together (features "
        f"{args.features}, {args.seeds} seeds x {args.episodes} episodes, batch {args.batch}, round-robin over the "
        f"cities) vs trained on the left-out city alone ({args.episodes} episodes); {EVAL_EPISODES} held-out demand "
        "seeds, paired with ED; mean ± std over seeds.", "", *lines, "",
        f"{trained_on.capitalize()}-city policy within {WITHIN_PCT:g}% of the target-trained one on {within} of "
        f"{len(rows)} cities; above ED on every seed on {above} of {len(rows)}.", runtime, ""])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data")
    p.add_argument("--seeds", type=seeds_arg, default=3)
    p.add_argument("--episodes", type=int, default=8_000, help="training episodes per seed (each run)")
    p.add_argument("--batch", type=int, default=4, help="episodes per update, nine-city runs (divides --episodes)")
    p.add_argument("--features", default="scale-free", choices=["paper", "scale-free"])
    p.add_argument("--cities", nargs="+", default=list(REAL_CITIES), help="the cities (default: the ten)")
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "leave_one_out")
    p.add_argument("--report-only", action="store_true", help="evaluate the runs already trained")
    args = p.parse_args()
    reuse_compilations(args.runs)
    t0 = time.perf_counter()
    runs = {c: {"others": train_on([o for o in args.cities if o != c], args.runs / f"without_{c}", args),
                "target": train_on([c], args.runs / f"only_{c}", args)} for c in args.cities}
    train_s = time.perf_counter() - t0
    if args.report_only:  # the trainings' own wall-clock times, as train.py recorded them
        train_s = sum(json.loads((run / "summary.json").read_text())["wall_s"]
                      for pair in runs.values() for run in pair.values())
    rows = [city_row(c, evaluate_on(c, runs[c], args.seeds, args.data_dir, args.runs / f"eval_{c}.json"))
            for c in args.cities]
    runtime = time.perf_counter() - t0
    text = report(rows, args, runtime, train_s)
    print("\n" + text)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "leave_one_out.md").write_text(text)
    doc = {"rows": rows, "args": {k: str(v) for k, v in vars(args).items()}, "runtime_s": runtime, "train_s": train_s}
    (RESULTS / "leave_one_out.json").write_text(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
