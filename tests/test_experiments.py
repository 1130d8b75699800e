"""The experiment scripts refuse a run they could not report (before any training), and report what they ran."""

from __future__ import annotations

import importlib
import json
import os
import signal
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
REFUSAL_S = 60  # seconds a refusal may take (it comes before any training)


def _import_experiment(monkeypatch, name):
    """An experiment module, imported with ``XLA_FLAGS`` restored afterwards (leave_one_out sets it on import)."""
    monkeypatch.syspath_prepend(str(EXPERIMENTS))
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    return importlib.import_module(name)


def _refused(monkeypatch, capsys, script, *args) -> str:
    """``script``'s error message for the command line ``args``: it must exit with status 2 (in this process:
    a refusal comes before any training, and a fresh interpreter per case cost seconds of imports)."""
    main = _import_experiment(monkeypatch, script).main
    monkeypatch.setattr(sys, "argv", [f"{script}.py", *args])

    def too_long(*_):  # a script that does not refuse would go on to train
        raise TimeoutError(f"{script} {' '.join(args)}: no refusal within {REFUSAL_S} s")

    previous = signal.signal(signal.SIGALRM, too_long)
    signal.alarm(REFUSAL_S)
    try:
        with pytest.raises(SystemExit) as e:
            main()
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert e.value.code == 2
    return capsys.readouterr().err

@pytest.mark.parametrize("script", ["zero_shot", "leave_one_out", "service_area", "granularity", "irregular",
                                    "paper_tables", "a2c_learning"])
def test_one_training_seed_is_refused_with_the_reason(script, monkeypatch, capsys):
    """The tables give the spread over seeds, and a one-seed run has no ``seed_<s>/`` checkpoints to evaluate."""
    assert "--seeds: must be >= 2" in _refused(monkeypatch, capsys, script, "--seeds", "1")


@pytest.mark.parametrize("script", ["zero_shot", "leave_one_out", "service_area", "granularity", "irregular"])
def test_features_are_spelt_either_way_and_an_unknown_one_is_refused(script, monkeypatch, capsys):
    """``scale-free`` (as train.py's --help spells it) and ``scale_free`` (as the code does) name the same
    features in every script; the refusal that follows shows they were accepted."""
    for spelt in ("scale-free", "scale_free"):
        assert "--seeds: must be >= 2" in _refused(monkeypatch, capsys, script, "--features", spelt, "--seeds", "1")
    err = _refused(monkeypatch, capsys, script, "--features", "foo")
    assert "invalid choice: 'foo' (choose from 'paper', 'scale-free')" in err


@pytest.mark.parametrize("pair", ["nyc_brooklyn", "nyc_brooklyn:", "chicago:chicago"])
def test_zero_shot_refuses_a_pair_that_is_not_two_cities(pair, monkeypatch, capsys):
    assert "write a pair of two different cities as A:B" in _refused(monkeypatch, capsys, "zero_shot", "--pairs", pair)


def test_zero_shot_refuses_a_negative_demand_spread(monkeypatch, capsys):
    err = _refused(monkeypatch, capsys, "zero_shot", "--demand-spread", "-1")
    assert "--demand-spread must be in [0, 10] (a log-normal sd; larger overflows float32), got -1.0" in err
    err = _refused(monkeypatch, capsys, "zero_shot", "--val-demand-spread", "nan")
    assert "--val-demand-spread must be in [0, 10] (a log-normal sd; larger overflows float32), got nan" in err


def test_leave_one_out_refuses_to_leave_out_a_city_it_does_not_train_on(monkeypatch, capsys):
    err = _refused(monkeypatch, capsys, "leave_one_out", "--left-out", "rome", "atlantis")
    assert "--left-out atlantis: not among --cities" in err



def test_leave_one_out_report_counts_the_targets_and_says_what_its_runtime_covers(monkeypatch):
    """The rows of ``leave_one_out.city_row`` and the table and summary ``leave_one_out.report`` makes of them."""
    leave_one_out = _import_experiment(monkeypatch, "leave_one_out")

    def row(city, others, target):
        return leave_one_out.city_row(city, {"ed": 100.0, "others": others, "target": target}, imbalance=0.25)

    rows = [row(f"city{i}", [101.0, 102.0, 103.0], [104.0, 104.0, 104.0]) for i in range(8)]
    rows += [row("below", [99.0, 103.0, 104.0], [103.0, 103.0, 103.0]),  # one seed below ED
             row("far", [101.0, 101.0, 101.0], [110.0, 110.0, 110.0])]  # 8.2% short of the target-trained
    cities = [r["city"] for r in rows]
    profiles = {c: {"imbalance": 0.25, "max_revenue_share": 2.0} for c in cities}
    args = SimpleNamespace(**leave_one_out.DEFAULTS, report_only=False, reuse=False)
    args.cities, args.left_out, args.episodes = cities, cities, 8000
    text = leave_one_out.report(rows, args, runtime_s=600.0, train_s=540.0, profiles=profiles)
    table = [line for line in text.splitlines() if line.split(" |")[0][2:] in cities]
    assert len(table) == 10 + 10  # the results, and every city's demand profile
    assert "trained on the other nine vs ED" in text
    assert "| far | 0.25 | 100 | +1.00% ± 0.00 | +10.00% ± 0.00 | -8.18% | yes |" in text
    assert "| below | 0.25 | 100 | +2.00% ± 2.65 | +3.00% ± 0.00 | -0.97% | no |" in text
    assert "| far | no | 0.25 | 2.00 |" in text
    assert ("Nine-city policy within 3% of the target-trained one on 9 of 10 left-out cities; "
            "above ED on every seed on 9 of 10.") in text
    assert "Runtime 10.0 min (9.0 min training)" in text
    # the command as typed: every option that differs from the defaults, and only those
    assert "`python experiments/leave_one_out.py --episodes 8000 --cities city0 " in text
    assert "--left-out city0 city1" in text and "--batch" not in text and "--target-episodes" not in text
    # four of ten left out: the policies are still nine-city ones
    args.left_out = cities[:4]
    assert "trained on the other nine vs ED" in leave_one_out.report(rows[:4], args, 600.0, 540.0, profiles)
    args.report_only = True
    text = leave_one_out.report(rows, args, 120.0, 540.0, profiles)
    assert "Runtime 2.0 min: evaluation of the runs already trained" in text
    assert "whose training took 9.0 min" in text


def test_leave_one_out_resolves_the_cities_to_leave_out(monkeypatch):
    resolve = _import_experiment(monkeypatch, "leave_one_out").resolve_left_out
    cities = ["a", "b", "c"]
    assert resolve(["all"], cities) == cities
    assert resolve(["c", "a"], cities) == ["c", "a"]
    with pytest.raises(ValueError, match="stands alone"):
        resolve(["all", "a"], cities)
    with pytest.raises(ValueError, match="--left-out d: not among --cities"):
        resolve(["a", "d"], cities)
    with pytest.raises(ValueError, match="twice"):
        resolve(["a", "a"], cities)


def test_leave_one_out_names_its_results_by_the_folds(monkeypatch):
    leave_one_out = _import_experiment(monkeypatch, "leave_one_out")
    name, ten = leave_one_out.results_name, leave_one_out.DEFAULTS["cities"]
    assert name(leave_one_out.DEFAULTS["left_out"], ten) == "leave_one_out"
    assert name(leave_one_out.resolve_left_out(["all"], ten), ten) == "leave_one_out_all"
    assert name(["rome", "chicago"], ten) == "leave_one_out_rome__chicago"
    assert name(["a", "b", "c"], ["a", "b", "c"]) == "leave_one_out_a__b__c"  # other cities: named by the folds
    assert name(leave_one_out.DEFAULTS["left_out"], ten, "batch") == "leave_one_out_returns_batch"
    assert name(["rome"], ten, "batch") == "leave_one_out_rome_returns_batch"
    assert name(["nyc_brooklyn"], ten, "ed", 1.0) == "leave_one_out_nyc_brooklyn_returns_ed_demand_spread_1"
    assert name(leave_one_out.DEFAULTS["left_out"], ten, features="paper") == "leave_one_out_paper"  # not the default's
    assert name(["rome"], ten, "ed", features="scale_free") == "leave_one_out_rome_returns_ed"
    assert name(leave_one_out.DEFAULTS["left_out"], ten, "episode", 0.0) == "leave_one_out"


def test_leave_one_out_reuses_a_finished_run_of_the_same_budget_and_trains_another(monkeypatch, tmp_path):
    """``--reuse``: the Brooklyn-trained run of an earlier invocation serves a nine-city run with a demand spread
    (the target-trained runs never use one); a run of other options is trained again."""
    leave_one_out = _import_experiment(monkeypatch, "leave_one_out")
    trained = []
    monkeypatch.setattr(leave_one_out.train, "main", lambda argv: trained.append(argv) or 0)
    run = tmp_path / "only_nyc_brooklyn"
    (run / "seed_0").mkdir(parents=True)
    seeds, features = leave_one_out.DEFAULTS["seeds"], leave_one_out.DEFAULTS["features"]
    (run / "summary.json").write_text(json.dumps({"episodes": 16000, "wall_s": 1.0, "seeds": list(range(seeds))}))
    (run / "seed_0" / "summary.json").write_text(json.dumps({"cities": ["nyc_brooklyn"], "config": {
        "a2c": {"returns": "ed", "demand_spread": 0.0}, "env": {"features": features}}}))
    args = SimpleNamespace(**leave_one_out.DEFAULTS, report_only=False, reuse=True, data_dir=tmp_path)
    args.returns, args.demand_spread = "ed", 1.0
    assert leave_one_out.train_on(["nyc_brooklyn"], run, args, left_out=False) == run
    assert trained == []  # reused: the target-trained run has no spread, whatever --demand-spread says
    assert leave_one_out.train_on(["chicago", "rome"], tmp_path / "without_x", args, left_out=True)
    assert len(trained) == 1 and trained[0][trained[0].index("--demand-spread") + 1] == "1.0"
    args.returns = "batch"  # another objective: trained again
    leave_one_out.train_on(["nyc_brooklyn"], run, args, left_out=False)
    assert len(trained) == 2
    args.returns, args.seeds = "ed", seeds + 1  # more seeds than the run holds: trained again
    leave_one_out.train_on(["nyc_brooklyn"], run, args, left_out=False)
    assert len(trained) == 3


def test_leave_one_out_refuses_a_negative_demand_spread(monkeypatch, capsys):
    err = _refused(monkeypatch, capsys, "leave_one_out", "--demand-spread", "-0.5")
    assert "--demand-spread must be in [0, 10] (a log-normal sd; larger overflows float32), got -0.5" in err


def test_zero_shot_names_its_results_and_refuses_a_repeated_pair(monkeypatch):
    zero_shot = _import_experiment(monkeypatch, "zero_shot")
    assert zero_shot.results_name(zero_shot.PAIRS) == "zero_shot"
    assert zero_shot.results_name([("nyc_brooklyn", "chicago")]) == "zero_shot_nyc_brooklyn-chicago"
    assert (zero_shot.results_name([("a_b", "c"), ("d", "e_f")]) == "zero_shot_a_b-c__d-e_f")
    assert zero_shot.results_name(zero_shot.PAIRS, "batch") == "zero_shot_returns_batch"
    assert (zero_shot.results_name([("nyc_brooklyn", "chicago")], "ed", 1.5)
            == "zero_shot_nyc_brooklyn-chicago_returns_ed_demand_spread_1.5")
    assert zero_shot.results_name(zero_shot.PAIRS, "episode", 0.0) == "zero_shot"
    pair = [("washington_dc", "shenzhen_downtown_east")]  # the scale-free features alone never replace the paper's
    assert (zero_shot.results_name(pair, "ed", features=["scale_free"])
            == "zero_shot_washington_dc-shenzhen_downtown_east_returns_ed_scale_free")
    assert zero_shot.results_name(pair, "ed", features=["paper"]) == zero_shot.results_name(pair, "ed")
    assert (zero_shot.results_name([("nyc_brooklyn", "chicago")], "ed", 1.0, 1.0)
            == "zero_shot_nyc_brooklyn-chicago_returns_ed_demand_spread_1_val_spread_1")
    assert (zero_shot.results_name(pair, "ed", features=["paper"], val_held_out=True)
            == "zero_shot_washington_dc-shenzhen_downtown_east_returns_ed_val_held_out")
    from amodjax.agents.a2c import RETURNS

    assert set(zero_shot.RETURNS_TEXT) == set(RETURNS)  # every --returns choice has its words in the tables
    assert zero_shot.repeated_pairs([("a", "b"), ("c", "d"), ("b", "a"), ("a", "b")]) == ["b:a", "a:b"]
    assert zero_shot.repeated_pairs(zero_shot.PAIRS) == []
    line = zero_shot.runtime_line(60.0, 1500.0, "python experiments/zero_shot.py", report_only=True)
    assert ("Runtime 1.0 min: evaluation of the runs already trained "
            "(`python experiments/zero_shot.py --report-only`)") in line
    assert "whose training took 25.0 min" in line
    assert "(25.0 min training)" in zero_shot.runtime_line(1620.0, 1500.0, "cmd", report_only=False)
    reused = zero_shot.runtime_line(120.0, 1500.0, "cmd", report_only=False, reused=True)
    assert "Runtime 2.0 min" in reused and "`cmd --reuse`" in reused and "took 25.0 min" in reused
    # the command as typed: a pair as A:B, and only the options that differ from the defaults
    args = SimpleNamespace(**zero_shot.DEFAULTS)
    assert zero_shot.command_options(args, zero_shot.DEFAULTS) == ""
    args.pairs, args.seeds = [("nyc_brooklyn", "chicago")], 5
    assert zero_shot.command_options(args, zero_shot.DEFAULTS) == " --seeds 5 --pairs nyc_brooklyn:chicago"
    args.val_held_out = True  # a flag, as typed
    assert zero_shot.command_options(args, zero_shot.DEFAULTS).endswith("nyc_brooklyn:chicago --val-held-out")
    assert zero_shot.held_out_cities("chicago", "rome") == tuple(
        c for c in zero_shot.REAL_CITIES if c not in ("chicago", "rome"))
    assert len(zero_shot.held_out_cities("nyc4x4", "grid4x4")) == len(zero_shot.REAL_CITIES)
    assert "chicago" not in zero_shot.held_out_cities("nyc_brooklyn", "chicago[0-3]")  # nor a sub-city's own city


def test_a_report_only_run_refuses_runs_of_another_budget_or_returns(monkeypatch, tmp_path):
    zero_shot = _import_experiment(monkeypatch, "zero_shot")
    (tmp_path / "summary.json").write_text('{"episodes": 100, "wall_s": 1.0}')
    assert zero_shot.check_budget(tmp_path, 100) == tmp_path
    with pytest.raises(SystemExit, match="trained for 100 episodes, not the 200"):
        zero_shot.check_budget(tmp_path, 200)
    (tmp_path / "seed_0").mkdir()  # a seed's configuration from before train.py --returns: per episode
    (tmp_path / "seed_0" / "summary.json").write_text('{"config": {"a2c": {"episodes": 100}}}')
    assert zero_shot.check_budget(tmp_path, 100) == tmp_path
    with pytest.raises(SystemExit, match="standardised its returns by 'episode', not 'batch'"):
        zero_shot.check_budget(tmp_path, 100, "batch")
    (tmp_path / "seed_0" / "summary.json").write_text('{"config": {"a2c": {"returns": "batch"}}}')
    assert zero_shot.check_budget(tmp_path, 100, "batch") == tmp_path
    with pytest.raises(SystemExit, match="trained with a demand spread of 0, not 1"):
        zero_shot.check_budget(tmp_path, 100, "batch", 1.0)
    (tmp_path / "seed_0" / "summary.json").write_text('{"config": {"a2c": {"returns": "ed", "demand_spread": 1.0}}}')
    assert zero_shot.check_budget(tmp_path, 100, "ed", 1.0) == tmp_path
    assert zero_shot.budget_difference(tmp_path, 100, "ed", 1.0) is None
    with pytest.raises(SystemExit, match="validated with a demand spread of 0, not 1"):
        zero_shot.check_budget(tmp_path, 100, "ed", 1.0, 1.0)
    (tmp_path / "seed_0" / "summary.json").write_text(
        '{"config": {"a2c": {"returns": "ed", "demand_spread": 1.0}, "validation": {"demand_spread": 1.0}}}')
    assert zero_shot.check_budget(tmp_path, 100, "ed", 1.0, 1.0) == tmp_path
    assert "validated with a demand spread of 1, not 0" in zero_shot.budget_difference(tmp_path, 100, "ed", 1.0)
    assert "holds no finished run" in zero_shot.budget_difference(tmp_path / "absent", 100)
    # --reuse and --report-only label the tables with the seeds, features, cities and batch asked for: the run's own
    (tmp_path / "summary.json").write_text('{"episodes": 100, "seeds": [0, 1]}')
    (tmp_path / "seed_0" / "summary.json").write_text(json.dumps({"cities": ["grid3x3", "grid2x3"], "config": {
        "a2c": {"returns": "ed", "batch": 2}, "env": {"features": "scale_free"}}}))
    same = {"seeds": 2, "features": "scale-free", "cities": ["grid3x3", "grid2x3"], "batch": 2}
    assert zero_shot.budget_difference(tmp_path, 100, "ed", **same) is None
    # --val-held-out: the checkpoint kept by the held-out cities alone, those named and no others
    assert "kept its checkpoint by the cities trained on, not by held-out cities rome" in zero_shot.budget_difference(
        tmp_path, 100, "ed", **same, val_cities=["rome"])
    recorded = json.loads((tmp_path / "seed_0" / "summary.json").read_text())
    for validation, message in [({"scenarios": ["rome"]}, "by the mean over its held-out cities and the cities trained "
                                                          "on, not by the held-out cities alone"),
                                ({"scenarios": ["chicago"], "select": "held-out"}, "by held-out cities chicago, not"),
                                ({"scenarios": ["rome"], "select": "held-out"}, None)]:
        recorded["config"]["validation"] = validation
        (tmp_path / "seed_0" / "summary.json").write_text(json.dumps(recorded))
        difference = zero_shot.budget_difference(tmp_path, 100, "ed", **same, val_cities=["rome"])
        assert difference is None if message is None else message in difference
    assert "held-out cities rome, not by the cities trained on" in zero_shot.budget_difference(
        tmp_path, 100, "ed", **same, val_cities=[])
    for other, message in [({"seeds": 3}, "holds 2 training seed(s), not 3"),
                           ({"features": "paper"}, "has 'scale_free' features, not 'paper'"),
                           ({"cities": ["grid3x3", "star3"]}, "was trained on grid3x3 grid2x3, not grid3x3 star3"),
                           ({"batch": 4}, "was trained at 2 episodes per update, not 4")]:
        assert message in zero_shot.budget_difference(tmp_path, 100, "ed", **{**same, **other})


def test_zero_shot_val_held_out_needs_every_real_city_before_training(monkeypatch, capsys, tmp_path):
    err = _refused(monkeypatch, capsys, "zero_shot", "--pairs", "grid2x2:grid3x3", "--val-held-out",
                   "--data-dir", str(tmp_path))
    assert "--val-held-out validates on every real city outside a pair: " in err and "chicago" in err


def test_zero_shot_val_held_out_refuses_a_validation_spread_that_would_not_count(monkeypatch, capsys):
    err = _refused(monkeypatch, capsys, "zero_shot", "--val-held-out", "--val-demand-spread", "1")
    assert "--val-demand-spread would not count" in err


def test_zero_shot_refuses_an_unknown_city_before_training(monkeypatch, capsys):
    err = _refused(monkeypatch, capsys, "zero_shot", "--pairs", "grid4x4:atlantis")
    assert "--pairs: " in err and "atlantis" in err


def test_leave_one_out_refuses_report_only_with_reuse(monkeypatch, capsys):
    err = _refused(monkeypatch, capsys, "leave_one_out", "--report-only", "--reuse")
    assert "--report-only and --reuse: give one" in err


@pytest.mark.slow
def test_model_selection_rules_pick_their_best_validation_and_the_target_bounds_them(monkeypatch, tmp_path, capsys):
    import json

    from amodjax.cli import evaluate, train

    run = tmp_path / "run"
    assert train.main(["--scenario", "grid2x2", "--steps", "4", "--episodes", "12", "--batch", "2",
                       "--updates-per-call", "2", "--val-every", "2", "--seeds", "2", "--eval-episodes", "2",
                       "--val-episodes", "2", "--no-progress", "--keep-validated", "--val-demand-spread", "1",
                       "--val-scenario", "grid3x2", "--out", str(run)]) == 0
    module = _import_experiment(monkeypatch, "model_selection")
    # "policies trained on the target": here one seed, fewer than the run's, of the run itself, recorded as the target's
    (reference := tmp_path / "reference" / "seed_0").mkdir(parents=True)
    for f in ("checkpoint_best.msgpack", "checkpoint_last.msgpack"):
        (reference / f).symlink_to(run / "seed_0" / f)
    recorded = json.loads((run / "seed_0" / "summary.json").read_text())
    (reference / "summary.json").write_text(json.dumps({**recorded, "cities": ["grid3x3"]}))
    reference = reference.parent
    monkeypatch.setattr(sys, "argv", ["model_selection.py", "--run", str(run), "--target", "grid3x3",
                                      "--target-run", str(reference), "--results-dir", str(tmp_path)])
    module.main()
    out = json.loads((tmp_path / "model_selection_run_on_grid3x3.json").read_text())
    rules, seeds = out["rules"], out["per_seed"]
    assert set(rules) == {"trained", "reweighted", "held_out", "all", "last", "oracle"}
    for s, seed in enumerate(seeds):
        val, target = seed["validation_gain_pct"], seed["target_gain_pct"]
        for rule in ("trained", "reweighted", "held_out", "all"):
            score = [sum(val[v][i] for v in rules[rule]["sets"]) for i in range(len(seed["updates"]))]
            assert rules[rule]["updates"][s] == seed["updates"][score.index(max(score))]
            assert rules[rule]["target_gain_pct"][s] <= rules["oracle"]["target_gain_pct"][s]
        assert rules["oracle"]["target_gain_pct"][s] == max(target)
        assert rules["last"]["updates"][s] == seed["updates"][-1] == 6
    assert rules["trained"]["sets"] == ["grid2x2"] and rules["held_out"]["sets"] == ["grid3x2"]
    # a kept policy's gain on the target is what evaluate.py gives it, on the same demand seeds
    capsys.readouterr()
    kept = run / "seed_1" / train.VALIDATED / "checkpoint_4.msgpack"
    assert evaluate.main(["--scenario", "grid3x3", "--policy", "ed", f"checkpoint:{kept}", f"checkpoint:{run}/seed_0",
                          "--episodes", "50", "--batch", "50", "--seed", str(out["seed"]),
                          "--out", str(tmp_path / "e.json")]) == 0
    ed, policy, best = (r["reward"]["mean"] for r in json.loads((tmp_path / "e.json").read_text())["results"])
    assert ed == pytest.approx(out["ed_reward"], rel=1e-6)
    assert seeds[1]["target_gain_pct"][1] == pytest.approx(100 * (policy - ed) / abs(ed), abs=1e-3)
    assert out["target_trained_gain_pct"] == pytest.approx(100 * (best - ed) / abs(ed), abs=1e-3)
    assert rules["oracle"]["vs_target_trained_pct"] == pytest.approx(
        100 * ((1 + rules["oracle"]["mean"] / 100) / (1 + out["target_trained_gain_pct"] / 100) - 1), abs=1e-4)
    # a city the run validated on is no target
    assert "was trained or validated on" in _refused(monkeypatch, capsys, "model_selection", "--run", str(run),
                                                       "--target", "grid3x2")


def test_zero_shot_pairs_each_transferred_run_with_the_target_trained_one_both_ways(monkeypatch, tmp_path):
    """``zero_shot.main``'s bookkeeping, the trainings and evaluations replaced: each city trains once as it is and
    once as the transferred policies do (spread and validation spread), each direction evaluates the source's
    transferred run beside the target's own, and the table names both spreads."""
    import json

    zero_shot = _import_experiment(monkeypatch, "zero_shot")
    trained, evaluated = [], []

    def train_city(city, features, args, runs, demand_spread=0.0, val_spread=0.0, target=None):
        out = runs / features / (city + zero_shot.spread_tag(demand_spread, val_spread)
                                 + (f"_val_held_out_{target}" if target else ""))
        out.mkdir(parents=True)
        (out / "summary.json").write_text(json.dumps({"wall_s": 60.0}))
        trained.append(out.name)
        return out

    def evaluate_on(target, runs, seeds, data_dir, out):
        evaluated.append((target, {city: run.name for city, run in runs.items()}, out.name))
        source = next(c for c in runs if c != target)
        return {"ed": 100.0, source: [102.0, 103.0], target: [104.0, 104.0]}

    monkeypatch.setattr(zero_shot, "train_city", train_city)
    monkeypatch.setattr(zero_shot, "evaluate_on", evaluate_on)
    monkeypatch.setattr(zero_shot, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(sys, "argv", ["zero_shot.py", "--pairs", "grid2x2:grid3x3", "--features", "paper",
                                      "--seeds", "2", "--demand-spread", "1", "--val-demand-spread", "0.5",
                                      "--runs", str(tmp_path / "runs")])
    zero_shot.main()
    tag = "_demand_spread_1_val_spread_0.5"
    assert trained == ["grid2x2" + tag, "grid3x3", "grid3x3" + tag, "grid2x2"]  # each once
    assert evaluated == [  # (target, {city: its run}, evaluation file): the source's transferred run, the target's own
        ("grid3x3", {"grid2x2": "grid2x2" + tag, "grid3x3": "grid3x3"}, f"on_grid3x3__grid2x2-grid3x3{tag}.json"),
        ("grid2x2", {"grid3x3": "grid3x3" + tag, "grid2x2": "grid2x2"}, f"on_grid2x2__grid2x2-grid3x3{tag}.json")]
    name = f"zero_shot_grid2x2-grid3x3{tag}"
    result = json.loads((tmp_path / "results" / f"{name}.json").read_text())
    assert (result["demand_spread"], result["val_demand_spread"]) == (1.0, 0.5)
    assert [r["transferred_vs_target_pct"] for r in result["results"]] == pytest.approx([-100 * 1.5 / 104] * 2)
    table = (tmp_path / "results" / f"{name}.md").read_text()
    assert "`train.py --demand-spread 1`" in table and "`train.py --val-demand-spread 0.5`" in table
    assert "--demand-spread 1.0 --val-demand-spread 0.5" in table and "(4.0 min training)" in table
    # --val-held-out: a transferred run per direction (validated on the real cities outside its pair), in the table
    trained.clear(), evaluated.clear()
    monkeypatch.setattr(zero_shot, "REAL_CITIES", ("grid2x3", "grid2x2", "grid3x2"))  # (synthetic: no data needed)
    monkeypatch.setattr(sys, "argv", ["zero_shot.py", "--pairs", "grid2x2:grid3x3", "grid2x2:grid4x4",
                                      "--features", "paper", "--seeds", "2", "--val-held-out",
                                      "--runs", str(tmp_path / "held")])
    zero_shot.main()
    assert trained == ["grid2x2_val_held_out_grid3x3", "grid3x3", "grid3x3_val_held_out_grid2x2", "grid2x2",
                       "grid2x2_val_held_out_grid4x4", "grid4x4", "grid4x4_val_held_out_grid2x2"]
    assert [e[2] for e in evaluated] == ["on_grid3x3__grid2x2-grid3x3_val_held_out.json",
                                         "on_grid2x2__grid2x2-grid3x3_val_held_out.json",
                                         "on_grid4x4__grid2x2-grid4x4_val_held_out.json",
                                         "on_grid2x2__grid2x2-grid4x4_val_held_out.json"]
    name = "zero_shot_grid2x2-grid3x3__grid2x2-grid4x4_val_held_out"
    result = json.loads((tmp_path / "results" / f"{name}.json").read_text())
    assert result["val_held_out"] and result["results"][0]["validation_cities"] == ["grid2x3", "grid3x2"]
    assert result["results"][2]["validation_cities"] == ["grid2x3", "grid3x2"]  # grid2x2 -> grid4x4: not the pair
    table = (tmp_path / "results" / f"{name}.md").read_text()
    assert "`train.py --val-scenario ... --val-select held-out`" in table and "--val-held-out`" in table


def test_paper_tables_report_only_refuses_runs_that_are_not_there(tmp_path, monkeypatch, capsys):
    """A table rebuilt without its learned rows would silently replace the committed one."""
    table = EXPERIMENTS / "results" / "paper_tables.json"
    before = table.read_bytes() if table.exists() else None
    err = _refused(monkeypatch, capsys, "paper_tables", "--runs", str(tmp_path), "--report-only")
    assert f"{tmp_path / 'nyc4x4_gcn'} holds no finished run" in err
    assert (table.read_bytes() if table.exists() else None) == before


@pytest.mark.parametrize("script, run", [("service_area", "paper/inner4x4"), ("irregular", "paper"),
                                         ("granularity", "single_4x4")])
def test_report_only_without_the_runs_stops_before_any_evaluation(script, run, tmp_path, monkeypatch):
    main = _import_experiment(monkeypatch, script).main
    monkeypatch.setattr(sys, "argv", [f"{script}.py", "--runs", str(tmp_path), "--report-only"])
    with pytest.raises(SystemExit, match=f"{tmp_path / run} holds no finished run"):
        main()
    assert not list(tmp_path.iterdir())  # no baseline sweep was run or written


@pytest.mark.parametrize("script, args, message", [
    ("decision_time", ["--stations", "0"], "argument --stations: must be an integer >= 1, got 0"),
    ("decision_time", ["--stations", "16", "-4"], "argument --stations: must be an integer >= 1, got -4"),
    ("decision_time", ["--stations", "16", "15"], "--stations 15 is not a square"),
    ("mpc_horizon", ["--horizons", "0"], "argument --horizons: must be an integer >= 1, got 0"),
    ("mpc_horizon", ["--data-dir", "/nonexistent"], "--data-dir: /nonexistent/scenario_nyc4x4_reconstructed.json"),
    ("decision_time", ["--mpc-time-limit", "-1"], "argument --mpc-time-limit: must be a finite number > 0, got -1"),
    ("decision_time", ["--mpc-time-limit", "nan"], "must be a finite number > 0, got nan"),  # meant no limit
    ("model_selection", ["--run", "/nonexistent", "--target", "rome"], "--run /nonexistent is not a directory"),
    ("cql_study", ["--scenario", "atlantis"], "--scenario: unknown scenario 'atlantis'"),
    ("paper_tables", ["--cities", "grid2x2", "nowhere"], "--cities: unknown scenario 'nowhere'"),
    ("paper_tables", ["--cities", "nyc4x4", "nyc4x4"], "--cities names a city twice: nyc4x4 nyc4x4"),
    ("cql_study", ["--scenario", "x/city.json"], "--scenario x/city.json: the results are named by the city"),
    ("cql_study", ["--seeds", "1"], "--seeds: must be >= 2"),  # printed "± nan"
    ("cql_study", ["--only"], "--only: expected at least one argument"),  # ran all eight settings
    ("zero_shot", ["--report-only", "--reuse"], "--report-only and --reuse: give one"),
    ("zero_shot", ["--pairs", "a:b:c"], "write a pair of two different cities as A:B, got 'a:b:c'"),
    ("zero_shot", ["--pairs", "x/city.json:grid2x2"], "x/city.json: the cities name the runs and the tables"),
])
def test_bad_counts_runs_and_cities_are_refused_before_any_measurement(script, args, message, monkeypatch, capsys):
    assert message in _refused(monkeypatch, capsys, script, *args)


def test_irregular_names_a_pretrained_run_given_relative_or_outside_the_checkout(tmp_path, monkeypatch):
    """Its label was the path relative to the checkout, which raised for any other path, after every sweep."""
    irregular = _import_experiment(monkeypatch, "irregular")
    for s in range(2):
        seed = tmp_path / "elsewhere" / "paper" / "inner4x4" / f"seed_{s}"
        seed.mkdir(parents=True)
        (seed / "checkpoint_best.msgpack").write_bytes(b"")
    kpis = {"reward": 1.0, "served_demand": 1.0, "rebalancing_cost": 1.0}
    monkeypatch.setattr(irregular, "train_run", lambda city, run, *args: run)
    monkeypatch.setattr(irregular, "sweep", lambda city, policies, out: {p: kpis for p in policies})
    tables = []
    monkeypatch.setattr(irregular, "write_results", lambda name, header, text, *args: tables.append("\n".join(text)))
    monkeypatch.chdir(tmp_path)
    for given in (tmp_path / "elsewhere", Path("elsewhere")):
        monkeypatch.setattr(sys, "argv", ["irregular.py", "--seeds", "2", "--features", "paper",
                                          "--runs", str(tmp_path / "runs"), "--pretrained", str(given)])
        irregular.main()
        assert f"A2C-GNN pre-trained on the inner 4x4 (`{given / 'paper' / 'inner4x4'}`), 0-shot" in tables[-1]


def test_paper_tables_report_only_reads_the_committed_sweeps_in_any_checkout(tmp_path, monkeypatch, capsys):
    """The committed sweeps name checkpoints by another checkout's absolute paths; their learned rows were dropped
    without a word, and a subset of cities replaced the combined table."""
    paper_tables = _import_experiment(monkeypatch, "paper_tables")
    results = tmp_path / "results"
    results.mkdir()
    sweep = json.loads((EXPERIMENTS / "results" / "paper_table_nyc4x4.json").read_text())
    assert any(r["policy"].startswith("checkpoint:/") for r in sweep["results"])  # absolute, as committed
    (results / "paper_table_nyc4x4.json").write_text(json.dumps(sweep))
    for kind in ("gcn", "mlp", "cnn"):
        (tmp_path / "runs" / f"nyc4x4_{kind}").mkdir(parents=True)
        (tmp_path / "runs" / f"nyc4x4_{kind}" / "summary.json").write_text("{}")
    monkeypatch.setattr(paper_tables, "RESULTS", results)
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--cities", "nyc4x4", "--runs", str(tmp_path / "runs"),
                                      "--report-only"])
    paper_tables.main()
    assert not (results / "paper_tables.md").exists()  # a subset: its own file
    methods = {r["method"]: r["seeds"] for r in json.loads((results / "paper_tables_nyc4x4.json").read_text())["rows"]}
    assert methods["A2C-GNN"] == methods["A2C-MLP"] == methods["A2C-CNN"] == 3
    sweep["results"] = [r for r in sweep["results"] if not r["policy"].endswith("nyc4x4_mlp/seed_1")]
    (results / "paper_table_nyc4x4.json").write_text(json.dumps(sweep))
    with pytest.raises(SystemExit, match=r"has no row of checkpoint:nyc4x4_mlp/seed_1 \(A2C-MLP\)"):
        paper_tables.main()


def test_model_selection_checks_its_runs_before_any_evaluation(tmp_path, monkeypatch, capsys):
    """A half-finished run, a stray seed_x/, and a --target-run that is not a finished run on the target gave
    tracebacks (some after every evaluation) or a gap to policies of another city."""
    def run(path, city, seeds=(0, 1)):
        for s in seeds:
            (path / f"seed_{s}").mkdir(parents=True)
            (path / f"seed_{s}" / "summary.json").write_text(json.dumps(
                {"cities": [city], "config": {"validation": {}}}))
        return path

    source = run(tmp_path / "source", "grid2x2")
    (source / "seed_x").mkdir()  # not a seed: ignored
    common = ["--run", str(source), "--target", "grid3x3"]
    err = _refused(monkeypatch, capsys, "model_selection", *common, "--target-run", str(tmp_path / "absent"))
    assert f"--target-run {tmp_path / 'absent'} holds no finished run of seeds" in err
    other = run(tmp_path / "other", "grid2x3")
    err = _refused(monkeypatch, capsys, "model_selection", *common, "--target-run", str(other))
    assert f"--target-run {other} was trained on grid2x3, not on the target grid3x3" in err
    (source / "seed_1" / "summary.json").unlink()
    err = _refused(monkeypatch, capsys, "model_selection", *common)
    assert f"{source / 'seed_1'} has no summary.json: the run is not finished" in err


def test_service_area_report_only_refuses_runs_of_another_budget_than_its_table_would_say(tmp_path, monkeypatch):
    """--report-only labelled 8-episode runs "16000 episodes": the runs' own budget must be the one asked for."""
    main = _import_experiment(monkeypatch, "service_area").main
    for run in ("inner4x4", "full8x8"):
        (tmp_path / "paper" / run).mkdir(parents=True)
        (tmp_path / "paper" / run / "summary.json").write_text(json.dumps({"episodes": 8, "seeds": [0, 1]}))
    monkeypatch.setattr(sys, "argv", ["service_area.py", "--runs", str(tmp_path), "--report-only", "--seeds", "2",
                                      "--features", "paper"])
    with pytest.raises(SystemExit, match=r"inner4x4 was trained for 8 episodes, not the 16000 this report would say"):
        main()


def test_model_selection_rank_correlation_shares_ranks_of_ties_and_has_none_for_tied_scores(monkeypatch):
    """Every validation gain 0.0 (a city where no policy moved from ED) showed a rank correlation of +0.80."""
    rank_correlation = _import_experiment(monkeypatch, "model_selection").rank_correlation
    assert np.isnan(rank_correlation(np.zeros(6), np.arange(6.0)))
    assert rank_correlation(np.array([1.0, 2, 3]), np.array([10.0, 20, 30])) == pytest.approx(1.0)
    assert rank_correlation(np.array([1.0, 1, 2]), np.array([1.0, 2, 3])) == pytest.approx(0.8660254)  # mean ranks
