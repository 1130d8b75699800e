"""A2C: the reference's losses, a learning step, determinism, resume, checkpoints."""

from __future__ import annotations

import csv
import dataclasses
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from amodjax.agents import checkpoint
from amodjax.agents.a2c import (
    A2CConfig,
    batch_standardized_returns,
    grid_shape,
    make_train,
    revenue_per_step,
    standardized_returns,
)
from amodjax.cities import load_scenario
from amodjax.cities.synthetic import grid_city
from amodjax.cli import evaluate, train
from amodjax.core.env import AMoDEnv
from amodjax.solvers import RebalancingSolver

CITY = grid_city(2, 2, steps=4, vehicles_per_region=5, seed=0)
TINY = A2CConfig(episodes=8, batch=2, updates_per_call=2)


def test_standardized_returns_match_the_reference_formula():
    rewards = jnp.array([3.0, -1.0, 2.0, 5.0])
    gamma = 0.97
    returns = np.zeros(4)
    acc = 0.0
    for t in reversed(range(4)):
        acc = float(rewards[t]) + gamma * acc
        returns[t] = acc
    expected = (returns - returns.mean()) / (returns.std(ddof=1) + np.finfo(np.float32).eps)
    np.testing.assert_allclose(np.asarray(standardized_returns(rewards, gamma)), expected, rtol=1e-5)


def test_batch_standardized_returns_keep_what_separates_the_episodes():
    rewards = jnp.array([[3.0, -1.0, 2.0, 5.0], [4.0, 0.0, 3.0, 6.0]])  # the second earns 1 more at every step
    returns = batch_standardized_returns(rewards, 0.97)
    flat = np.asarray(returns).ravel()
    assert flat.mean() == pytest.approx(0.0, abs=1e-6) and flat.std(ddof=1) == pytest.approx(1.0, rel=1e-5)
    assert (np.asarray(returns[1]) > np.asarray(returns[0])).all()  # the better episode stays better at every step
    per_episode = jax.vmap(standardized_returns, in_axes=(0, None))(rewards, 0.97)
    assert not (np.asarray(per_episode[1]) > np.asarray(per_episode[0])).all()  # standardised alone, it does not
    np.testing.assert_allclose(np.asarray(batch_standardized_returns(rewards[:1], 0.97))[0],
                               np.asarray(standardized_returns(rewards[0], 0.97)), rtol=1e-5)  # one episode: the same


def test_revenue_per_step_puts_stacked_cities_on_one_scale():
    """Batch returns divide each episode's rewards by its city's revenue per step: a city whose prices are
    ten times another's has ten times the scale, one city a scalar."""
    from amodjax.core.scenario import stack

    rich = CITY.replace(expected_revenue=10 * CITY.expected_revenue)
    scales = np.asarray(revenue_per_step(stack([CITY, rich])))
    assert scales.shape == (2,) and scales[1] == pytest.approx(10 * scales[0], rel=1e-6) and scales[0] > 0
    assert np.asarray(revenue_per_step(CITY)).shape == ()


def test_the_ed_baseline_is_ed_on_the_episodes_own_demand():
    """returns="ed" subtracts ED's rewards on the same key: the same requests at every step, ED's flows."""
    from amodjax.core.episode import rollout
    from amodjax.policies import equal_distribution

    agent, init, _ = make_train(dataclasses.replace(TINY, returns="ed"), AMoDEnv())
    actor = init(jax.random.key(0), CITY).params["actor"]
    key = jax.random.key(7)
    trained = rollout(agent.env, agent.policy(actor, "sample"), key, CITY, lambda tr: tr.info["requests"])
    ed = rollout(agent.env, equal_distribution, key, CITY, lambda tr: (tr.info["requests"], tr.reward))
    np.testing.assert_array_equal(np.asarray(trained), np.asarray(ed[0]))
    np.testing.assert_array_equal(np.asarray(agent.ed_rewards(key, CITY)), np.asarray(ed[1]))


def test_an_unknown_returns_standardisation_is_refused():
    with pytest.raises(ValueError, match="returns must be one of"):
        A2CConfig(returns="none")


@pytest.mark.parametrize("network", ["mlp", "cnn"])
def test_mlp_and_cnn_start_at_equal_distribution(network):
    """ED start: at initialisation the mean action is ED's on any observation (all concentrations equal)."""
    config = A2CConfig(network=network, grid_shape=grid_shape(CITY) if network == "cnn" else None)
    agent, init, _ = make_train(config, AMoDEnv())
    actor = init(jax.random.key(0), CITY).params["actor"]
    for key in jax.random.split(jax.random.key(1), 3):
        obs = jax.random.uniform(key, (CITY.num_regions, 21))
        conc = np.asarray(agent.concentration(actor, obs, CITY))
        np.testing.assert_allclose(conc, conc[0], rtol=1e-6)
        assert conc[0] == pytest.approx(30.0, rel=1e-3)
    random_start = make_train(dataclasses.replace(config, ed_start=False), AMoDEnv())
    conc = np.asarray(random_start[0].concentration(random_start[1](jax.random.key(0), CITY).params["actor"],
                                                     obs, CITY))
    assert np.ptp(conc) > 1e-4  # the paper's start: region preferences from random weights


@pytest.mark.parametrize("network", ["gcn", "mlp", "cnn"])
def test_one_update_decreases_the_loss_on_a_fixed_batch(network):
    # ed_start=False: a random head, so that the first step moves every layer (the ED start's zero
    # head passes no gradient to the layers below it on the first update)
    config = A2CConfig(network=network, batch=4, episodes=4, actor_lr=1e-4, critic_lr=1e-3, ed_start=False,
                       grid_shape=grid_shape(CITY) if network == "cnn" else None)
    agent, init, _ = make_train(config, AMoDEnv())
    ts = init(jax.random.key(0), CITY)
    keys = jax.random.split(jax.random.key(1), 4)
    obs, actions, rewards, _ = jax.jit(jax.vmap(lambda k: agent.collect(ts.params["actor"], k, CITY)))(keys)

    @jax.jit  # one compilation instead of op-by-op dispatch
    def losses(params):
        a, c = jax.vmap(lambda o, act, r: agent.losses(params, o, act, r, CITY))(obs, actions, rewards)
        return a.mean(), c.mean()

    def loss(params):
        return tuple(float(x) for x in losses(params))

    before = loss(ts.params)
    grads = jax.jit(jax.grad(lambda p: sum(losses(p))))(ts.params)
    params = {}
    for part, opt in (("actor", agent.actor_opt), ("critic", agent.critic_opt)):
        upd, _ = opt.update(grads[part], opt.init(ts.params[part]), ts.params[part])
        params[part] = jax.tree.map(lambda p, u: p + u, ts.params[part], upd)
    # the actor loss is judged with the old critic: its advantages are constants of the update
    actor_after = loss({"actor": params["actor"], "critic": ts.params["critic"]})[0]
    critic_after = loss(params)[1]
    assert actor_after < before[0] and critic_after < before[1]


def test_tiny_training_run_is_deterministic():
    def run():
        _, init, chunk = make_train(TINY, AMoDEnv())
        ts, metrics = chunk(init(jax.random.key(3), CITY), CITY)
        return ts, metrics

    (a, ma), (b, mb) = run(), run()
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(np.asarray(ma["reward"]), np.asarray(mb["reward"]))


def _train(tmp_path, name, *extra):
    out = tmp_path / name
    rc = train.main(["--scenario", "grid2x2", "--steps", "4", "--episodes", "8", "--batch", "2",
                     "--updates-per-call", "2", "--seed", "5", "--eval-episodes", "2", "--val-episodes", "2",
                     "--no-progress", "--out", str(out), *extra])
    assert rc == 0
    return out


def _log(out):
    with (out / "log.csv").open() as f:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]


def test_resume_refuses_a_different_configuration(tmp_path):
    _train(tmp_path, "run", "--max-updates", "2")
    out = tmp_path / "run"
    rc = train.main(["--scenario", "grid2x2", "--steps", "4", "--episodes", "8", "--batch", "4",
                     "--seed", "5", "--no-progress", "--out", str(out), "--resume"])
    assert rc == 2


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    agent, init, chunk = make_train(TINY, AMoDEnv())
    ts, _ = chunk(init(jax.random.key(1), CITY), CITY)
    checkpoint.save(tmp_path / "c.msgpack", ts, {"a2c": TINY.to_dict()})
    restored, meta = checkpoint.load(tmp_path / "c.msgpack", init(jax.random.key(9), CITY))
    assert meta["a2c"] == TINY.to_dict()
    obs, state = AMoDEnv().reset(jax.random.key(2), CITY)
    for mode in ("mean", "sample"):
        a = agent.policy(ts.params["actor"], mode)(jax.random.key(4), obs, state, CITY)
        b = agent.policy(restored.params["actor"], mode)(jax.random.key(4), obs, state, CITY)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(restored.update) == int(ts.update)


def test_faithful_mode_is_the_papers_setting():
    args = train.parse_args(["--faithful"])
    cfg = train.a2c_config(args, CITY)
    assert (cfg.batch, cfg.actor_lr, cfg.critic_lr, cfg.episodes, cfg.gamma) == (1, 1e-3, 1e-3, 16_000, 0.97)
    assert (cfg.min_concentration, cfg.max_grad_norm, cfg.entropy_coef) == (0.0, None, 0.0)  # no stabiliser
    cfg = train.a2c_config(train.parse_args(["--faithful", "--episodes", "100"]), CITY)
    assert cfg.episodes == 100 and cfg.batch == 1


def test_grid_shape_is_read_from_coordinates():
    assert grid_shape(grid_city(3, 4, steps=2)) == (3, 4)


def test_evaluate_loads_the_trained_checkpoint(tmp_path):
    run = _train(tmp_path, "run", "--eval-seed", "77")
    out = tmp_path / "eval.json"
    assert evaluate.main(["--scenario", "grid2x2", "--steps", "4", "--policy", f"checkpoint:{run}",
                          "--episodes", "2", "--batch", "2", "--seed", "77", "--out", str(out)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    result = json.loads(out.read_text())
    assert result["reward"]["mean"] == pytest.approx(summary["final_eval"]["policy"]["reward"]["mean"], rel=1e-6)
    # --action applies to the checkpoint alone; ED's row does not claim sampled actions
    assert evaluate.main(["--scenario", "grid2x2", "--steps", "4", "--policy", f"checkpoint:{run}", "ed",
                          "--action", "sample", "--episodes", "2", "--batch", "2", "--out", str(out)]) == 0
    assert [r["action"] for r in json.loads(out.read_text())["results"]] == ["sample", None]


@pytest.mark.slow
def test_a_checkpoint_runs_in_its_own_environment_and_refuses_another_naming_the_field(tmp_path, capsys,
                                                                                      monkeypatch):
    """The library refuses a different environment; evaluate.py adopts the checkpoint's unless told
    otherwise, and an explicit option that contradicts it is an error naming the field."""
    from amodjax.agents.a2c import policy_from_checkpoint
    from amodjax.core.env import EnvConfig

    run = _train(tmp_path, "run", "--matching-objective", "profit", "--no-clip", "--features", "scale-free")
    with pytest.raises(ValueError, match="matching_objective: 'profit' vs 'price'"):
        policy_from_checkpoint(run, AMoDEnv(), CITY)
    with pytest.raises(ValueError, match="lookahead: 10 vs 5"):
        policy_from_checkpoint(run, AMoDEnv(EnvConfig(matching_objective="profit", clip_matching_reward=False,
                                                      features="scale_free", lookahead=5)), CITY)
    common = ["--scenario", "grid2x2", "--steps", "4", "--policy", f"checkpoint:{run}", "ed", "--episodes", "2",
              "--batch", "2"]
    out = tmp_path / "eval.json"
    assert evaluate.main([*common, "--out", str(out)]) == 0
    assert "matching_objective: 'price' vs 'profit'" in capsys.readouterr().out  # said, not silent
    for row in json.loads(out.read_text())["results"]:  # ED too: the rows stay paired
        env = row["env"]
        assert (env["matching_objective"], env["clip_matching_reward"], env["features"]) == ("profit", False,
                                                                                           "scale_free")
    assert evaluate.main([*common[:-5], "--episodes", "2", "--batch", "2", "--matching-objective", "profit"]) == 0
    # (agrees)
    capsys.readouterr()
    assert evaluate.main([*common, "--clip"]) == 2
    err = capsys.readouterr().err
    assert "clip_matching_reward: False vs True" in err and "leave the option out" in err
    assert evaluate.main([*common, "--features", "paper"]) == 2
    assert "features: 'scale_free' vs 'paper'" in capsys.readouterr().err
    # The solver is not learned: any backend evaluates the checkpoint (HiGHS, to check a result), in its environment
    assert evaluate.main([*common, "--solver", "highs", "--out", str(out)]) == 0
    assert {(r["solver"], r["env"]["features"]) for r in json.loads(out.read_text())["results"]} == {
        ("highs", "scale_free")}
    # Two checkpoints of different environments in one sweep: refused (their rows would not pair).
    envs = {"checkpoint:a": EnvConfig(), "checkpoint:b": EnvConfig(lookahead=5), "ed": None}
    monkeypatch.setattr(evaluate, "trained_env_config", envs.get)
    with pytest.raises(ValueError, match="checkpoint:a and checkpoint:b were trained in different environments "
                                         r"\(lookahead: 10 vs 5\)"):
        evaluate.sweep_env_config(evaluate.parse_args(["--policy", "checkpoint:a", "ed", "checkpoint:b"]))
    envs["checkpoint:b"] = EnvConfig(solver=RebalancingSolver(backend="pd"))  # trained with other solvers:
    with pytest.raises(ValueError, match=r"solver.backend: 'auto' vs 'pd'\): evaluate them .* \(or name a --solver\)"):
        evaluate.sweep_env_config(evaluate.parse_args(["--policy", "checkpoint:a", "checkpoint:b"]))
    assert evaluate.sweep_env_config(evaluate.parse_args(["--policy", "checkpoint:a", "checkpoint:b", "--solver",
                                                          "ssp"])).solver.backend == "ssp"  # unless one is named


def test_a_cnn_checkpoint_refuses_another_grid_with_the_same_size(tmp_path):
    from amodjax.agents.a2c import policy_from_checkpoint

    run = _train(tmp_path, "cnn", "--network", "cnn")
    with pytest.raises(ValueError, match="CNN for the \\(2, 2\\) grid"):
        policy_from_checkpoint(run, AMoDEnv(), grid_city(1, 4, steps=4))


def test_seeds_and_cities_are_vmap_axes_of_one_trainer():
    """make_train's functions take the scenario as an argument: vmap over seeds equals separate runs."""
    _, init, chunk = make_train(TINY, AMoDEnv())
    keys = jax.random.split(jax.random.key(0), 2)
    batched, metrics = jax.vmap(chunk, in_axes=(0, None))(jax.vmap(init, in_axes=(0, None))(keys, CITY), CITY)
    for i in range(2):
        single, m = chunk(init(keys[i], CITY), CITY)
        np.testing.assert_allclose(np.asarray(metrics["reward"][i]), np.asarray(m["reward"]), rtol=1e-5)
        for x, y in zip(jax.tree.leaves(single.params), jax.tree.leaves(batched.params), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y[i]), rtol=1e-4, atol=1e-6)


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def test_several_seeds_train_together_like_separate_runs(tmp_path):
    """--seed 5 6: one directory per seed, an across-seed summary, and seed 6 as if trained alone."""
    both = _train(tmp_path, "both", "--seed", "5", "6")
    alone = _train(tmp_path, "alone", "--seed", "6")
    assert sorted(p.name for p in both.iterdir()) == ["seed_5", "seed_6", "summary.json"]
    a, b = _rows(both / "seed_6" / "log.csv"), _rows(alone / "log.csv")
    assert len(a) == len(b) == 4
    for x, y in zip(a, b, strict=True):
        assert float(x["reward"]) == pytest.approx(float(y["reward"]), rel=1e-4)
    across = json.loads((both / "summary.json").read_text())
    per_seed = [json.loads((both / f"seed_{s}" / "summary.json").read_text()) for s in (5, 6)]
    gains = [s["final_eval"]["reward_gain_vs_ed_pct"] for s in per_seed]
    assert across["seeds"] == [5, 6] and across["reward_gain_vs_ed_pct"]["mean"] == pytest.approx(np.mean(gains))
    with pytest.raises(FileNotFoundError, match="several seeds"):
        checkpoint.resolve(both)
    # evaluate.py's checkpoint:DIR of such a run: one policy per seed, each its own final evaluation
    out = tmp_path / "eval.json"
    assert evaluate.main(["--scenario", "grid2x2", "--steps", "4", "--policy", f"checkpoint:{both}", "--episodes",
                          "2", "--batch", "2", "--seed", "1000000", "--out", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert [r["policy"] for r in results] == [f"checkpoint:{both / 'seed_5'}", f"checkpoint:{both / 'seed_6'}"]
    for r, s in zip(results, per_seed, strict=True):
        assert r["reward"]["mean"] == pytest.approx(s["final_eval"]["policy"]["reward"]["mean"], rel=1e-6)


def test_a_run_without_a_validated_policy_points_to_its_last_checkpoint(tmp_path):
    """A run stopped before its first validation has checkpoint_last only: checkpoint:DIR says so and names it."""
    out = tmp_path / "early"  # what such a run leaves (resolve looks at the names only)
    out.mkdir()
    (out / checkpoint.LAST).write_bytes(b"")
    with pytest.raises(FileNotFoundError, match=f"stopped before its first validation; its last policy is "
                                                f"{out / checkpoint.LAST}"):
        checkpoint.resolve(out)
    assert checkpoint.resolve(out / checkpoint.LAST) == out / checkpoint.LAST


@pytest.mark.slow
def test_resume_after_an_interruption_reproduces_the_uninterrupted_run(tmp_path):
    """Logs, validations, the last and the best checkpoint of an interrupted and resumed run equal
    the uninterrupted run's (the interruption falls inside a validation interval); checkpoint_best
    is the best validated policy and checkpoint:DIR loads it."""
    extra = ["--episodes", "16", "--val-every", "2", "--val-episodes", "2"]
    full = _train(tmp_path, "full", *extra)
    part = _train(tmp_path, "part", *extra, "--max-updates", "3")
    assert not (part / "summary.json").exists() and len(_log(part)) == 3
    _train(tmp_path, "part", *extra, "--resume")
    assert _log(part) == _log(full)
    vals = _rows(full / "validation.csv")
    assert [int(r["update"]) for r in vals] == [2, 4, 6, 8] and vals == _rows(part / "validation.csv")
    summary = json.loads((full / "summary.json").read_text())
    assert summary["episodes"] == 16 and {"policy", "last", "ed"} <= summary["final_eval"].keys()
    best = max(vals, key=lambda r: float(r["reward"]))
    assert summary["validation"]["best_update"] == int(best["update"])
    # from the rewards as validation.csv has them, so a last policy that is the best is exactly 0% from it
    assert summary["validation"]["last_within_pct_of_best"] == pytest.approx(
        100 * (float(vals[-1]["reward"]) - float(best["reward"])) / abs(float(best["reward"])), rel=1e-9, abs=1e-12)
    target = make_train(TINY, AMoDEnv())[1](jax.random.key(0), CITY)
    for name in (checkpoint.LAST, checkpoint.BEST):
        a, meta = checkpoint.load(full / name, target)
        b, _ = checkpoint.load(part / name, target)
        for x, y in zip(jax.tree.leaves((a.params, a.opt_state, a.update)),
                        jax.tree.leaves((b.params, b.opt_state, b.update)), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    a, meta = checkpoint.load(full / checkpoint.BEST, target)
    assert int(a.update) == int(best["update"]) == meta["best"]["update"]
    assert checkpoint.resolve(full) == full / checkpoint.BEST
    rows = _log(full)  # the log carries what a collapse shows first
    for key in ("actor_grad_norm", "critic_grad_norm", "conc_min", "conc_max", "conc_sum", "entropy", "adv_std",
                "adv_absmax", "log_prob_min", "sanitised_share"):
        assert all(np.isfinite(float(r[key])) for r in rows), key
    assert all(float(r["conc_min"]) >= 1.0 for r in rows) and all(float(r["sanitised_share"]) == 0 for r in rows)


def test_validation_interval_must_fit_the_chunks(tmp_path):
    assert train.main(["--scenario", "grid2x2", "--val-every", "3", "--updates-per-call", "2",
                       "--out", str(tmp_path / "x")]) == 2


@pytest.mark.parametrize("args, message", [
    (["--max-updates", "0"], "--max-updates must be >= 1, got 0"),  # it would stop before saving anything
    (["--seed", "1", "--seeds", "2"], "--seed 1 and --seeds 2: give one"),  # --seed would be dropped silently
])
def test_options_that_would_do_nothing_or_be_ignored_are_refused(args, message, tmp_path, capsys):
    assert train.main(["--scenario", "grid2x2", "--no-progress", *args, "--out", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_concentration_floor_bounds_the_policy_and_leaves_padding_alone():
    """The default adds min_concentration to every real region's concentration (faithful: nothing)."""
    from amodjax.core.scenario import pad

    city = pad(CITY, 6)
    obs, _ = AMoDEnv().reset(jax.random.key(0), city)
    for config, floor in ((TINY, 1.0), (A2CConfig.faithful(episodes=8), 0.0)):
        agent, init, _ = make_train(config, AMoDEnv())
        params = init(jax.random.key(0), city).params["actor"]
        raw = agent.networks(city)[0].apply(params, obs, city.adjacency, city.node_mask)
        conc = np.asarray(agent.concentration(params, obs, city))
        mask = np.asarray(city.node_mask)
        np.testing.assert_allclose(conc[mask], np.asarray(raw)[mask] + floor, rtol=1e-6)
        assert (conc[mask] >= floor).all() and (conc[~mask] == 1.0).all()


def test_an_existing_run_is_never_overwritten_silently(tmp_path, capsys):
    run = _train(tmp_path, "run", "--max-updates", "2")
    before = (run / "log.csv").read_text()
    assert train.main(["--scenario", "grid2x2", "--steps", "4", "--no-progress", "--out", str(run)]) == 2
    assert "already holds a run" in capsys.readouterr().err and (run / "log.csv").read_text() == before
    _train(tmp_path, "run", "--overwrite")  # starts afresh
    assert len(_log(run)) == 4


def test_resume_names_every_differing_field(tmp_path, capsys):
    run = _train(tmp_path, "run", "--max-updates", "2")
    rc = train.main(["--scenario", "grid2x2", "--steps", "5", "--episodes", "8", "--batch", "2",
                     "--updates-per-call", "2", "--seed", "5", "--solver", "highs", "--no-progress",
                     "--out", str(run), "--resume"])
    err = capsys.readouterr().err
    assert rc == 2 and "scenario.steps: 4 vs 5" in err and "env.solver.backend: 'auto' vs 'highs'" in err


def test_a_corrupt_checkpoint_is_named(tmp_path):
    path = tmp_path / "bad.msgpack"
    path.write_bytes(b"\x93\x01not a checkpoint")
    with pytest.raises(ValueError, match="bad.msgpack: not a readable amodjax checkpoint"):
        checkpoint.load_meta(path)
    # readable, but not what this version records: each named with the file
    from amodjax.policies.trained import trained_env_config

    _, init, _ = make_train(TINY, AMoDEnv())
    state = init(jax.random.key(0), CITY)
    for meta, message in [([1, 2], "not a readable amodjax checkpoint"),
                          ({"a2c": TINY.to_dict(), "env": {**AMoDEnv().config.to_dict(), "features": "xyz"}},
                           "its recorded configuration is not one this version runs (features must be one of"),
                          ({"a2c": TINY.to_dict(), "env": {**AMoDEnv().config.to_dict(), "speed": 3}},
                           "its recorded configuration is not one this version runs (unknown environment option")]:
        checkpoint.save(path, state, meta if isinstance(meta, dict) else {})
        if not isinstance(meta, dict):  # a metadata list, written by hand
            raw = serialization.msgpack_restore(path.read_bytes())
            path.write_bytes(serialization.msgpack_serialize({**raw, "meta": json.dumps(meta)}))
        with pytest.raises(ValueError, match=f"bad.msgpack.*{re.escape(message)}"):
            trained_env_config(f"checkpoint:{path}")


@pytest.mark.parametrize("fraction", [0.0, 1.0])
def test_learning_rates_decay_to_their_final_fraction_at_the_last_update(fraction):
    """``final_lr_fraction``: the rates fall linearly to that fraction of theirs by the run's last update, so
    at 0 the last update leaves the networks unchanged; at 1 (constant rates, the default) it does not."""
    config = A2CConfig(episodes=4, batch=2, updates_per_call=1, final_lr_fraction=fraction)
    _, init, chunk = make_train(config, AMoDEnv())
    first, _ = chunk(init(jax.random.key(0), CITY), CITY)
    last, _ = chunk(first, CITY)
    moved = [not np.array_equal(np.asarray(a), np.asarray(b))
             for a, b in zip(jax.tree.leaves(first.params), jax.tree.leaves(last.params), strict=True)]
    assert any(moved) == (fraction == 1.0)


def test_final_lr_fraction_outside_zero_one_is_refused():
    with pytest.raises(ValueError, match="final_lr_fraction must be in"):
        A2CConfig(final_lr_fraction=1.5)


def test_demand_spread_trains_each_episode_on_its_own_reweighted_city():
    """With ``demand_spread`` (and ``demand_volume``) an update's episode i runs on ``reweight_demand(key_i, city)``,
    ``key_i`` from the update's own demand stream: the update's reward in the metrics is those episodes' (with the
    ED baseline on)."""
    from amodjax.agents.a2c import DEMAND_STREAM
    from amodjax.core.augment import reweight_demand, with_headroom

    roomy = with_headroom(CITY)
    config = dataclasses.replace(TINY, demand_spread=0.8, demand_volume=0.3, returns="ed")
    agent, init, chunk = make_train(config, AMoDEnv())
    state = init(jax.random.key(4), roomy)
    _, metrics = chunk(state, roomy, 1)
    key = jax.random.fold_in(state.run_key, 0)
    demand_keys = jax.random.split(jax.random.fold_in(key, DEMAND_STREAM), 2)
    collect = jax.jit(agent.collect)  # compiled once for the four episodes below
    rewards = [float(collect(state.params["actor"], k, reweight_demand(d, roomy, 0.8, 0.3))[2].sum())
               for k, d in zip(jax.random.split(key, 2), demand_keys, strict=True)]
    assert float(metrics["reward"][0]) == pytest.approx(np.mean(rewards), rel=1e-5)
    plain = [float(collect(state.params["actor"], k, roomy)[2].sum()) for k in jax.random.split(key, 2)]
    assert np.mean(plain) != pytest.approx(np.mean(rewards), rel=1e-5)  # the reweighting changed the episodes


def test_demand_spread_on_stacked_cities_runs_and_a_negative_one_is_refused():
    from amodjax.core.augment import with_headroom
    from amodjax.core.scenario import stack

    both = with_headroom(stack([CITY, grid_city(2, 3, steps=4, vehicles_per_region=4, seed=1)]))
    _, init, chunk = make_train(dataclasses.replace(TINY, demand_spread=0.5), AMoDEnv())
    _, metrics = chunk(init(jax.random.key(0), both), both)
    assert np.isfinite(np.asarray(metrics["reward_by_city"])).all()
    for bad in (-0.1, float("inf"), float("nan"), 30.0):  # 30: exp(2 s) squared overflows float32 (NaN factors)
        for name in ("demand_spread", "demand_volume"):
            with pytest.raises(ValueError, match=rf"{name} must be in \[0, 10\]"):
                A2CConfig(**{name: bad})
    assert A2CConfig(demand_spread=10.0).demand_spread == 10.0
    assert A2CConfig(demand_volume=0.5).reweights_demand and not A2CConfig().reweights_demand


@pytest.mark.slow
def test_train_cli_records_the_demand_spread_and_validates_on_the_city_itself(tmp_path):
    from amodjax.core.episode import batch_rollout, episode_keys, episode_totals
    from amodjax.policies import equal_distribution

    out = _train(tmp_path, "spread", "--demand-spread", "0.5")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["a2c"]["demand_spread"] == 0.5
    # validation runs on the city as it is: ED's reward there is ED's on the plain city, the same demand seeds
    plain = load_scenario("grid2x2", steps=4)
    keys = episode_keys(summary["validation"]["seed"], summary["validation"]["episodes"])
    ed = episode_totals(batch_rollout(AMoDEnv(), equal_distribution, keys, plain))["reward"].mean()
    assert summary["validation"]["ed"] == pytest.approx(float(ed), rel=1e-6)



@pytest.mark.slow
def test_validation_sets_reweighted_and_held_out_and_the_kept_policies(tmp_path, capsys):
    """--val-demand-spread adds the city reweighted, --val-scenario a city not trained on, to the sets the
    validation score averages; --keep-validated keeps every validated policy (--overwrite removes them)."""
    from amodjax.agents.a2c import DEMAND_STREAM
    from amodjax.core.augment import reweight_demand, with_headroom
    from amodjax.core.episode import batch_rollout, episode_keys, episode_totals
    from amodjax.policies import equal_distribution

    out = _train(tmp_path, "val", "--val-demand-spread", "1", "--val-scenario", "grid2x3", "--keep-validated",
                 "--val-every", "2")
    summary = json.loads((out / "summary.json").read_text())
    # a resumed run must validate the same way; trained and evaluated on the one city
    assert summary["config"]["validation"]["demand_spread"] == 1.0
    assert summary["config"]["validation"]["scenarios"] == ["grid2x3"]
    assert "select" not in summary["config"]["validation"]  # --val-select all, the default: as runs from before it
    assert summary["cities"] == ["grid2x2"] and "by_city" not in summary["final_eval"]
    # ED's validation reward on the reweighted set: validation episode i on the city reweighted by its own key
    plain = with_headroom(load_scenario("grid2x2", steps=4))
    keys = episode_keys(summary["validation"]["seed"], summary["validation"]["episodes"])
    ed = [float(episode_totals(batch_rollout(AMoDEnv(), equal_distribution, k[None],
                                             reweight_demand(jax.random.fold_in(k, DEMAND_STREAM), plain, 1.0)))
                ["reward"][0]) for k in keys]
    eds = summary["validation"]["ed"]
    assert sorted(eds) == ["grid2x2", "grid2x2~reweighted", "grid2x3"]
    assert eds["grid2x2~reweighted"] == pytest.approx(np.mean(ed), rel=1e-5)
    assert eds["grid2x2~reweighted"] != pytest.approx(eds["grid2x2"])
    with (out / "validation.csv").open() as f:
        rows = list(csv.DictReader(f))
    for r in rows:  # the score is the mean of the three sets' gains
        assert float(r["gain_vs_ed_pct"]) == pytest.approx(np.mean(
            [float(r[f"gain_vs_ed_pct:{name}"]) for name in eds]), abs=0.02)
    kept = sorted(int(p.stem.split("_")[1]) for p in (out / train.VALIDATED).glob("checkpoint_*.msgpack"))
    assert kept == [int(r["update"]) for r in rows] == [2, 4]
    template = make_train(TINY, AMoDEnv())[1](jax.random.key(0), CITY)
    same = checkpoint.load(out / train.VALIDATED / f"checkpoint_{summary['validation']['best_update']}.msgpack",
                           template)[0]
    for x, y in zip(jax.tree.leaves(same.params), jax.tree.leaves(checkpoint.load(out / checkpoint.BEST,
                                                                                  template)[0].params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # the best is one of the kept policies
    _train(tmp_path, "val", "--overwrite", "--max-updates", "2")  # without the option: no stale policies left
    assert not list((out / train.VALIDATED).glob("checkpoint_*.msgpack"))
    capsys.readouterr()
    for extra, message in ((["--val-demand-spread", "-1"], "--val-demand-spread must be in [0, 10]"),
                           (["--val-demand-spread", "100"], "--val-demand-spread must be in [0, 10]"),
                           (["--val-scenario", "grid2x2"], "other cities than --scenario"),
                           (["--val-scenario", "grid2x3", "--network", "mlp"], "--val-scenario needs --network gcn"),
                           (["--val-scenario", "no_such_city"], "no_such_city"),
                           (["--val-select", "held-out"], "--val-select held-out needs --val-scenario"),
                           (["--val-select", "held-out", "--val-scenario", "grid2x3", "--val-demand-spread", "1"],
                            "--val-demand-spread's reweighted sets would not count")):
        assert train.main(["--scenario", "grid2x2", "--steps", "4", "--episodes", "8", *extra,
                           "--out", str(tmp_path / "bad")]) == 2
        assert message in capsys.readouterr().err


@pytest.mark.slow
def test_val_select_held_out_keeps_the_checkpoint_best_on_the_held_out_city_alone(tmp_path):
    """--val-select held-out: validations are scored by the held-out cities' gain alone (the city trained on
    is still validated, in its own column), checkpoint_best is the update best by that score, and the run
    records the rule (a resumed run must select the same way)."""
    out = _train(tmp_path, "held", "--val-scenario", "grid2x3", "--val-select", "held-out", "--val-every", "2")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["validation"]["select"] == "held-out"
    with (out / "validation.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["update"]) for r in rows] == [2, 4]
    for r in rows:  # the score is the held-out city's gain, not the mean with the city trained on
        assert float(r["gain_vs_ed_pct"]) == pytest.approx(float(r["gain_vs_ed_pct:grid2x3"]), abs=0.01)
        assert "gain_vs_ed_pct:grid2x2" in r
    assert float(rows[0]["ed_reward"]) == pytest.approx(summary["validation"]["ed"]["grid2x3"], rel=1e-5)
    best = max(rows, key=lambda r: float(r["gain_vs_ed_pct"]))  # (the first of equal scores: a strict >)
    assert summary["validation"]["best_update"] == int(best["update"])


def test_an_out_directory_that_cannot_be_made_is_refused_before_any_work(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    for out, message in ((tmp_path / "file" / "run", "file is a file, not a directory"),
                         (tmp_path / "file", "file is a file; it must be a directory")):
        assert train.main(["--scenario", "grid2x2", "--no-progress", "--out", str(out)]) == 2
        assert message in capsys.readouterr().err


def test_resuming_other_seeds_than_the_run_holds_says_which_to_give(tmp_path, capsys):
    for s in (5, 6):  # the layout of a two-seed run (the check reads no checkpoint)
        (tmp_path / "two" / f"seed_{s}").mkdir(parents=True)
        (tmp_path / "two" / f"seed_{s}" / checkpoint.LAST).write_bytes(b"")
    for seeds in ([5], [5, 6, 7]):
        with pytest.raises(ValueError, match=r"holds the runs of seed\(s\) 5, 6.*together with --seed 5 6"):
            train.check_resumed_seeds(tmp_path / "two", seeds)
    train.check_resumed_seeds(tmp_path / "two", [5, 6])
    (tmp_path / "one").mkdir()
    (tmp_path / "one" / checkpoint.LAST).write_bytes(b"")
    assert train.main(["--scenario", "grid2x2", "--steps", "4", "--seeds", "2", "--no-progress",
                       "--out", str(tmp_path / "one"), "--resume"]) == 2
    assert "holds the run of one seed" in capsys.readouterr().err


def test_resuming_a_run_killed_before_its_summary_across_seeds_writes_it(tmp_path, capsys):
    """A kill between the seeds' summaries and the one across them: --resume said "evaluated; nothing to do"."""
    run = tmp_path / "two"
    options = ["--scenario", "grid2x2", "--steps", "4", "--episodes", "8", "--batch", "2", "--updates-per-call", "2",
               "--seeds", "2", "--eval-episodes", "2", "--val-episodes", "2", "--no-progress", "--out", str(run)]
    assert train.main(options) == 0
    across = json.loads((run / "summary.json").read_text())
    (run / "summary.json").unlink()
    capsys.readouterr()
    assert train.main([*options, "--resume"]) == 0
    assert "running the final evaluation" in capsys.readouterr().out
    assert json.loads((run / "summary.json").read_text())["reward_gain_vs_ed_pct"] == across["reward_gain_vs_ed_pct"]


def test_resuming_a_finished_run_does_nothing_and_a_longer_one_is_pointed_to_init(tmp_path, capsys):
    run = _train(tmp_path, "run")
    summary = (run / "summary.json").read_text()
    capsys.readouterr()
    assert train.main(["--scenario", "grid2x2", "--steps", "4", "--episodes", "8", "--batch", "2",
                       "--updates-per-call", "2", "--seed", "5", "--eval-episodes", "2", "--val-episodes", "2",
                       "--no-progress", "--out", str(run), "--resume"]) == 0
    assert "the run is finished (update 4 of 4) and evaluated; nothing to do" in capsys.readouterr().out
    assert (run / "summary.json").read_text() == summary  # not re-evaluated, its timings kept
    assert train.main(["--scenario", "grid2x2", "--steps", "4", "--episodes", "16", "--batch", "2",
                       "--updates-per-call", "2", "--seed", "5", "--eval-episodes", "2", "--val-episodes", "2",
                       "--no-progress", "--out", str(run), "--resume"]) == 2
    assert (f"a2c.episodes: 8 vs 16 (to train it for another number of episodes, start a new run from it: "
            f"--init {run})") in capsys.readouterr().err
    (run / "summary.json").unlink()  # as a Ctrl-C in the final evaluation leaves it: --resume runs that alone
    assert train.main(["--scenario", "grid2x2", "--steps", "4", "--episodes", "8", "--batch", "2",
                       "--updates-per-call", "2", "--seed", "5", "--eval-episodes", "2", "--val-episodes", "2",
                       "--no-progress", "--out", str(run), "--resume"]) == 0
    out = capsys.readouterr().out
    assert "training finished at update 4; running the final evaluation" in out
    assert "as its checkpoints record (this run only evaluated)" in out  # the time is not this run's
    resumed = json.loads((run / "summary.json").read_text())
    assert resumed["final_eval"] == json.loads(summary)["final_eval"]
    # the recorded time is the training's, its last validation included
    recorded = checkpoint.load_meta(run / checkpoint.LAST)["wall_s"]
    assert resumed["wall_s"] == pytest.approx(recorded, abs=0.01)  # (plus the moment before the loop)
    assert recorded <= json.loads(summary)["wall_s"] < recorded + 0.5


def test_a_sweep_refuses_a_checkpoint_that_does_not_fit_a_later_city_before_any_episode(tmp_path, capsys):
    config = dataclasses.replace(TINY, network="mlp")
    _, init, _ = make_train(config, AMoDEnv())
    file = tmp_path / "mlp.msgpack"  # an untrained MLP for the 2x2 city (the check reads its metadata alone)
    checkpoint.save(file, init(jax.random.key(0), CITY),
                    {"a2c": config.to_dict(), "env": AMoDEnv().config.to_dict(), "num_regions": 4})
    assert evaluate.main(["--scenario", "grid2x2", "grid2x3", "--steps", "4", "--policy", "ed", f"checkpoint:{file}",
                          "--episodes", "2", "--batch", "2", "--out", str(tmp_path / "sweep.json")]) == 2
    out, err = capsys.readouterr()
    assert "is an MLP for 4 regions; this city has 6" in err
    assert "grid2x2" not in out and not (tmp_path / "sweep.json").exists()  # nothing evaluated, nothing lost


def test_the_progress_bar_shows_each_citys_reward_when_training_on_several():
    """The postfix: reward, served, rebalancing cost over seeds and updates; each city's reward with several."""
    metrics = {"reward": jnp.array([[1.0, 3.0]]), "served_demand": jnp.array([[2.0, 2.0]]),
               "rebalancing_cost": jnp.array([[5.0, 7.0]]),
               "reward_by_city": jnp.array([[[10.0, 100.0], [20.0, 300.0]]])}  # (seeds, updates, cities)
    assert train.progress_postfix(metrics, ["grid2x2"]) == {"reward": "2", "served": "2", "reb_cost": "6"}
    assert train.progress_postfix(metrics, ["a", "b"]) == {"reward": "2", "served": "2", "reb_cost": "6",
                                                           "a": "15", "b": "200"}
