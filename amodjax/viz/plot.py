"""Pictures of cities, episodes, training runs and evaluations (matplotlib, works under Agg).

Every plotting function takes an optional ``ax`` (a new figure is made when it is ``None``)
and returns the Axes it drew on.  Artists carry a ``gid`` so that tests and callers can find
them: ``"regions"``, ``"graph_edges"``, ``"flow"`` (one arrow per flow entry), ``"labels"``.

Shapes: ``N`` regions, ``T`` episode steps.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.patches import FancyArrowPatch

from amodjax.configs import is_integer
from amodjax.core.env import AMoDEnv
from amodjax.core.episode import Policy, record_trace, rollout
from amodjax.core.scenario import Scenario, check_one_city

# ---------------------------------------------------------------------------- city map


def region_xy(coords: np.ndarray) -> np.ndarray:
    """(N, 2) plot positions (x, y) from scenario coords (N, 2).

    Grid (row, col) coords (non-negative integers) put row 0 at the top: ``(col, -row)``;
    other coords (lat, lon) become ``(lon, lat)``.
    """
    coords = np.asarray(coords, np.float64)
    is_grid = coords.size > 0 and np.allclose(coords, np.round(coords)) and coords.min() >= 0
    return np.stack([coords[:, 1], -coords[:, 0] if is_grid else coords[:, 0]], -1)


def graph_edges(adjacency: np.ndarray, node_mask: np.ndarray) -> np.ndarray:
    """(E, 2) undirected edges ``i < j`` of the GCN graph (N, N) between real regions (N,)."""
    a = np.asarray(adjacency) > 0
    a = a | a.T
    mask = np.asarray(node_mask, bool)
    i, j = np.nonzero(np.triu(a, k=1) & mask[:, None] & mask[None, :])
    return np.stack([i, j], -1)


def _new_ax(figsize=(6.0, 5.0)) -> Axes:
    _, ax = plt.subplots(figsize=figsize, layout="constrained")
    return ax


def _checked(name: str, values, shape: tuple[int, ...]) -> np.ndarray:
    """``values`` as float64 of ``shape``, finite and >= 0 (vehicle counts), else ``ValueError`` naming ``name``:
    a (N,) flow, or counts of another city, would be broadcast or cut to fit and drawn wrong."""
    a = np.asarray(values, np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape} for this city of {shape[0]} regions, got {a.shape}")
    if not np.isfinite(a).all() or (a < 0).any():
        raise ValueError(f"{name} must hold finite vehicle counts >= 0")
    return a


def city_map(
    scenario: Scenario,
    idle: np.ndarray | None = None,
    flow: np.ndarray | None = None,
    ax: Axes | None = None,
    *,
    title: str | None = None,
    colorbar: bool = True,
    labels: bool = True,
) -> Axes:
    """Regions, GCN graph, idle vehicles (N,) as coloured/sized nodes and a flow (N, N) as arrows.

    One arrow per non-zero ``flow[i, j]``, ``i != j``, between real regions; its width grows
    with the number of vehicles (annotated on the arrow).  Curved arrows keep ``i -> j`` and
    ``j -> i`` apart.
    """
    check_one_city(scenario, "city_map")
    n = scenario.num_regions
    idle = None if idle is None else _checked("idle", idle, (n,))
    flow = None if flow is None else _checked("flow", flow, (n, n))
    ax = ax or _new_ax()
    mask = np.asarray(scenario.node_mask, bool)
    xy = region_xy(np.asarray(scenario.coords))
    real = np.nonzero(mask)[0]

    edges = graph_edges(np.asarray(scenario.adjacency), mask)
    lines = LineCollection(xy[edges], colors="0.8", linewidths=1.0, zorder=1, gid="graph_edges")
    ax.add_collection(lines)

    if idle is None:
        nodes = ax.scatter(xy[real, 0], xy[real, 1], s=300, c="tab:blue", edgecolors="k", zorder=3)
    else:
        counts = np.asarray(idle, np.float64)[real]
        size = 120 + 600 * counts / max(counts.max(), 1.0)
        nodes = ax.scatter(xy[real, 0], xy[real, 1], s=size, c=counts, cmap="viridis", vmin=0,
                           vmax=max(counts.max(), 1.0), edgecolors="k", zorder=3)
        if colorbar:
            ax.figure.colorbar(nodes, ax=ax, label="idle vehicles", shrink=0.8)
    nodes.set_gid("regions")

    if flow is not None:
        f = np.asarray(flow, np.float64)
        f = f * mask[:, None] * mask[None, :]
        np.fill_diagonal(f, 0.0)
        top = max(f.max(), 1.0)
        for i, j in zip(*np.nonzero(f > 0), strict=True):
            arrow = FancyArrowPatch(
                xy[i], xy[j], arrowstyle="-|>", mutation_scale=12 + 6 * f[i, j] / top,
                connectionstyle="arc3,rad=0.2", linewidth=0.8 + 3.5 * f[i, j] / top,
                color="tab:red", alpha=0.8, shrinkA=11, shrinkB=11, zorder=4, gid="flow")
            ax.add_patch(arrow)
            mid = (xy[i] + xy[j]) / 2 + 0.1 * np.array([xy[j, 1] - xy[i, 1], xy[i, 0] - xy[j, 0]])
            label = f"{int(f[i, j])}" if f[i, j].is_integer() else f"{f[i, j]:.2f}"  # (a relaxed flow: 0.4, not 0)
            ax.text(*mid, label, color="tab:red", fontsize=7, ha="center", va="center", zorder=5,
                    gid="flow_label", bbox=dict(boxstyle="round,pad=0.15", fc="w", ec="none", alpha=0.8))

    if labels:
        for r in real:
            ax.text(*xy[r], str(r), ha="center", va="center", fontsize=8, color="w", weight="bold",
                    zorder=6, gid="labels")

    pad = 0.6
    ax.set_xlim(xy[real, 0].min() - pad, xy[real, 0].max() + pad)
    ax.set_ylim(xy[real, 1].min() - pad, xy[real, 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title is not None:
        ax.set_title(title)
    return ax


# ---------------------------------------------------------------------------- episodes


def episode_trace(env: AMoDEnv, policy: Policy, key: jax.Array, scenario: Scenario) -> dict[str, np.ndarray]:
    """One episode as :func:`amodjax.core.episode.rollout` (same key, same episode) plus the fleet.

    Returns host arrays: the per-step ``info`` (T,) of ``rollout``, and at each decision point
    ``idle`` (T, N) idle vehicles, ``in_transit`` (T,) vehicles on the road, ``action`` (T, N)
    and the rebalancing ``flow`` (T, N, N) of the step.
    """
    try:
        hash(policy)
    except TypeError:  # a policy that cannot be a static argument (an unfrozen dataclass): compiled for this call
        return jax.tree.map(np.asarray, jax.jit(lambda k, sc: rollout(env, policy, k, sc, record_trace))(key, scenario))
    return jax.tree.map(np.asarray, _trace(env, policy, key, scenario))


@partial(jax.jit, static_argnums=(0, 1))
def _trace(env: AMoDEnv, policy: Policy, key: jax.Array, scenario: Scenario) -> dict[str, jax.Array]:
    return rollout(env, policy, key, scenario, record_trace)


def kpi_panel(infos: Mapping[str, np.ndarray], ax: Axes | None = None, *, title: str | None = None) -> Axes:
    """Per-step KPIs of one episode: served, unserved requests, rebalancing vehicles (T,).

    ``infos`` is a ``rollout`` info dict or an :func:`episode_trace`; with ``idle`` ((T,) or
    (T, N)) and ``in_transit`` (T,) the fleet state is drawn dashed on a right-hand axis.
    """
    if missing := [k for k in ("served_demand", "requests", "rebalancing_vehicles") if k not in infos]:
        raise ValueError(f"kpi_panel needs {', '.join(missing)} (a rollout's info or an episode_trace)")
    served = np.asarray(infos["served_demand"])
    if served.ndim != 1:
        raise ValueError(f"kpi_panel draws one episode, whose KPIs are (T,); got {served.shape}: pick one "
                         "(infos[k][i]) or average them first")
    if uneven := [k for k in ("requests", "rebalancing_vehicles", "in_transit") if k in infos
                  and np.shape(infos[k]) != served.shape]:
        raise ValueError(f"kpi_panel: {uneven[0]} has shape {np.shape(infos[uneven[0]])}, served_demand {served.shape}")
    if "idle" in infos and np.shape(infos["idle"])[:1] != served.shape:
        raise ValueError(f"kpi_panel: idle has shape {np.shape(infos['idle'])}, not ({len(served)},) or "
                         f"({len(served)}, N)")
    ax = ax or _new_ax((7.0, 3.5))
    steps = np.arange(len(served))
    ax.plot(steps, served, "o-", label="served", color="tab:green")
    ax.plot(steps, np.asarray(infos["requests"]) - served, "s-", label="unserved", color="tab:red")
    ax.plot(steps, np.asarray(infos["rebalancing_vehicles"]), "^-", label="rebalancing", color="tab:purple")
    ax.set_xlabel("step")
    ax.set_ylabel("requests / vehicles per step")
    handles, names = ax.get_legend_handles_labels()
    if "idle" in infos or "in_transit" in infos:
        right = ax.twinx()
        for k, color in (("idle", "tab:blue"), ("in_transit", "tab:orange")):
            if k in infos:
                v = np.asarray(infos[k])
                v = v.reshape(len(steps), -1).sum(-1)
                right.plot(steps, v, "--", color=color, label=k.replace("_", "-"))
        right.set_ylabel("vehicles (dashed)")
        right.set_ylim(bottom=0)
        h2, n2 = right.get_legend_handles_labels()
        handles, names = handles + h2, names + n2
    ax.set_ylim(bottom=0)
    ax.legend(handles, names, fontsize=8, loc="upper right", ncols=2)
    if title is not None:
        ax.set_title(title)
    return ax


# ---------------------------------------------------------------------------- training


def read_log(log: str | Path | Sequence[Mapping]) -> dict[str, np.ndarray]:
    """Columns of a ``train.py`` ``log.csv`` (a path, or rows as dicts) as float arrays."""
    if isinstance(log, str | Path):
        if Path(log).is_dir():  # a run directory: its log
            log = Path(log) / "log.csv"
        with open(log, newline="") as f:
            rows = list(csv.DictReader(f))
    else:
        rows = list(log)
    if not rows:
        raise ValueError("the training log has no rows")
    if missing := [k for k in ("episodes", "reward") if k not in rows[0]]:
        raise ValueError(f"not a train.py log.csv: no {', '.join(missing)} column (it has {', '.join(rows[0])})")
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (T,) -> (T,); the first points average what there is."""
    if not is_integer(window) or window < 1:
        raise ValueError(f"window must be an integer >= 1 (updates), got {window!r}")
    values = np.asarray(values, np.float64)
    c = np.concatenate([[0.0], np.cumsum(values)])
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def learning_curves(
    log: str | Path | Sequence[Mapping], ax: Axes | None = None, *, x: str = "episodes",
    window: int | None = None, title: str | None = None,
) -> Axes:
    """Reward and rebalancing cost ($, left) and served demand (right) per update vs ``x``.

    ``x`` is ``"episodes"`` or ``"wall_s"``; raw values are faint, the smoothed line (moving
    average over ``window`` updates, default ~5% of the run) is solid.  One point per log row.
    """
    if x not in ("episodes", "wall_s"):
        raise ValueError(f"x must be 'episodes' or 'wall_s', got {x!r}")
    cols = read_log(log)
    ax = ax or _new_ax((7.0, 3.5))
    xs = cols[x]
    window = window or max(1, len(xs) // 20)
    right = ax.twinx()
    series = (("reward", "tab:blue", ax), ("rebalancing_cost", "tab:red", ax), ("served_demand", "tab:green", right))
    for k, color, axis in series:
        if k not in cols:
            continue
        axis.plot(xs, cols[k], color=color, alpha=0.25, linewidth=0.8)
        axis.plot(xs, smooth(cols[k], window), color=color, linewidth=2.0, label=k.replace("_", " "))
    ax.set_xlabel("training episodes" if x == "episodes" else "wall-clock seconds")
    ax.set_ylabel("$ per episode")
    right.set_ylabel("served requests per episode")
    h1, n1 = ax.get_legend_handles_labels()
    h2, n2 = right.get_legend_handles_labels()
    ax.legend(h1 + h2, n1 + n2, fontsize=8, loc="center right")
    if title is not None:
        ax.set_title(title)
    return ax


# ---------------------------------------------------------------------------- evaluations


def _mean_std(result: Mapping, metric: str) -> tuple[float, float]:
    if metric in result:
        return float(result[metric]["mean"]), float(result[metric]["std"])
    if metric not in result.get("per_episode", {}):
        raise ValueError(f"no {metric!r} in these results (they hold {sorted(result.get('per_episode', result))})")
    values = np.asarray(result["per_episode"][metric])  # an evaluate_policy result
    return float(values.mean()), float(values.std())


def comparison_bars(
    results: Mapping[str, Mapping], metric: str = "reward", ax: Axes | None = None, *, title: str | None = None
) -> Axes:
    """One bar per policy: mean of ``metric`` with a std error bar.

    ``results`` maps a name to a summary (``{metric: {"mean", "std"}}``, e.g. evaluate.py's
    JSON of one run or :func:`amodjax.eval.evaluation.summarize`) or to an ``evaluate_policy`` result; or it is
    evaluate.py's JSON of a sweep (``{"results": [...]}``: one bar per policy, per city where there are several).
    """
    if isinstance(results.get("results"), list):  # evaluate.py's JSON of a sweep
        rows = results["results"]
        several = len({r["scenario"] for r in rows}) > 1
        results = {f"{r['policy']} on {r['scenario']}" if several else r["policy"]: r for r in rows}
    if not results:
        raise ValueError("comparison_bars needs the results of at least one policy")
    ax = ax or _new_ax((1.2 + 1.0 * len(results), 3.5))
    names = list(results)
    stats = np.array([_mean_std(results[n], metric) for n in names]).reshape(-1, 2)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    bars = ax.bar(names, stats[:, 0], yerr=stats[:, 1], capsize=5,
                  color=[colors[k % len(colors)] for k in range(len(names))])
    ax.bar_label(bars, fmt="%.0f", label_type="center", color="w", fontsize=8)
    ax.set_ylabel(f"{metric.replace('_', ' ')} per episode")
    ax.set_title(title if title is not None else f"{metric.replace('_', ' ')} (mean ± std)")
    return ax
