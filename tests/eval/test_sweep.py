"""Evaluation sweeps: policies x scenarios in one run, paired demand, tables, sharding, registry."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from amodjax.cities.synthetic import grid_city
from amodjax.cli import evaluate
from amodjax.core.env import AMoDEnv
from amodjax.policies import registry

ROOT = Path(__file__).resolve().parents[2]
SMALL = ["--steps", "4", "--episodes", "4", "--batch", "2"]


def test_sweep_writes_table_csv_json_with_paired_demand(tmp_path):
    out, table, rows = tmp_path / "s.json", tmp_path / "s.md", tmp_path / "s.csv"
    rc = evaluate.main(["--scenario", "grid2x2", "grid3x3", "--policy", "ed", "none", "random", *SMALL,
                        "--out", str(out), "--table", str(table), "--csv", str(rows)])
    assert rc == 0
    doc = json.loads(out.read_text())
    results = doc["results"]
    assert [(r["scenario"], r["policy"]) for r in results] == [
        (s, p) for s in ("grid2x2", "grid3x3") for p in ("ed", "none", "random")]
    for s in ("grid2x2", "grid3x3"):
        requests = [r["per_episode"]["requests"] for r in results if r["scenario"] == s]
        assert all(x == requests[0] for x in requests)  # the same demand draws for every policy
    md = table.read_text()
    assert md.count("\n") == 2 + 6 and "| grid3x3 | none |" in md
    with rows.open() as f:
        assert len(list(csv.DictReader(f))) == 6
    assert doc["sweep_s"] > 0


def test_a_new_policy_is_one_registered_function():
    @registry.policy("all_to_region_0")
    def _make(context, arg):
        return lambda key, obs, state, scenario: jnp.zeros(scenario.num_regions).at[0].set(1.0)

    try:
        context = registry.PolicyContext(AMoDEnv(), grid_city(2, 2, steps=3))
        run = registry.evaluate("all_to_region_0", context, episodes=2, batch=2, seed=0)
        assert run["per_episode"]["rebalancing_cost"].min() > 0
        assert registry.known("all_to_region_0")
    finally:
        registry.POLICIES.pop("all_to_region_0")


@pytest.mark.slow
def test_sharded_sweep_equals_single_device(tmp_path):
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2")
    outs = []
    for devices in ("1", "2"):
        out = tmp_path / f"d{devices}.json"
        subprocess.run([sys.executable, str(ROOT / "evaluate.py"), "--scenario", "grid3x3", "--policy", "ed",
                        "random", *SMALL, "--devices", devices, "--out", str(out)],
                       check=True, env=env, cwd=ROOT, capture_output=True, timeout=300)
        outs.append(json.loads(out.read_text())["results"])
    for a, b in zip(*outs, strict=True):
        for k in ("reward", "served_demand", "rebalancing_cost"):
            np.testing.assert_allclose(a["per_episode"][k], b["per_episode"][k], rtol=1e-6)
