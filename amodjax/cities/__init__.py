"""Cities: the reference JSON format, calibrated presets of real cities, synthetic grid, star and field cities.

``fieldGxG`` (:mod:`amodjax.cities.field`) is one continuous city at granularity ``G``: the same
demand, fleet and geography at every ``G``, for granularity studies.

``NAME[REGIONS]`` is the sub-city of ``NAME`` on some of its regions (service-area and
irregular-geography experiments): ``field8x8[18-21,26-29,34-37,42-45]`` is the inner 4x4 of the
8x8 field city, with the induced sub-graph; ``NAME[REGIONS;knn=K]`` links each region to its
``K`` nearest by travel time instead, and ``NAME[all;knn=K]`` keeps every region.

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
from amodjax.configs import is_seed
from amodjax.core.scenario import Scenario, ScenarioError, select_regions

GRID = re.compile(r"^grid(\d+)x(\d+)$")
STAR = re.compile(r"^star(\d+)$")
FIELD = re.compile(r"^(field|metro)(\d+)x(\d+)$")
METRO_RESIDENTIAL = 0.35  # metroGxG: the field city with its homes near the centre (a dense core)
SUBCITY = re.compile(r"^(?P<base>.+)\[(?P<spec>[^\[\]]*)\]$")
DATA_DIR_ENV = "AMODJAX_DATA_DIR"


def default_data_dir() -> Path:
    """Where presets look for ``scenario_<city>.json``: ``$AMODJAX_DATA_DIR``, else ``./data``."""
    return Path(os.environ.get(DATA_DIR_ENV) or "data")


def available_scenarios() -> list[str]:
    """Scenario names :func:`load_scenario` accepts: the synthetic patterns and the presets (a JSON path works too)."""
    return ["gridNxM", "starN", "fieldGxG", "metroGxG", "NAME[REGIONS;knn=K]", *sorted(PRESETS)]


def base_city(name: str) -> str:
    """The city a sub-city name cuts from: ``"chicago[0-3;knn=2]"`` -> ``"chicago"`` (a name without a selection
    is its own base)."""
    while m := SUBCITY.match(name):
        name = m["base"]
    return name


def parse_subcity(spec: str, name: str) -> tuple[list[int] | None, int | None]:
    """``"18-21,26;knn=3"`` -> ``([18, 19, 20, 21, 26], 3)``; ``None`` for every region / the induced graph."""
    regions, knn, selected = None, None, ""
    for part in (p.strip() for p in spec.split(";")):
        if part.startswith("knn="):
            value = part.removeprefix("knn=")
            if not value.isdigit() or int(value) < 1:
                raise ScenarioError(f"'{name}': knn must be an integer >= 1, got '{value}'")
            if knn is not None:
                raise ScenarioError(f"'{name}': knn given twice; give it once (NAME[REGIONS;knn=K])")
            knn = int(value)
        elif part and selected:
            raise ScenarioError(f"'{name}': two region selections ('{selected}', '{part}'); give one list, "
                                "separated by commas (NAME[0-3,5-8])")
        elif part == "all":
            selected = part
        elif part:
            selected = part
            regions = []
            for item in (i.strip() for i in part.split(",")):
                lo, dash, hi = item.partition("-")
                if not lo.isdigit() or (dash and not hi.isdigit()) or (dash and int(hi) < int(lo)):
                    raise ScenarioError(f"'{name}': '{item}' is not a region id or an increasing range a-b "
                                        "(write NAME[0,3,5-8] or NAME[all;knn=3])")
                regions.extend(range(int(lo), int(hi if dash else lo) + 1))
        else:
            raise ScenarioError(f"'{name}': empty region selection (write NAME[0,3,5-8] or NAME[all;knn=3])")
    return regions, knn


def _synthetic_city(name: str, steps: int | None, beta: float | None, city_seed: int) -> Scenario:
    """The synthetic city ``name`` (``gridNxM``, ``fieldGxG``, ``metroGxG`` or ``starN``)."""
    if m := GRID.match(name):
        overrides = {k: v for k, v in (("steps", steps), ("beta", beta)) if v is not None}
        return grid_city(int(m[1]), int(m[2]), seed=city_seed, **overrides)
    if m := FIELD.match(name):
        if m[2] != m[3]:
            raise ScenarioError(f"a field city is discretised on a square grid ({m[1]}GxG, e.g. {m[1]}8x8)")
        overrides = {k: v for k, v in (("steps", steps), ("beta", beta)) if v is not None}
        if m[1] == "metro":
            overrides["residential"] = METRO_RESIDENTIAL
        return field_city(int(m[2]), seed=city_seed, **overrides)
    m = STAR.match(name)
    overrides = {"steps": steps} if steps is not None else {}
    return star_to_complete(int(m[1]), seed=city_seed, **overrides)


def load_scenario(
    name: str = "grid4x4", *, data_dir: str | Path | None = None, demand_ratio: float | None = None,
    json_hr: int | None = None, json_tstep: int | None = None, beta: float | None = None,
    steps: int | None = None, city_seed: int = 0,
) -> Scenario:
    """The scenario ``name``: ``gridNxM`` / ``starN`` / ``fieldGxG`` / ``metroGxG`` (synthetic), a preset, a
    reference-format JSON path, or a sub-city ``NAME[REGIONS]`` / ``NAME[REGIONS;knn=K]`` of any of them.

    ``None`` knobs keep the city's defaults (a preset's calibrated values); ``data_dir`` (default
    :func:`default_data_dir`) holds the presets' files.  Raises :class:`ScenarioError` naming the
    problem for an unknown or malformed scenario.
    """
    if isinstance(name, os.PathLike):  # a pathlib.Path to a file, as data_dir takes one
        name = os.fspath(name)
    if not isinstance(name, str) or not name.strip():
        raise ScenarioError(f"a scenario is a name or a path to a JSON file, got {name!r}")
    if not is_seed(city_seed):
        raise ScenarioError(f"city_seed must be an integer in [0, 2**63), got {city_seed!r}")
    if (m := SUBCITY.match(name)) and not Path(name).exists():
        regions, knn = parse_subcity(m["spec"], name)
        base = load_scenario(m["base"], data_dir=data_dir, demand_ratio=demand_ratio, json_hr=json_hr,
                             json_tstep=json_tstep, beta=beta, steps=steps, city_seed=city_seed)
        return select_regions(base, range(base.num_regions) if regions is None else regions, name, knn)
    json_knobs = {"demand_ratio": demand_ratio, "json_hr": json_hr, "json_tstep": json_tstep}
    synthetic = GRID.match(name) or STAR.match(name) or FIELD.match(name)
    if synthetic:  # options that have no meaning for a synthetic city are refused, not ignored
        given = [k for k, v in json_knobs.items() if v is not None] + (["beta"] if STAR.match(name) and beta is not None
                                                                        else [])
        if given:
            kind = "grid" if GRID.match(name) else "star" if STAR.match(name) else "field"
            raise ScenarioError(f"{', '.join(given)} (--{given[0].replace('_', '-')}) has no meaning for the synthetic "
                                f"{kind} city '{name}': it applies to JSON cities and presets")
        try:
            return _synthetic_city(name, steps, beta, city_seed)
        except ScenarioError as e:  # the builders' checks (a size of 0, a bad --steps, ...), with the city named
            raise ScenarioError(f"'{name}': {e}") from None
    data_dir = default_data_dir() if data_dir is None else Path(data_dir)
    knobs = dict(demand_ratio=demand_ratio, json_hr=json_hr, json_tstep=json_tstep, beta=beta, steps=steps)
    if name in PRESETS:
        return preset(name, **knobs).load(data_dir)
    path = Path(name)
    if path.suffix == ".json" and not path.is_file():
        raise ScenarioError(f"{path}: file not found")
    if path.is_dir():
        raise ScenarioError(f"{path} is a directory: name a JSON file, a preset or a synthetic city")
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
    raise ScenarioError(f"unknown scenario '{name}': not gridNxM, starN, fieldGxG, metroGxG, a preset "
                        f"({', '.join(sorted(PRESETS))}), an existing JSON file or a sub-city NAME[REGIONS]")
