"""The benchmark contract refuses bad options before any measurement, naming them."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.parametrize("args, message", [
    (["--n", "0"], "argument --n: must be an integer >= 1, got 0"),
    (["--n", "1"], "--n must be >= 2 (one region has nothing to rebalance), got 1"),
    (["--n", "4", "--batch", "0"], "argument --batch: must be an integer >= 1, got 0"),
    (["--n", "4", "--check", "0"], "argument --check: must be an integer >= 1, got 0"),  # was a ZeroDivisionError
    (["--n", "4", "--repeats", "0"], "argument --repeats: must be an integer >= 1, got 0"),  # wrote NaN
    (["--n", "4", "--backend", "bogus"], "argument --backend: invalid choice: 'bogus'"),
    (["--batch", "4", "--json", "x.json"], "--batch, --json configure one measurement: give --n too"),
    (["--n", "4", "--json", "/"], "--json / is a directory, not a file"),
    (["--n", "4", "--quick"], "--quick sizes the sweep and --n measures one configuration: give one"),
])
def test_bench_rebalancing_refuses_bad_options_before_measuring(args, message, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    bench = importlib.import_module("bench_rebalancing")
    monkeypatch.setattr(sys, "argv", ["bench_rebalancing.py", *args])
    monkeypatch.setattr(bench, "contract", lambda args: pytest.fail("measured despite a bad option"))
    with pytest.raises(SystemExit) as e:
        bench.main()
    assert e.value.code == 2 and message in capsys.readouterr().err
