"""One policy trained on several cities at once: round-robin episodes, per-city logs and evaluations."""

from __future__ import annotations

import csv
import dataclasses
import json

import jax
import numpy as np
import pytest

from amodjax.agents.a2c import A2CConfig, make_train
from amodjax.cities.synthetic import grid_city
from amodjax.cli import evaluate, train
from amodjax.core.env import AMoDEnv
from amodjax.core.scenario import city, pad, stack

A = grid_city(2, 2, steps=4, vehicles_per_region=5, seed=0)
B = grid_city(2, 3, steps=4, vehicles_per_region=4, seed=1)
CONFIG = A2CConfig(episodes=8, batch=2, updates_per_call=2)


@pytest.mark.parametrize("returns", ["episode", "batch", "ed"])
def test_two_copies_of_a_city_train_exactly_like_the_city(returns):
    _, init, chunk = make_train(dataclasses.replace(CONFIG, returns=returns), AMoDEnv())
    alone, _ = chunk(init(jax.random.key(3), A), A)
    twice, metrics = chunk(init(jax.random.key(3), stack([A, A])), stack([A, A]))
    for x, y in zip(jax.tree.leaves(alone.params), jax.tree.leaves(twice.params), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-7)
    assert metrics["reward_by_city"].shape == (2, 2)


def test_episodes_go_round_robin_over_the_cities():
    """Update 0 with a batch of 2 on [A, B]: episode 0 runs on A, episode 1 on B (both padded to B's size)."""
    agent, init, chunk = make_train(CONFIG, AMoDEnv())
    both = stack([A, B])
    state = init(jax.random.key(4), both)
    _, metrics = chunk(state, both, 1)
    keys = jax.random.split(jax.random.fold_in(state.run_key, 0), 2)
    for c in range(2):  # each city's reward in the update is that of its own episode, with that key
        _, _, rewards, _ = agent.collect(state.params["actor"], keys[c], city(both, c))
        assert float(metrics["reward_by_city"][0, c]) == pytest.approx(float(rewards.sum()), rel=1e-5)
    _, _, padded_a, _ = agent.collect(state.params["actor"], keys[0], pad(A, B.num_regions))
    assert float(metrics["reward_by_city"][0, 0]) == pytest.approx(float(padded_a.sum()), rel=1e-5)


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_train_py_on_two_cities_logs_validates_and_evaluates_each(tmp_path, capsys):
    out = tmp_path / "two"
    rc = train.main(["--scenario", "grid2x2", "grid2x3", "--steps", "4", "--episodes", "8", "--batch", "2",
                     "--updates-per-call", "2", "--eval-episodes", "2", "--val-episodes", "2", "--no-progress",
                     "--out", str(out)])
    assert rc == 0
    log = _rows(out / "log.csv")
    assert len(log) == 4 and all(np.isfinite(float(r["reward:grid2x2"])) for r in log)
    val = _rows(out / "validation.csv")
    for r in val:  # the score is the mean of the cities' gains
        assert float(r["gain_vs_ed_pct"]) == pytest.approx(
            (float(r["gain_vs_ed_pct:grid2x2"]) + float(r["gain_vs_ed_pct:grid2x3"])) / 2, abs=0.02)
    summary = json.loads((out / "summary.json").read_text())
    by_city = summary["final_eval"]["by_city"]
    assert sorted(by_city) == ["grid2x2", "grid2x3"] and summary["cities"] == ["grid2x2", "grid2x3"]
    assert summary["final_eval"]["reward_gain_vs_ed_pct"] == pytest.approx(
        np.mean([by_city[c]["reward_gain_vs_ed_pct"] for c in by_city]))
    assert summary["config"]["scenario"]["scenario"] == ["grid2x2", "grid2x3"]
    capsys.readouterr()
    # the policy runs on a city it was not trained on
    assert evaluate.main(["--scenario", "grid3x3", "--steps", "4", "--policy", f"checkpoint:{out}",
                          "--episodes", "2", "--batch", "2"]) == 0


@pytest.mark.parametrize("args, message", [
    (["--scenario", "grid2x2", "grid2x2"], "lists a city twice"),
    (["--scenario", "grid2x2", "grid2x3", "--network", "cnn"], "--network cnn runs on one grid"),
])
def test_bad_city_lists_are_refused(args, message, tmp_path, capsys):
    assert train.main([*args, "--steps", "4", "--episodes", "4", "--out", str(tmp_path / "r")]) == 2
    assert message in capsys.readouterr().err


def test_cities_of_different_episode_lengths_are_not_stacked():
    from amodjax.core.scenario import ScenarioError

    with pytest.raises(ScenarioError, match="different episode lengths"):
        stack([A, grid_city(2, 2, steps=5)])

