#!/usr/bin/env bash
# What makes A2C stable at 2 episodes per update (issue: A2C-GNN must learn on every seed).
# NYC 4x4 stand-in, 16,000 episodes, seeds 0-4 trained together; one change at a time from the
# paper's algorithm at batch 2 (the default itself is the nyc4x4_gcn run of experiments/a2c_learning.py):
#   paper   Adam 1e-3, no concentration floor (concentration = softplus + 1e-20)
#   floor   Adam 1e-3, concentration = softplus + 1
#   lr      Adam 5e-4, no floor
# Prints, per configuration and seed, the held-out gain vs ED of the last and of the best-validated
# checkpoint, the final validation relative to the best, and the lowest concentration the last
# 500 updates saw (a collapsed region sits near 0).   DATA=../shared/data bash experiments/stability_ablation.sh
set -euo pipefail
if [ $# -gt 0 ]; then  # no options: --help (or anything else) shows the comment above instead of training
  sed -n '2,/^set -euo/p' "$0" | sed '$d'
  case "$1" in -h|--help) exit 0 ;; *) echo "$(basename "$0") takes no arguments (environment: DATA, PY)" >&2; exit 2 ;; esac
fi
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/stability}
CONFIGS=${CONFIGS:-paper floor lr}
mkdir -p "$OUT"
echo "| configuration | seed | last checkpoint vs ED | best checkpoint vs ED | last validation vs best | min concentration, last 500 updates |"
echo "|---|---|---|---|---|---|"
for name in $CONFIGS; do
  case $name in
    paper) opts=(--lr 1e-3 --min-concentration 0) ;;
    floor) opts=(--lr 1e-3) ;;
    lr) opts=(--min-concentration 0) ;;
    *) echo "unknown configuration $name" >&2; exit 2 ;;
  esac
  $PY train.py --scenario nyc4x4 --data-dir "$DATA" --seeds 5 --episodes 16000 --no-progress --overwrite \
      --out "$OUT/$name" "${opts[@]}" > "$OUT/$name.txt"
  $PY - "$OUT/$name" "$name" <<'PY'
import csv, json, sys
from pathlib import Path
run, name = Path(sys.argv[1]), sys.argv[2]
for d in sorted(run.glob("seed_*")):
    s = json.loads((d / "summary.json").read_text())
    with (d / "log.csv").open() as f:
        low = min(float(r["conc_min"]) for r in list(csv.DictReader(f))[-500:])
    f, v = s["final_eval"], s["validation"]
    print(f"| {name} | {s['seed']} | {f['last_reward_gain_vs_ed_pct']:+.2f}% | {f['reward_gain_vs_ed_pct']:+.2f}% "
          f"| {v['last_within_pct_of_best']:+.2f}% | {low:.3g} |")
PY
done
