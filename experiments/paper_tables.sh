#!/usr/bin/env bash
# The paper-style tables (Tables I-II) with every baseline over 3 training seeds and the
# MPC-tri-level bracket (mpc3 <= tri-level <= MPC-standard); see experiments/paper_tables.py.
#   DATA=../shared/data bash experiments/paper_tables.sh [--seeds 3] [--cities ...] [--report-only]
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data}
PY=${PY:-.venv/bin/python}
exec $PY experiments/paper_tables.py --data-dir "$DATA" "$@"
