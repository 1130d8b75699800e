"""Built-in synthetic cities that need no data file (the default city of every command).

* :func:`grid_city` — a grid city of any size with a morning commute peak from the outer
  (residential) regions towards the centre (business), so that demand is imbalanced and a
  fleet left alone piles up in the centre.
* :func:`star_to_complete` — demand that morphs from a star around a hub into uniform demand
  between all pairs over the episode.

Both are deterministic functions of their parameters (``numpy.random.default_rng(seed)``
draws the price and demand jitter) and return :func:`amodjax.core.scenario.make_scenario` results
with demand for ``H = 2 T`` steps, as the reference draws demand for twice the episode.

Shapes: ``N`` regions, ``H = 2 T`` demand steps.
"""

from __future__ import annotations

import numpy as np

from amodjax.core.scenario import (
    Scenario,
    ScenarioError,
    check_fits_in_memory,
    grid_adjacency,
    grid_coords,
    make_scenario,
)

# ---------------------------------------------------------------------------- validation


def _require_int(name: str, value: int, minimum: int) -> int:
    """``value`` as an int >= ``minimum``, else a ScenarioError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer | float | np.floating):
        raise ScenarioError(f"{name} must be an integer, got {value!r}")
    if not np.isfinite(value) or int(value) != value:
        raise ScenarioError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ScenarioError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _require_float(name: str, value: float, minimum: float = 0.0) -> float:
    """``value`` as a finite float >= ``minimum``, else a ScenarioError naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ScenarioError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v) or v < minimum:
        raise ScenarioError(f"{name} must be finite and >= {minimum}, got {value!r}")
    return v


def _require_fraction(name: str, value: float, upper: float = 1.0) -> float:
    """``value`` in ``[0, upper)`` (a jitter amplitude), else a ScenarioError naming ``name``."""
    v = _require_float(name, value)
    if v >= upper:
        raise ScenarioError(f"{name} must be in [0, {upper}), got {value!r}")
    return v


# ------------------------------------------------------------------------ building blocks


def manhattan_blocks(coords: np.ndarray) -> np.ndarray:
    """(N, N) int Manhattan distance in blocks between region centres ``coords`` (N, 2)."""
    return np.abs(coords[:, None, :] - coords[None, :, :]).sum(-1).round().astype(np.int32)


def grid_travel_time(coords: np.ndarray, steps_per_block: int) -> np.ndarray:
    """(N, N) int32 travel time in steps: ``max(manhattan * steps_per_block, 1)``.

    ``coords`` (N, 2) are grid (row, col); intra-region trips take one step.
    """
    return np.maximum(manhattan_blocks(coords) * steps_per_block, 1).astype(np.int32)


def destination_choice(travel_time: np.ndarray, trip_length_preference: float) -> np.ndarray:
    """(N, N) row-stochastic destination weights ``~ exp(-preference * travel_time)``.

    ``travel_time`` (N, N) in steps. As the reference simulator: a positive preference makes
    short trips more likely, a negative one long trips.
    """
    logits = -trip_length_preference * travel_time.astype(np.float64)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    return w / w.sum(-1, keepdims=True)


def centrality(coords: np.ndarray) -> np.ndarray:
    """(N,) in [0, 1]: 1 for the central ring of the grid, 0 for the outermost ring.

    Rings are Chebyshev distances of ``coords`` (N, 2) from the grid centre; a city with a
    single ring (1x1, 2x2) is all centre.
    """
    centre = (coords.max(0) + coords.min(0)) / 2
    ring = np.abs(coords - centre).max(-1)
    span = ring.max() - ring.min()
    if span <= 0:
        return np.ones(len(coords))
    return 1.0 - (ring - ring.min()) / span


def gaussian_peak(horizon: int, peak_step: float, peak_width: float) -> np.ndarray:
    """(H,) ``exp(-(t - peak_step)^2 / (2 peak_width^2))`` for ``t = 0..H-1``."""
    t = np.arange(horizon, dtype=np.float64)
    return np.exp(-0.5 * ((t - peak_step) / peak_width) ** 2)


def directed_flow(
    origin_weight: np.ndarray, destination_weight: np.ndarray, choice: np.ndarray
) -> np.ndarray:
    """(N, N) OD pattern: origin ``i`` sends ``origin_weight[i]`` trips per unit rate.

    ``origin_weight`` (N,), ``destination_weight`` (N,), ``choice`` (N, N) destination
    weights; each origin splits its trips over destinations by ``destination_weight *
    choice``. Origins with no admissible destination send nothing.
    """
    w = choice * destination_weight[None, :]
    total = w.sum(-1, keepdims=True)
    share = np.divide(w, total, out=np.zeros_like(w), where=total > 0)
    return origin_weight[:, None] * share


def jittered_price(
    trip_time: np.ndarray,
    base_fare: float,
    fare_per_step: float,
    jitter: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """(N, N) price ``(base_fare + fare_per_step * trip_time) * U[1 - jitter, 1 + jitter]``.

    ``trip_time`` (N, N) in steps; one multiplicative draw per OD pair.
    """
    noise = rng.uniform(1.0 - jitter, 1.0 + jitter, size=trip_time.shape)
    return (base_fare + fare_per_step * trip_time) * noise


def _over_horizon(matrix: np.ndarray, horizon: int) -> np.ndarray:
    """(H, N, N) copy of a time-invariant (N, N) ``matrix``."""
    return np.broadcast_to(matrix, (horizon, *matrix.shape)).copy()


# -------------------------------------------------------------------------------- cities


def grid_city(
    nlat: int = 4,
    nlon: int = 4,
    steps: int = 20,
    *,
    minutes_per_step: float = 3.0,
    steps_per_block: int = 1,
    vehicles_per_region: int = 10,
    base_rate: float = 0.5,
    peak_rate: float = 2.5,
    counter_flow: float = 0.1,
    peak_step: float | None = None,
    peak_width: float | None = None,
    trip_length_preference: float = 0.25,
    demand_jitter: float = 0.2,
    base_fare: float = 5.0,
    fare_per_step: float = 3.0,
    price_jitter: float = 0.2,
    beta: float = 0.5,
    seed: int = 0,
) -> Scenario:
    """A ``nlat x nlon`` grid city with a morning commute peak (region ``r = row*nlon + col``).

    Travel (trip and rebalancing) times: ``max(manhattan * steps_per_block, 1)`` steps.
    Demand rate ``lambda_ij^t`` (requests per step) for ``t = 0..2T-1``, the sum of

    * a base flow: each origin issues ``base_rate`` requests per step, destinations chosen with
      weights ``exp(-trip_length_preference * travel_time)`` (the reference's choice model);
    * a commute peak ``g(t) = exp(-(t - peak_step)^2 / (2 peak_width^2))`` (defaults: peak at
      ``0.4 T``, width ``0.15 T``): each outer (residential) region issues up to ``peak_rate *
      g(t)`` requests towards the central (business) regions, weighted by how peripheral the
      origin and how central the destination (rings of :func:`centrality`);
    * a counter-flow centre -> outskirts with ``counter_flow`` times the peak's volume.

    Each origin's rate is scaled by a seeded factor in ``[1 - demand_jitter, 1 + demand_jitter]``
    (the reference's ``alpha``). Price: ``(base_fare + fare_per_step * trip_time)`` times a
    seeded per-pair factor in ``[1 - price_jitter, 1 + price_jitter]``, constant in time.
    Every region starts with ``vehicles_per_region`` idle vehicles. Cost per vehicle-step:
    ``beta * minutes_per_step``. GCN graph: the 8-neighbour grid with self-loops.

    The defaults (4x4, T = 20: 160 vehicles, ~20 requests per step on average and ~40 at the
    peak step 8) are calibrated so that a fleet left alone serves about 64-69% of the requests
    (city seeds 0-3) and equal-distribution rebalancing (min-cost-flow LP) about 87-88%, with
    a higher profit too (a NumPy estimate: greedy matching by price, vehicles idle again
    ``tau + 1`` steps after dispatch; ``tests/test_synthetic.py`` keeps a simplified version).
    """
    nlat = _require_int("nlat", nlat, 1)
    nlon = _require_int("nlon", nlon, 1)
    steps = _require_int("steps", steps, 1)
    check_fits_in_memory(nlat * nlon, 2 * steps, f"grid_city({nlat}x{nlon}, T={steps})")
    minutes_per_step = _require_float("minutes_per_step", minutes_per_step)
    if minutes_per_step <= 0:
        raise ScenarioError(f"minutes_per_step must be > 0, got {minutes_per_step!r}")
    steps_per_block = _require_int("steps_per_block", steps_per_block, 1)
    vehicles_per_region = _require_int("vehicles_per_region", vehicles_per_region, 1)
    base_rate = _require_float("base_rate", base_rate)
    peak_rate = _require_float("peak_rate", peak_rate)
    counter_flow = _require_float("counter_flow", counter_flow)
    if base_rate + peak_rate <= 0:
        raise ScenarioError("base_rate and peak_rate are both 0: the city has no demand")
    peak_step = 0.4 * steps if peak_step is None else _require_float("peak_step", peak_step)
    peak_width = 0.15 * steps if peak_width is None else _require_float("peak_width", peak_width)
    if peak_width <= 0:
        raise ScenarioError(f"peak_width must be > 0, got {peak_width!r}")
    trip_length_preference = _require_float(
        "trip_length_preference", trip_length_preference, minimum=-np.inf
    )
    demand_jitter = _require_fraction("demand_jitter", demand_jitter)
    base_fare = _require_float("base_fare", base_fare)
    fare_per_step = _require_float("fare_per_step", fare_per_step)
    price_jitter = _require_fraction("price_jitter", price_jitter)
    beta = _require_float("beta", beta)

    rng = np.random.default_rng(seed)
    horizon = 2 * steps
    n = nlat * nlon
    coords = grid_coords(nlat, nlon)
    travel = grid_travel_time(coords, steps_per_block)
    choice = destination_choice(travel, trip_length_preference)
    business = centrality(coords)
    residential = 1.0 - business
    origin_level = rng.uniform(1.0 - demand_jitter, 1.0 + demand_jitter, size=n)

    base = directed_flow(np.full(n, base_rate), np.ones(n), choice)
    commute = directed_flow(residential, business, choice)
    counter = directed_flow(business, residential, choice)
    if counter.sum() > 0:
        counter *= counter_flow * commute.sum() / counter.sum()
    peak = gaussian_peak(horizon, peak_step, peak_width)
    rate = base[None] + peak_rate * peak[:, None, None] * (commute + counter)[None]
    rate = rate * origin_level[None, :, None]

    price = jittered_price(travel, base_fare, fare_per_step, price_jitter, rng)
    return make_scenario(
        demand_rate=rate,
        price=_over_horizon(price, horizon),
        trip_time=_over_horizon(travel, horizon),
        rebalancing_time=travel,
        initial_idle=np.full(n, vehicles_per_region, np.int32),
        cost_per_step=beta * minutes_per_step,
        steps=steps,
        adjacency=grid_adjacency(nlat, nlon),
        coords=coords,
        source=f"grid_city({nlat}x{nlon}, T={steps})",
    )


def star_to_complete(
    n: int = 16,
    steps: int = 20,
    hub: int = 0,
    *,
    minutes_per_step: float = 3.0,
    steps_per_block: int = 1,
    vehicles_per_region: int = 8,
    rate_per_pair: float = 0.1,
    base_fare: float = 5.0,
    fare_per_step: float = 3.0,
    price_jitter: float = 0.2,
    beta: float = 0.5,
    seed: int = 0,
) -> Scenario:
    """Demand morphing linearly from a star around ``hub`` into a complete graph.

    Our reading of the reference code's "star to complete" pattern: at step 0 requests flow
    only between ``hub`` and every other region (both directions, ``rate_per_pair`` each);
    over the episode the star weight ``s(t) = 1 - t / (T - 1)`` decays linearly and a uniform
    demand ``rate_per_pair`` between all ordered pairs of distinct regions grows as ``1 -
    s(t)``, so step ``T - 1`` (and the look-ahead steps ``T..2T-1``) is the complete graph.
    The star's total volume equals the complete graph's (the star pairs are scaled by
    ``n / 2``), so only the pattern changes, not the amount of demand. (The reference's
    ``Star2Complete`` class instead adds a static star from a set of centre regions on top of
    a weak complete demand, modulated by a time profile; this function follows the name.)

    Regions lie on the first ``n`` cells of a ``ceil(sqrt(n))``-wide square grid; travel
    times, prices, fleet, cost and GCN graph are as in :func:`grid_city`. Prices are zero
    where there is no demand.
    """
    n = _require_int("n", n, 2)
    steps = _require_int("steps", steps, 1)
    check_fits_in_memory(n, 2 * steps, f"star_to_complete(n={n}, T={steps})")
    hub = _require_int("hub", hub, 0)
    if hub >= n:
        raise ScenarioError(f"hub must be a region in 0..{n - 1}, got {hub}")
    minutes_per_step = _require_float("minutes_per_step", minutes_per_step)
    if minutes_per_step <= 0:
        raise ScenarioError(f"minutes_per_step must be > 0, got {minutes_per_step!r}")
    steps_per_block = _require_int("steps_per_block", steps_per_block, 1)
    vehicles_per_region = _require_int("vehicles_per_region", vehicles_per_region, 1)
    rate_per_pair = _require_float("rate_per_pair", rate_per_pair)
    if rate_per_pair <= 0:
        raise ScenarioError(f"rate_per_pair must be > 0, got {rate_per_pair!r}")
    base_fare = _require_float("base_fare", base_fare)
    fare_per_step = _require_float("fare_per_step", fare_per_step)
    price_jitter = _require_fraction("price_jitter", price_jitter)
    beta = _require_float("beta", beta)

    rng = np.random.default_rng(seed)
    horizon = 2 * steps
    side = int(np.ceil(np.sqrt(n)))
    coords = grid_coords(side, side)[:n]
    travel = grid_travel_time(coords, steps_per_block)

    complete = rate_per_pair * (1.0 - np.eye(n))
    star = np.zeros((n, n))
    star[hub, :] = star[:, hub] = rate_per_pair * n / 2
    star[hub, hub] = 0.0
    star_weight = star_weight_profile(horizon, steps)
    rate = star_weight[:, None, None] * star + (1.0 - star_weight)[:, None, None] * complete

    price = jittered_price(travel, base_fare, fare_per_step, price_jitter, rng)
    price = np.where(rate > 0, _over_horizon(price, horizon), 0.0)
    trip_time = np.where(rate > 0, _over_horizon(travel, horizon), 0).astype(np.int32)
    return make_scenario(
        demand_rate=rate,
        price=price,
        trip_time=trip_time,
        rebalancing_time=travel,
        initial_idle=np.full(n, vehicles_per_region, np.int32),
        cost_per_step=beta * minutes_per_step,
        steps=steps,
        adjacency=grid_adjacency(side, side)[:n, :n],
        coords=coords,
        source=f"star_to_complete(n={n}, T={steps}, hub={hub})",
    )


def star_weight_profile(horizon: int, steps: int) -> np.ndarray:
    """(H,) weight of the star: 1 at step 0, linearly down to 0 at step ``T - 1``, then 0."""
    if steps == 1:
        return np.concatenate([[1.0], np.zeros(horizon - 1)])
    t = np.arange(horizon, dtype=np.float64)
    return np.clip(1.0 - t / (steps - 1), 0.0, 1.0)
