"""Many devices, many processes: training and sweeps spread over them equal a single device's.

Two forced host devices stand in for a GPU pair and two subprocesses joined on the loopback
interface (a local coordinator) for two hosts; each run is a subprocess because JAX's devices
and its distributed runtime are fixed when it starts.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from amodjax import distributed
from amodjax.agents import checkpoint
from amodjax.agents.a2c import A2CConfig, make_train
from amodjax.cities.synthetic import grid_city
from amodjax.core.env import AMoDEnv

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ["--scenario", "grid2x2", "--steps", "4", "--episodes", "8", "--batch", "4", "--updates-per-call", "2",
         "--seed", "5", "--eval-episodes", "2", "--val-episodes", "2", "--no-progress"]
SWEEP = ["--scenario", "grid2x2", "grid2x3", "--steps", "4", "--episodes", "5", "--batch", "4"]
TWO_DEVICES = {"XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(script: str, args: list[str], env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / script), *args], env={**os.environ, **(env or {})}, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(*procs: subprocess.Popen) -> None:
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err


def _two_processes(script: str, args: list[str], out0: list[str], out1: list[str]) -> list[subprocess.Popen]:
    """``script`` started as a two-process job (one CPU device each) on the loopback interface."""
    address = f"127.0.0.1:{_free_port()}"
    return [_start(script, [*args, *out, "--coordinator", address, "--num-processes", "2", "--process-id", str(i)])
            for i, out in enumerate((out0, out1))]


@pytest.mark.slow
def test_training_on_two_processes_with_a_resume_equals_one_device(tmp_path):
    hosts = ["--out", str(tmp_path / "hosts")]  # the same directory: only process 0 writes
    _finish(*_two_processes("train.py", [*TRAIN, "--max-updates", "1"], hosts, hosts))
    assert not (tmp_path / "hosts" / "summary.json").exists()
    assert len((tmp_path / "hosts" / "log.csv").read_text().splitlines()) == 1 + 1  # header and update 1
    _finish(*_two_processes("train.py", [*TRAIN, "--resume"], hosts, hosts))  # interrupted, resumed
    summary = json.loads((tmp_path / "hosts" / "summary.json").read_text())
    assert (summary["devices"], summary["processes"]) == (2, 2)
    # the same two updates on this process's one device (seed 5, as TRAIN says)
    _, init, chunk = make_train(A2CConfig(episodes=8, batch=4, updates_per_call=2), AMoDEnv())
    city = grid_city(2, 2, steps=4)
    one, _ = chunk(init(jax.random.key(5), city), city)
    state, _ = checkpoint.load(tmp_path / "hosts" / checkpoint.LAST, one)
    assert int(state.update) == 2
    for a, b in zip(jax.tree.leaves(one.params), jax.tree.leaves(state.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_a_sweep_over_two_processes_gives_the_single_process_results(tmp_path):
    policies = ["--policy", "ed", "mpc"]  # compiled and sharded; on the host, episodes split by process
    _finish(_start("evaluate.py", [*SWEEP, *policies, "--out", str(tmp_path / "single.json")]),
            *_two_processes("evaluate.py", [*SWEEP, *policies], ["--out", str(tmp_path / "hosts.json")],
                            ["--out", str(tmp_path / "x.json")]))
    assert not (tmp_path / "x.json").exists()
    one, two = (json.loads((tmp_path / f).read_text()) for f in ("single.json", "hosts.json"))
    assert [(r["scenario"], r["policy"]) for r in one["results"]] == [(r["scenario"], r["policy"])
                                                                      for r in two["results"]]
    for a, b in zip(one["results"], two["results"], strict=True):  # every episode's KPIs
        assert a["per_episode"] == b["per_episode"], (a["scenario"], a["policy"])
    strip = lambda table: [line.rsplit("|", 2)[0] for line in table.splitlines()]  # noqa: E731 (episodes/s differ)
    assert strip(one["table"]) == strip(two["table"])


@pytest.mark.slow
def test_two_device_training_equals_one_device_and_compiles_once_across_chunks_and_a_resume():
    """With returns standardised over the batch, whose statistics span both devices' episodes (a psum); the
    per-episode default across devices is the two-process test's."""
    script = textwrap.dedent("""
        import pathlib, tempfile
        import jax, numpy as np, amodjax
        from amodjax.agents import checkpoint
        from amodjax.agents.a2c import A2CConfig, make_train
        from amodjax.eval.evaluation import episode_sharding
        compiles = []
        jax.monitoring.register_event_duration_secs_listener(
            lambda name, *_, **__: compiles.append(name) if name.endswith("backend_compile_duration") else None)
        env, city = amodjax.make("grid2x2", steps=4)
        config = A2CConfig(batch=4, episodes=16, updates_per_call=1, returns="batch")
        agent, init, chunk = make_train(config, env, episode_sharding(2))
        state, _ = chunk(init(jax.random.key(0), city), city)
        path = pathlib.Path(tempfile.mkdtemp()) / "c.msgpack"
        checkpoint.save(path, state, {})
        restored = agent.place(checkpoint.load(path, agent.init(jax.random.key(0), city))[0])
        before = len(compiles)
        state, _ = chunk(state, city)  # the previous chunk's state
        chunk(restored, city)  # a state read from a checkpoint
        print("recompiled", len(compiles) - before)
        _, init1, chunk1 = make_train(config, env)  # one device
        one = chunk1(chunk1(init1(jax.random.key(0), city), city)[0], city)[0]
        close = all(np.allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
                    for a, b in zip(jax.tree.leaves(one.params), jax.tree.leaves(state.params)))
        print("devices", len(jax.tree.leaves(state.params)[0].sharding.device_set), "equal", close)
    """)
    proc = subprocess.run([sys.executable, "-c", script], env={**os.environ, **TWO_DEVICES}, cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    recompiled, devices = proc.stdout.splitlines()[-2:]
    assert recompiled == "recompiled 0"
    assert devices == "devices 2 equal True"  # parameters on both devices, equal to one device's


def _args(**kw) -> argparse.Namespace:
    return argparse.Namespace(**{"coordinator": None, "num_processes": None, "process_id": None, **kw})


@pytest.mark.parametrize("kw, env, message", [
    (dict(coordinator="127.0.0.1:1234"), {}, "--num-processes, --process-id missing"),
    (dict(coordinator="127.0.0.1:1234", num_processes=2, process_id=2), {}, "--process-id must be in [0, "),
    ({}, {"JAX_COORDINATOR_ADDRESS": "127.0.0.1:1234", "JAX_NUM_PROCESSES": "two"}, "$JAX_NUM_PROCESSES must be"),
    ({}, {"JAX_COORDINATOR_ADDRESS": "127.0.0.1:1234", "JAX_NUM_PROCESSES": "2"}, "--process-id missing"),
])
def test_an_incomplete_multi_process_setup_is_refused_before_contacting_anyone(kw, env, message, monkeypatch):
    for var in distributed.ENV_VARS:
        monkeypatch.delenv(var, raising=False)
    for var, value in env.items():
        monkeypatch.setenv(var, value)
    with pytest.raises(ValueError) as e:
        distributed.initialize(_args(**kw))
    assert message in str(e.value)


def test_a_single_process_needs_no_runtime(monkeypatch):
    for var in (*distributed.ENV_VARS, "SLURM_NTASKS"):
        monkeypatch.delenv(var, raising=False)
    assert distributed.initialize(_args()) == 1
    assert distributed.initialize(_args(coordinator="127.0.0.1:1", num_processes=1, process_id=0)) == 1
    assert jax.process_count() == 1 and distributed.is_main()
    assert distributed.all_agree(True) and not distributed.all_agree(False)


def test_processes_started_with_different_options_all_refuse_the_run_naming_them(tmp_path):
    """Process 1 is given another episode length and seed: both exit with an error naming the two options,
    instead of mixing their episodes into one result (or failing inside a collective)."""
    procs = _two_processes("train.py", [*TRAIN, "--out", str(tmp_path / "r")], [], ["--steps", "0", "--seed", "6"])
    results = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [2, 2]
    assert all("started with different --seed, --steps (as given" in err for _, err in results), results
    assert "but for --process-id, --data-dir, --no-progress" in results[0][1]
    assert not (tmp_path / "r").exists()


def test_a_process_whose_options_do_not_parse_still_stops_the_others_at_once():
    """argparse refuses process 1's policy name: it joins the run only to say so, and process 0 stops at once
    instead of waiting for it until the join timeout."""
    procs = _two_processes("evaluate.py", ["--scenario", "grid2x2", "--steps", "4", "--episodes", "2"],
                           ["--policy", "ed"], ["--policy", "edd"])
    results = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [2, 2]
    assert "another process of the run could not parse its options" in results[0][1]
    assert "unknown policy 'edd'" in results[1][1]


def test_a_process_whose_others_never_start_gives_up_saying_so(tmp_path):
    address = f"127.0.0.1:{_free_port()}"
    p = _start("evaluate.py", ["--scenario", "grid2x2", "--policy", "ed", "--coordinator", address,
                               "--num-processes", "2", "--process-id", "0"], env={distributed.JOIN_TIMEOUT_VAR: "3"})
    _, err = p.communicate(timeout=120)  # JAX aborts it (a fatal error, not an exception) after 3 s
    assert p.returncode != 0
    assert f"process 0 of 2: joining the run at {address} (waiting 3 s, and JAX's few more, for the others" in err
