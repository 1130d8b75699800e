#!/usr/bin/env bash
# The rebalancing benchmark contract at the sizes of issue 8, for the exact backends ssp and pd,
# on heavy (50-100 vehicles per region) and realistic (2-10) instances; one JSON per run in
# benchmarks/results/ and a markdown table on stdout.  ~8 min on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
out=benchmarks/results
mkdir -p "$out"
for kind in heavy realistic; do
  for cfg in "16 1024" "64 256" "100 256" "400 1"; do
    set -- $cfg
    for backend in ssp pd; do
      check=32; [ "$1" = 400 ] && check=20
      [ "$1" = 400 ] && [ "$backend" = ssp ] && check=1  # ssp takes ~6 s per N=400 instance
      # the median of 3 timed runs below N=400, where one takes 20 ms to 10 s (single runs of heavy ssp N=16 took
      # 25-60 us per instance within minutes on 2026-12-20), one at N=400
      repeats=3; [ "$1" = 400 ] && repeats=1
      "$PY" benchmarks/bench_rebalancing.py --n "$1" --batch "$2" --backend "$backend" --instances "$kind" \
        --check "$check" --repeats "$repeats" --json "$out/rebalancing_${backend}_n$1_b$2_${kind}.json" > /dev/null
    done
  done
  # N = 400 objectives against HiGHS on 20 instances (issue 8), pd only
  "$PY" benchmarks/bench_rebalancing.py --n 400 --batch 20 --backend pd --instances "$kind" --check 20 --repeats 1 \
    --json "$out/rebalancing_pd_n400_b20_${kind}.json" > /dev/null
done
"$PY" - <<'PYEOF'
import json, pathlib
rows = [json.loads(p.read_text()) for p in sorted(pathlib.Path("benchmarks/results").glob("rebalancing_*.json"))]
rows.sort(key=lambda r: (r["instances"], r["n"], r["backend"]))
print("| instances | N | batch | backend | us / instance | HiGHS us / instance | gap median / max (vs HiGHS, n) | certified | pd phases (max) |")
print("|---|---|---|---|---|---|---|---|---|")
for r in rows:
    print(f"| {r['instances']} | {r['n']} | {r['batch']} | {r['backend']} | {r['us_per_instance']:,.1f} | "
          f"{r['highs_us_per_instance']:,.0f} | {100*r['gap_median']:.3f}% / {100*r['gap_max']:.3f}% ({r['gap_instances']}) | "
          f"{r['certified']}/{r['solved']} | {r['pd_phases_max']} |")
PYEOF
