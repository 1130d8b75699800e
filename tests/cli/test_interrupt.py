"""Ctrl-C: the first stops a training run at its next checkpoint and names it; a second stops it at once."""

import csv
import os
import signal

import pytest

from amodjax.agents import checkpoint
from amodjax.cli import train
from amodjax.cli.interrupt import StopRequest


@pytest.fixture(autouse=True)
def python_default_ctrl_c():
    """Ctrl-C as an interactive Python has it (pytest-xdist's workers ignore SIGINT, and StopRequest then stays out)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _ctrl_c():
    os.kill(os.getpid(), signal.SIGINT)


def test_the_first_ctrl_c_sets_the_flag_the_second_raises_and_the_handler_is_restored(capsys):
    before = signal.getsignal(signal.SIGINT)
    with StopRequest("stopping soon") as stop:
        _ctrl_c()
        assert stop.requested and "stopping soon" in capsys.readouterr().err
        with pytest.raises(KeyboardInterrupt):
            _ctrl_c()
    assert signal.getsignal(signal.SIGINT) is before


def test_a_disabled_request_leaves_ctrl_c_as_it_was():
    with StopRequest("unused", enabled=False) as stop, pytest.raises(KeyboardInterrupt):
        _ctrl_c()
    assert not stop.requested


def test_a_handler_someone_else_installed_is_left_alone():
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # e.g. a background job, or pytest-xdist's worker
    with StopRequest("unused"):
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN


ARGS = ["--scenario", "grid2x2", "--steps", "4", "--episodes", "16", "--batch", "2", "--updates-per-call", "2",
        "--val-every", "4", "--val-episodes", "2", "--eval-episodes", "2", "--no-progress"]


def _last_logged_update(out):
    with (out / "log.csv").open() as f:
        return int(list(csv.DictReader(f))[-1]["update"])


def test_ctrl_c_in_training_stops_at_the_next_checkpoint_and_names_it(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    real = train._write_csv
    calls = []

    def write_csv_then_ctrl_c(*a):  # Ctrl-C while the first chunk's files are written, before its checkpoint
        real(*a)
        calls.append(1)
        if len(calls) == 1:
            _ctrl_c()

    monkeypatch.setattr(train, "_write_csv", write_csv_then_ctrl_c)
    assert train.main([*ARGS, "--out", str(out)]) == 130
    assert "interrupted after update 2; resume with --resume" in capsys.readouterr().err
    state, _ = checkpoint._read(out / checkpoint.LAST)  # the update the message names is the one saved
    assert int(state["update"]) == 2 == _last_logged_update(out) and not (out / "summary.json").exists()
    monkeypatch.setattr(train, "_write_csv", real)
    assert train.main([*ARGS, "--out", str(out), "--resume"]) == 0
    assert _last_logged_update(out) == 8 and (out / "summary.json").exists()


def test_a_second_ctrl_c_before_the_first_checkpoint_says_nothing_was_saved(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"

    def ctrl_c_twice(*a):
        _ctrl_c()
        _ctrl_c()

    monkeypatch.setattr(train, "_write_csv", ctrl_c_twice)
    assert train.main([*ARGS, "--out", str(out)]) == 130
    assert "before the first checkpoint: nothing was saved" in capsys.readouterr().err
    assert not (out / checkpoint.LAST).exists()


def test_a_non_finite_loss_stops_the_run_naming_the_update_and_keeps_the_last_checkpoint(tmp_path, monkeypatch,
                                                                                          capsys):
    """NaN parameters act as ED (their actions are sanitised): a diverged run must stop, not report ED's reward."""
    import jax.numpy as jnp

    real = train.make_train

    def poisoned_after_update_2(config, env, sharding=None):
        agent, init, chunk = real(config, env, sharding)

        def chunk_with_nan(ts, scenario, n=config.updates_per_call):
            ts, metrics = chunk(ts, scenario, n)
            updates = ts.update - n + 1 + jnp.arange(n)  # the updates this chunk ran
            return ts, {**metrics, "critic_loss": jnp.where(updates > 2, jnp.nan, metrics["critic_loss"])}

        return agent, init, chunk_with_nan

    monkeypatch.setattr(train, "make_train", poisoned_after_update_2)
    out = tmp_path / "run"
    assert train.main([*ARGS, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "training diverged: critic_loss is nan at update 3 of seed 0" in err
    assert "the checkpoint of update 2 is unchanged" in err
    state, _ = checkpoint._read(out / checkpoint.LAST)
    assert int(state["update"]) == 2 and not (out / "summary.json").exists()
