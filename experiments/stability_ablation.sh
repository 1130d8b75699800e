#!/usr/bin/env bash
# What makes A2C stable at 2 episodes per update (issue: A2C-GNN must learn on every seed).
# NYC 4x4 stand-in, 16,000 episodes, seeds 1 and 2 (the ones the paper's settings collapse on),
# trained together; one change at a time from the paper's algorithm at batch 2:
#   paper      lr 1e-3, no concentration floor
#   floor      lr 1e-3, concentration = softplus + 1
#   floor+clip lr 1e-3, floor, global gradient norm clipped at 1
#   lr         lr 5e-4, no floor
#   default    lr 5e-4, floor (the default)
# Prints, per configuration and seed, the held-out gain vs ED of the last and of the best-validated
# checkpoint and the final validation relative to the best.   DATA=../shared/data bash experiments/stability_ablation.sh
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data}
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/stability}
run() {
  local name=$1; shift
  $PY train.py --scenario nyc4x4 --data-dir "$DATA" --seed 1 2 --episodes 16000 --no-progress --overwrite \
      --out "$OUT/$name" "$@" > "$OUT/$name.txt"
  for s in 1 2; do
    $PY - "$OUT/$name/seed_$s/summary.json" "$name" "$s" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
f, v = d["final_eval"], d["validation"]
print(f"| {sys.argv[2]} | {sys.argv[3]} | {f['last_reward_gain_vs_ed_pct']:+.2f}% | {f['reward_gain_vs_ed_pct']:+.2f}% "
      f"| {v['last_within_pct_of_best']:+.2f}% | {d['wall_s']:.0f} |")
PY
  done
}
mkdir -p "$OUT"
echo "| configuration | seed | last checkpoint vs ED | best checkpoint vs ED | last validation vs best | train s (2 seeds) |"
echo "|---|---|---|---|---|---|"
run paper --lr 1e-3 --min-concentration 0
run floor --lr 1e-3
run floor+clip --lr 1e-3 --max-grad-norm 1
run lr --min-concentration 0
run default
