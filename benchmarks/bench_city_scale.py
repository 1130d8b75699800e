"""ED rollouts on synthetic grid cities of 64, 100 and 400 regions, per rebalancing backend.

    python benchmarks/bench_city_scale.py [--quick]

``gridNxN`` cities (default options: 10 vehicles per region, T = 20), the equal-distribution
policy; episodes per second exclude compilation.  HiGHS is a host callback (one instance at a
time), so it runs fewer episodes: its episodes/s does not depend on the batch.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import markdown_table  # noqa: E402

import amodjax  # noqa: E402

# (city, backend, batch, episodes)
RUNS = [
    ("grid8x8", "pd", 256, 256), ("grid8x8", "ssp", 256, 256), ("grid8x8", "highs", 16, 16),
    ("grid10x10", "pd", 256, 256), ("grid10x10", "ssp", 256, 256), ("grid10x10", "highs", 8, 8),
    ("grid20x20", "pd", 16, 16), ("grid20x20", "ssp", 2, 2), ("grid20x20", "highs", 2, 2),
]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a quarter of the episodes")
    args = p.parse_args()
    rows = []
    for city, backend, batch, episodes in RUNS:
        if args.quick:
            batch = episodes = max(1, episodes // 4)
        env, scenario = amodjax.make(city, solver=backend)
        run = amodjax.evaluate("ed", env, scenario, episodes=episodes, batch=batch, seed=0)
        rows.append([city, scenario.num_regions, backend, run["batch"], episodes, f"{run['compile_s']:.1f}",
                     f"{run['episodes_per_s']:.2f}", f"{run['per_episode']['reward'].mean():.1f}",
                     f"{run['per_episode']['reward'][:2].mean():.1f}"])
        print(rows[-1], flush=True)
    print()
    print(f"ED rollouts on grid cities, T=20, {jax.device_count()} x {jax.devices()[0].platform}")
    print(markdown_table(["city", "N", "solver", "batch", "episodes", "compile s", "episodes/s", "mean reward",
                          "reward, episodes 0-1 (same demand for every solver)"], rows))


if __name__ == "__main__":
    main()
