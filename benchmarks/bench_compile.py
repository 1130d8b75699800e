"""How long XLA takes to compile one A2C training chunk, by compiler flags (why the tests set theirs).

    python benchmarks/bench_compile.py [--repeats 3] [--city grid2x2] [--steps 4]

Each flag set compiles the same program (``make_train``'s chunk: 2 updates of 4 episodes on a small
city, as the tests' runs) in a fresh interpreter, the sets taking turns ``--repeats`` times, since
this machine's speed drifts between runs minutes apart.  The table gives each set's median trace +
lowering and compile seconds: first XLA's defaults (what users get), then the flags of
``tests/conftest.py``'s ``FAST_COMPILE`` added one at a time, the last row being the tests' own.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from amodjax.cli.options import positive_int

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import markdown_table  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def tests_flags() -> list[str]:
    """``FAST_COMPILE`` of ``tests/conftest.py``, read from its source (importing it needs pytest)."""
    tree = ast.parse((ROOT / "tests" / "conftest.py").read_text())
    value = next(node.value for node in tree.body if isinstance(node, ast.Assign)
                 and any(getattr(t, "id", None) == "FAST_COMPILE" for t in node.targets))
    return ast.literal_eval(value).split()


def flag_sets() -> dict[str, str]:
    """XLA's defaults, then the tests' flags added one at a time (the last set is all of them)."""
    flags = tests_flags()
    return {"XLA's defaults": "", **{" + ".join(flags[: i + 1]): " ".join(flags[: i + 1]) for i in range(len(flags))}}


PROBE = """
import json, sys, time, jax, amodjax
from amodjax.agents.a2c import A2CConfig, make_train
env, city = amodjax.make(sys.argv[1], steps=int(sys.argv[2]))
_, init, chunk = make_train(A2CConfig(episodes=8, batch=4, updates_per_call=2), env)
state = init(jax.random.key(0), city)
t0 = time.perf_counter(); lowered = chunk.lower(state, city); t1 = time.perf_counter(); lowered.compile()
print(json.dumps({"lower_s": t1 - t0, "compile_s": time.perf_counter() - t1}))
"""


def probe(flags: str, city: str, steps: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    out = subprocess.run([sys.executable, "-c", PROBE, city, str(steps)], env={**env, "XLA_FLAGS": flags},
                         cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=positive_int, default=3)
    p.add_argument("--city", default="grid2x2")
    p.add_argument("--steps", type=positive_int, default=4)
    args = p.parse_args()
    sets = flag_sets()
    runs = {name: [] for name in sets}
    for _ in range(args.repeats):
        for name, flags in sets.items():
            runs[name].append(probe(flags, args.city, args.steps))
            print(name, runs[name][-1], flush=True)
    base = np.median([r["compile_s"] for r in runs["XLA's defaults"]])
    rows = []
    for name in sets:
        lower, compile_s = (float(np.median([r[k] for r in runs[name]])) for k in ("lower_s", "compile_s"))
        rows.append([name, f"{lower:.2f}", f"{compile_s:.2f}", f"{base / compile_s:.2f}x"])
    print()
    print(f"{args.city}, {args.steps} steps, median of {args.repeats} (sets alternated)")
    print(markdown_table(["XLA_FLAGS", "trace + lower s", "compile s", "compile vs defaults"], rows))


if __name__ == "__main__":
    main()
