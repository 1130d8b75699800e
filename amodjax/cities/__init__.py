"""Cities: the reference JSON format, calibrated presets of real cities, synthetic grid, star and field cities.

``fieldGxG`` (:mod:`amodjax.cities.field`) is one continuous city at granularity ``G``: the same
demand, fleet and geography at every ``G``, for granularity studies.

:func:`load_scenario` builds any of them from one name; adding a city is a new entry in
:data:`amodjax.cities.presets.PRESETS` (its parameters; the data file comes from the user) or a
new generator in :mod:`amodjax.cities.synthetic` plus its name pattern here.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from amodjax.cities.field import field_city
from amodjax.cities.presets import PRESETS, preset
from amodjax.cities.synthetic import grid_city, star_to_complete
from amodjax.core.scenario import Scenario, ScenarioError

GRID = re.compile(r"^grid(\d+)x(\d+)$")
STAR = re.compile(r"^star(\d+)$")
FIELD = re.compile(r"^field(\d+)x(\d+)$")
DATA_DIR_ENV = "AMODJAX_DATA_DIR"


def default_data_dir() -> Path:
    """Where presets look for ``scenario_<city>.json``: ``$AMODJAX_DATA_DIR``, else ``./data``."""
    return Path(os.environ.get(DATA_DIR_ENV) or "data")


def available_scenarios() -> list[str]:
    """Scenario names :func:`load_scenario` accepts: the synthetic patterns and the presets (a JSON path works too)."""
    return ["gridNxM", "starN", "fieldGxG", *sorted(PRESETS)]


def load_scenario(
    name: str = "grid4x4", *, data_dir: str | Path | None = None, demand_ratio: float | None = None,
    json_hr: int | None = None, json_tstep: int | None = None, beta: float | None = None,
    steps: int | None = None, city_seed: int = 0,
) -> Scenario:
    """The scenario ``name``: ``gridNxM`` / ``starN`` (synthetic), a preset, or a reference-format JSON path.

    ``None`` knobs keep the city's defaults (a preset's calibrated values); ``data_dir`` (default
    :func:`default_data_dir`) holds the presets' files.  Raises :class:`ScenarioError` naming the
    problem for an unknown or malformed scenario.
    """
    json_knobs = {"demand_ratio": demand_ratio, "json_hr": json_hr, "json_tstep": json_tstep}
    synthetic = GRID.match(name) or STAR.match(name) or FIELD.match(name)
    if synthetic:  # options that have no meaning for a synthetic city are refused, not ignored
        given = [k for k, v in json_knobs.items() if v is not None] + (["beta"] if STAR.match(name) and beta is not None
                                                                        else [])
        if given:
            kind = "grid" if GRID.match(name) else "star" if STAR.match(name) else "field"
            raise ScenarioError(f"{', '.join(given)} (--{given[0].replace('_', '-')}) has no meaning for the synthetic "
                                f"{kind} city '{name}': it applies to JSON cities and presets")
    if m := GRID.match(name):
        overrides = {k: v for k, v in (("steps", steps), ("beta", beta)) if v is not None}
        return grid_city(int(m[1]), int(m[2]), seed=city_seed, **overrides)
    if m := FIELD.match(name):
        if m[1] != m[2]:
            raise ScenarioError(f"'{name}': a field city is discretised on a square grid (fieldGxG, e.g. field8x8)")
        overrides = {k: v for k, v in (("steps", steps), ("beta", beta)) if v is not None}
        return field_city(int(m[1]), seed=city_seed, **overrides)
    if m := STAR.match(name):
        overrides = {"steps": steps} if steps is not None else {}
        return star_to_complete(int(m[1]), seed=city_seed, **overrides)
    data_dir = default_data_dir() if data_dir is None else Path(data_dir)
    knobs = dict(demand_ratio=demand_ratio, json_hr=json_hr, json_tstep=json_tstep, beta=beta, steps=steps)
    if name in PRESETS:
        return preset(name, **knobs).load(data_dir)
    path = Path(name)
    if path.suffix == ".json" and not path.is_file():
        raise ScenarioError(f"{path}: file not found")
    if path.suffix == ".json" or path.exists():
        from amodjax.cities.city_json import load_city

        stem = path.stem.removeprefix("scenario_").removesuffix("_reconstructed")
        if stem in PRESETS:
            p = preset(stem, **knobs)
            return load_city(path, p.demand_ratio, p.json_hr, p.json_tstep, p.beta, p.steps)
        if demand_ratio is None or json_hr is None:
            raise ScenarioError(f"{path}: not a known city, so demand_ratio (--demand-ratio) and json_hr "
                                "(--json-hr) are required")
        return load_city(path, demand_ratio, json_hr, 3 if json_tstep is None else json_tstep,
                         0.5 if beta is None else beta, 20 if steps is None else steps)
    raise ScenarioError(f"unknown scenario '{name}': not gridNxM, starN, fieldGxG, a preset "
                        f"({', '.join(sorted(PRESETS))}) or an existing JSON file")
