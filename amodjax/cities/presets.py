"""Calibrated parameters of the real cities (numbers only; the data files come from the user).

The values are those of the reference repositories (``shared/data/CITIES.md``: GNN-RL
``main.py`` for NYC 4x4; RL4AMOD ``calibrated_parameters.json`` for the others).  A preset names
the file it expects (``scenario_<city>.json``) inside a user-given data directory.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from amodjax.core.scenario import Scenario, ScenarioError


@dataclass(frozen=True)
class CityPreset:
    """Reference simulator knobs of one city (see ``amodjax.cities.city_json``)."""

    files: tuple[str, ...]  # candidate file names in the data directory, first found wins
    demand_ratio: float
    json_hr: int
    json_tstep: int = 3
    beta: float = 0.5
    steps: int = 20

    def load(self, data_dir: str | Path) -> Scenario:
        from amodjax.cities.city_json import load_city

        data_dir = Path(data_dir)
        for name in self.files:
            if (data_dir / name).is_file():
                return load_city(data_dir / name, self.demand_ratio, self.json_hr,
                                 self.json_tstep, self.beta, self.steps)
        raise ScenarioError(f"none of {list(self.files)} found in data directory {data_dir} (point --data-dir, "
                            "data_dir= in Python, or $AMODJAX_DATA_DIR at the folder holding the city files)")


def _city(name: str, demand_ratio: float, json_hr: int, beta: float) -> CityPreset:
    return CityPreset((f"scenario_{name}.json",), demand_ratio, json_hr, beta=beta)


PRESETS: dict[str, CityPreset] = {
    # The paper's NYC 4x4 (the original file is not public; the stand-in is tried second).
    "nyc4x4": CityPreset(("scenario_nyc4x4.json", "scenario_nyc4x4_reconstructed.json"),
                         demand_ratio=0.5, json_hr=7, json_tstep=3, beta=0.5, steps=60),
    "san_francisco": _city("san_francisco", 2, 19, 0.2),
    "washington_dc": _city("washington_dc", 4.2, 19, 0.5),
    "chicago": _city("chicago", 1.8, 19, 0.5),
    "nyc_man_north": _city("nyc_man_north", 1.8, 19, 0.5),
    "nyc_man_middle": _city("nyc_man_middle", 1.8, 19, 0.5),
    "nyc_man_south": _city("nyc_man_south", 1.8, 19, 0.5),
    "nyc_brooklyn": _city("nyc_brooklyn", 9, 19, 0.5),
    "porto": _city("porto", 4, 8, 0.1),
    "rome": _city("rome", 1.8, 8, 0.1),
    "shenzhen_baoan": _city("shenzhen_baoan", 2.5, 8, 0.5),
    "shenzhen_downtown_west": _city("shenzhen_downtown_west", 2.5, 8, 0.5),
    "shenzhen_downtown_east": _city("shenzhen_downtown_east", 3, 8, 0.5),
    "shenzhen_north": _city("shenzhen_north", 3, 8, 0.5),
}


def preset(name: str, **overrides) -> CityPreset:
    """The preset ``name`` with some knobs replaced (``None`` values are ignored)."""
    if name not in PRESETS:
        raise ScenarioError(f"unknown city preset '{name}' (known: {', '.join(sorted(PRESETS))})")
    return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})
