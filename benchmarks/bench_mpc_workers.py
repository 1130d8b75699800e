"""Host-run planners (MPC-standard, mpc3) on 1 and on several worker processes, side by side.

    python benchmarks/bench_mpc_workers.py [--scenario nyc4x4] [--episodes 50] [--workers 1 2]

Times ``mpc_episodes`` / the ``mpc3`` runner on the same episodes with each number of worker
processes (wall-clock, worker start-up and compilation included: what a table costs), and
checks that every configuration returns the same rewards.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import DATA_DIR, markdown_table  # noqa: E402

from amodjax.cities import load_scenario  # noqa: E402
from amodjax.cli.options import positive_int  # noqa: E402
from amodjax.core.env import EnvConfig  # noqa: E402
from amodjax.core.episode import episode_keys  # noqa: E402
from amodjax.policies.mpc import MPCConfig, mpc3_episode, mpc_episode, run_episodes  # noqa: E402

PLANNERS = {"mpc": mpc_episode, "mpc3": mpc3_episode}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="nyc4x4")
    p.add_argument("--episodes", type=positive_int, default=50)
    p.add_argument("--horizon", type=positive_int, default=MPCConfig.horizon)
    p.add_argument("--workers", type=positive_int, nargs="+", default=[1, 2])
    args = p.parse_args()
    scenario = load_scenario(args.scenario, data_dir=DATA_DIR)
    keys = episode_keys(1_000_000, args.episodes)
    config = MPCConfig(horizon=args.horizon)
    rows = []
    for name, episode in PLANNERS.items():
        reference = None
        for workers in args.workers:
            t0 = time.perf_counter()
            reward = run_episodes(episode, scenario, keys, config, EnvConfig(), workers)["reward"].sum(-1)
            wall = time.perf_counter() - t0
            reference = reward if reference is None else reference
            rows.append([name, args.scenario, args.episodes, workers, f"{wall:.1f}", f"{args.episodes / wall:.2f}",
                         f"{reward.mean():.0f}", "yes" if np.array_equal(reward, reference) else "NO"])
    print(markdown_table(["planner", "scenario", "episodes", "workers", "wall s", "episodes/s", "mean reward",
                          "same rewards as 1 worker"], rows))


if __name__ == "__main__":  # spawned workers re-import this file: only the main process runs
    main()
