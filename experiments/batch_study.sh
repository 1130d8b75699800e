#!/usr/bin/env bash
# Why A2C's default is 2 episodes per update: the same 16,000 episodes at 16 per update (the
# batch-2 runs are those of experiments/a2c_learning.py).  DATA=../shared/data bash experiments/batch_study.sh
set -euo pipefail
if [ $# -gt 0 ]; then  # no options: --help (or anything else) shows the comment above instead of training
  sed -n '2,/^set -euo/p' "$0" | sed '$d'
  case "$1" in -h|--help) exit 0 ;; *) echo "$(basename "$0") takes no arguments (environment: DATA, PY)" >&2; exit 2 ;; esac
fi
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data}
PY=${PY:-.venv/bin/python}
for city in nyc4x4 nyc_brooklyn; do
  $PY train.py --scenario $city --data-dir "$DATA" --batch 16 --episodes 16000 --no-progress \
      --out runs/batch_study/${city}_b16 | tail -n 4
done
