"""Built-in synthetic cities: shapes, determinism, structure and calibration."""

from __future__ import annotations

import numpy as np
import pytest

from amodjax.cities.synthetic import centrality, grid_city, star_to_complete
from amodjax.core.scenario import ScenarioError, grid_adjacency, grid_coords, to_numpy


@pytest.fixture(scope="module")
def city() -> dict[str, np.ndarray]:
    return to_numpy(grid_city())


def test_default_shapes(city):
    s = grid_city()
    assert s.steps == 20 and s.horizon == 40 and s.num_regions == 16
    assert city["demand_rate"].shape == (40, 16, 16)
    assert city["price"].shape == city["trip_time"].shape == (40, 16, 16)
    assert city["rebalancing_time"].shape == (16, 16)
    np.testing.assert_array_equal(city["adjacency"], grid_adjacency(4, 4))
    np.testing.assert_array_equal(city["coords"], grid_coords(4, 4))
    assert float(city["cost_per_step"]) == pytest.approx(0.5 * 3)


def test_deterministic_under_seed():
    a, b, c = (to_numpy(grid_city(seed=k)) for k in (7, 7, 8))
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["price"], c["price"])
    assert not np.array_equal(a["demand_rate"], c["demand_rate"])
    np.testing.assert_array_equal(a["trip_time"], c["trip_time"])


def test_travel_times_are_manhattan(city):
    rc = grid_coords(4, 4)
    manhattan = np.abs(rc[:, None] - rc[None]).sum(-1)
    expected = np.maximum(manhattan, 1)
    np.testing.assert_array_equal(city["rebalancing_time"], expected)
    assert (city["trip_time"] >= 1).all()
    np.testing.assert_array_equal(city["trip_time"][5], expected)
    slow = to_numpy(grid_city(steps_per_block=2))["rebalancing_time"]
    np.testing.assert_array_equal(slow, np.maximum(2 * manhattan, 1))


def test_demand_peaks_in_the_morning(city):
    per_step = city["demand_rate"].sum((1, 2))
    assert per_step.argmax() == 8  # 0.4 T
    assert per_step.max() > 3 * per_step[0]
    assert per_step[:20].std() > 0.2 * per_step[:20].mean()
    early = to_numpy(grid_city(peak_step=3))["demand_rate"].sum((1, 2))
    assert early.argmax() == 3


def test_destinations_prefer_short_trips(city):
    rate, tt = city["demand_rate"][0], city["trip_time"][0]
    corner = rate[0]  # off-peak the base flow dominates
    assert corner[1] > corner[2] > corner[3]  # along the first row: 1, 2, 3 blocks
    assert np.corrcoef(rate[0], tt[0])[0, 1] < 0


def test_prices_grow_with_trip_time(city):
    price, tt = city["price"][0].ravel(), city["trip_time"][0].ravel()
    means = [price[tt == k].mean() for k in range(1, tt.max() + 1)]
    assert np.all(np.diff(means) > 0)
    base = 5.0 + 3.0 * tt
    assert ((price >= 0.8 * base - 1e-4) & (price <= 1.2 * base + 1e-4)).all()
    np.testing.assert_array_equal(city["price"][0], city["price"][-1])


def test_peak_flows_into_the_centre(city):
    business = centrality(grid_coords(4, 4)) > 0.5
    assert business.sum() == 4 and business[[5, 6, 9, 10]].all()
    peak = city["demand_rate"][8]
    inflow = peak[~business][:, business].sum()
    outflow = peak[business][:, ~business].sum()
    assert inflow > 3 * outflow
    off_peak = city["demand_rate"][0]
    net_peak = inflow - outflow
    net_off = off_peak[~business][:, business].sum() - off_peak[business][:, ~business].sum()
    assert net_peak > 5 * abs(net_off)


@pytest.mark.parametrize("nlat, nlon", [(1, 1), (2, 3), (8, 8), (1, 5)])
def test_other_grid_sizes(nlat, nlon):
    s = grid_city(nlat, nlon, steps=6)
    n = nlat * nlon
    d = to_numpy(s)
    assert d["demand_rate"].shape == (12, n, n)
    assert s.fleet_size == 10 * n
    assert (d["demand_rate"] > 0).all() and (d["trip_time"] >= 1).all()
    np.testing.assert_array_equal(d["adjacency"], grid_adjacency(nlat, nlon))


def test_star_to_complete_morphs():
    s = star_to_complete(n=9, steps=10, hub=4)
    d = to_numpy(s)
    rate = d["demand_rate"]
    assert rate.shape == (20, 9, 9)
    star = rate[0] > 0
    expected_star = np.zeros((9, 9), bool)
    expected_star[4, :] = expected_star[:, 4] = True
    expected_star[4, 4] = False
    np.testing.assert_array_equal(star, expected_star)
    complete = ~np.eye(9, dtype=bool)
    for t in (9, 15, 19):  # the last episode step and the look-ahead
        np.testing.assert_array_equal(rate[t] > 0, complete)
        np.testing.assert_allclose(rate[t][complete], 0.1, rtol=1e-6)
    totals = rate.sum((1, 2))
    np.testing.assert_allclose(totals, totals[0], rtol=1e-5)  # only the pattern changes
    hub_share = (rate[:, 4, :].sum(-1) + rate[:, :, 4].sum(-1)) / totals
    assert np.all(np.diff(hub_share[:10]) < 0)
    assert (d["price"][rate == 0] == 0).all() and (d["price"][rate > 0] > 0).all()
    assert (d["trip_time"][rate > 0] >= 1).all()
    assert s.fleet_size == 8 * 9


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(nlat=0), "nlat"),
        (dict(nlon=-2), "nlon"),
        (dict(steps=0), "steps"),
        (dict(vehicles_per_region=0), "vehicles_per_region"),
        (dict(base_rate=-1.0), "base_rate"),
        (dict(peak_rate=float("nan")), "peak_rate"),
        (dict(counter_flow=-0.1), "counter_flow"),
        (dict(base_fare=-1.0), "base_fare"),
        (dict(fare_per_step=-1.0), "fare_per_step"),
        (dict(price_jitter=1.0), "price_jitter"),
        (dict(demand_jitter=-0.5), "demand_jitter"),
        (dict(beta=-0.1), "beta"),
        (dict(minutes_per_step=0), "minutes_per_step"),
        (dict(steps_per_block=0), "steps_per_block"),
        (dict(peak_width=0.0), "peak_width"),
        (dict(nlat=2.5), "nlat"),
        (dict(steps=float("nan")), "steps"),
        (dict(nlon="4"), "nlon"),
        (dict(trip_length_preference=float("inf")), "trip_length_preference"),
    ],
)
def test_grid_city_rejects_bad_parameters(kwargs, name):
    with pytest.raises(ScenarioError, match=name):
        grid_city(**kwargs)


def test_grid_city_without_demand_is_rejected():
    with pytest.raises(ScenarioError, match="no demand"):
        grid_city(base_rate=0.0, peak_rate=0.0)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(n=1), "n"),
        (dict(hub=16), "hub"),
        (dict(hub=-1), "hub"),
        (dict(steps=0), "steps"),
        (dict(rate_per_pair=0.0), "rate_per_pair"),
        (dict(vehicles_per_region=0), "vehicles_per_region"),
    ],
)
def test_star_to_complete_rejects_bad_parameters(kwargs, name):
    with pytest.raises(ScenarioError, match=name):
        star_to_complete(**kwargs)


# ---------------------------------------------------------------- calibration (NumPy sim)


def _served_fraction(d: dict[str, np.ndarray], steps: int, rebalance: bool, seed: int) -> float:
    """Served share of requests: greedy matching by price per origin, vehicles idle again
    ``tau + 1`` steps after dispatch; optional equal-distribution rebalancing moved greedily
    from surplus to the nearest deficit region (a stand-in for the min-cost flow)."""
    rng = np.random.default_rng(seed)
    rate, price, tt, reb = d["demand_rate"], d["price"], d["trip_time"], d["rebalancing_time"]
    n = rate.shape[1]
    idle = d["initial_idle"].astype(np.int64).copy()
    arrivals = np.zeros((steps + 2 * int(max(tt.max(), reb.max())) + 2, n), np.int64)
    served = requested = 0
    for t in range(steps):
        idle += arrivals[t]
        demand = rng.poisson(rate[t])
        requested += demand.sum()
        for i in range(n):
            for j in np.argsort(-price[t, i], kind="stable"):
                x = min(idle[i], demand[i, j])
                idle[i] -= x
                served += x
                arrivals[t + tt[t, i, j] + 1, j] += x
        if rebalance:
            gap = idle - idle.sum() // n  # > 0 surplus, < 0 deficit
            order = np.argsort(reb, axis=None, kind="stable")
            for i, j in zip(*np.unravel_index(order, reb.shape), strict=True):
                if i != j and gap[i] > 0 and gap[j] < 0:
                    y = min(gap[i], -gap[j])
                    gap[i] -= y
                    gap[j] += y
                    idle[i] -= y
                    arrivals[t + reb[i, j] + 1, j] += y
    return served / requested


def test_default_city_calibration(city):
    none = np.mean([_served_fraction(city, 20, False, k) for k in range(4)])
    equal = np.mean([_served_fraction(city, 20, True, k) for k in range(4)])
    assert 0.6 <= none <= 0.85
    assert equal > none + 0.1


@pytest.mark.parametrize("name, option", [("grid3x3", "demand_ratio"), ("grid3x3", "json_hr"),
                                          ("grid3x3", "json_tstep"), ("star5", "beta")])
def test_options_without_meaning_for_a_synthetic_city_are_refused(name, option):
    from amodjax.cities import load_scenario

    with pytest.raises(ScenarioError, match=f"{option} .* has no meaning for the synthetic"):
        load_scenario(name, **{option: 2})


def test_zero_steps_is_refused():
    from amodjax.cities import load_scenario

    with pytest.raises(ScenarioError, match="steps"):
        load_scenario("grid2x2", steps=0)


def test_a_missing_scenario_file_says_so():
    from amodjax.cities import load_scenario

    with pytest.raises(ScenarioError, match="nowhere/scenario_x.json: file not found"):
        load_scenario("nowhere/scenario_x.json")
