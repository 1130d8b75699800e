"""Scenario loading (reference semantics), validation, presets, sub-graphs, padding."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from amodjax.cities import load_scenario
from amodjax.cities.city_json import city_arrays, load_city, read_json
from amodjax.cities.presets import PRESETS, preset
from amodjax.cities.synthetic import grid_city
from amodjax.core import scenario as scenario_module
from amodjax.core.scenario import (
    ScenarioError,
    demand_profile,
    grid_adjacency,
    make_scenario,
    pad,
    select_regions,
    stack,
    to_numpy,
)

GOLDEN = {
    "nyc4_noreb": ("scenario_nyc4x4_reconstructed.json", (0.5, 7, 3, 0.5, 60)),
    "brooklyn_noreb": ("scenario_nyc_brooklyn.json", (9, 19, 3, 0.5, 20)),
    "sf_noreb": ("scenario_san_francisco.json", (2, 19, 3, 0.2, 20)),
}
STATIC = ("poisson_rate", "price", "demand_time_steps", "reb_time_steps", "acc_init",
          "beta_per_step", "tf")


@pytest.mark.parametrize("golden", sorted(GOLDEN))
def test_loader_reproduces_golden_static_arrays_exactly(data_dir, golden):
    file, args = GOLDEN[golden]
    ref = np.load(data_dir / "golden" / f"{golden}.npz")
    ours = city_arrays(read_json(data_dir / file), *args)
    for key in STATIC:
        assert ours[key].shape == ref[key].shape, key
        np.testing.assert_array_equal(ours[key], ref[key], err_msg=key)


def test_loaded_scenario_has_reference_sizes(data_dir):
    s = load_city(data_dir / "scenario_nyc_brooklyn.json", 9, 19, 3, 0.5, 20)
    assert s.num_regions == 14 and s.horizon == 40 and s.steps == 20
    assert int(s.fleet_size) == 14 * 107
    # topology_graph is the GCN graph: symmetric, with self-loops
    a = np.asarray(s.adjacency)
    assert np.array_equal(a, a.T) and np.all(np.diag(a) == 1) and a.sum() < 14 * 14


def test_grid_adjacency_is_8_neighbour_with_self_loops():
    a = grid_adjacency(4, 4)
    assert a.sum(1)[0] == 4  # corner: itself + 3
    assert a.sum(1)[5] == 9  # interior: itself + 8
    assert np.array_equal(a, a.T)


@pytest.fixture(scope="module")
def brooklyn_json(data_dir):
    return read_json(data_dir / "scenario_nyc_brooklyn.json")


def _broken(doc, mutate):
    doc = copy.deepcopy(doc)
    mutate(doc)
    return doc


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("rebTime"), "missing key 'rebTime'"),
        (lambda d: d["demand"][7].pop("price"), "demand[7]: missing field 'price'"),
        (lambda d: d["demand"][3].update(demand=-1.0), "demand[3]: negative demand rate"),
        (lambda d: d["demand"][5].update(price=-2.0), "demand[5]: negative price"),
        (lambda d: d["demand"][2].update(origin=99), "demand[2]: origin 99 is not a region id"),
        (lambda d: d["demand"][4].update(travel_time=float("nan")), "demand[4]: field 'travel_time' is not finite"),
        (lambda d: d["demand"][1].update(demand="lots"), "demand[1]: field 'demand' must be a number"),
        (lambda d: d["rebTime"][0].update(destination=-1), "rebTime[0]: destination -1 is not a region id"),
        (lambda d: d.update(totalAcc=[{"hour": 19, "acc": 0}]), "0 per region"),
        (lambda d: d.update(totalAcc=[{"hour": 19, "acc": 1600.5}]), "a whole number of vehicles, got 1600.5"),
        (lambda d: d.update(totalAcc=[{"hour": 3, "acc": 100}]),
         "no totalAcc record for hour 19, the initial-fleet hour: json_hr 19 + round(json_tstep / 2 * T / 60) with "
         "json_tstep 3, T 20"),
        (lambda d: d.update(nlat=True), "nlat and nlon must be positive integers, got True"),  # not read as 1
        (lambda d: d["rebTime"].append({**d["rebTime"][1], "reb_time": d["rebTime"][1]["reb_time"] + 60}),
         "for hour 19, origin 0, destination 2, but rebTime[1] gives 6.4465"),  # a conflicting duplicate
        (lambda d: d.update(rebTime=[r for r in d["rebTime"] if not (r["origin"] == 0 and r["destination"] == 1)]),
         "no rebTime record for hour 19, origin 0, destination 1"),
        (lambda d: d.update(topology_graph=None), "'topology_graph' must be a list of"),
        (lambda d: [r.update(demand=1e300) for r in d["demand"]], "is above 1e+05 requests per step"),
        # times in the wrong unit: vehicle queues of billions of steps (killed for memory), or past int32 (a false
        # "shorter than one step")
        (lambda d: [r.update(travel_time=3e5) for r in d["demand"]],
         "trip time of 100,000 steps at (t, i, j) = (0, 1, 6) is longer than 16,384 steps, the most the vehicle"),
        (lambda d: [r.update(travel_time=1e10) for r in d["demand"]], "trip time of 3,333,333,333 steps"),
        (lambda d: [r.update(reb_time=1e12) for r in d["rebTime"]],
         "rebalancing time of 333,333,333,333 steps at (i, j) = (0, 1) is longer than 16,384 steps"),
    ],
)
def test_malformed_file_names_file_record_and_problem(brooklyn_json, tmp_path, mutate, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_broken(brooklyn_json, mutate)))
    with pytest.raises(ScenarioError) as err:
        load_city(path, 9, 19, 3, 0.5, 20)
    assert "bad.json" in str(err.value) and message in str(err.value)


def test_an_episode_longer_than_the_demand_data_is_warned_about(data_dir):
    # Brooklyn's requests span minutes 1140-1319, 60 steps of 3 minutes from json_hr 19
    with pytest.warns(UserWarning, match=r"demand data ends at minute 1320 \(json_hr 19, json_tstep 3\): steps "
                                         r"60\.\.69 of every episode of T 70 steps have no requests"):
        load_city(data_dir / "scenario_nyc_brooklyn.json", 9, 19, 3, 0.5, 70)
    load_city(data_dir / "scenario_nyc_brooklyn.json", 9, 19, 3, 0.5, 60)  # the data's whole window: no warning


def test_a_city_too_big_for_memory_is_refused_before_allocating(monkeypatch):
    monkeypatch.setattr(scenario_module, "available_memory", lambda: 2**30)
    with pytest.raises(ScenarioError, match=r"grid_city\(200x200, T=20\): 40000 regions x 40 demand steps need about "
                                            r"4,768\.4 GiB .* more than the 1\.0 GiB available"):
        load_scenario("grid200x200")
    with pytest.raises(ScenarioError, match=r"3000 regions x 40 demand steps"):
        load_scenario("star3000")
    assert load_scenario("grid8x8").num_regions == 64  # 0.01 GiB: fits


def test_a_fleet_whose_counts_are_not_exact_in_float32_is_refused():
    with pytest.raises(ScenarioError, match=r"a fleet of 268,435,456 vehicles is more than 16,777,216"):
        grid_city(4, 4, vehicles_per_region=2**24)


def test_empty_demand_window_is_an_error(data_dir):
    with pytest.raises(ScenarioError, match=r"no demand between minute 0 and 60 \(json_hr 0, json_tstep 3, T 20, "
                                            r"demand_ratio 9\); the file's requests span minutes 1140-1319"):
        load_city(data_dir / "scenario_nyc_brooklyn.json", 9, 0, 3, 0.5, 20)


def test_unreadable_files_are_errors(tmp_path):
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_city(tmp_path / "missing.json", 1, 0)
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(ScenarioError, match="not valid JSON"):
        load_city(tmp_path / "x.json", 1, 0)


def test_presets_carry_calibrated_numbers(data_dir):
    p = PRESETS["nyc_brooklyn"]
    assert (p.demand_ratio, p.json_hr, p.json_tstep, p.beta, p.steps) == (9, 19, 3, 0.5, 20)
    n4 = PRESETS["nyc4x4"]
    assert (n4.demand_ratio, n4.json_hr, n4.json_tstep, n4.beta, n4.steps) == (0.5, 7, 3, 0.5, 60)
    s = preset("nyc4x4").load(data_dir)  # falls back to the reconstructed stand-in
    assert s.num_regions == 16 and s.steps == 60
    assert preset("nyc_brooklyn", steps=10).steps == 10
    with pytest.raises(ScenarioError, match="unknown city preset 'atlantis'"):
        preset("atlantis")


@pytest.fixture(scope="module")
def nyc4(data_dir):
    return load_city(data_dir / "scenario_nyc4x4_reconstructed.json", 0.5, 7, 3, 0.5, 60)


def test_select_regions_takes_the_induced_subcity(nyc4):
    inner = [5, 6, 9, 10]
    sub = select_regions(nyc4, inner)
    full, part = to_numpy(nyc4), to_numpy(sub)
    np.testing.assert_array_equal(part["demand_rate"], full["demand_rate"][:, inner][:, :, inner])
    np.testing.assert_array_equal(part["rebalancing_time"], full["rebalancing_time"][np.ix_(inner, inner)])
    np.testing.assert_array_equal(part["adjacency"], full["adjacency"][np.ix_(inner, inner)])
    with pytest.raises(ScenarioError, match="unknown region 16"):
        select_regions(nyc4, [0, 16])
    with pytest.raises(ScenarioError, match="duplicate"):
        select_regions(nyc4, [1, 1])


def test_pad_and_stack_masks_extra_regions(nyc4):
    sub = select_regions(nyc4, [0, 1, 2])
    padded = pad(sub, 6)
    p = to_numpy(padded)
    assert p["node_mask"].tolist() == [True] * 3 + [False] * 3
    assert p["demand_rate"][:, 3:].sum() == 0 and p["demand_rate"][:, :, 3:].sum() == 0
    assert p["initial_idle"][3:].sum() == 0 and p["adjacency"][3:].sum() == 0
    both = stack([nyc4, sub])
    assert both.demand_rate.shape == (2, 120, 16, 16)
    assert np.asarray(both.node_mask).sum(1).tolist() == [16, 3]
    with pytest.raises(ScenarioError, match="pad"):
        pad(nyc4, 4)


def _three_regions(rate_ij, steps=2, extra_late=0.0):
    """Three regions; ``rate_ij`` (3, 3) requests per step for ``steps`` steps, then ``extra_late`` 0 -> 1."""
    h = steps + 1
    rate = np.broadcast_to(np.asarray(rate_ij, float), (h, 3, 3)).copy()
    rate[steps:] = 0.0
    rate[steps:, 0, 1] = extra_late  # beyond the episode: must not count
    price = np.where(rate > 0, 10.0, 0.0)
    price[:, 2, :] *= 3  # region 2's trips pay three times as much
    trip = np.where(rate > 0, 1, 0).astype(np.int32)
    return make_scenario(rate, price, trip, np.ones((3, 3), np.int32) - np.eye(3, dtype=np.int32),
                         np.array([5, 5, 5]), 0.5, steps)


def test_demand_profile_measures_imbalance_and_the_revenue_range_over_the_episode():
    balanced = _three_regions([[0, 1, 0], [0, 0, 1], [1, 0, 0]], extra_late=50.0)  # a cycle: in = out
    one_way = _three_regions([[0, 2, 0], [0, 0, 0], [0, 0, 0]])  # every trip 0 -> 1
    half = _three_regions([[0, 2, 0], [1, 0, 0], [0, 0, 0]])  # 3 trips, one not matched by a return
    assert demand_profile(balanced)["imbalance"] == pytest.approx(0.0)
    assert demand_profile(one_way)["imbalance"] == pytest.approx(1.0)
    assert demand_profile(half)["imbalance"] == pytest.approx(1 / 3)
    # revenue per region 10, 10, 30 per step: the largest over the mean is 30 / (50 / 3)
    assert demand_profile(balanced)["max_revenue_share"] == pytest.approx(1.8)
    padded = pad(half, 5)  # padding regions are not regions of the city
    assert demand_profile(padded) == pytest.approx(demand_profile(half))
    with pytest.raises(ScenarioError, match="one city, not a stack"):
        demand_profile(stack([half, one_way]))


def test_prices_equal_in_float32_tie_so_padding_stacking_and_selecting_keep_the_matching_order():
    """Padding, stacking and selecting regions rebuild the rankings from the stored (float32)
    prices: prices that differ only below float32's precision must tie in the first build too
    (as in the matching's objective), or a padded city matches differently from itself.  Chicago
    and NYC Manhattan-north have such prices; here destination 2 is dearer than 1 in float64 only,
    and the tie goes to the shorter trip (the higher profit)."""
    f = scenario_module._host_fields(grid_city(3, 3, steps=4))
    price = f["price"].astype(np.float64)
    price[:, 0, 1], price[:, 0, 2] = 10.0, 10.0 * (1 + 1e-9)
    assert np.float32(price[0, 0, 1]) == np.float32(price[0, 0, 2])
    f["trip_time"] = f["trip_time"].copy()
    f["trip_time"][:, 0, 1], f["trip_time"][:, 0, 2] = 1, 3
    city_ = scenario_module.make_scenario(**{**f, "price": price})
    position = np.asarray(city_.price_position)
    assert (position[:, 0, 1] < position[:, 0, 2]).all()  # a tie in float32: the shorter trip first

    def real_order(s, n=city_.num_regions):  # each real origin's real destinations in matching order
        r = np.asarray(s.price_rank)[:, :n]
        return np.stack([r[t, i][r[t, i] < n] for t in range(r.shape[0]) for i in range(n)])

    bigger = grid_city(4, 4, steps=4)
    for other in (pad(city_, 13), scenario_module.city(stack([city_, bigger]), 0),
                  select_regions(city_, range(city_.num_regions))):
        np.testing.assert_array_equal(real_order(other)[: len(real_order(city_))], real_order(city_))


def test_a_topology_graph_that_leaves_a_region_alone_is_warned_about(brooklyn_json, tmp_path):
    path = tmp_path / "alone.json"
    path.write_text(json.dumps({**brooklyn_json, "topology_graph": []}))
    with pytest.warns(UserWarning, match=r"region 0 \(and 13 more\) has no neighbour in 'topology_graph'"):
        load_city(path, 9, 19, 3, 0.5, 20)
