"""ED rollouts on the NYC 4x4 stand-in: JAX env (vmapped batches) vs the NumPy/HiGHS loop.

    python benchmarks/bench_rollouts.py [--quick]

Scenario: scenario_nyc4x4_reconstructed.json, demand_ratio 0.5, json_hr 7, json_tstep 3,
beta 0.5, T 60 (the paper's NYC 4x4 setting).  Episodes per second exclude compilation.

Two speed-ups: against the original code itself (``ORIGINAL_S_PER_EPISODE``: the unchanged
reference with an in-process HiGHS, its best case, measured beside ours on this 2-core
machine) and against our own sequential NumPy + HiGHS loop (``amodjax.testing.reference``),
timed in this run and labelled as such.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import DATA_DIR, markdown_table  # noqa: E402

from amodjax.cities.city_json import load_city  # noqa: E402
from amodjax.core.demand import episode_requests  # noqa: E402
from amodjax.core.env import AMoDEnv, EnvConfig  # noqa: E402
from amodjax.core.scenario import to_numpy  # noqa: E402
from amodjax.eval.evaluation import evaluate_policy  # noqa: E402
from amodjax.policies import equal_distribution  # noqa: E402
from amodjax.solvers import RebalancingSolver  # noqa: E402
from amodjax.testing.reference import equal_distribution as ref_ed  # noqa: E402
from amodjax.testing.reference import run_episode  # noqa: E402

ORIGINAL_S_PER_EPISODE = 0.205  # the original gnn-rl-for-amod ED episode of this city, HiGHS in process


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] + " Needs the NYC 4x4 file: $AMODJAX_DATA_DIR "
                                "(default ../shared/data beside the repository).")
    p.add_argument("--quick", action="store_true", help="fewer episodes")
    p.add_argument("--solver", default=RebalancingSolver().backend)
    args = p.parse_args()
    path = DATA_DIR / "scenario_nyc4x4_reconstructed.json"
    if not path.exists():
        sys.exit(f"needs {path} (set AMODJAX_DATA_DIR)")
    scenario = load_city(path, 0.5, 7, 3, 0.5, 60)
    env = AMoDEnv(EnvConfig(solver=RebalancingSolver(backend=args.solver)))

    rows = []
    ref_episodes = 1 if args.quick else 3
    host = dict(to_numpy(scenario), steps=scenario.steps)
    t0 = time.perf_counter()
    ref_rewards = []
    for i in range(ref_episodes):
        demand = np.asarray(episode_requests(jax.random.key(i), scenario.demand_rate, scenario.poisson))
        ref_rewards.append(run_episode(host, demand, ref_ed)["reward"].sum())
    ref_rate = ref_episodes / (time.perf_counter() - t0)
    rows.append(["our NumPy + HiGHS loop (sequential)", 1, ref_episodes, "-", f"{ref_rate:.2f}",
                 f"{ref_rate * ORIGINAL_S_PER_EPISODE:.2f}x", "1x", f"{np.mean(ref_rewards):.0f}"])

    for batch in (1, 64, 256, 1024):
        episodes = batch * (1 if args.quick or batch >= 256 else 2) if batch > 1 else (4 if args.quick else 10)
        run = evaluate_policy(env, equal_distribution, scenario, episodes, batch, seed=0)
        rows.append([f"JAX env, solver {args.solver}", batch, episodes, f"{run['compile_s']:.1f}",
                     f"{run['episodes_per_s']:.1f}", f"{run['episodes_per_s'] * ORIGINAL_S_PER_EPISODE:.0f}x",
                     f"{run['episodes_per_s'] / ref_rate:.0f}x",
                     f"{run['per_episode']['reward'].mean():.0f}"])
        print(rows[-1], flush=True)

    print()
    print(f"ED rollouts, NYC 4x4 stand-in, T=60, {jax.device_count()} x {jax.devices()[0].platform}")
    print(markdown_table(["implementation", "batch", "episodes", "compile s", "episodes/s",
                          f"vs original ({ORIGINAL_S_PER_EPISODE} s/episode)", "vs our NumPy loop", "mean reward"],
                         rows))


if __name__ == "__main__":
    main()
