"""One continuous city at any granularity: a demand field discretised on a ``g x g`` grid of regions.

The city is a square of ``size_km`` with a fixed continuous description: where trips start and
end over time, a fleet, a speed and a fare.  Demand is a sum of two components, each a
distribution of (origin, destination) points in the square represented by a fixed cloud of
samples (drawn once from ``seed``, the same for every granularity):

* a base flow of ``base_rate`` requests per step: origins from all hotspots and a uniform
  background, destinations a random displacement of mean ``trip_km`` from the origin;
* a morning commute of up to ``peak_rate`` requests per step (a Gaussian peak in time at
  ``0.4 T``, width ``0.15 T``): origins in the four residential hotspots (``residential`` from
  the edges: near the corners by default), destinations in the business hotspot at the centre.

``metroGxG`` is the same city with the homes at 0.35 from the edges: a dense core whose inner
half (the inner 4x4 of 8x8) holds ~44% of the trips and ~67% of the fleet, and a sparse outer
ring: the service-area expansion city (``experiments/service_area.py``).

:func:`field_city` bins the samples on a ``g x g`` grid: the rate between regions ``i`` and
``j`` is each component's rate times the share of its samples that start in ``i`` and end in
``j``.  So every granularity carries exactly the same total demand per step, and a coarse grid's
rates are the sums of the finer grid's blocks (``g`` a multiple of the coarse one; tested).  The
fleet (``fleet`` vehicles, the same total at every ``g``) starts where the base flow starts
(largest-remainder rounding).  Travel times are the Euclidean distance between region centres
(the mean distance within a cell for intra-region trips) times ``detour`` over ``speed_kmh``, in
steps (at least one); prices ``base_fare + fare_per_km * distance``; cost per vehicle-step
``beta * minutes_per_step``.

Shapes: ``N = g * g`` regions (region ``r = row * g + col``), ``H = 2 T`` demand steps.
"""

from __future__ import annotations

import numpy as np

from amodjax.cities.synthetic import _require_float, _require_int, gaussian_peak
from amodjax.core.scenario import (
    Scenario,
    ScenarioError,
    check_fits_in_memory,
    grid_adjacency,
    grid_coords,
    make_scenario,
)

SAMPLES = 200_000  # (origin, destination) samples per demand component
RESIDENTIAL = 0.2  # the residential hotspots' distance from the square's edges (unit square)
BUSINESS = np.array([[0.5, 0.5]])
MEAN_INTRA_CELL = 0.5214  # mean distance between two uniform points of a unit square


def _reflect(x: np.ndarray) -> np.ndarray:
    """Points folded back into the unit square (a displacement past an edge comes back in)."""
    x = np.abs(x) % 2.0
    return np.where(x > 1.0, 2.0 - x, x)


def _hotspot_points(rng: np.random.Generator, centres: np.ndarray, spread: float, n: int) -> np.ndarray:
    """(n, 2) points around ``centres`` (K, 2), each a Gaussian of std ``spread`` (unit square)."""
    which = rng.integers(len(centres), size=n)
    return _reflect(centres[which] + rng.normal(0.0, spread, size=(n, 2)))


def residential_centres(inset: float) -> np.ndarray:
    """(4, 2) hotspot centres at ``inset`` from the edges of the unit square, one near each corner."""
    lo, hi = inset, 1.0 - inset
    return np.array([[lo, lo], [lo, hi], [hi, lo], [hi, hi]])


def demand_samples(seed: int, trip_km: float, size_km: float, spread: float = 0.08, background: float = 0.3,
                   residential: float = RESIDENTIAL):
    """The field's samples: ``{"base": (origins, destinations), "commute": (...)}``, each (SAMPLES, 2) in [0, 1]^2."""
    rng = np.random.default_rng(seed)
    homes = residential_centres(residential)
    hot = _hotspot_points(rng, np.concatenate([homes, BUSINESS]), spread, SAMPLES)
    uniform = rng.uniform(size=(SAMPLES, 2))
    base_o = np.where(rng.uniform(size=(SAMPLES, 1)) < background, uniform, hot)
    angle = rng.uniform(0, 2 * np.pi, SAMPLES)
    length = rng.exponential(trip_km / size_km, SAMPLES)
    base_d = _reflect(base_o + length[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1))
    commute_o = _hotspot_points(rng, homes, spread, SAMPLES)
    commute_d = _hotspot_points(rng, BUSINESS, 1.5 * spread, SAMPLES)
    return {"base": (base_o, base_d), "commute": (commute_o, commute_d)}


def _cell(points: np.ndarray, g: int) -> np.ndarray:
    """(n,) region index ``row * g + col`` of points (n, 2) in the unit square."""
    rc = np.minimum((points * g).astype(np.int64), g - 1)
    return rc[:, 0] * g + rc[:, 1]


def od_shares(origins: np.ndarray, destinations: np.ndarray, g: int) -> np.ndarray:
    """(g*g, g*g) share of the samples going from each region to each region (sums to 1)."""
    n = g * g
    counts = np.bincount(_cell(origins, g) * n + _cell(destinations, g), minlength=n * n)
    return counts.reshape(n, n) / len(origins)


def split_fleet(fleet: int, weights: np.ndarray) -> np.ndarray:
    """(N,) int32 vehicles proportional to ``weights`` summing to exactly ``fleet`` (largest remainder)."""
    exact = fleet * weights / weights.sum()
    idle = np.floor(exact).astype(np.int64)
    order = np.argsort(-(exact - idle), kind="stable")
    idle[order[: fleet - idle.sum()]] += 1
    return idle.astype(np.int32)


def field_city(
    g: int = 4,
    steps: int = 20,
    *,
    size_km: float = 8.0,
    fleet: int = 250,
    base_rate: float = 24.0,
    peak_rate: float = 40.0,
    trip_km: float = 2.5,
    speed_kmh: float = 20.0,
    detour: float = 1.3,
    minutes_per_step: float = 3.0,
    base_fare: float = 5.0,
    fare_per_km: float = 4.0,
    beta: float = 0.3,
    residential: float = RESIDENTIAL,
    seed: int = 0,
) -> Scenario:
    """The field city discretised on a ``g x g`` grid (see the module docstring).

    The defaults (T = 20: ~790 requests an episode, 250 vehicles) make vehicles scarce and the
    commute imbalanced: measured on 16 episodes, a fleet left alone serves 66% (4x4) and 56%
    (8x8) of the requests, equal distribution 74% and 65%, with a slightly higher reward
    (8,743 vs 8,625 on 4x4; 7,181 vs 6,770 on 8x8), leaving room for a policy that rebalances
    where demand will be.
    """
    g = _require_int("g", g, 1)
    steps = _require_int("steps", steps, 1)
    check_fits_in_memory(g * g, 2 * steps, f"field_city({g}x{g}, T={steps})")
    fleet = _require_int("fleet", fleet, 1)
    for name, value in (("size_km", size_km), ("trip_km", trip_km), ("speed_kmh", speed_kmh),
                        ("minutes_per_step", minutes_per_step)):
        if _require_float(name, value) <= 0:
            raise ScenarioError(f"{name} must be > 0, got {value!r}")
    if not 0 <= _require_float("residential", residential) <= 0.5:
        raise ScenarioError(f"residential must be in [0, 0.5] (an inset from the edges), got {residential!r}")
    if _require_float("detour", detour) < 1:
        raise ScenarioError(f"detour must be >= 1, got {detour!r}")
    base_rate, peak_rate = _require_float("base_rate", base_rate), _require_float("peak_rate", peak_rate)
    if base_rate + peak_rate <= 0:
        raise ScenarioError("base_rate and peak_rate are both 0: the city has no demand")
    base_fare, fare_per_km = _require_float("base_fare", base_fare), _require_float("fare_per_km", fare_per_km)
    beta = _require_float("beta", beta)

    samples = demand_samples(seed, trip_km, size_km, residential=residential)
    base, commute = (od_shares(*samples[k], g) for k in ("base", "commute"))
    horizon = 2 * steps
    peak = gaussian_peak(horizon, 0.4 * steps, 0.15 * steps)
    rate = base_rate * base[None] + peak_rate * peak[:, None, None] * commute[None]

    coords = grid_coords(g, g)
    cell_km = size_km / g
    km = np.sqrt(((coords[:, None] - coords[None]) ** 2).sum(-1)) * cell_km
    km[np.diag_indices(g * g)] = MEAN_INTRA_CELL * cell_km
    minutes = km * detour / speed_kmh * 60.0
    travel = np.maximum(np.round(minutes / minutes_per_step), 1).astype(np.int32)
    price = base_fare + fare_per_km * km * detour
    return make_scenario(
        demand_rate=rate,
        price=np.broadcast_to(price, (horizon, g * g, g * g)).copy(),
        trip_time=np.broadcast_to(travel, (horizon, g * g, g * g)).copy(),
        rebalancing_time=travel,
        initial_idle=split_fleet(fleet, base.sum(1)),
        cost_per_step=beta * minutes_per_step,
        steps=steps,
        adjacency=grid_adjacency(g, g),
        coords=coords,
        source=f"field_city({g}x{g}, T={steps})",
    )
