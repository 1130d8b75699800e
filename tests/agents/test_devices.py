"""Training spread over devices equals training on one (two forced host devices, in subprocesses)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

from amodjax.agents import checkpoint
from amodjax.agents.a2c import A2CConfig, make_train
from amodjax.cities.synthetic import grid_city
from amodjax.core.env import AMoDEnv

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ["--scenario", "grid2x2", "--steps", "4", "--episodes", "8", "--batch", "4", "--updates-per-call", "2",
         "--seed", "5", "--eval-episodes", "2", "--val-episodes", "2", "--no-progress"]


def _train(out: Path, *extra) -> subprocess.CompletedProcess:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *TRAIN, "--out", str(out), *extra],
                          env=env, cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_two_device_training_equals_one_device_training(tmp_path):
    runs = {}
    for devices in ("1", "2"):
        proc = _train(tmp_path / devices, "--devices", devices)
        assert proc.returncode == 0, proc.stderr
        runs[devices] = tmp_path / devices
        assert json.loads((runs[devices] / "summary.json").read_text())["devices"] == int(devices)
    target = make_train(A2CConfig(episodes=8, batch=4, updates_per_call=2), AMoDEnv())[1](
        jax.random.key(0), grid_city(2, 2, steps=4))
    one, _ = checkpoint.load(runs["1"] / checkpoint.LAST, target)
    two, _ = checkpoint.load(runs["2"] / checkpoint.LAST, target)
    assert int(one.update) == int(two.update) == 2
    for a, b in zip(jax.tree.leaves(one.params), jax.tree.leaves(two.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    # a batch that does not split over the devices asked for is refused up front
    proc = _train(tmp_path / "odd", "--devices", "2", "--batch", "2", "--episodes", "6", "--updates-per-call", "1",
                  "--batch", "3")
    assert proc.returncode == 2 and "does not split evenly over 2 devices" in proc.stderr
