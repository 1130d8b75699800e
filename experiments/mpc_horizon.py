"""How long must MPC-standard's horizon be?  Mean episode reward vs horizon on the NYC 4x4 stand-in.

    python experiments/mpc_horizon.py [--data-dir ../shared/data] [--episodes 4]

The default horizon (``MPCConfig.horizon``) should be one beyond which a longer horizon changes
the reward by < 0.5%; the whole episode (60 steps) is the longest possible.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from amodjax.cities.city_json import load_city
from amodjax.cli.options import positive_int
from amodjax.core.scenario import ScenarioError
from amodjax.policies.mpc import MPCConfig, mpc_episodes

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", type=Path, default=ROOT.parent / "shared" / "data")
    p.add_argument("--episodes", type=positive_int, default=4)
    p.add_argument("--horizons", type=positive_int, nargs="+", default=[10, 20, 30, 60])
    args = p.parse_args()
    try:
        scenario = load_city(args.data_dir / "scenario_nyc4x4_reconstructed.json", 0.5, 7, 3, 0.5, 60)
    except ScenarioError as e:
        p.error(f"--data-dir: {e}")
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(100), i))(np.arange(args.episodes))
    rows = []
    for h in args.horizons:
        t0 = time.perf_counter()
        reward = mpc_episodes(scenario, keys, MPCConfig(horizon=h))["reward"].sum(-1).mean()
        rows.append((h, reward, (time.perf_counter() - t0) / args.episodes))
    best = rows[-1][1]
    print("| horizon | mean reward | vs longest | s / episode |\n|---|---|---|---|")
    for h, r, s in rows:
        print(f"| {h} | {r:.0f} | {100 * (r - best) / abs(best):+.2f}% | {s:.1f} |")


if __name__ == "__main__":
    main()
