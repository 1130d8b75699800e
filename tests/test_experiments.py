"""The experiment scripts refuse a run they could not report (before any training)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.mark.parametrize("script", ["zero_shot", "leave_one_out", "service_area", "granularity", "irregular",
                                    "paper_tables", "a2c_learning"])
def test_one_training_seed_is_refused_with_the_reason(script):
    """The tables give the spread over seeds, and a one-seed run has no ``seed_<s>/`` checkpoints to evaluate."""
    run = subprocess.run([sys.executable, str(EXPERIMENTS / f"{script}.py"), "--seeds", "1"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2
    assert "--seeds: must be >= 2" in run.stderr
