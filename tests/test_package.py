"""The package's shape: a small front door, every module importable on its own (no import cycle)."""

from __future__ import annotations

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import amodjax


def module_imports() -> dict[str, set[str]]:
    """Module -> the amodjax modules it imports at module level (imports inside functions are lazy)."""
    root = Path(amodjax.__file__).parent
    names = {m.name for m in pkgutil.walk_packages(amodjax.__path__, "amodjax.")} | {"amodjax"}
    graph = {}
    for name in names:
        rel = Path(*name.split(".")[1:])
        path = root / rel / "__init__.py" if (root / rel).is_dir() else (root / rel).with_suffix(".py")
        deps = set()
        for node in ast.parse(path.read_text()).body:  # top level only
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("amodjax"):
                deps |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in names else node.module
                         for a in node.names}
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("amodjax")}
        graph[name] = {d for d in deps if d in names and d != name}
    return graph


def test_no_import_cycle():
    """Between modules, ignoring a package's imports of its own submodules (how registries load built-ins)."""
    graph = module_imports()
    assert {"amodjax.core.env", "amodjax.solvers.ssp", "amodjax.policies.cql", "amodjax.cli.train"} <= set(graph)
    edges = {m: {d for d in deps if not d.startswith(m + ".")} for m, deps in graph.items()}
    state: dict[str, int] = {}

    def visit(m, path):
        state[m] = 1
        for d in edges[m]:
            assert state.get(d) != 1, "import cycle: " + " -> ".join([*path, m, d])
            if d not in state:
                visit(d, [*path, m])
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [])


def test_every_subpackage_imports_first_in_a_fresh_interpreter():
    for name in ("amodjax.policies.cql", "amodjax.solvers.ssp", "amodjax.agents.a2c", "amodjax.cli.evaluate"):
        proc = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, f"{name}: {proc.stderr[-2000:]}"


def test_front_door_makes_rolls_out_and_evaluates():
    env, scenario = amodjax.make("grid2x2", steps=3, solver="ssp", lookahead=4)
    assert env.config.lookahead == 4 and scenario.steps == 3
    other, _ = amodjax.make("grid2x2", features="scale_free", demand_balance=True)  # every environment field
    assert (other.config.features, other.config.demand_balance) == ("scale_free", True)
    assert amodjax.make("grid2x2", features="scale-free")[0].config.features == "scale_free"  # the CLI's spelling
    infos = amodjax.rollout(env, amodjax.policies.equal_distribution, jax.random.key(0), scenario)
    assert infos["reward"].shape == (3,) and np.all(np.asarray(infos["fleet"]) == int(scenario.initial_idle.sum()))
    result = amodjax.evaluate("ed", env, scenario, episodes=3, batch=3, seed=1)
    assert result["per_episode"]["reward"].shape == (3,)
    # the same demand key gives the same episode as the front door's rollout
    np.testing.assert_allclose(result["per_episode"]["reward"][0],
                               float(amodjax.rollout(env, amodjax.policies.equal_distribution,
                                                     amodjax.episode_keys(1, 3)[0], scenario)["reward"].sum()),
                               rtol=1e-5)
    assert {"ed", "none", "random", "cql", "mpc", "checkpoint"} <= set(amodjax.available_policies())
    assert "nyc_brooklyn" in amodjax.available_scenarios()


def test_front_door_errors_name_the_problem():
    for name, option, message in [("", {}, "a scenario is a name or a path to a JSON file, got ''"),
                                  ("grid2x2", {"city_seed": 1.5}, r"city_seed must be an integer in \[0, 2\*\*63\)"),
                                  ("grid2x2", {"city_seed": True}, "city_seed must be an integer"),
                                  (Path(__file__).parent, {}, "is a directory: name a JSON file")]:
        with pytest.raises(amodjax.ScenarioError, match=message):
            amodjax.make(name, **option)
    with pytest.raises(amodjax.ScenarioError, match="unknown scenario 'nowhere'"):
        amodjax.make("nowhere")
    with pytest.raises(ValueError, match="unknown rebalancing backend 'simplex'"):
        amodjax.make("grid2x2", solver="simplex")
    with pytest.raises(TypeError, match=r"make\(\) got unknown option\(s\) \['lookahaed'\]: the scenario's are "):
        amodjax.make("grid2x2", lookahaed=3)
    env, scenario = amodjax.make("grid2x2", steps=3)
    with pytest.raises(ValueError, match=r"action must be one of \['mean', 'sample'\], got 'bogus'"):
        amodjax.evaluate("ed", env, scenario, episodes=2, batch=2, action="bogus")
    with pytest.raises(ValueError, match=r"action='sample' changes only checkpoint policies .*, not 'ed'"):
        amodjax.evaluate("ed", env, scenario, episodes=2, batch=2, action="sample")
    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\*\*63\), got -1"):
        amodjax.evaluate("ed", env, scenario, episodes=2, batch=2, seed=-1)
    from amodjax.core.scenario import pad, stack
    stacked = stack([pad(scenario, 9), amodjax.make("grid3x3", steps=3)[1]])  # would average two cities' episodes
    with pytest.raises(ValueError, match="evaluate takes one city; this scenario stacks 2: pick one"):
        amodjax.evaluate("ed", env, stacked, episodes=2, batch=2)
    with pytest.raises(ValueError, match="reset takes one city; this scenario stacks 2"):
        env.reset(amodjax.episode_keys(0, 1)[0], stacked)
    with pytest.raises(TypeError, match=r"policy must be a registered name .* rollout\(\) and batch_rollout"):
        amodjax.evaluate(amodjax.policies.equal_distribution, env, scenario)


def test_make_takes_a_path_object_to_a_city_file(data_dir):
    _, by_path = amodjax.make(data_dir / "scenario_nyc_brooklyn.json", steps=4)  # was a TypeError in the regex
    _, by_name = amodjax.make(str(data_dir / "scenario_nyc_brooklyn.json"), steps=4)
    assert by_path.num_regions == by_name.num_regions and by_path.steps == by_name.steps == 4
