"""``train.py --init``: a run that starts from a trained policy's networks (fine-tuning, curricula)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from amodjax.agents import checkpoint
from amodjax.cli import train

BASE = ["--steps", "4", "--episodes", "8", "--batch", "2", "--updates-per-call", "2", "--eval-episodes", "2",
        "--val-episodes", "2", "--no-progress"]


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A trained run of seeds 0 and 1 on the 2x2 grid."""
    out = tmp_path_factory.mktemp("init") / "src"
    assert train.main(["--scenario", "grid2x2", *BASE, "--seeds", "2", "--out", str(out)]) == 0
    return out


def _prepare(tmp_path, *args, scenario="grid2x2"):
    return train.prepare(train.parse_args(["--scenario", scenario, *BASE, "--out", str(tmp_path / "ft"), *args]))


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _best(run_dir, like):
    """The networks of ``run_dir``'s best checkpoint (restored into the structure of one seed of ``like``)."""
    return checkpoint.load(checkpoint.resolve(run_dir), train._seed_slice(like, 0))[0].params


def test_each_seed_starts_from_its_own_seed_of_the_checkpointed_run(source, tmp_path):
    run = _prepare(tmp_path, "--seeds", "2", "--init", str(source))
    for s in range(2):
        for a, b in zip(_leaves(run.state.params), _leaves(_best(source / f"seed_{s}", run.state)), strict=True):
            np.testing.assert_array_equal(a[s], b)
    assert run.base_meta["init"] == str(source)  # recorded in every checkpoint of the run
    with pytest.raises(ValueError, match="holds no run of seed 2"):
        _prepare(tmp_path, "--seed", "2", "--init", str(source))


def test_one_checkpoint_starts_every_seed_on_a_larger_city_with_a_fresh_optimiser(source, tmp_path):
    one = source / "seed_1" / checkpoint.BEST
    run = _prepare(tmp_path, "--seed", "5", "7", "--init", str(one), scenario="grid2x3")
    fresh = _prepare(tmp_path, "--seed", "5", "7", scenario="grid2x3")
    for a, b, c in zip(_leaves(run.state.params), _leaves(_best(one, run.state)), _leaves(fresh.state.params),
                       strict=True):
        np.testing.assert_array_equal(a[0], b)  # the GCN's parameters fit 6 regions as well as 4
        np.testing.assert_array_equal(a[1], b)
        assert a.shape == c.shape
    assert any(not np.array_equal(a, c) for a, c in zip(_leaves(run.state.params), _leaves(fresh.state.params),
                                                        strict=True))
    for a, c in zip(_leaves(run.state.opt_state), _leaves(fresh.state.opt_state), strict=True):
        np.testing.assert_array_equal(a, c)  # Adam's moments start at zero, not at the checkpoint's
    assert (np.asarray(run.state.update) == 0).all()


def test_a_run_with_a_decaying_learning_rate_starts_one_with_a_constant_rate(tmp_path):
    """--init takes only the networks: a schedule's optimiser state (one more counter) does not stand in the way."""
    decayed = tmp_path / "decayed"
    assert train.main(["--scenario", "grid2x2", *BASE, "--final-lr-fraction", "0", "--out", str(decayed)]) == 0
    run = _prepare(tmp_path, "--init", str(decayed))
    for a, b in zip(_leaves(run.state.params), _leaves(checkpoint.load_params(checkpoint.resolve(decayed),
                                                                               train._seed_slice(run.state, 0).params)),
                    strict=True):
        np.testing.assert_array_equal(a[0], b)


@pytest.mark.parametrize("extra, message", [
    (["--features", "scale-free"], "env.features: 'paper' vs 'scale_free'"),
    (["--network", "mlp"], "a2c.network: 'gcn' vs 'mlp'"),
    (["--demand-balance"], "env.demand_balance: False vs True"),
])
def test_a_checkpoint_of_another_network_or_observation_is_refused_naming_the_field(source, tmp_path, capsys,
                                                                                      extra, message):
    rc = train.main(["--scenario", "grid2x2", *BASE, "--seeds", "2", "--init", str(source),
                     "--out", str(tmp_path / "ft"), *extra])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "ft").exists()


def test_a_missing_init_checkpoint_is_named(tmp_path, capsys):
    rc = train.main(["--scenario", "grid2x2", *BASE, "--init", str(tmp_path / "nowhere"),
                     "--out", str(tmp_path / "ft")])
    assert rc == 2 and "--init: no checkpoint at" in capsys.readouterr().err


def test_resume_refuses_a_run_with_another_start(source, capsys):
    rc = train.main(["--scenario", "grid2x2", *BASE, "--seeds", "2", "--init", str(source / "seed_0"),
                     "--out", str(source), "--resume"])
    assert rc == 2 and f"init: None vs '{source / 'seed_0'}'" in capsys.readouterr().err


def test_an_mlp_started_on_a_city_of_another_size_is_told_why_it_does_not_fit(tmp_path, capsys):
    src = tmp_path / "mlp"
    assert train.main(["--scenario", "grid2x2", *BASE, "--network", "mlp", "--out", str(src)]) == 0
    rc = train.main(["--scenario", "grid2x3", *BASE, "--network", "mlp", "--init", str(src),
                     "--out", str(tmp_path / "ft")])
    err = capsys.readouterr().err
    assert rc == 2 and "its parameters do not fit this network" in err
    assert "an mlp's weights are sized to its city (this checkpoint's has 4 regions); only a gcn's fit any city" in err


def test_resume_takes_the_start_however_its_path_is_spelt(source, tmp_path, monkeypatch, capsys):
    """--init /abs/run then --resume --init ../run (the same directory) was refused as another start."""
    run = tmp_path / "ft"
    common = ["--scenario", "grid2x2", *BASE, "--seeds", "2", "--out", str(run)]
    assert train.main([*common, "--init", str(source), "--max-updates", "2"]) == 0
    monkeypatch.chdir(source.parent)
    assert train.main([*common, "--init", source.name, "--resume"]) == 0
    assert "resuming from update 2" in capsys.readouterr().out
