"""Results of evaluation sweeps as text: one run's KPI block, a paper-style markdown table, CSV rows."""

from __future__ import annotations

import csv
import io

TABLE_KPIS = ("reward", "served_demand", "rebalancing_cost")


def format_run(result: dict) -> str:
    rows = [("KPI (per episode)", "mean", "std")]
    for k in ("reward", "served_demand", "requests", "revenue", "trip_cost", "rebalancing_cost"):
        rows.append((k, f"{result[k]['mean']:.1f}", f"{result[k]['std']:.1f}"))
    width = max(len(r[0]) for r in rows)
    r = result
    lines = [f"{r['scenario']} | policy {r['policy']} | {r['episodes']} episodes | seed {r['seed']}"]
    lines += [f"  {a:<{width}}  {b:>12}  {c:>10}" for a, b, c in rows]
    lines.append(f"  {r['episodes_per_s']:.1f} episodes/s (wall {r['wall_s']:.2f} s, compile {r['compile_s']:.1f} s)")
    return "\n".join(lines)


def oracle_of(results: list[dict]) -> dict[str, float]:
    """Mean reward of the MPC oracle (``mpc`` or ``mpc:H``) per scenario, if it was evaluated."""
    return {r["scenario"]: r["reward"]["mean"] for r in results if r["policy"].partition(":")[0] == "mpc"}


def format_table(results: list[dict]) -> str:
    """Paper-style markdown table, one block of rows per scenario."""
    oracle = oracle_of(results)
    lines = ["| scenario | policy | reward | vs oracle | served demand | rebalancing cost | episodes/s |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        ref = oracle.get(r["scenario"])
        dev = f"{100 * (r['reward']['mean'] - ref) / abs(ref):+.1f}%" if ref else "-"
        cells = [f"{r[k]['mean']:.0f} ± {r[k]['std']:.0f}" for k in TABLE_KPIS]
        lines.append(f"| {r['scenario']} | {r['policy']} | {cells[0]} | {dev} | {cells[1]} | {cells[2]} | "
                     f"{r['episodes_per_s']:.1f} |")
    return "\n".join(lines)


def csv_text(results: list[dict]) -> str:
    """One CSV row per (scenario, policy): KPI means and stds, % vs the oracle, timings."""
    oracle = oracle_of(results)
    f = io.StringIO(newline="")
    w = csv.writer(f)
    w.writerow(["scenario", "policy", "episodes", *[f"{k}_{s}" for k in TABLE_KPIS for s in ("mean", "std")],
                "reward_vs_oracle_pct", "wall_s", "compile_s"])
    for r in results:
        ref = oracle.get(r["scenario"])
        dev = 100 * (r["reward"]["mean"] - ref) / abs(ref) if ref else ""
        w.writerow([r["scenario"], r["policy"], r["episodes"],
                    *[r[k][s] for k in TABLE_KPIS for s in ("mean", "std")], dev, r["wall_s"], r["compile_s"]])
    return f.getvalue()
