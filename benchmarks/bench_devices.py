"""Training and evaluation throughput and peak memory vs batch size and device count.

    python benchmarks/bench_devices.py [--quick]

Each configuration runs in its own process (so its peak resident memory is its own): one
device; two devices of one process (``XLA_FLAGS=--xla_force_host_platform_device_count=2`` on a
CPU, or the real devices when JAX sees several); and two processes of one device each, joined by
``jax.distributed`` on the loopback interface (what two hosts do, on one machine).  A2C-GCN
updates on grid4x4 (T = 20) and ED evaluation episodes, compile excluded; the peak RSS is
process 0's.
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


def worker(devices: int, batch: int, updates: int, processes: int, process_id: int, port: int) -> dict:
    import jax

    if processes > 1:
        jax.distributed.initialize(f"127.0.0.1:{port}", processes, process_id)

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
    for _ in range(2):
        state, _ = jax.block_until_ready(chunk(state, scenario))
    train_eps = 2 * batch * updates / (time.perf_counter() - t0)
    run = evaluate_policy(env, equal_distribution, scenario, 4 * batch, batch, 0, devices)
    return {"devices": devices, "processes": processes, "device_kind": jax.devices()[0].device_kind, "batch": batch,
            "train_episodes_per_s": train_eps, "eval_episodes_per_s": run["episodes_per_s"],
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--worker", nargs=6, type=int, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        print(json.dumps(worker(*args.worker)))
        return
    import socket

    from _common import markdown_table

    forced = dict(os.environ)
    forced.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    rows = []
    for batch in ((16,) if args.quick else (16, 64, 256)):
        for devices, processes in ((1, 1), (2, 1), (2, 2)):
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            procs = [subprocess.Popen([sys.executable, __file__, "--worker", str(devices), str(batch), "4",
                                       str(processes), str(i), str(port)],
                                      env=forced if processes == 1 else dict(os.environ),
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                     for i in range(processes)]
            outs = [p.communicate()[0] for p in procs]
            if any(p.returncode for p in procs):
                raise SystemExit(f"worker failed: devices={devices} processes={processes} batch={batch}")
            r = json.loads(outs[0].strip().splitlines()[-1])
            rows.append([r["device_kind"], r["devices"], r["processes"], r["batch"],
                         f"{r['train_episodes_per_s']:.1f}", f"{r['eval_episodes_per_s']:.1f}",
                         f"{r['peak_rss_mib']:.0f}"])
            print(rows[-1], flush=True)
    print()
    print(markdown_table(["device", "devices", "processes", "batch", "A2C training episodes/s",
                          "ED evaluation episodes/s", "peak RSS MiB (process 0)"], rows))


if __name__ == "__main__":
    main()
