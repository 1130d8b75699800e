"""Granularity (paper Fig. 4 left): one continuous city at 4x4 .. 20x20; GCN policies trained on 4x4, or 4x4-10x10.

    python experiments/granularity.py [--seeds 3] [--episodes 16000] [--multi-episodes 2000]
                                      [--multi-init single none] [--features scale-free]
                                      [--resume | --report-only]

The city is the field city (:mod:`amodjax.cities.field`): the same demand field, fleet and
geography discretised at every granularity ``g``.  A2C-GNN runs, seeds 0 .. K-1 each
(``train.py --seeds K``, the default settings, the exact ``pd`` solver):

* trained on ``field4x4`` alone (``--episodes`` per seed, 2 per update as the default);
* trained on ``field4x4 field6x6 field8x8 field10x10`` together (episodes round-robin over the
  four; ``--multi-episodes`` per seed, ``--multi-batch`` per update: fewer than the single run,
  because every episode then costs a 100-region step; said in the table).  With
  ``--multi-init single`` (the default) each seed starts from the same seed's 4x4 policy
  (``train.py --init``: a curriculum, small city first); ``none``: from scratch; both: two runs.

Each seed's best validated checkpoint runs unchanged on ``field{g}x{g}`` for g = 4, 6, ..., 20
(paired with ED on the same held-out demand seeds: 50 episodes up to 12x12, 16 above), and
MPC-standard (perfect foresight, HiGHS) where it is fast enough (``--mpc-up-to``), with every policy
again on its 4 episodes (the first 4 held-out demand seeds).
Writes ``experiments/results/granularity.{md,json,png}`` (``granularity_paper.*`` with ``--features paper``):
the reward relative to ED at every g and relative to MPC-standard where it ran.  Training runs go
to ``runs/granularity/`` (``runs/granularity_paper/``);
``--resume`` continues runs an earlier invocation left unfinished (a finished one is only
re-evaluated), ``--report-only`` evaluates the runs as they are.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from zero_shot import check_budget, reuse_compilations, seeds_arg

from amodjax.agents import checkpoint
from amodjax.cli import evaluate, train
from amodjax.cli.options import FEATURES_METAVAR, features_arg, positive_int

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
SINGLE, MULTI = ["field4x4"], ["field4x4", "field6x6", "field8x8", "field10x10"]
SINGLE_BATCH = 2  # episodes per update on 4x4 alone: train.py's default
EVAL_SEED = 1_000_000  # train.py's held-out evaluation demand seeds
MPC_EPISODES = 4  # MPC-standard solves one LP per step: the first 4 of the held-out demand seeds, every policy


def train_run(name: str, cities: list[str], episodes: int, batch: int, args, init: Path | None = None) -> Path:
    out = args.runs / name
    if args.report_only:  # the tables label the runs with these options: the runs must have them
        return check_budget(out, episodes, seeds=args.seeds, features=args.features, cities=cities, batch=batch)
    again = "--resume" if args.resume and (out / "seed_0" / checkpoint.LAST).exists() else "--overwrite"
    rc = train.main(["--scenario", *cities, "--solver", "pd", "--features", args.features,
                     "--episodes", str(episodes), "--seeds", str(args.seeds), "--batch", str(batch),
                     *(["--init", str(init)] if init else []), "--out", str(out), again, "--no-progress"])
    if rc != 0:
        raise SystemExit(f"training {name} failed with exit code {rc}")
    return out


def evaluate_at(g: int, runs: dict[str, Path], args) -> dict:
    """Mean rewards on field{g}x{g}: ED, every seed of every run, and MPC-standard if g <= --mpc-up-to."""
    episodes = 50 if g <= 12 else 16
    target = f"field{g}x{g}"
    policies = ["ed"] + [f"checkpoint:{run / f'seed_{s}'}" for run in runs.values() for s in range(args.seeds)]
    out = args.runs / f"eval_{target}.json"
    rc = evaluate.main(["--scenario", target, "--policy", *policies, "--episodes", str(episodes),
                        "--batch", str(episodes), "--seed", str(EVAL_SEED), "--out", str(out)])
    if rc != 0:
        raise SystemExit(f"evaluating on {target} failed with exit code {rc}")
    rewards = {r["policy"]: r["reward"]["mean"] for r in json.loads(out.read_text())["results"]}
    result = {"g": g, "episodes": episodes, "ed": rewards["ed"],
              **{name: [rewards[f"checkpoint:{run / f'seed_{s}'}"] for s in range(args.seeds)]
                 for name, run in runs.items()}}
    if g <= args.mpc_up_to:  # the first episodes of the same demand seeds, MPC in the checkpoints' environment
        mpc_out = args.runs / f"eval_{target}_mpc.json"
        rc = evaluate.main(["--scenario", target, "--policy", "mpc", *policies, "--episodes", str(MPC_EPISODES),
                            "--seed", str(EVAL_SEED), "--out", str(mpc_out)])
        if rc != 0:
            raise SystemExit(f"MPC on {target} failed with exit code {rc}")
        mpc = {r["policy"]: r["reward"]["mean"] for r in json.loads(mpc_out.read_text())["results"]}
        result["mpc_episodes"] = {"mpc": mpc["mpc"], "ed": mpc["ed"],
                                  **{name: [mpc[f"checkpoint:{run / f'seed_{s}'}"] for s in range(args.seeds)]
                                     for name, run in runs.items()}}
    return result


def _mean_sd(gains: np.ndarray) -> str:
    """A table cell: the mean ± sd over seeds of gains in %."""
    return f"{gains.mean():+.2f}% ± {gains.std(ddof=1):.2f}" if gains.size > 1 else f"{gains[0]:+.2f}%"


def _yes(ok: bool) -> str:
    return "yes" if ok else "no"


def pct(x, ref) -> np.ndarray:
    return 100 * (np.asarray(x, float) - ref) / abs(ref)


def plot(rows: list[dict], names: dict[str, str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_mpc = [r for r in rows if "mpc_episodes" in r]
    fig, axes = plt.subplots(1, 2 if with_mpc else 1, figsize=(11 if with_mpc else 5.5, 3.5), squeeze=False)
    panels = [(axes[0, 0], rows, lambda r, key: pct(r[key], r["ed"]), "reward vs ED (%)")]
    if with_mpc:  # where MPC-standard ran, on its episodes
        panels.append((axes[0, 1], with_mpc, lambda r, key: pct(r["mpc_episodes"][key], r["mpc_episodes"]["mpc"]),
                       f"reward vs MPC-standard (%, {MPC_EPISODES} episodes)"))
    for ax, some, gain, ylabel in panels:
        g = [r["g"] for r in some]
        for key, label in names.items():
            gains = np.array([gain(r, key) for r in some])  # (G, seeds)
            ax.errorbar(g, gains.mean(1), yerr=gains.std(1, ddof=1) if gains.shape[1] > 1 else None, marker="o",
                        capsize=3, label=label)
        ax.axhline(0, color="grey", lw=0.8)
        ax.set_xlabel("granularity g (g x g regions)")
        ax.set_ylabel(ylabel)
        ax.set_xticks(g)
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=seeds_arg, default=3)
    p.add_argument("--episodes", type=positive_int, default=16_000, help="training episodes per seed on 4x4 alone")
    p.add_argument("--multi-episodes", type=positive_int, default=2_000, help="training episodes per seed on 4x4-10x10")
    p.add_argument("--multi-batch", type=positive_int, default=4,
                   help="episodes per update on 4x4-10x10 (one per city)")
    p.add_argument("--multi-init", nargs="+", choices=["single", "none"], default=["single"],
                   help="4x4-10x10 runs: from the 4x4 policy of the same seed (single) and/or from scratch (none)")
    p.add_argument("--features", default="scale_free", type=features_arg, metavar=FEATURES_METAVAR)
    p.add_argument("--granularities", type=positive_int, nargs="+", default=list(range(4, 21, 2)))
    p.add_argument("--mpc-up-to", type=int, default=8, help="run MPC-standard up to this granularity")
    p.add_argument("--runs", type=Path, help="training runs (default runs/granularity, with the paper's features "
                   "runs/granularity_paper)")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue the runs an earlier invocation left")
    again.add_argument("--report-only", action="store_true", help="evaluate the runs as they are")
    args = p.parse_args()
    stem = "granularity" if args.features == "scale_free" else f"granularity_{args.features}"  # the results' names
    args.runs = args.runs or ROOT / "runs" / stem
    reuse_compilations(args.runs)
    t0 = time.perf_counter()
    runs = {"single": train_run("single_4x4", SINGLE, args.episodes, SINGLE_BATCH, args)}
    for init in args.multi_init:
        start = runs["single"] if init == "single" else None
        runs[f"multi_from_{init}"] = train_run(f"multi_4x4_10x10_from_{init}", MULTI, args.multi_episodes,
                                               args.multi_batch, args, init=start)
    t1 = time.perf_counter()
    # the runs' own training wall time (a run resumed or reused here was trained by an earlier invocation)
    train_s = sum(json.loads((run / "summary.json").read_text())["wall_s"] for run in runs.values())
    rows = []
    for g in args.granularities:
        rows.append(evaluate_at(g, runs, args))
        print(rows[-1], flush=True)
    names = {"single": f"trained on 4x4 ({args.episodes} episodes)",
             "multi_from_single": f"4x4 policy, then trained on 4x4-10x10 ({args.multi_episodes} episodes)",
             "multi_from_none": f"trained on 4x4-10x10 from scratch ({args.multi_episodes} episodes)"}
    names = {key: names[key] for key in runs}
    lines = [f"| g | regions | episodes | {' | '.join(f'{label}: vs ED' for label in names.values())} | "
             f"MPC-standard vs ED ({MPC_EPISODES} episodes) | "
             f"{' | '.join(f'{label}: vs MPC-standard' for label in names.values())} |",
             "|---|---|---|" + "---|" * (2 * len(names) + 1)]
    for r in rows:
        cells = [_mean_sd(pct(r[key], r["ed"])) for key in names]
        mpc = r.get("mpc_episodes")
        mpc_cells = ([f"{pct(mpc['mpc'], mpc['ed']):+.2f}%", *(_mean_sd(pct(mpc[key], mpc["mpc"])) for key in names)]
                     if mpc else ["not run", *("-" for _ in names)])
        lines.append(f"| {r['g']} | {r['g'] ** 2} | {r['episodes']} | {' | '.join(cells)} | "
                     f"{' | '.join(mpc_cells)} |")
    above = [f"{label}: {_yes(all(pct(r[key], r['ed']).mean() > 0 for r in rows))} "
             f"(every seed: {_yes(all((pct(r[key], r['ed']) > 0).all() for r in rows))})"
             for key, label in names.items()]
    eval_s = time.perf_counter() - t1
    text = "\n".join([
        f"A2C-GNN on the field city at every granularity (features {args.features}, {args.seeds} training "
        f"seeds, mean ± std over seeds of the reward gain vs ED on held-out demand, paired).", "",
        f"`python experiments/granularity.py {' '.join(sys.argv[1:])}`", "", *lines, "",
        "Above ED at every granularity, mean over seeds (the issue's target is for a policy trained on "
        f"4x4-10x10): {'; '.join(above)}.",
        *([f"From scratch, the 4x4-10x10 policy has {args.multi_episodes} episodes "
           f"({args.multi_episodes // args.multi_batch} updates) against the 4x4 policy's {args.episodes} "
           f"({args.episodes // SINGLE_BATCH} updates), from which the curriculum run starts."]
          if "multi_from_none" in runs else []),
        f"Runtime on the 2-core CPU machine: training {train_s / 60:.1f} min (the runs' wall time), evaluation "
        f"{eval_s / 60:.1f} min, this invocation {(time.perf_counter() - t0) / 60:.1f} min"
        f"{' (--resume: runs trained earlier were re-evaluated, not retrained)' if args.resume else ''}.", ""])
    print("\n" + text)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{stem}.md").write_text(text)
    doc = {"rows": rows, "args": {k: str(v) for k, v in vars(args).items()}, "training_s": train_s,
           "evaluation_s": eval_s}
    (RESULTS / f"{stem}.json").write_text(json.dumps(doc, indent=2))
    plot(rows, names, RESULTS / f"{stem}.png")


if __name__ == "__main__":
    main()
