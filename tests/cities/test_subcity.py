"""Sub-cities by name, ``NAME[REGIONS]`` / ``NAME[REGIONS;knn=K]``: the service-area and irregular-geography cities."""

from __future__ import annotations

import numpy as np
import pytest

from amodjax.cities import base_city, load_scenario, parse_subcity
from amodjax.core.scenario import ScenarioError, knn_adjacency, to_numpy

INNER = [18, 19, 20, 21, 26, 27, 28, 29, 34, 35, 36, 37, 42, 43, 44, 45]


def test_the_inner_4x4_of_8x8_by_name_is_the_induced_subcity():
    full, inner = to_numpy(load_scenario("field8x8")), to_numpy(load_scenario("field8x8[18-21,26-29,34-37,42-45]"))
    sub = np.ix_(INNER, INNER)
    np.testing.assert_array_equal(inner["demand_rate"], full["demand_rate"][:, INNER][:, :, INNER])
    np.testing.assert_array_equal(inner["initial_idle"], full["initial_idle"][INNER])
    np.testing.assert_array_equal(inner["rebalancing_time"], full["rebalancing_time"][sub])
    # the induced grid graph of the inner block is the 4x4 grid graph
    np.testing.assert_array_equal(inner["adjacency"], to_numpy(load_scenario("grid4x4"))["adjacency"])


def test_knn_links_each_region_to_its_k_nearest_symmetrically():
    t = np.array([[0, 1, 5, 9], [1, 0, 2, 8], [5, 2, 0, 3], [9, 8, 3, 0]])
    a = knn_adjacency(t, 1)  # nearest: 0->1, 1->0, 2->1, 3->2
    expected = np.eye(4) + np.array([[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]])
    np.testing.assert_array_equal(a, expected)
    assert (knn_adjacency(t, 10) == 1).all()  # k >= N - 1: complete graph


def test_a_disjoint_selection_with_knn_has_every_region_connected():
    corners = load_scenario("field8x8[0,7,56,63;knn=1]")
    a = to_numpy(corners)["adjacency"]
    assert a.shape == (4, 4) and (a.sum(1) >= 2).all()  # self-loop plus at least one neighbour
    with pytest.warns(UserWarning, match=r"region 0 \(and 3 more\) has no neighbour .* add ;knn=K"):
        induced = to_numpy(load_scenario("field8x8[0,7,56,63]"))["adjacency"]
    np.testing.assert_array_equal(induced, np.eye(4))  # far apart: no grid edges between them
    complete = to_numpy(load_scenario("field8x8[0,1,2;knn=5]"))["adjacency"]  # k >= N - 1: every pair
    np.testing.assert_array_equal(complete, np.ones((3, 3)))
    whole = load_scenario("grid4x4[all;knn=2]")
    assert whole.num_regions == 16


def test_base_city_strips_the_selection():
    assert base_city("chicago[0-3;knn=2]") == base_city("chicago") == "chicago"
    assert base_city("metro8x8[18-21][0,1]") == "metro8x8"


def test_parse_subcity():
    assert parse_subcity("18-21,26;knn=3", "x") == ([18, 19, 20, 21, 26], 3)
    assert parse_subcity("all", "x") == (None, None)


@pytest.mark.parametrize("name, message", [
    ("field8x8[3-1]", "increasing range"),
    ("field8x8[a]", "not a region id"),
    ("field8x8[]", "empty region selection"),
    ("field8x8[0,1;knn=0]", "knn must be an integer >= 1"),
    ("field8x8[0,64]", "unknown region 64"),
    ("field8x8[2,2]", "duplicate"),
    ("field8x8[0-3;5-8]", r"two region selections \('0-3', '5-8'\)"),
    ("field8x8[all;0,1]", "two region selections"),
    ("field8x8[0-3;knn=2;knn=3]", "knn given twice"),
    ("nowhere[0,1]", "unknown scenario 'nowhere'"),
])
def test_bad_subcity_names_are_refused(name, message):
    with pytest.raises(ScenarioError, match=message):
        load_scenario(name)


def test_a_one_region_subcity_is_a_city_where_every_policy_is_ed():
    # Legal if useless: nothing can be rebalanced, so a random policy earns exactly what ED does, at no cost.
    import amodjax
    env, one = amodjax.make("grid4x4[5]")
    assert one.num_regions == 1
    ed, rand = (amodjax.evaluate(p, env, one, episodes=4, batch=4)["per_episode"] for p in ("ed", "random"))
    np.testing.assert_array_equal(rand["reward"], ed["reward"])
    assert (ed["rebalancing_cost"] == 0).all() and (ed["served_demand"] > 0).any()
