"""Benchmark of the rebalancing backends: time per instance and accuracy vs HiGHS.

Usage: ``python benchmarks/bench_rebalancing.py [--quick]``.  Prints one markdown table
(backend x N x batch): microseconds per instance (compile excluded, median of repeats,
``block_until_ready``) and the relative objective gap ``(obj - opt) / max(opt, 1)``
against the exact optimum (:func:`amodjax.solvers.exact.rebalancing_lp`) on a sample.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from amodjax.solvers import RebalancingSolver, flow_cost, rebalance
from amodjax.solvers.exact import rebalancing_lp

BACKENDS = {
    "ssp (default)": RebalancingSolver(),
    "admm (1000 it)": RebalancingSolver("admm", iterations=1000),
    "boxosqp (4000 it)": RebalancingSolver("boxosqp", iterations=4000),
    "highs": RebalancingSolver("highs"),
}


def random_instance(rng, n):
    """Poisson idle (50-100 per region), floor(dirichlet * total) desired, euclidean times;
    every second instance has triangle-inequality violations."""
    pts = rng.uniform(0, 1, (n, 2))
    t = np.maximum(1, np.round(np.linalg.norm(pts[:, None] - pts[None], axis=-1)
                               * rng.uniform(6, 15)))
    if rng.random() < 0.5:
        t = t + (rng.random((n, n)) < 0.1) * rng.integers(1, 6, (n, n))
    np.fill_diagonal(t, 0)
    idle = rng.poisson(rng.uniform(50, 100), n)
    desired = np.floor(rng.dirichlet(np.full(n, rng.choice([0.3, 1.0, 5.0])))
                       * idle.sum()).astype(int)
    return idle, desired, t.astype(np.int32)


def make_batch(rng, n, batch):
    inst = [random_instance(rng, n) for _ in range(batch)]
    return tuple(jnp.asarray(np.stack(a)) for a in zip(*inst, strict=True))


def skip_reason(name, n, batch, quick):
    """Why a combination is not run (None = run it)."""
    if name.startswith("boxosqp") and (n > 16 or batch > 1):
        return "boxosqp ~0.15-0.3 s/instance"
    if name.startswith("highs") and n >= 400:
        return "HiGHS at N=400 too slow"
    if name.startswith("highs") and batch > 1:
        return "host callback runs sequentially: per-instance time = batch 1"
    if name.startswith("admm") and n > 16 and batch > 1:
        return "admm is not accurate beyond N=16 (see batch 1)"
    if name.startswith("ssp") and n * n * batch > 64 * 64 * 1024:
        return "minutes on 2 cores; per-instance time is flat in the batch at this N (see smaller batches)"
    if name.startswith("admm") and n >= 400:
        return "minutes on 2 cores"
    if quick and n > 16 and (batch > 1 or n >= 400):
        return "--quick"
    return None


def time_per_instance(fn, args, batch, repeats):
    fn(*args).block_until_ready()  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(*args).block_until_ready()
        times.append(time.perf_counter() - start)
    return 1e6 * float(np.median(times)) / batch


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes only (< 1 min)")
    args = parser.parse_args()
    sizes = (16, 64) if args.quick else (16, 64, 100, 400)
    batches = (1, 256) if args.quick else (1, 256, 1024)
    rng = np.random.default_rng(0)
    count = {16: 16, 64: 4, 100: 4}
    sample = {n: [random_instance(rng, n) for _ in range(count.get(n, 0))] for n in sizes}
    optimum = {n: np.array([rebalancing_lp(*p)[1] for p in sample[n]]) for n in sizes}
    rows = []
    for name, solver in BACKENDS.items():
        fn = jax.jit(jax.vmap(lambda i, d, t, m, k, s=solver: rebalance(i, d, t, m, k, s)))
        for n in sizes:
            accuracy = "-"
            for batch in batches:
                reason = skip_reason(name, n, batch, args.quick)
                if reason is not None:
                    rows.append((name, n, batch, f"skipped ({reason})", ""))
                    continue
                idle, desired, t = make_batch(rng, n, batch)
                mask = jnp.ones(idle.shape, bool)
                keys = jax.random.split(jax.random.PRNGKey(0), batch)
                repeats = 1 if name.startswith(("highs", "boxosqp")) or n > 16 else 3
                us = time_per_instance(fn, (idle, desired, t, mask, keys), batch, repeats)
                if accuracy == "-" and sample[n]:
                    accuracy = measure_accuracy(fn, sample[n], optimum[n])
                rows.append((name, n, batch, f"{us:,.1f}", accuracy))
                print(*rows[-1], sep=" | ", flush=True)
    print()
    print("| backend | N | batch | us / instance | gap vs HiGHS: median / max (infeasible) |")
    print("|---|---|---|---|---|")
    for name, n, batch, us, acc in rows:
        print(f"| {name} | {n} | {batch} | {us} | {acc} |")


def measure_accuracy(fn, sample, optimum):
    """Median / max relative gap and infeasible count on a sample of instances."""
    idle, desired, t = (jnp.asarray(np.stack(a)) for a in zip(*sample, strict=True))
    mask = jnp.ones(idle.shape, bool)
    keys = jax.random.split(jax.random.PRNGKey(1), idle.shape[0])
    flow = np.asarray(fn(idle, desired, t, mask, keys))
    out, inn = flow.sum(2), flow.sum(1)
    idle, desired = np.asarray(idle), np.asarray(desired)
    bad = ((flow < 0).any((1, 2)) | (out > idle).any(1) | (idle - out + inn < desired).any(1))
    gap = (np.asarray(flow_cost(flow, t)) - optimum) / np.maximum(optimum, 1)
    return f"{100 * np.median(gap):.3f}% / {100 * gap.max():.3f}% ({int(bad.sum())})"


if __name__ == "__main__":
    main()
