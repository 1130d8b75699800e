"""Shared pytest fixtures."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The shared real-data folder beside the repository (or ``$AMODJAX_DATA_DIR``).

    Tests that use it skip with a reason when the folder is absent.
    """
    env = os.environ.get("AMODJAX_DATA_DIR")
    path = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"
    if not path.is_dir():
        pytest.skip(f"real-data folder not found: {path} (set AMODJAX_DATA_DIR)")
    return path


# The tests' programs are tiny and compiled once or twice each, so compiling is most of the suite's time
# (about half of every in-process test's), and these flags cut it 2-3x (a training chunk: 10.4 s with XLA's
# defaults, 3.5 s with these; `python benchmarks/bench_compile.py`, two runs):
# * no LLVM optimisation passes (level 0): they cost more than they save on programs run a few times;
# * XLA's older elemental emitters for fusions instead of its MLIR fusion emitters, whose pass pipelines
#   were a fifth of a compile;
# * no instructions above AVX, so no fused multiply-adds: LLVM contracts a multiply and an add only where
#   they land in one kernel, so with FMA a training run resumed with other chunk sizes (another program,
#   other fusions) came out 1 ulp from the uninterrupted one under the emitters above.  Without FMA every
#   operation rounds once, whatever the fusions, as IEEE arithmetic prescribes.
# The flags change roundings, not semantics: XLA's CPU backend compiles without fast-math under all of
# them.  Users get XLA's defaults (the resume test passes with them too).
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false --xla_cpu_max_isa=AVX"
CACHE_OPTIONS = {"jax_persistent_cache_min_compile_time_secs": 0.2, "jax_persistent_cache_min_entry_size_bytes": 0}


def pytest_configure(config):
    """One persistent JAX compilation cache for the whole session: many tests compile the same
    tiny programs (training runs of one configuration, rollouts of one city), and a hit skips
    XLA's compiler.  The main process makes a fresh directory (removed at the end, so timings never
    depend on an earlier run) and names it in the environment, which the xdist workers and every
    process a test starts inherit; JAX reads these variables when it is imported (``XLA_FLAGS`` when
    its CPU backend starts)."""
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # the main process (workers inherit it)
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()
        config._jax_cache = tempfile.mkdtemp(prefix="amodjax-jax-cache-")
        os.environ.update({"JAX_COMPILATION_CACHE_DIR": config._jax_cache,
                           **{name.upper(): str(value) for name, value in CACHE_OPTIONS.items()}})
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    for name, value in CACHE_OPTIONS.items():
        jax.config.update(name, value)


def pytest_collection_modifyitems(items):
    """The tests marked ``slow`` first (otherwise in their order): on two workers a long test started near the
    end would leave the other worker idle."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def pytest_unconfigure(config):
    if getattr(config, "_jax_cache", None):
        shutil.rmtree(config._jax_cache, ignore_errors=True)
