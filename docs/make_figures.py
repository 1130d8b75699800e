"""Regenerate the README picture: ``python docs/make_figures.py`` writes ``docs/city_map.png``.

The default city (``grid_city()``, 4x4), one episode under equal distribution (ED), and the
step of that episode with the most rebalancing: idle vehicles at the decision point and the
rebalancing flow ED sends.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402

from amodjax.cities.synthetic import grid_city  # noqa: E402
from amodjax.core.env import AMoDEnv  # noqa: E402
from amodjax.policies import equal_distribution  # noqa: E402
from amodjax.viz.plot import city_map, episode_trace  # noqa: E402

OUT = Path(__file__).resolve().parent


def main() -> int:
    scenario = grid_city()
    trace = episode_trace(AMoDEnv(), equal_distribution, jax.random.key(0), scenario)
    t = int(np.argmax(trace["flow"].sum((1, 2))))
    ax = city_map(scenario, idle=trace["idle"][t], flow=trace["flow"][t],
                  title=f"grid_city() 4x4, step {t}: ED rebalances {int(trace['flow'][t].sum())} vehicles")
    ax.figure.set_size_inches(5.5, 4.6)
    path = OUT / "city_map.png"
    ax.figure.savefig(path, dpi=110)
    print(f"wrote {path} ({path.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
