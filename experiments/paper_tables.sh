#!/usr/bin/env bash
# The paper-style tables (issue: evaluation sweeps): every policy on the same 50 held-out demand
# seeds per city, MPC-standard as the oracle; the learned policies as the default (best-validated)
# checkpoint of each of the 5 training seeds of experiments/a2c_learning.py (runs/learning/*).
#   DATA=../shared/data bash experiments/paper_tables.sh
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data}
PY=${PY:-.venv/bin/python}
R=runs/learning
OUT=experiments/results
SEEDS=${SEEDS:-0 1 2 3 4}
common=(--data-dir "$DATA" --episodes 50 --batch 50 --seed 1000000)
seeds() { for s in $SEEDS; do printf 'checkpoint:%s/seed_%s ' "$1" "$s"; done; }
# shellcheck disable=SC2046
$PY evaluate.py --scenario nyc4x4 "${common[@]}" \
    --policy ed none cql mpc $(seeds $R/nyc4x4_mlp) $(seeds $R/nyc4x4_gcn) \
    --out $OUT/paper_table_nyc4x4.json --table $OUT/paper_table_nyc4x4.md --csv $OUT/paper_table_nyc4x4.csv
# shellcheck disable=SC2046
$PY evaluate.py --scenario nyc_brooklyn "${common[@]}" \
    --policy ed none cql mpc $(seeds $R/nyc_brooklyn_mlp) $(seeds $R/nyc_brooklyn_gcn) \
    --out $OUT/paper_table_brooklyn.json --table $OUT/paper_table_brooklyn.md --csv $OUT/paper_table_brooklyn.csv
