"""The evaluate.py contract: options, JSON output, batch-size independence, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from amodjax.cli import evaluate

ROOT = Path(__file__).resolve().parents[2]
REQUIRED = {"scenario", "policy", "episodes", "seed", "reward", "served_demand", "rebalancing_cost",
            "wall_s", "episodes_per_s", "compile_s"}


def _run(tmp_path, *extra) -> dict:
    out = tmp_path / "result.json"
    rc = evaluate.main(["--scenario", "grid3x3", "--steps", "5", "--out", str(out), *extra])
    assert rc == 0
    return json.loads(out.read_text())


def test_writes_the_contract_fields(tmp_path):
    r = _run(tmp_path, "--policy", "ed", "--episodes", "6", "--batch", "4", "--seed", "3")
    assert REQUIRED <= r.keys()
    assert r["episodes"] == 6 and r["policy"] == "ed" and r["seed"] == 3
    assert set(r["reward"]) == {"mean", "std"} and len(r["per_episode"]["reward"]) == 6
    assert r["rebalancing_cost"]["mean"] > 0


def test_results_do_not_depend_on_the_batch_size(tmp_path):
    a = _run(tmp_path, "--policy", "ed", "--episodes", "5", "--batch", "5")
    b = _run(tmp_path, "--policy", "ed", "--episodes", "5", "--batch", "2")
    np.testing.assert_allclose(a["per_episode"]["reward"], b["per_episode"]["reward"], rtol=1e-6)


def test_no_rebalancing_costs_nothing(tmp_path):
    r = _run(tmp_path, "--policy", "none", "--episodes", "3", "--batch", "3", "--no-progress")  # (as train.py's)
    assert r["rebalancing_cost"]["mean"] == 0.0


def test_json_scenario_with_reference_knobs(tmp_path, data_dir):
    out = tmp_path / "b.json"
    rc = evaluate.main(["--scenario", str(data_dir / "scenario_nyc_brooklyn.json"), "--demand-ratio", "9",
                        "--json-hr", "19", "--json-tstep", "3", "--beta", "0.5", "--steps", "4",
                        "--policy", "none", "--episodes", "2", "--batch", "2", "--out", str(out)])
    assert rc == 0 and json.loads(out.read_text())["episodes"] == 2


@pytest.mark.parametrize("args, message", [
    (["--scenario", "atlantis"], "unknown scenario 'atlantis'"),
    (["--scenario", "grid0x3"], "'grid0x3': nlat must be >= 1, got 0"),  # a synthetic city's check, named
    (["--features", "scale free"], "invalid choice: 'scale free' (choose from 'paper', 'scale-free')"),
    (["--scenario", "nyc_brooklyn", "--data-dir", "/nonexistent"], "none of ['scenario_nyc_brooklyn.json'] found"),
    (["--scenario", "grid2x2", "--episodes", "0"], "--episodes: must be an integer >= 1, got 0"),
    (["--policy", "ed:xyz"], "policy 'ed' takes no argument, got 'ed:xyz'"),
    (["--policy", "mpc:abc"], "mpc:H needs a positive integer H, got 'abc'"),
    (["--policy", "checkpoint"], "policy 'checkpoint' needs a path: checkpoint:PATH"),
    (["--policy", "greedy"], "unknown policy 'greedy'"),
    (["--seed", str(2**64)], "a seed must be in [0, 2**63)"),
    (["--city-seed", "-1"], "a seed must be in [0, 2**63)"),
    (["--out", "/"], "--out / is a directory, not a file"),
    (["--policy", "ed", "none", "ed"], "--policy lists ed more than once"),  # the same row twice
    (["--policy", "checkpoint:runs/x", "checkpoint:runs/x/"], "--policy lists checkpoint:runs/x more than once"),
    (["--scenario", "grid2x2", "grid2x2"], "--scenario lists grid2x2 more than once"),
    (["--policy", "ed", "random", "--action", "sample"],
     "--action sample changes only checkpoint policies (their Dirichlet draws); none of --policy ed random is one"),
])
def test_bad_options_give_clear_errors(args, message):
    proc = subprocess.run([sys.executable, str(ROOT / "evaluate.py"), *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)
    assert proc.returncode == 2 and message in proc.stderr


def test_a_sub_city_by_name_takes_the_knobs_and_all_regions_is_the_city(tmp_path):
    whole = _run(tmp_path, "--policy", "ed", "--episodes", "3", "--batch", "3")
    out = tmp_path / "sub.json"
    rc = evaluate.main(["--scenario", "grid3x3[all]", "grid3x3[0,2,6,8;knn=1]", "--steps", "5", "--policy", "ed",
                        "--episodes", "3", "--batch", "3", "--out", str(out)])
    assert rc == 0
    same, corners = json.loads(out.read_text())["results"]
    assert same["steps"] == corners["steps"] == 5
    np.testing.assert_array_equal(same["per_episode"]["reward"], whole["per_episode"]["reward"])
    assert corners["scenario"] == "grid3x3[0,2,6,8;knn=1]" and corners["requests"]["mean"] < whole["requests"]["mean"]


@pytest.mark.parametrize("devices", [0, -1, "more"])
def test_a_count_of_devices_jax_does_not_see_is_refused_before_any_episode(devices, tmp_path, capsys):
    import jax

    count = jax.device_count() + 1 if devices == "more" else devices
    assert evaluate.main(["--scenario", "grid2x2", "--devices", str(count), "--out", str(tmp_path / "r.json")]) == 2
    message = f"--devices must be in [1, {jax.device_count()}] (the devices JAX sees), got {count}"
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


def test_ctrl_c_in_a_sweep_says_how_far_it_got_and_writes_nothing(tmp_path, monkeypatch, capsys):
    from amodjax.policies import registry

    real = registry.evaluate

    def ctrl_c_at_the_second(policy, *a):
        if policy == "none":
            raise KeyboardInterrupt
        return real(policy, *a)

    monkeypatch.setattr(registry, "evaluate", ctrl_c_at_the_second)
    out = tmp_path / "r.json"
    rc = evaluate.main(["--scenario", "grid2x2", "--steps", "3", "--episodes", "2", "--policy", "ed", "none",
                        "--out", str(out)])
    assert rc == 130 and not out.exists()
    assert "interrupted at none on grid2x2 (1 of 2 evaluations done): nothing written" in capsys.readouterr().err
