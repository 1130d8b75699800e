"""The city a fleet operates in: an immutable pytree of arrays with static sizes.

Shapes: ``N`` regions, ``H`` demand steps (``H = 2 T``: the reference draws demand for twice
the episode so that look-ahead features near the end are defined), ``T`` episode steps.

A :class:`Scenario` is built on the host with NumPy by :func:`make_scenario` (the loaders in
:mod:`amodjax.cities.city_json` and :mod:`amodjax.cities.synthetic` call it) and then lives on the device.
Scenarios of different cities become vmappable together with :func:`pad` and :func:`stack`.
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from amodjax.core.demand import MAX_RATE, PoissonPlan, poisson_plan


class ScenarioError(ValueError):
    """A scenario (file, preset or arrays) is malformed or inconsistent."""


# Vehicle counts are exact integers in float32 (observations, relaxed solvers) up to 2**24.
MAX_FLEET = 2**24
# The longest trip or rebalancing time, in steps: every episode carries a queue of vehicles in transit this long
# per region (and shifts it each step), so a time past it is a unit mistake rather than a city (2**14 steps: 11
# days at one-minute steps).
MAX_TIME_STEPS = 2**14
# Host bytes per (t, i, j) cell while a scenario is built: the float64 inputs, the rankings
# (int64 during the sort): 56 bytes at peak (tracemalloc, grid 12x12 and 20x20), plus 20
# for the device copies (three float32/int32 arrays, four int16 rankings).
BYTES_PER_CELL = 80


def available_memory() -> int:
    """Bytes of memory available to a new allocation (Linux ``MemAvailable``; else total RAM)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_fits_in_memory(num_regions: int, horizon: int, source: str) -> None:
    """Refuse, before allocating, a city whose (H, N, N) arrays cannot fit in this machine's memory."""
    need = BYTES_PER_CELL * horizon * num_regions**2
    have = available_memory()
    if need > have:
        raise ScenarioError(
            f"{source}: {num_regions} regions x {horizon} demand steps need about {need / 2**30:,.1f} GiB for the "
            f"scenario's (H, N, N) arrays, more than the {have / 2**30:,.1f} GiB available here "
            "(use fewer regions or a shorter episode)"
        )


@struct.dataclass
class Scenario:
    """Static description of a city for one episode length.

    Attributes (arrays, shapes):
      demand_rate:      (H, N, N) float  Poisson rate of requests i -> j issued at step t.
      price:            (H, N, N) float  price per trip ($); 0 where there is no demand.
      trip_time:        (H, N, N) int32  trip time in steps (>= 1 where rate > 0, else 0).
      rebalancing_time: (N, N) int32     empty-vehicle travel time in steps (>= 1 off-diagonal, 0 on it).
      initial_idle:     (N,) int32       idle vehicles per region at step 0.
      cost_per_step:    () float         operating cost per vehicle-step ($) = beta * dt.
      adjacency:        (N, N) float     GCN graph with self-loops (0/1), zero for padding.
      node_mask:        (N,) bool        True for real regions, False for padding.
      coords:           (N, 2) float     region positions for plots (grid row/col or lat/lon).
      price_rank:       (H, N, N) int16  per (t, origin): destinations by descending price
                                         (int32 from 32,768 regions on; see ``index_dtype``).
      price_position:   (H, N, N) int16  its inverse: where destination j stands in origin i's order.
      profit_rank:      (H, N, N) int16  same by descending ``price - cost_per_step * trip_time``.
      profit_position:  (H, N, N) int16  its inverse.
      expected_revenue: (H, N) float     ``sum_j demand_rate * price`` per origin (observations).
      steps:            static int       episode length T.
      queue_length:     static int       1 + the longest trip or rebalancing time (in-transit queue).
      poisson:          static PoissonPlan  which Poisson samplers the rates need (see demand.py).
    """

    demand_rate: jax.Array
    price: jax.Array
    trip_time: jax.Array
    rebalancing_time: jax.Array
    initial_idle: jax.Array
    cost_per_step: jax.Array
    adjacency: jax.Array
    node_mask: jax.Array
    coords: jax.Array
    price_rank: jax.Array
    price_position: jax.Array
    profit_rank: jax.Array
    profit_position: jax.Array
    expected_revenue: jax.Array
    steps: int = struct.field(pytree_node=False)
    queue_length: int = struct.field(pytree_node=False)
    poisson: PoissonPlan = struct.field(pytree_node=False)

    @property
    def num_regions(self) -> int:
        return self.initial_idle.shape[-1]

    @property
    def horizon(self) -> int:
        """Number of steps with demand data (``H``)."""
        return self.demand_rate.shape[-3]

    @property
    def fleet_size(self) -> jax.Array:
        return self.initial_idle.sum(-1)

    def _repr_html_(self) -> str:  # notebooks
        n_real = int(np.asarray(self.node_mask).sum())
        return (
            f"<b>Scenario</b>: {n_real} regions (padded to {self.num_regions}), "
            f"T = {self.steps} steps, fleet {int(np.asarray(self.fleet_size).sum())}, "
            f"mean requests/step {float(np.asarray(self.demand_rate)[..., : self.steps, :, :].sum() / self.steps):.1f}"
        )


def grid_coords(nlat: int, nlon: int) -> np.ndarray:
    """(nlat*nlon, 2) (row, col) of region ``r = row * nlon + col``."""
    rows, cols = np.divmod(np.arange(nlat * nlon), nlon)
    return np.stack([rows, cols], -1).astype(np.float32)


def grid_adjacency(nlat: int, nlon: int) -> np.ndarray:
    """8-neighbour grid graph with self-loops, as ``torch_geometric.utils.grid``."""
    rc = grid_coords(nlat, nlon)
    diff = np.abs(rc[:, None, :] - rc[None, :, :]).max(-1)
    return (diff <= 1).astype(np.float32)


def edges_adjacency(n: int, edges: Sequence[tuple[int, int]]) -> np.ndarray:
    """Symmetric adjacency with self-loops from an edge list (``topology_graph``)."""
    a = np.eye(n, dtype=np.float32)
    for i, j in edges:
        a[i, j] = a[j, i] = 1.0
    return a


def knn_adjacency(travel_time: np.ndarray, k: int) -> np.ndarray:
    """Symmetric graph with self-loops linking each region to its ``k`` nearest by travel time (``k >= N - 1``:
    every pair, the complete graph).

    Distance is the mean of both directions of ``travel_time`` (N, N), so it needs no map
    coordinates (cities read from JSON have none); ties go to the lower region index.
    """
    t = np.asarray(travel_time, np.float64)
    n = t.shape[0]
    dist = (t + t.T) / 2
    dist[np.diag_indices(n)] = np.inf
    nearest = np.argsort(dist, axis=1, kind="stable")[:, :min(k, n - 1)]
    a = np.eye(n, dtype=np.float32)
    rows = np.repeat(np.arange(n), nearest.shape[1])
    a[rows, nearest.ravel()] = a[nearest.ravel(), rows] = 1.0
    return a


def index_dtype(num_regions: int) -> np.dtype:
    """Dtype of the rankings' region indices: int16 (half of int32's memory, and the matching
    gathers with it about as fast) while it holds every index, else int32."""
    return np.dtype(np.int16 if num_regions <= np.iinfo(np.int16).max else np.int32)


def _rank_desc(weight: np.ndarray, tie_break: np.ndarray) -> np.ndarray:
    """Per (t, origin): destinations by descending ``weight``, ties by descending
    ``tie_break``, then by index.  (H, N, N) of :func:`index_dtype`.

    Ties in price are broken towards the higher-profit (shorter) trip: the matching LP is
    indifferent, and this is the vertex HiGHS returns on the reference's golden episodes.
    """
    n = weight.shape[-1]
    index = np.broadcast_to(np.arange(n), weight.shape)
    return np.lexsort((index, -tie_break, -weight), axis=-1).astype(index_dtype(n))


def _positions(rank: np.ndarray) -> np.ndarray:
    """The inverse of each ranking in ``rank`` (..., N, N): ``position[..., i, rank[..., i, k]] = k``.

    One step at a time, so the fancy-index temporaries stay (N, N).
    """
    n = rank.shape[-1]
    flat = rank.reshape(-1, n, n)
    position = np.empty_like(flat)
    rows = np.arange(n)[:, None]
    order = np.broadcast_to(np.arange(n, dtype=rank.dtype), (n, n))
    for t, r in enumerate(flat):
        position[t, rows, r] = order
    return position.reshape(rank.shape)


def _rankings(price: np.ndarray, profit: np.ndarray) -> dict[str, jax.Array]:
    """The matching's destination orders by price and by profit (ties by the other), and their inverses."""
    price_rank, profit_rank = _rank_desc(price, profit), _rank_desc(profit, price)
    return dict(price_rank=jnp.asarray(price_rank), price_position=jnp.asarray(_positions(price_rank)),
                profit_rank=jnp.asarray(profit_rank), profit_position=jnp.asarray(_positions(profit_rank)))


def make_scenario(
    demand_rate: np.ndarray,
    price: np.ndarray,
    trip_time: np.ndarray,
    rebalancing_time: np.ndarray,
    initial_idle: np.ndarray,
    cost_per_step: float,
    steps: int,
    adjacency: np.ndarray | None = None,
    coords: np.ndarray | None = None,
    node_mask: np.ndarray | None = None,
    source: str = "scenario",
) -> Scenario:
    """Validate host arrays and build a :class:`Scenario` (derived rankings included).

    ``source`` names the origin of the arrays in error messages (a file, a preset).
    """
    rate = np.asarray(demand_rate, np.float64)
    price = np.asarray(price, np.float64)
    trip_time = np.asarray(trip_time)
    reb = np.asarray(rebalancing_time)
    idle = np.asarray(initial_idle)
    if rate.ndim != 3 or rate.shape[1] != rate.shape[2]:
        raise ScenarioError(f"{source}: demand_rate must have shape (H, N, N), got {rate.shape}")
    h, n, _ = rate.shape
    check_fits_in_memory(n, h, source)
    if not np.all(np.isfinite(rate)):
        raise ScenarioError(f"{source}: demand_rate has non-finite values")
    if (rate < 0).any():
        raise ScenarioError(f"{source}: negative demand rate at (t, i, j) = {tuple(np.argwhere(rate < 0)[0])}")
    if (rate > MAX_RATE).any():
        where = tuple(int(x) for x in np.argwhere(rate > MAX_RATE)[0])
        raise ScenarioError(f"{source}: demand rate {rate[where]:.4g} at (t, i, j) = {where} is above {MAX_RATE:.0e} "
                            "requests per step between one pair of regions, where the Poisson sampler is exact "
                            "(lower the demand ratio or use shorter steps)")
    for name, arr, shape in [
        ("price", price, (h, n, n)),
        ("trip_time", trip_time, (h, n, n)),
        ("rebalancing_time", reb, (n, n)),
        ("initial_idle", idle, (n,)),
    ]:
        if arr.shape != shape:
            raise ScenarioError(f"{source}: {name} must have shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ScenarioError(f"{source}: {name} has non-finite values")
    if not np.isfinite(cost_per_step) or cost_per_step < 0:
        raise ScenarioError(f"{source}: cost per vehicle-step must be finite and >= 0, got {cost_per_step}")
    if steps < 1 or steps > h:
        raise ScenarioError(f"{source}: episode length T={steps} must be in [1, {h}] (demand steps)")
    if (price < 0).any():
        raise ScenarioError(f"{source}: negative price at (t, i, j) = {tuple(np.argwhere(price < 0)[0])}")
    for name, arr in (("trip time", trip_time), ("rebalancing time", reb)):
        if (arr > MAX_TIME_STEPS).any():
            where = tuple(int(x) for x in np.argwhere(arr > MAX_TIME_STEPS)[0])
            axes = "(t, i, j)" if arr.ndim == 3 else "(i, j)"
            steps = f"{arr[where]:,.0f}" if arr[where] < 1e15 else f"{arr[where]:.3g}"
            raise ScenarioError(f"{source}: {name} of {steps} steps at {axes} = {where} is longer than "
                                f"{MAX_TIME_STEPS:,} steps, the most the vehicle queues "
                                "hold (are the times in minutes, and the step as long as meant?)")
    short = (rate > 0) & (trip_time < 1)
    if short.any():
        raise ScenarioError(f"{source}: trip time < 1 step where demand > 0 at {tuple(np.argwhere(short)[0])}")
    mask = np.ones(n, bool) if node_mask is None else np.asarray(node_mask, bool)
    off_diag = ~np.eye(n, dtype=bool) & mask[:, None] & mask[None, :]
    if (reb[off_diag] < 1).any():
        raise ScenarioError(f"{source}: rebalancing time < 1 step between distinct regions")
    if (idle < 0).any():
        raise ScenarioError(f"{source}: negative initial fleet in region {int(np.argmax(idle < 0))}")
    if idle.sum() <= 0:
        raise ScenarioError(f"{source}: the fleet is empty (initial idle vehicles sum to 0)")
    if idle.sum() > MAX_FLEET:
        raise ScenarioError(f"{source}: a fleet of {idle.sum():,} vehicles is more than {MAX_FLEET:,} (2**24), the "
                            "most whose counts stay exact in float32")
    if rate[:steps].sum() <= 0:
        raise ScenarioError(f"{source}: no demand in the episode window (steps 0..{steps - 1})")
    if adjacency is None:
        adjacency = np.ones((n, n), np.float32)
    adjacency = np.asarray(adjacency, np.float32) * mask[:, None] * mask[None, :]
    if coords is None:
        side = int(np.ceil(np.sqrt(n)))
        coords = grid_coords(side, side)[:n]
    cost = float(cost_per_step)
    reachable = off_diag | np.eye(n, dtype=bool)
    queue_length = 1 + int(max(trip_time.max(), reb[reachable].max()))
    f32 = float  # the default float dtype: float32, or float64 under jax.enable_x64
    stored_price = jnp.asarray(price, f32)
    # Ranked as stored: prices that differ only below float32's precision are ties here, as in the
    # matching's objective, so a padded, stacked or sub-selected copy keeps the same order.
    price_as_used = np.asarray(stored_price)
    cost_as_used = np.asarray(jnp.asarray(cost, f32))
    return Scenario(
        demand_rate=jnp.asarray(rate, f32),
        price=stored_price,
        trip_time=jnp.asarray(trip_time, jnp.int32),
        rebalancing_time=jnp.asarray(reb, jnp.int32),
        initial_idle=jnp.asarray(idle, jnp.int32),
        cost_per_step=jnp.asarray(cost, f32),
        adjacency=jnp.asarray(adjacency, f32),
        node_mask=jnp.asarray(mask),
        coords=jnp.asarray(coords, f32),
        **_rankings(price_as_used, price_as_used - cost_as_used * trip_time.astype(price_as_used.dtype)),
        expected_revenue=jnp.asarray((rate * price).sum(-1), f32),
        steps=int(steps),
        queue_length=queue_length,
        poisson=poisson_plan(float(rate.max())),
    )


def to_numpy(scenario: Scenario) -> dict[str, np.ndarray]:
    """Host copy of the arrays of one (unbatched) scenario."""
    return {k: np.asarray(v) for k, v in vars(scenario).items() if isinstance(v, jax.Array)}


def demand_profile(scenario: Scenario) -> dict[str, float]:
    """How lopsided one (unbatched) city's demand is, over the episode's ``steps`` (expected rates).

    ``imbalance``: ``sum_i |out_i - in_i| / (2 sum_i out_i)``, the share of requested trips that
    would have to be driven back empty to keep every region's count of vehicles where it started
    (0: every region receives as many trips as it sends; 1: every trip leaves a region that receives
    none).  ``max_revenue_share``: the largest region's expected revenue over the episode over the
    mean region's (close to the episode average of the largest scale-free revenue feature).  A
    policy trained on a city sees only that city's range of both.  Raises :class:`ScenarioError`
    for stacked cities (take one with :func:`city`).
    """
    if np.ndim(scenario.node_mask) != 1:
        raise ScenarioError("demand_profile takes one city, not a stack of them: take one with city(stacked, i)")
    real = np.asarray(scenario.node_mask)
    rate = np.asarray(scenario.demand_rate)[: scenario.steps][:, real][:, :, real].sum(0)
    out, arriving = rate.sum(1), rate.sum(0)
    revenue = np.asarray(scenario.expected_revenue)[: scenario.steps, real].sum(0)
    return {"imbalance": float(np.abs(out - arriving).sum() / max(2 * out.sum(), 1e-30)),
            "max_revenue_share": float(revenue.max() / max(revenue.mean(), 1e-30))}


def _host_fields(s: Scenario) -> dict:
    d = to_numpy(s)
    return dict(
        demand_rate=d["demand_rate"], price=d["price"], trip_time=d["trip_time"],
        rebalancing_time=d["rebalancing_time"], initial_idle=d["initial_idle"],
        cost_per_step=float(d["cost_per_step"]), steps=s.steps, adjacency=d["adjacency"],
        coords=d["coords"], node_mask=d["node_mask"],
    )


def warn_isolated(adjacency: np.ndarray, source: str, where: str, ids: np.ndarray | None = None) -> None:
    """Warn, naming the first, when a region of a city of several has only its self-loop in ``adjacency``
    (N, N): the GCN passes it nothing.  ``ids``: the regions' names (default 0..N-1)."""
    alone = np.flatnonzero((np.asarray(adjacency) > 0).sum(1) <= 1)
    if adjacency.shape[0] > 1 and alone.size:
        name = int(alone[0] if ids is None else ids[alone[0]])
        warnings.warn(f"{source}: region {name} (and {alone.size - 1} more) has no neighbour {where}", stacklevel=3)


def select_regions(scenario: Scenario, regions: Sequence[int], source: str = "selection",
                   knn: int | None = None) -> Scenario:
    """The sub-city on ``regions`` (any subset, in the given order; e.g. the inner 4x4 of 8x8).

    Demand to or from other regions is dropped (as the reference's ``json_regions``).  The GCN
    graph is the induced sub-graph, or with ``knn`` the :func:`knn_adjacency` of the sub-city's
    rebalancing times (for a disjoint selection, whose induced sub-graph has few edges).
    """
    idx = np.asarray(regions, np.int64)
    n = scenario.num_regions
    if idx.ndim != 1 or idx.size == 0:
        raise ScenarioError(f"{source}: regions must be a non-empty 1-D list")
    bad = idx[(idx < 0) | (idx >= n)]
    if bad.size:
        raise ScenarioError(f"{source}: unknown region {int(bad[0])} (the city has regions 0..{n - 1})")
    if np.unique(idx).size != idx.size:
        raise ScenarioError(f"{source}: duplicate region ids in {idx.tolist()}")
    if knn is not None and (isinstance(knn, bool) or not isinstance(knn, int) or knn < 1):
        raise ScenarioError(f"{source}: knn must be an integer >= 1, got {knn!r}")
    f = _host_fields(scenario)
    sub = np.ix_(idx, idx)
    adjacency = f["adjacency"][sub] if knn is None else knn_adjacency(f["rebalancing_time"][sub], knn)
    if knn is None:
        warn_isolated(adjacency, source, "in the induced graph of the selection; add ;knn=K to link each region to "
                                         "its K nearest", idx)
    return make_scenario(
        demand_rate=f["demand_rate"][:, idx][:, :, idx], price=f["price"][:, idx][:, :, idx],
        trip_time=f["trip_time"][:, idx][:, :, idx], rebalancing_time=f["rebalancing_time"][sub],
        initial_idle=f["initial_idle"][idx], cost_per_step=f["cost_per_step"], steps=f["steps"],
        adjacency=adjacency, coords=f["coords"][idx], node_mask=f["node_mask"][idx],
        source=source,
    )


def pad(scenario: Scenario, num_regions: int) -> Scenario:
    """Pad to ``num_regions`` with masked regions: no vehicles, no demand, no graph edges.

    Padded regions are unreachable for rebalancing (a large travel time) so they change nothing.
    """
    n = scenario.num_regions
    if num_regions < n:
        raise ScenarioError(f"cannot pad a {n}-region scenario down to {num_regions} regions")
    if num_regions == n:
        return scenario
    f = _host_fields(scenario)
    k = num_regions - n
    big = int(f["rebalancing_time"].max()) + 1

    def pad_nn(a, value=0):
        widths = [(0, 0)] * (a.ndim - 2) + [(0, k), (0, k)]
        return np.pad(a, widths, constant_values=value)

    reb = pad_nn(f["rebalancing_time"], big)
    reb[np.arange(n, num_regions), np.arange(n, num_regions)] = 0
    return make_scenario(
        demand_rate=pad_nn(f["demand_rate"]), price=pad_nn(f["price"]),
        trip_time=pad_nn(f["trip_time"]), rebalancing_time=reb,
        initial_idle=np.pad(f["initial_idle"], (0, k)), cost_per_step=f["cost_per_step"],
        steps=f["steps"], adjacency=pad_nn(f["adjacency"]),
        coords=np.pad(f["coords"], ((0, k), (0, 0)), constant_values=-1.0),
        node_mask=np.pad(f["node_mask"], (0, k)), source="padding",
    )


def stack(scenarios: Sequence[Scenario]) -> Scenario:
    """Stack scenarios along a new leading axis (vmap over cities); pads to a common N and H."""
    if not scenarios:
        raise ScenarioError("stack needs at least one scenario")
    steps = {s.steps for s in scenarios}
    if len(steps) != 1:
        raise ScenarioError(f"cannot stack scenarios with different episode lengths {sorted(steps)}")
    n = max(s.num_regions for s in scenarios)
    h = max(s.horizon for s in scenarios)
    padded = [_pad_horizon(pad(s, n), h) for s in scenarios]
    # Static sizes must agree for one treedef: take the largest (always safe).
    q = max(s.queue_length for s in padded)
    plan = functools.reduce(PoissonPlan.merge, (s.poisson for s in padded))
    padded = [s.replace(queue_length=q, poisson=plan) for s in padded]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *padded)


def is_stacked(scenario: Scenario) -> bool:
    """Whether ``scenario`` holds several cities along a leading axis (:func:`stack`)."""
    return scenario.initial_idle.ndim == 2


def check_one_city(scenario: Scenario, what: str) -> None:
    """``ValueError`` naming ``what`` (a function that takes one city) when ``scenario`` is stacked."""
    if is_stacked(scenario):
        raise ValueError(f"{what} takes one city; this scenario stacks {scenario.initial_idle.shape[0]}: pick one "
                         "with amodjax.core.scenario.city(scenario, i) (batch_rollout takes them all)")


def city(scenario: Scenario, index) -> Scenario:
    """City ``index`` (an int or a traced int, or an array of them) of a stacked scenario."""
    return jax.tree.map(lambda x: x[index], scenario)


def _pad_horizon(s: Scenario, h: int) -> Scenario:
    """Extend the demand arrays to ``h`` steps with no demand."""
    extra = h - s.horizon
    if extra == 0:
        return s
    f = _host_fields(s)
    for key in ("demand_rate", "price", "trip_time"):
        f[key] = np.pad(f[key], ((0, extra), (0, 0), (0, 0)))
    return make_scenario(**f, source="horizon padding")
