"""Learning results of A2C-GNN, A2C-MLP and A2C-CNN (issue: A2C-GNN), reproducible by one command.

    python experiments/a2c_learning.py [--episodes 16000] [--data-dir ../shared/data] [--runs runs/learning]

Trains, with the default A2C settings (batch 2, Adam 1e-3), on
* the NYC 4x4 stand-in (scenario_nyc4x4_reconstructed.json, 0.5 / 7 / 3 / 0.5, T 60): GCN, MLP, CNN;
* nyc_brooklyn (preset parameters, T 20): GCN, MLP;
each followed by train.py's held-out evaluation (50 episodes, mean action, demand seeds not used
in training, paired with ED on the same draws).  Writes ``experiments/results/a2c_learning.md``
(the table), ``a2c_learning.json`` and ``a2c_learning_curves.png`` (reward vs episodes and vs
seconds), and keeps each run's log and summary under ``experiments/results/a2c/<run>/``.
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

from amodjax.cli import train  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

RESULTS = ROOT / "experiments" / "results"
RUNS = [  # name, scenario options, network
    ("nyc4x4_gcn", ["--scenario", "nyc4x4"], "gcn"),
    ("nyc4x4_mlp", ["--scenario", "nyc4x4"], "mlp"),
    ("nyc4x4_cnn", ["--scenario", "nyc4x4"], "cnn"),
    ("nyc_brooklyn_gcn", ["--scenario", "nyc_brooklyn"], "gcn"),
    ("nyc_brooklyn_mlp", ["--scenario", "nyc_brooklyn"], "mlp"),  # for the paper table (CNN: grid cities only)
]


def read_log(path: Path) -> dict[str, np.ndarray]:
    rows = np.genfromtxt(path, delimiter=",", names=True)
    return {k: np.asarray(rows[k]) for k in rows.dtype.names}


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    window = max(1, min(window, len(y)))
    return np.convolve(y, np.ones(window) / window, mode="valid")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=16_000)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data")
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "learning", help="where checkpoints go")
    p.add_argument("--only", nargs="*", help="run only these names")
    args = p.parse_args()

    for name, scenario, network in RUNS:
        if args.only and name not in args.only:
            continue
        out = args.runs / name
        rc = train.main([*scenario, "--data-dir", str(args.data_dir), "--network", network,
                         "--episodes", str(args.episodes), "--batch", str(args.batch), "--seed", str(args.seed),
                         "--out", str(out), "--no-progress"])
        if rc != 0:
            sys.exit(f"training {name} failed ({rc})")
        keep = RESULTS / "a2c" / name
        keep.mkdir(parents=True, exist_ok=True)
        for f in ("log.csv", "summary.json"):
            shutil.copy(out / f, keep / f)

    # the table and the curves cover every run kept so far (so --only refreshes one row)
    table = []
    fig, (ax_ep, ax_s) = plt.subplots(1, 2, figsize=(11, 4))
    for name, _, _ in RUNS:
        keep = RESULTS / "a2c" / name
        if not (keep / "summary.json").exists():
            continue
        s = json.loads((keep / "summary.json").read_text())
        ev = s["final_eval"]
        table.append({
            "run": name, "episodes": s["episodes"], "train_s": s["wall_s"],
            "reward": ev["policy"]["reward"], "ed_reward": ev["ed"]["reward"],
            "gain_pct": ev["reward_gain_vs_ed_pct"],
            "served": ev["policy"]["served_demand"]["mean"], "ed_served": ev["ed"]["served_demand"]["mean"],
            "reb_cost": ev["policy"]["rebalancing_cost"]["mean"], "ed_reb_cost": ev["ed"]["rebalancing_cost"]["mean"],
        })
        log = read_log(keep / "log.csv")
        window = max(1, len(log["reward"]) // 50)
        ax_ep.plot(log["episodes"][window - 1:], smooth(log["reward"], window), label=name)
        ax_s.plot(log["wall_s"][window - 1:], smooth(log["reward"], window), label=name)

    for ax, xlabel in ((ax_ep, "training episodes"), (ax_s, "wall-clock seconds (2-core CPU)")):
        ax.set_xlabel(xlabel)
        ax.set_ylabel("episode reward (sampled actions, smoothed)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / "a2c_learning_curves.png", dpi=110)

    lines = ["| run | episodes | train s | reward (mean ± std) | ED reward | vs ED | served | ED served | "
             "rebalancing cost | ED rebalancing cost |", "|" + "---|" * 10]
    for r in table:
        lines.append(f"| {r['run']} | {r['episodes']} | {r['train_s']:.0f} | {r['reward']['mean']:.0f} ± "
                     f"{r['reward']['std']:.0f} | {r['ed_reward']['mean']:.0f} | {r['gain_pct']:+.2f}% | "
                     f"{r['served']:.0f} | {r['ed_served']:.0f} | {r['reb_cost']:.0f} | {r['ed_reb_cost']:.0f} |")
    text = "\n".join(lines)
    (RESULTS / "a2c_learning.md").write_text(
        "Made by `python experiments/a2c_learning.py` (held-out evaluation: 50 episodes, Dirichlet-mean "
        "actions, paired with ED on the same demand draws).\n\n" + text + "\n")
    (RESULTS / "a2c_learning.json").write_text(json.dumps(table, indent=2))
    print(text)


if __name__ == "__main__":
    main()
