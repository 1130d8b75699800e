"""Benchmark of the rebalancing backends: time per instance and accuracy vs HiGHS.

Usage: ``python benchmarks/bench_rebalancing.py [--quick]``.  Prints one markdown table
(backend x N x batch): microseconds per instance (compile excluded, median of repeats,
``block_until_ready``) and the relative objective gap ``(obj - opt) / max(opt, 1)``
against the exact optimum (:func:`amodjax.solvers.exact.rebalancing_lp`) on a sample.

One configuration, as a stable contract for checks (HiGHS timed in the same run on the same
instances; ``certified`` = instances whose flow passes the LP-duality certificate of
:mod:`amodjax.solvers.certificate`, with duals from the ``pd`` backend)::

    python benchmarks/bench_rebalancing.py --n N --batch B --backend NAME|default \
        [--instances realistic|heavy] --json OUT
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from amodjax.cli.options import positive_int, seed_arg
from amodjax.io import atomic_write_text, check_writable
from amodjax.solvers import RebalancingSolver, available, flow_cost, rebalance
from amodjax.solvers.exact import rebalancing_lp

BACKENDS = {
    "ssp (default)": RebalancingSolver(),
    "pd (exact primal-dual)": RebalancingSolver("pd"),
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


def realistic_instance(rng, n):
    """A city step: a few idle vehicles per region (Poisson, mean 2-10), desired counts from a
    noisy share of the fleet, integer travel times in steps on a grid-like city (1-2 steps per
    block) with a tenth of the pairs slower than the detour (triangle-inequality violations)."""
    side = int(np.ceil(np.sqrt(n)))
    rc = np.stack(np.divmod(np.arange(n), side), -1)
    t = np.maximum(1, np.abs(rc[:, None] - rc[None]).sum(-1) * rng.integers(1, 3))
    t = t + (rng.random((n, n)) < 0.1) * rng.integers(1, 4, (n, n))
    np.fill_diagonal(t, 0)
    idle = rng.poisson(rng.uniform(2, 10), n)
    desired = np.floor(rng.dirichlet(np.full(n, 2.0)) * idle.sum()).astype(int)
    return idle, desired, t.astype(np.int32)


INSTANCES = {"heavy": random_instance, "realistic": realistic_instance}


def make_batch(rng, n, batch, kind="heavy"):
    inst = [INSTANCES[kind](rng, n) for _ in range(batch)]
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
    if name.startswith("pd") and n * n * batch > 100 * 100 * 256:
        return "minutes on 2 cores; see the smaller batches"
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


def contract(args) -> dict:
    """One (n, batch, backend, instances) measurement with HiGHS beside it on the same instances."""
    from amodjax.solvers.certificate import certify
    from amodjax.solvers.common import sanitize
    from amodjax.solvers.primal_dual import primal_dual

    backend = RebalancingSolver().backend if args.backend == "default" else args.backend
    solver = RebalancingSolver(backend)
    rng = np.random.default_rng(args.seed)
    idle, desired, t = make_batch(rng, args.n, args.batch, args.instances)
    mask = jnp.ones(idle.shape, bool)
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    fn = jax.jit(jax.vmap(lambda i, d, tt, m, k: rebalance(i, d, tt, m, k, solver)))
    us = time_per_instance(fn, (idle, desired, t, mask, keys), args.batch, args.repeats)
    flow = fn(idle, desired, t, mask, keys)
    duals = jax.jit(jax.vmap(lambda i, d, tt, m: primal_dual(*sanitize(i, d, tt, m), 4 * args.n)))(
        idle, desired, t, mask)
    cert = jax.vmap(certify)(flow, idle, desired, t, mask, duals.u, duals.v)
    check = min(args.batch, args.check)
    highs = RebalancingSolver("highs")
    one = jax.jit(jax.vmap(lambda i, d, tt, m, k: rebalance(i, d, tt, m, k, highs)))
    sub = tuple(a[:check] for a in (idle, desired, t, mask, keys))
    highs_us = time_per_instance(one, sub, check, 1)
    optimum = np.array([rebalancing_lp(*(np.asarray(a[b]) for a in (idle, desired, t)))[1] for b in range(check)])
    gap = (np.asarray(flow_cost(flow[:check], t[:check])) - optimum) / np.maximum(optimum, 1)
    return {"n": args.n, "batch": args.batch, "backend": backend, "instances": args.instances,
            "us_per_instance": us, "highs_us_per_instance": highs_us,
            "gap_median": float(np.median(gap)), "gap_max": float(gap.max()), "gap_instances": check,
            "certified": int(np.asarray(cert["optimal"]).sum()), "solved": args.batch,
            "pd_phases_max": int(np.asarray(duals.phases).max()),
            "pd_budget_exhausted": int(np.asarray(duals.exhausted).sum())}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes only (< 1 min)")
    parser.add_argument("--n", type=positive_int, help="one configuration (the contract): regions (>= 2)")
    parser.add_argument("--batch", type=positive_int, default=1, help="instances solved in one vmapped call")
    parser.add_argument("--backend", default="default", choices=["default", *available()],
                        help="a registered backend or 'default'")
    parser.add_argument("--instances", choices=sorted(INSTANCES), default="heavy")
    parser.add_argument("--json", type=str, help="write the contract's result here")
    parser.add_argument("--check", type=positive_int, default=32,
                        help="instances compared with HiGHS (and timed for it)")
    parser.add_argument("--repeats", type=positive_int, default=3)
    parser.add_argument("--seed", type=seed_arg, default=0)
    args = parser.parse_args()
    contract_only = [f"--{k}" for k in ("batch", "backend", "instances", "json", "check", "repeats", "seed")
                     if getattr(args, k) != parser.get_default(k)]
    if args.n is None and contract_only:  # the full sweep would start and ignore them
        parser.error(f"{', '.join(contract_only)} configure one measurement: give --n too")
    if args.n is not None and args.quick:
        parser.error("--quick sizes the sweep and --n measures one configuration: give one")
    if args.n is not None and args.n < 2:
        parser.error(f"--n must be >= 2 (one region has nothing to rebalance), got {args.n}")
    if args.json:
        try:  # before the measurement, not after it
            check_writable(Path(args.json), "--json")
        except ValueError as e:
            parser.error(str(e))
    if args.n is not None:
        result = contract(args)
        print(json.dumps(result, indent=2))
        if args.json:
            atomic_write_text(Path(args.json), json.dumps(result, indent=2))
        return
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
