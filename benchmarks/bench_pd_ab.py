"""The ``pd`` solver of this checkout against the ``pd`` of another commit, interleaved in one process.

    python benchmarks/bench_pd_ab.py --against COMMIT [--repeats 5] [--quick]

This machine's speed drifts by up to 2x between runs minutes apart (benchmarks/RESULTS.md §1b), so
two separate benchmark runs do not compare two versions of a solver.  Here both versions solve the
same instances (``bench_rebalancing``'s heavy and realistic kinds), one batch after the other,
``--repeats`` times; the table gives each one's fastest run, their ratio, and checks that both
reach the same (optimal) objective.  The other commit's ``amodjax/solvers/primal_dual.py`` is read
with ``git show`` and loaded beside this one (on this checkout's other modules).
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from bench_rebalancing import make_batch

from amodjax.cli.options import positive_int
from amodjax.solvers import RebalancingSolver, flow_cost, registry
from amodjax.solvers.common import sanitize

ROOT = Path(__file__).resolve().parents[1]
MODULE = "amodjax/solvers/primal_dual.py"
SIZES = [(16, 1024), (64, 256), (100, 256), (400, 8)]


def load_pd(commit: str | None):
    """This checkout's ``primal_dual`` module (``commit`` None) or another commit's, loaded under its own name."""
    if commit is None:
        from amodjax.solvers import primal_dual
        return primal_dual
    source = subprocess.run(["git", "show", f"{commit}:{MODULE}"], cwd=ROOT, check=True, capture_output=True,
                            text=True).stdout
    path = Path(tempfile.mkdtemp()) / "primal_dual_other.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("primal_dual_other", path)
    module = importlib.util.module_from_spec(spec)
    register = registry.register
    registry.register = lambda name: (lambda fn: fn)  # keep this checkout's "pd" in the registry
    try:
        spec.loader.exec_module(module)
    finally:
        registry.register = register
    return module


def solver(module, n):
    """The registered backend's batch solve (as ``rebalance`` calls it, vmapped) and, untimed, its phases."""
    mask = jnp.ones(n, bool)
    solve = jax.jit(jax.vmap(lambda i, d, c: module.solve(*sanitize(i, d, c, mask), None, RebalancingSolver("pd"))))
    phases = jax.jit(jax.vmap(lambda i, d, c: module.primal_dual(*sanitize(i, d, c, mask), 4 * n).phases))
    return solve, phases


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", required=True, help="the commit whose pd is compared (e.g. HEAD~1)")
    p.add_argument("--repeats", type=positive_int, default=5)
    p.add_argument("--quick", action="store_true", help="N = 16 and 64 only")
    args = p.parse_args()
    ours, theirs = load_pd(None), load_pd(args.against)
    print(f"pd of this checkout vs pd of {args.against}; fastest of {args.repeats} interleaved runs, "
          f"{jax.devices()[0].device_kind}\n")
    print(f"| instances | N | batch | {args.against} us / instance | this checkout us / instance | speed-up "
          "| phases (max), before / now | same objective |")
    print("|---|---|---|---|---|---|---|---|")
    for kind in ("heavy", "realistic"):
        for n, batch in SIZES[:2] if args.quick else SIZES:
            inst = make_batch(np.random.default_rng(0), n, batch, kind)
            fns, phases = zip(*(solver(m, n) for m in (theirs, ours)), strict=True)
            flows = [jax.block_until_ready(f(*inst)) for f in fns]  # compile
            best = [np.inf, np.inf]
            for _ in range(args.repeats):
                for k, f in enumerate(fns):
                    start = time.perf_counter()
                    jax.block_until_ready(f(*inst))
                    best[k] = min(best[k], (time.perf_counter() - start) / batch * 1e6)
            most = [int(ph(*inst).max()) for ph in phases]
            same = bool(np.allclose(flow_cost(flows[0], inst[2]), flow_cost(flows[1], inst[2])))
            print(f"| {kind} | {n} | {batch} | {best[0]:,.0f} | {best[1]:,.0f} | {best[0] / best[1]:.2f}x "
                  f"| {most[0]} / {most[1]} | {'yes' if same else 'NO'} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
