"""The field city: one continuous demand field, the same city at every granularity."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from amodjax.cities import load_scenario
from amodjax.cities.field import field_city
from amodjax.core.env import AMoDEnv
from amodjax.core.episode import rollout
from amodjax.core.scenario import ScenarioError
from amodjax.policies import equal_distribution

INNER_4X4_OF_8X8 = [18, 19, 20, 21, 26, 27, 28, 29, 34, 35, 36, 37, 42, 43, 44, 45]


def test_every_granularity_carries_the_same_demand_and_fleet():
    cities = {g: field_city(g, steps=10) for g in (1, 2, 4, 8, 20)}
    totals = {g: np.asarray(c.demand_rate, np.float64).sum((1, 2)) for g, c in cities.items()}
    for g, c in cities.items():
        np.testing.assert_allclose(totals[g], totals[1], rtol=1e-5, err_msg=f"{g}x{g}")
        assert int(np.asarray(c.initial_idle).sum()) == 250 and c.num_regions == g * g


def test_a_coarse_grid_is_the_sum_of_the_finer_grids_blocks():
    coarse, fine = (np.asarray(field_city(g, steps=6).demand_rate, np.float64) for g in (4, 8))
    h = fine.shape[0]
    # fine region (r, c) lies in coarse region (r // 2, c // 2): sum the 2x2 blocks of origins and of destinations
    blocks = fine.reshape(h, 4, 2, 4, 2, 4, 2, 4, 2).sum((2, 4, 6, 8)).reshape(h, 16, 16)
    np.testing.assert_allclose(blocks, coarse, rtol=1e-5, atol=1e-7)


def test_a_field_city_runs_and_keeps_its_vehicles():
    city = load_scenario("field6x6", steps=8, city_seed=3)
    out = jax.jit(lambda k: rollout(AMoDEnv(), equal_distribution, k, city))(jax.random.key(0))
    assert float(np.asarray(out["requests"]).sum()) > 0
    assert np.all(np.asarray(out["fleet"]) == 250)  # every step: idle + in transit


def test_the_metro_city_has_its_demand_and_fleet_in_the_core():
    """metroGxG (the service-area city): homes near the centre put much of the city inside its inner half."""
    inner = np.ix_(INNER_4X4_OF_8X8, INNER_4X4_OF_8X8)
    share = {}
    for name in ("field8x8", "metro8x8"):
        city = load_scenario(name, steps=6)
        rate = np.asarray(city.demand_rate, np.float64).sum(0)
        share[name] = (rate[inner].sum() / rate.sum(), np.asarray(city.initial_idle)[INNER_4X4_OF_8X8].sum() / 250)
    assert share["field8x8"][0] < 0.15 and share["metro8x8"][0] > 0.4  # trips within the core
    assert share["metro8x8"][1] > 0.6 > share["field8x8"][1]  # vehicles starting there
    np.testing.assert_allclose(np.asarray(load_scenario("metro8x8", steps=6).demand_rate).sum(),
                               np.asarray(load_scenario("field8x8", steps=6).demand_rate).sum(), rtol=1e-5)


@pytest.mark.parametrize("name, kw, message", [
    ("field4x6", {}, "square grid"),
    ("metro4x6", {}, "metroGxG"),
    ("field4x4", {"demand_ratio": 2.0}, "no meaning for the synthetic field city"),
])
def test_bad_field_names_and_options_are_refused(name, kw, message):
    with pytest.raises(ScenarioError, match=message):
        load_scenario(name, **kw)
    with pytest.raises(ScenarioError, match="fleet must be >= 1"):
        field_city(4, fleet=0)
    with pytest.raises(ScenarioError, match=r"residential must be in \[0, 0.5\]"):
        field_city(4, residential=0.7)
