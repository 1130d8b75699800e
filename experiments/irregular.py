"""Irregular geographies (paper Table IV): A2C-GNN on 16 regions that no grid represents.

    python experiments/irregular.py [--seeds 3] [--episodes 16000] [--features paper scale-free] [--report-only]

The service area is 16 regions of ``metro8x8`` in two disjoint pieces: a 3x4 downtown (rows
2-4, columns 2-5) and a 2x2 district in the far corner (rows 6-7, columns 6-7), with the graph
linking each region to its 3 nearest by travel time (``knn=3``; the induced grid graph would
leave the district an island).  Demand to or from the rest of the city is dropped.

For each node-feature choice A2C-GNN is trained on it with seeds 0 .. K-1 (``train.py --seeds K``,
the default settings with the ``pd`` solver, as the service-area runs, so that they evaluate in one
environment), and the policy trained by ``experiments/service_area.py`` on the inner 4x4
of the same city is run on it unchanged ("pre-trained", when that run exists).  All run on 50
held-out demand seeds (train.py's final-evaluation seeds) paired with ED, no rebalancing,
MPC-standard and ``mpc3`` (the MPC-tri-level lower bound: a valid policy with perfect foresight).
Writes ``experiments/results/irregular.{md,json}``: reward with % deviation from the MPC-tri-level
lower bound and from MPC-standard, served demand, rebalancing cost; learned rows averaged over
seeds.  Training runs go to ``runs/irregular/``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from service_area import ROOT, sweep, train_run, write_results
from zero_shot import gain as pct
from zero_shot import seeds_arg, spread

from amodjax.cli.options import FEATURES_METAVAR, features_arg, positive_int

CITY = "metro8x8[18-21,26-29,34-37,54-55,62-63;knn=3]"


def rows_of(features: str, baselines: dict, runs: dict[str, list[dict]]) -> list[str]:
    tri, mpc, ed = (baselines[k]["reward"] for k in ("mpc3", "mpc", "ed"))
    rows = {"ED": [baselines["ed"]], "no rebalancing": [baselines["none"]], **runs,
            "MPC-tri-level (lower bound, `mpc3`)": [baselines["mpc3"]], "MPC-standard": [baselines["mpc"]]}
    lines = [f"**Features {features}** (learned rows: mean over seeds)", "",
             "| policy | reward (% dev. MPC-tri-level lower bound) | % dev. MPC-standard | vs ED (mean ± std over "
             "seeds) | served demand | rebalancing cost ($) |", "|---|---|---|---|---|---|"]
    for name, results in rows.items():
        reward = np.array([r["reward"] for r in results])
        lines.append(f"| {name} | {reward.mean():,.0f} ({pct(reward.mean(), tri):+.1f}%) | "
                     f"{pct(reward.mean(), mpc):+.1f}% | {spread(pct(reward, ed))} | "
                     f"{np.mean([r['served_demand'] for r in results]):,.0f} | "
                     f"{np.mean([r['rebalancing_cost'] for r in results]):,.0f} |")
    return lines + [""]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=seeds_arg, default=3)
    p.add_argument("--episodes", type=positive_int, default=16_000, help="training episodes per seed")
    p.add_argument("--features", nargs="+", default=["paper", "scale_free"], type=features_arg,
                   metavar=FEATURES_METAVAR)
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "irregular")
    p.add_argument("--pretrained", type=Path, default=ROOT / "runs" / "service_area",
                   help="experiments/service_area.py's runs: their <features>/inner4x4 policies run here unchanged")
    p.add_argument("--report-only", action="store_true", help="evaluate the runs already trained")
    args = p.parse_args()
    t0 = time.perf_counter()
    trained = {f: train_run(CITY, args.runs / f, f, args.episodes, args) for f in args.features}
    train_s = time.perf_counter() - t0
    args.runs.mkdir(parents=True, exist_ok=True)
    baselines = sweep(CITY, ["ed", "none", "mpc", "mpc3"], args.runs / "eval_baselines.json")
    text, doc = [], {"baselines": baselines, "features": {}}
    for f, run in trained.items():
        ckpts = {"trained": [f"checkpoint:{run / f'seed_{s}'}" for s in range(args.seeds)]}
        pretrained = args.pretrained / f / "inner4x4"
        if all((pretrained / f"seed_{s}" / "checkpoint_best.msgpack").is_file() for s in range(args.seeds)):
            ckpts["pretrained"] = [f"checkpoint:{pretrained / f'seed_{s}'}" for s in range(args.seeds)]
        results = sweep(CITY, ["ed", *(c for v in ckpts.values() for c in v)], args.runs / f"eval_{f}.json")
        if results["ed"] != baselines["ed"]:  # the same demand draws, the same dynamics: must be identical
            raise SystemExit(f"ED differs between the sweeps ({results['ed']} vs {baselines['ed']}): not paired")
        where = pretrained.resolve()  # named from the checkout where it lies in it, else as given
        where = where.relative_to(ROOT.resolve()) if where.is_relative_to(ROOT.resolve()) else pretrained
        labels = {"trained": f"A2C-GNN (trained here, {args.episodes} episodes, {args.seeds} seeds)",
                  "pretrained": f"A2C-GNN pre-trained on the inner 4x4 (`{where}`), 0-shot"}
        runs = {labels[k]: [results[c] for c in v] for k, v in ckpts.items()}
        text += rows_of(f, baselines, runs)
        if "pretrained" not in ckpts:
            text += [f"(No pre-trained row: {pretrained} has no {args.seeds} seeds; run experiments/service_area.py "
                     "first.)", ""]
        doc["features"][f] = {"runs": runs}
    write_results("irregular", "Irregular geography (paper Table IV): 16 regions of metro8x8 in two disjoint "
                  f"pieces, k-nearest-neighbour graph (`{CITY}`); 50 held-out demand seeds, paired.", text, doc,
                  args, t0, train_s)

if __name__ == "__main__":
    main()
