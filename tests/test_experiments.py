"""The experiment scripts refuse a run they could not report (before any training), and report what they ran."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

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


@pytest.mark.parametrize("pair", ["nyc_brooklyn", "nyc_brooklyn:", "chicago:chicago"])
def test_zero_shot_refuses_a_pair_that_is_not_two_cities(pair):
    run = subprocess.run([sys.executable, str(EXPERIMENTS / "zero_shot.py"), "--pairs", pair],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2
    assert "write a pair of two different cities as A:B" in run.stderr


def test_leave_one_out_refuses_to_leave_out_a_city_it_does_not_train_on():
    run = subprocess.run([sys.executable, str(EXPERIMENTS / "leave_one_out.py"), "--left-out", "rome", "atlantis"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2
    assert "--left-out atlantis: not among --cities" in run.stderr


def test_leave_one_out_report_counts_the_targets_and_says_what_its_runtime_covers(monkeypatch):
    """The rows of ``leave_one_out.city_row`` and the table and summary ``leave_one_out.report`` makes of them."""
    monkeypatch.syspath_prepend(str(EXPERIMENTS))
    import leave_one_out

    def row(city, others, target):
        return leave_one_out.city_row(city, {"ed": 100.0, "others": others, "target": target}, imbalance=0.25)

    rows = [row(f"city{i}", [101.0, 102.0, 103.0], [104.0, 104.0, 104.0]) for i in range(8)]
    rows += [row("below", [99.0, 103.0, 104.0], [103.0, 103.0, 103.0]),  # one seed below ED
             row("far", [101.0, 101.0, 101.0], [110.0, 110.0, 110.0])]  # 8.2% short of the target-trained
    cities = [r["city"] for r in rows]
    args = SimpleNamespace(features="scale-free", seeds=3, episodes=8000, batch=4, target_episodes=16000,
                           cities=cities, left_out=cities, report_only=False)
    text = leave_one_out.report(rows, args, runtime_s=600.0, train_s=540.0)
    table = [line for line in text.splitlines() if line.startswith("| city") or line.startswith("| below")
             or line.startswith("| far")]
    assert len(table) == 10
    assert "trained on the other nine vs ED" in text
    assert "| far | 0.25 | 100 | +1.00% ± 0.00 | +10.00% ± 0.00 | -8.18% | yes |" in text
    assert "| below | 0.25 | 100 | +2.00% ± 2.65 | +3.00% ± 0.00 | -0.97% | no |" in text
    assert ("Nine-city policy within 3% of the target-trained one on 9 of 10 left-out cities; "
            "above ED on every seed on 9 of 10.") in text
    assert "Runtime 10.0 min (9.0 min training)" in text
    assert "--left-out city0 city1" in text  # not the default cities: the command says which
    # four of ten left out: the policies are still nine-city ones
    args.left_out = cities[:4]
    assert "trained on the other nine vs ED" in leave_one_out.report(rows[:4], args, 600.0, 540.0)
    args.report_only = True
    assert "evaluation of the runs already trained" in leave_one_out.report(rows, args, 120.0, 540.0)
