"""Training and evaluation throughput and peak memory vs batch size and device count.

    python benchmarks/bench_devices.py [--quick]

Each configuration runs in its own process (so its peak resident memory is its own) with
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` on a CPU, or the real devices when JAX
sees several: A2C-GCN updates on grid4x4 (T = 20) and ED evaluation episodes, compile excluded.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def worker(devices: int, batch: int, updates: int) -> dict:
    import jax

    import amodjax
    from amodjax.agents.a2c import A2CConfig, make_train
    from amodjax.eval.evaluation import episode_sharding, evaluate_policy
    from amodjax.policies import equal_distribution

    env, scenario = amodjax.make("grid4x4")
    sharding = episode_sharding(devices)
    config = A2CConfig(batch=batch, episodes=batch * updates, updates_per_call=updates)
    _, init, chunk = make_train(config, env, sharding)
    state = init(jax.random.key(0), scenario)
    state, _ = jax.block_until_ready(chunk(state, scenario))  # compile + first chunk
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(chunk(state, scenario))
    train_eps = batch * updates / (time.perf_counter() - t0)
    run = evaluate_policy(env, equal_distribution, scenario, 4 * batch, batch, 0, devices)
    return {"devices": devices, "device_kind": jax.devices()[0].device_kind, "batch": batch,
            "train_episodes_per_s": train_eps, "eval_episodes_per_s": run["episodes_per_s"],
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--worker", nargs=3, type=int, metavar=("DEVICES", "BATCH", "UPDATES"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        print(json.dumps(worker(*args.worker)))
        return
    from _common import markdown_table

    env = dict(os.environ)
    env.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    rows = []
    for batch in ((16,) if args.quick else (16, 64, 256)):
        for devices in (1, 2):
            out = subprocess.run([sys.executable, __file__, "--worker", str(devices), str(batch), "4"], env=env,
                                 capture_output=True, text=True, check=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            rows.append([r["device_kind"], r["devices"], r["batch"], f"{r['train_episodes_per_s']:.1f}",
                         f"{r['eval_episodes_per_s']:.1f}", f"{r['peak_rss_mib']:.0f}"])
            print(rows[-1], flush=True)
    print()
    print(markdown_table(["device", "devices", "batch", "A2C training episodes/s", "ED evaluation episodes/s",
                          "peak RSS MiB"], rows))


if __name__ == "__main__":
    main()
