"""The plots render and draw what the data says (counts of nodes, edges, arrows, bars, points)."""

from __future__ import annotations

import csv
import json

import jax
import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.container import BarContainer  # noqa: E402
from matplotlib.patches import FancyArrowPatch  # noqa: E402

from amodjax.cities.synthetic import grid_city  # noqa: E402
from amodjax.core.env import AMoDEnv  # noqa: E402
from amodjax.core.scenario import pad, stack  # noqa: E402
from amodjax.policies import equal_distribution  # noqa: E402
from amodjax.viz import plot  # noqa: E402


@pytest.fixture(scope="module")
def city():
    return grid_city(3, 3, steps=6)


@pytest.fixture(scope="module")
def trace(city):
    return plot.episode_trace(AMoDEnv(), equal_distribution, jax.random.key(0), city)


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


def save(ax, path):
    ax.figure.savefig(path, dpi=60)
    assert path.stat().st_size > 2000
    return path


def by_gid(ax, gid):
    return [a for a in ax.get_children() if a.get_gid() == gid]


def test_city_map_draws_regions_edges_and_one_arrow_per_flow(city, trace, tmp_path):
    t = int(np.argmax(trace["flow"].sum((1, 2))))
    flow = trace["flow"][t]
    assert flow.sum() > 0
    ax = save(plot.city_map(city, idle=trace["idle"][t], flow=flow), tmp_path / "map.png") and plt.gca()
    (nodes,) = by_gid(ax, "regions")
    assert len(nodes.get_offsets()) == 9
    (edges,) = by_gid(ax, "graph_edges")
    assert len(edges.get_segments()) == 20  # 3x3 king graph: 12 straight + 8 diagonal
    arrows = [p for p in ax.patches if isinstance(p, FancyArrowPatch)]
    off_diag = flow * (1 - np.eye(9))
    assert len(arrows) == np.count_nonzero(off_diag) == len(by_gid(ax, "flow"))
    widths = {round(a.get_linewidth(), 3) for a in arrows}
    assert len(widths) == len(set(off_diag[off_diag > 0].tolist()))  # width ~ flow
    assert len(by_gid(ax, "labels")) == 9
    assert len(ax.figure.axes) == 2  # the colorbar


def test_city_map_skips_padding_and_self_loops(city, tmp_path):
    padded = pad(city, 12)
    flow = np.zeros((12, 12))
    flow[0, 0] = flow[0, 10] = 3  # a self-loop and a flow to a padded region: no arrows
    flow[1, 2] = 2
    ax = plot.city_map(padded, flow=flow)
    save(ax, tmp_path / "padded.png")
    assert len(by_gid(ax, "regions")[0].get_offsets()) == 9
    assert len(by_gid(ax, "graph_edges")[0].get_segments()) == 20
    assert len(by_gid(ax, "flow")) == 1


def test_episode_trace_flows_are_the_steps_and_conserve_vehicles(city, trace):
    # (equal to rollout's infos under the same key by construction; not re-run here: a second compile)
    assert trace["flow"].shape == (city.steps, 9, 9) and trace["idle"].shape == (city.steps, 9)
    reb_time = np.asarray(city.rebalancing_time)
    np.testing.assert_allclose(trace["rebalancing_cost"],
                               float(city.cost_per_step) * (trace["flow"] * reb_time).sum((1, 2)), rtol=1e-5)
    np.testing.assert_array_equal(trace["flow"].sum((1, 2)), trace["rebalancing_vehicles"])
    fleet = int(np.asarray(city.initial_idle).sum())
    # decision point: after matching, before rebalancing; all vehicles are idle or on the road
    np.testing.assert_array_equal(trace["idle"].sum(1) + trace["in_transit"], fleet)


def test_kpi_panel_one_point_per_step(city, trace, tmp_path):
    ax = plot.kpi_panel(trace)
    save(ax, tmp_path / "kpi.png")
    lines = ax.get_lines() + ax.figure.axes[1].get_lines()
    assert len(lines) == 5  # served, unserved, rebalancing, idle, in-transit
    assert all(len(line.get_xdata()) == city.steps for line in lines)
    unserved = ax.get_lines()[1].get_ydata()
    np.testing.assert_array_equal(unserved, trace["requests"] - trace["served_demand"])
    plain = plot.kpi_panel({k: trace[k] for k in ("served_demand", "requests", "rebalancing_vehicles")})
    assert len(plain.figure.axes) == 1


def test_plots_of_one_city_or_episode_refuse_a_stack_or_batch_naming_what_to_pick(city, trace):
    stacked = stack([city, pad(grid_city(2, 2, steps=6), 9)])
    for draw, what in ((lambda: plot.city_map(stacked), "city_map"),
                       (lambda: plot.episode_trace(AMoDEnv(), equal_distribution, jax.random.key(0), stacked),
                        "rollout")):
        with pytest.raises(ValueError, match=f"{what} takes one city; this scenario stacks 2: pick one with "):
            draw()
    batch = {k: np.stack([trace[k]] * 4) for k in ("served_demand", "requests", "rebalancing_vehicles")}
    with pytest.raises(ValueError, match=r"kpi_panel draws one episode, whose KPIs are \(T,\); got \(4, 6\)"):
        plot.kpi_panel(batch)


def test_city_map_refuses_counts_or_flows_that_do_not_fit_the_city(city):
    """A (N,) flow was stretched to (N, N) and drawn as arrows; counts of a bigger city were cut to fit."""
    n = city.num_regions
    for kwargs, message in [({"flow": np.ones(n)}, rf"flow must have shape \({n}, {n}\)"),
                            ({"idle": np.arange(n + 2)}, rf"idle must have shape \({n},\) for this city of {n}"),
                            ({"flow": np.full((n, n), np.inf)}, "flow must hold finite vehicle counts >= 0"),
                            ({"idle": -np.ones(n)}, "idle must hold finite vehicle counts >= 0")]:
        with pytest.raises(ValueError, match=message):
            plot.city_map(city, **kwargs)
    flow = np.zeros((n, n))
    flow[0, 1] = 0.4  # a relaxed solver's flow: labelled as it is, not as 0
    ax = plot.city_map(city, flow=flow)
    assert [t.get_text() for t in ax.texts if t.get_gid() == "flow_label"] == ["0.40"]


def write_log(path, rows):
    fields = ["update", "episodes", "wall_s", "reward", "served_demand", "rebalancing_cost",
              "actor_loss", "critic_loss"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        for u in range(rows):
            w.writerow({"update": u + 1, "episodes": 16 * (u + 1), "wall_s": 0.1 * u, "reward": 100 + u,
                        "served_demand": 50 + u % 3, "rebalancing_cost": 10.0, "actor_loss": 0.0, "critic_loss": 1.0})


@pytest.mark.parametrize("x", ["episodes", "wall_s"])
def test_learning_curves_one_point_per_log_row(tmp_path, x):
    log = tmp_path / "log.csv"
    write_log(log, 37)
    ax = plot.learning_curves(log, x=x)
    save(ax, tmp_path / "curves.png")
    lines = [line for a in ax.figure.axes for line in a.get_lines()]
    assert len(lines) == 6  # raw + smoothed for reward, rebalancing cost, served demand
    assert all(len(line.get_xdata()) == 37 for line in lines)
    np.testing.assert_allclose(lines[0].get_xdata(), plot.read_log(log)[x])


def test_learning_curves_accepts_rows_and_rejects_unknown_x():
    rows = [{"episodes": 1, "wall_s": 0, "reward": 1.0}, {"episodes": 2, "wall_s": 1, "reward": 3.0}]
    ax = plot.learning_curves(rows, window=2)
    np.testing.assert_allclose(ax.get_lines()[1].get_ydata(), [1.0, 2.0])
    with pytest.raises(ValueError, match="x must be"):
        plot.learning_curves(rows, x="updates")
    with pytest.raises(ValueError, match="not a train.py log.csv: no episodes, reward column"):
        plot.learning_curves([{"seed": 0}])


def test_learning_curves_read_a_run_directory_as_its_log(tmp_path):
    write_log(tmp_path / "log.csv", 5)  # was an IsADirectoryError
    assert len(plot.learning_curves(tmp_path).get_lines()[0].get_xdata()) == 5


def test_comparison_bars_one_bar_per_policy(tmp_path):
    results = {"ed": {"reward": {"mean": 900.0, "std": 30.0}},
               "none": {"reward": {"mean": 700.0, "std": 50.0}},
               "a2c-gcn": {"per_episode": {"reward": np.array([950.0, 1050.0])}}}
    ax = plot.comparison_bars(results, "reward")
    save(ax, tmp_path / "bars.png")
    (bars,) = [c for c in ax.containers if isinstance(c, BarContainer)]
    assert len(bars) == 3
    np.testing.assert_allclose([b.get_height() for b in bars], [900, 700, 1000])
    assert [t.get_text() for t in ax.get_xticklabels()] == list(results)


def test_comparison_bars_take_evaluate_py_sweep_json_and_name_a_missing_metric(tmp_path):
    """Its docstring promised evaluate.py's JSON, which a sweep writes as {"results": [...]}: that raised TypeError."""
    from amodjax.cli import evaluate

    out = tmp_path / "sweep.json"
    assert evaluate.main(["--scenario", "grid2x2", "--steps", "3", "--policy", "ed", "none", "--episodes", "2",
                          "--batch", "2", "--out", str(out)]) == 0
    sweep = json.loads(out.read_text())
    ax = plot.comparison_bars(sweep, "served_demand")
    assert [t.get_text() for t in ax.get_xticklabels()] == ["ed", "none"]
    (bars,) = [c for c in ax.containers if isinstance(c, BarContainer)]
    np.testing.assert_allclose([b.get_height() for b in bars],
                               [r["served_demand"]["mean"] for r in sweep["results"]])
    with pytest.raises(ValueError, match="no 'profit' in these results"):
        plot.comparison_bars({"ed": {"per_episode": {"reward": np.ones(2)}}}, "profit")
    with pytest.raises(ValueError, match="needs the results of at least one policy"):
        plot.comparison_bars({})
    with pytest.raises(ValueError, match="window must be an integer >= 1"):
        plot.smooth(np.arange(5.0), 0)


def test_kpi_panel_names_what_it_lacks_and_episode_trace_takes_an_unhashable_policy(trace):
    with pytest.raises(ValueError, match="kpi_panel needs requests"):
        plot.kpi_panel({"served_demand": trace["served_demand"], "rebalancing_vehicles": trace["served_demand"]})
    with pytest.raises(ValueError, match=r"kpi_panel: requests has shape \(3,\)"):
        plot.kpi_panel({**trace, "requests": trace["requests"][:3]})

    class Policy:  # not hashable (__eq__ without __hash__), as an unfrozen dataclass
        def __eq__(self, other):
            return self is other

        def __call__(self, key, obs, state, scenario):
            return equal_distribution(key, obs, state, scenario)

    city = grid_city(2, 2, steps=4)
    got = plot.episode_trace(AMoDEnv(), Policy(), jax.random.key(0), city)
    want = plot.episode_trace(AMoDEnv(), equal_distribution, jax.random.key(0), city)
    np.testing.assert_array_equal(got["reward"], want["reward"])
