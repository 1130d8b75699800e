"""Learning results of A2C-GNN and A2C-MLP over several training seeds, reproducible by one command.

    python experiments/a2c_learning.py [--seeds 5] [--episodes 16000] [--data-dir ../shared/data] [--only NAME ..]

Trains, with the default (stable) A2C settings, every run below with seeds 0 .. K-1 together in
one compiled, vmapped call (``train.py --seeds K``):
* the NYC 4x4 stand-in (scenario_nyc4x4_reconstructed.json, 0.5 / 7 / 3 / 0.5, T 60): GCN, MLP;
* nyc_brooklyn (preset parameters, T 20): GCN, MLP;
and the paper's algorithm (``--faithful``: batch 1, Adam 1e-3, no stabiliser) on NYC 4x4 with the
same seeds, for comparison (``--only nyc4x4_gcn_faithful``; not in the default list: ~4 min a seed).
Each seed's default checkpoint (the best validated one) and its last one are evaluated on 50
held-out demand seeds with the Dirichlet-mean action, paired with ED.  Writes
``experiments/results/a2c_learning.md`` (the table: means over seeds with their spread),
``a2c_learning.json`` and ``a2c_learning_curves.png`` (every seed's learning curve, one panel per
run), and keeps each seed's log (every 10th update), validations and summary under
``experiments/results/a2c/<run>/`` (``--report-only`` rebuilds the table and plot from them).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from zero_shot import seeds_arg  # noqa: E402

from amodjax.cli import train  # noqa: E402
from amodjax.cli.options import positive_int  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
RUNS = {  # name: (train.py options, in the default list)
    "nyc4x4_gcn": (["--scenario", "nyc4x4", "--network", "gcn"], True),
    "nyc_brooklyn_gcn": (["--scenario", "nyc_brooklyn", "--network", "gcn"], True),
    # the MLP as first measured (its default start, batch 2); the baseline recipe (ED start, batch 8)
    # and its seeds are in experiments/paper_tables.py
    "nyc4x4_mlp": (["--scenario", "nyc4x4", "--network", "mlp", "--no-ed-start"], True),
    "nyc_brooklyn_mlp": (["--scenario", "nyc_brooklyn", "--network", "mlp", "--no-ed-start"], True),
    "nyc4x4_gcn_faithful": (["--scenario", "nyc4x4", "--network", "gcn", "--faithful"], False),
}


def read_csv(path: Path) -> dict[str, np.ndarray]:
    rows = np.genfromtxt(path, delimiter=",", names=True)
    return {k: np.atleast_1d(rows[k]) for k in rows.dtype.names}


def thin_log(src: Path, dst: Path, every: int = 10) -> None:
    """Keep every ``every``-th update of a run's log.csv (the full log stays in the run directory)."""
    lines = src.read_text().splitlines()
    dst.write_text("\n".join([lines[0], *lines[every::every]]) + "\n")


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    window = max(1, min(window, len(y)))
    return np.convolve(y, np.ones(window) / window, mode="valid")


def spread(values) -> str:
    v = np.asarray(values, float)
    return f"{v.mean():+.2f}% ± {v.std(ddof=1) if v.size > 1 else 0:.2f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=seeds_arg, default=5)
    p.add_argument("--episodes", type=positive_int, default=16_000)
    p.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data")
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "learning", help="where checkpoints go")
    p.add_argument("--only", nargs="*", choices=sorted(RUNS), help="run only these (default: the default list)")
    p.add_argument("--report-only", action="store_true", help="no training: rebuild the table and plot from results")
    args = p.parse_args()

    for name, (options, default) in RUNS.items():
        if args.report_only or (args.only and name not in args.only) or (not args.only and not default):
            continue
        out = args.runs / name
        shutil.rmtree(out, ignore_errors=True)
        rc = train.main([*options, "--data-dir", str(args.data_dir), "--episodes", str(args.episodes),
                         "--seeds", str(args.seeds), "--out", str(out), "--no-progress"])
        if rc != 0:
            sys.exit(f"training {name} failed ({rc})")
        keep = RESULTS / "a2c" / name
        shutil.rmtree(keep, ignore_errors=True)
        for seed_dir in sorted(out.glob("seed_*")):
            (keep / seed_dir.name).mkdir(parents=True)
            for f in ("validation.csv", "summary.json"):
                shutil.copy(seed_dir / f, keep / seed_dir.name / f)
            thin_log(seed_dir / "log.csv", keep / seed_dir.name / "log.csv")
        shutil.copy(out / "summary.json", keep / "summary.json")

    # the table and the curves cover every run kept so far (so --only refreshes one row)
    kept = [n for n in RUNS if (RESULTS / "a2c" / n / "summary.json").exists()]
    table = []
    fig, axes = plt.subplots(1, len(kept), figsize=(4.2 * len(kept), 3.8), squeeze=False)
    for ax, name in zip(axes[0], kept, strict=True):
        keep = RESULTS / "a2c" / name
        across = json.loads((keep / "summary.json").read_text())
        seeds = [json.loads((keep / f"seed_{s}" / "summary.json").read_text()) for s in across["seeds"]]
        ev = [s["final_eval"] for s in seeds]
        table.append({
            "run": name, "seeds": across["seeds"], "episodes": across["episodes"], "train_s": across["wall_s"],
            "reward": [e["policy"]["reward"]["mean"] for e in ev], "ed_reward": ev[0]["ed"]["reward"]["mean"],
            "gain_pct": [e["reward_gain_vs_ed_pct"] for e in ev],
            "last_gain_pct": [e["last_reward_gain_vs_ed_pct"] for e in ev],
            "last_val_vs_best_pct": [s["validation"]["last_within_pct_of_best"] for s in seeds],
            "served": [e["policy"]["served_demand"]["mean"] for e in ev],
            "ed_served": ev[0]["ed"]["served_demand"]["mean"],
            "reb_cost": [e["policy"]["rebalancing_cost"]["mean"] for e in ev],
            "ed_reb_cost": ev[0]["ed"]["rebalancing_cost"]["mean"],
        })
        for s in across["seeds"]:
            log = read_csv(keep / f"seed_{s}" / "log.csv")
            window = max(1, len(log["reward"]) // 40)
            ax.plot(log["episodes"][window - 1:], smooth(log["reward"], window), lw=1, label=f"seed {s}")
        ax.axhline(ev[0]["ed"]["reward"]["mean"], color="k", ls="--", lw=1, label="ED (held-out)")
        ax.set_title(f"{name} ({len(across['seeds'])} seeds, {across['wall_s']:.0f} s)", fontsize=9)
        ax.set_xlabel("training episodes per seed")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("episode reward (sampled actions, smoothed)")
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / "a2c_learning_curves.png", dpi=110)

    lines = ["| run | seeds | episodes per seed | train s (all seeds) | reward, mean over seeds | ED reward | "
             "vs ED (best ckpt), mean ± std | min over seeds | vs ED (last ckpt) | last validation vs best | "
             "served (ED) | rebalancing cost (ED) |", "|" + "---|" * 12]
    for r in table:
        lines.append(
            f"| {r['run']} | {len(r['seeds'])} | {r['episodes']} | {r['train_s']:.0f} | "
            f"{np.mean(r['reward']):.0f} | "
            f"{r['ed_reward']:.0f} | {spread(r['gain_pct'])} | {min(r['gain_pct']):+.2f}% | "
            f"{spread(r['last_gain_pct'])} | {min(r['last_val_vs_best_pct']):+.2f}% (worst seed) | "
            f"{np.mean(r['served']):.0f} ({r['ed_served']:.0f}) | "
            f"{np.mean(r['reb_cost']):.0f} ({r['ed_reb_cost']:.0f}) |")
    per_seed = ["", "Per seed (vs ED, best checkpoint / last checkpoint):", ""]
    for r in table:
        cells = ", ".join(f"{s}: {g:+.1f}% / {gl:+.1f}%" for s, g, gl in zip(r["seeds"], r["gain_pct"],
                                                                            r["last_gain_pct"], strict=True))
        per_seed.append(f"* {r['run']}: {cells}")
    text = "\n".join(lines + per_seed)
    (RESULTS / "a2c_learning.md").write_text(
        "Made by `python experiments/a2c_learning.py` (held-out evaluation: 50 episodes, Dirichlet-mean "
        "actions, paired with ED on the same demand draws; std = across training seeds; 'last validation vs best' "
        "= the final validation reward relative to the seed's best, worst seed).\n\n" + text + "\n")
    (RESULTS / "a2c_learning.json").write_text(json.dumps(table, indent=2))
    print(text)


if __name__ == "__main__":
    main()
