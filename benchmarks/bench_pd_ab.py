"""A solver of this checkout (``pd``, or ``--backend ssp``) against the same solver of another commit, interleaved.

    python benchmarks/bench_pd_ab.py --against COMMIT [--backend pd|ssp] [--repeats 5] [--quick] [--rollouts]

This machine's speed drifts by up to 2x between runs minutes apart (benchmarks/RESULTS.md §1b), so
two separate benchmark runs do not compare two versions of a solver.  Here both versions solve the
same instances (``bench_rebalancing``'s heavy and realistic kinds), one batch after the other,
``--repeats`` times; the table gives each one's fastest run, their ratio, and how many instances
each version solves at a lower cost than the other (0 / 0: the same objective everywhere).
``--rollouts`` also times ED episodes of the NYC 4x4 stand-in (T=60, batch 1024, needs
``$AMODJAX_DATA_DIR``) under each version, interleaved the same way.  The other commit's module is
read with ``git show`` and loaded beside this one (on this checkout's other modules).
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
MODULES = {"pd": "amodjax/solvers/primal_dual.py", "ssp": "amodjax/solvers/ssp.py"}
SIZES = [(16, 1024), (64, 256), (100, 256), (400, 8)]


def load(backend: str, commit: str | None):
    """This checkout's module of ``backend`` (``commit`` None) or another commit's, loaded under its own name; the
    other's ``solve`` is registered as ``backend@commit`` (this checkout's ``backend`` stays as it is)."""
    if commit is None:
        return importlib.import_module(f"amodjax.solvers.{Path(MODULES[backend]).stem}")
    source = subprocess.run(["git", "show", f"{commit}:{MODULES[backend]}"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / f"{backend}_other.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(f"{backend}_other", path)
    module = importlib.util.module_from_spec(spec)
    register = registry.register
    registry.register = lambda name: register(f"{name}@{commit}")
    try:
        spec.loader.exec_module(module)
    finally:
        registry.register = register
    return module


def solver(module, backend, n):
    """The backend's batch solve (as ``rebalance`` calls it, vmapped) and, untimed, ``pd``'s phases (else None)."""
    mask = jnp.ones(n, bool)
    config = RebalancingSolver(backend)
    solve = jax.jit(jax.vmap(lambda i, d, c: module.solve(*sanitize(i, d, c, mask), None, config)))
    if backend != "pd":
        return solve, None
    return solve, jax.jit(jax.vmap(lambda i, d, c: module.primal_dual(*sanitize(i, d, c, mask), 4 * n).phases))


def rollouts(names, repeats):
    """ED episodes per second of the NYC 4x4 stand-in under each registered backend in ``names``, fastest of
    ``repeats`` interleaved runs of 1,024 episodes, and the mean reward of each."""
    from _common import DATA_DIR

    from amodjax.cities.city_json import load_city
    from amodjax.core.env import AMoDEnv, EnvConfig
    from amodjax.eval.evaluation import evaluate_policy
    from amodjax.policies import equal_distribution

    path = DATA_DIR / "scenario_nyc4x4_reconstructed.json"
    if not path.exists():
        sys.exit(f"--rollouts needs {path} (set AMODJAX_DATA_DIR)")
    city = load_city(path, 0.5, 7, 3, 0.5, 60)
    envs = [AMoDEnv(EnvConfig(solver=RebalancingSolver(name))) for name in names]
    best, reward = [0.0] * len(names), [0.0] * len(names)
    for _ in range(repeats):
        for k, env in enumerate(envs):
            run = evaluate_policy(env, equal_distribution, city, 1024, 1024, seed=0)
            best[k], reward[k] = max(best[k], run["episodes_per_s"]), float(run["per_episode"]["reward"].mean())
    return best, reward


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", required=True, help="the commit whose solver is compared (e.g. HEAD~1)")
    p.add_argument("--backend", choices=sorted(MODULES), default="pd")
    p.add_argument("--repeats", type=positive_int, default=5)
    p.add_argument("--quick", action="store_true", help="N = 16 and 64 only")
    p.add_argument("--rollouts", action="store_true", help="also ED rollouts of the NYC 4x4 stand-in, batch 1024")
    args = p.parse_args()
    ours, theirs = load(args.backend, None), load(args.backend, args.against)
    names = (f"{args.backend}@{args.against}", args.backend)
    print(f"{args.backend} of this checkout vs {args.backend} of {args.against}; fastest of {args.repeats} "
          f"interleaved runs, {jax.devices()[0].device_kind}\n")
    print(f"| instances | N | batch | {args.against} us / instance | this checkout us / instance | speed-up "
          f"| phases (max), before / now | instances cheaper: {args.against} / this checkout |")
    print("|---|---|---|---|---|---|---|---|")
    for kind in ("heavy", "realistic"):
        for n, batch in SIZES[:2] if args.quick else SIZES:
            inst = make_batch(np.random.default_rng(0), n, batch, kind)
            fns, phases = zip(*(solver(m, args.backend, n) for m in (theirs, ours)), strict=True)
            flows = [jax.block_until_ready(f(*inst)) for f in fns]  # compile
            best = [np.inf, np.inf]
            for _ in range(args.repeats):
                for k, f in enumerate(fns):
                    start = time.perf_counter()
                    jax.block_until_ready(f(*inst))
                    best[k] = min(best[k], (time.perf_counter() - start) / batch * 1e6)
            most = " / ".join(str(int(ph(*inst).max())) for ph in phases) if phases[1] else "-"
            cost = [np.asarray(flow_cost(f, inst[2])) for f in flows]
            print(f"| {kind} | {n} | {batch} | {best[0]:,.0f} | {best[1]:,.0f} | {best[0] / best[1]:.2f}x "
                  f"| {most} | {(cost[0] < cost[1]).sum()} / {(cost[1] < cost[0]).sum()} |", flush=True)
    if args.rollouts:
        rate, reward = rollouts(names, args.repeats)
        print(f"\nED rollouts, NYC 4x4 stand-in, T=60, batch 1024: {args.against} {rate[0]:,.0f} episodes/s "
              f"(mean reward {reward[0]:,.2f}), this checkout {rate[1]:,.0f} (mean reward {reward[1]:,.2f}): "
              f"{rate[1] / rate[0]:.2f}x")


if __name__ == "__main__":
    sys.exit(main())
