"""Loader for the reference scenario JSON schema (gnn-rl-for-amod / graph-meta-rl-for-amod).

Semantics reproduced exactly from the reference ``Scenario(json_file, demand_ratio, json_hr,
json_tstep, tf)`` (see ``shared/data/CITIES.md``):

* JSON minute ``m`` goes to step ``(m - 60 json_hr) // json_tstep``; steps ``0..2T-1`` are kept.
* per (origin, destination, step): rate ``sum(v) * demand_ratio``; price the demand-weighted
  mean; trip time ``max(round(mean_tt / json_tstep), 1)`` steps (round half to even); the sums
  are accumulated in file order with the reference's operation order, so the floats are
  bit-identical.  A cell whose records all have rate 0 carries no demand.
* rebalancing times: the ``rebTime`` records of hour ``json_hr`` only,
  ``max(round(reb_time / json_tstep), 1)`` steps between distinct regions (0 on the
  diagonal), constant over the episode.
* initial fleet: ``totalAcc`` of hour ``json_hr + int(round(json_tstep / 2 * T / 60))``, split
  evenly, ``int(acc / N)`` per region.
* GCN graph: ``topology_graph`` when present (with self-loops), else the 8-neighbour grid.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from amodjax.core.scenario import (
    Scenario,
    ScenarioError,
    check_fits_in_memory,
    edges_adjacency,
    grid_adjacency,
    grid_coords,
    make_scenario,
    warn_isolated,
)

REQUIRED_KEYS = ("nlat", "nlon", "demand", "rebTime", "totalAcc")
DEMAND_FIELDS = ("time_stamp", "origin", "destination", "demand", "travel_time", "price")
REB_FIELDS = ("time_stamp", "origin", "destination", "reb_time")


def _fields(record: Any, fields: tuple[str, ...], where: str) -> list[float]:
    """The named numeric fields of one record, validated (present, numeric, finite)."""
    if not isinstance(record, dict):
        raise ScenarioError(f"{where}: expected an object, got {type(record).__name__}")
    values = []
    for f in fields:
        if f not in record:
            raise ScenarioError(f"{where}: missing field '{f}'")
        v = record[f]
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ScenarioError(f"{where}: field '{f}' must be a number, got {v!r}")
        if not math.isfinite(v):
            raise ScenarioError(f"{where}: field '{f}' is not finite ({v})")
        values.append(v)
    return values


def _region(v: float, n: int, field: str, where: str) -> int:
    if v != int(v) or not 0 <= v < n:
        raise ScenarioError(f"{where}: {field} {v} is not a region id (the city has regions 0..{n - 1})")
    return int(v)


def city_arrays(
    data: dict, demand_ratio: float, json_hr: int, json_tstep: int, beta: float, steps: int,
    source: str = "<json>",
) -> dict[str, np.ndarray]:
    """The reference's static arrays for one JSON document (float64, host).

    Returns a dict with the keys of the golden files: ``poisson_rate``, ``price``,
    ``demand_time_steps`` (H, N, N), ``reb_time_steps`` (N, N), ``acc_init`` (N,),
    ``beta_per_step`` (), ``tf`` (), plus ``adjacency`` and ``coords`` for the GCN and plots.
    """
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: the top level must be a JSON object")
    for key in REQUIRED_KEYS:
        if key not in data:
            raise ScenarioError(f"{source}: missing key '{key}'")
    for name, value in [("demand_ratio", demand_ratio), ("beta", beta)]:
        if not math.isfinite(value) or value < 0:
            raise ScenarioError(f"{source}: {name} must be finite and >= 0, got {value}")
    if json_tstep <= 0:
        raise ScenarioError(f"{source}: json_tstep must be > 0 minutes, got {json_tstep}")
    if steps < 1:
        raise ScenarioError(f"{source}: the episode length T must be >= 1, got {steps}")
    nlat, nlon = data["nlat"], data["nlon"]
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (nlat, nlon)):
        raise ScenarioError(f"{source}: nlat and nlon must be positive integers, got {nlat!r}, {nlon!r}")
    n = nlat * nlon
    horizon = 2 * steps
    check_fits_in_memory(n, horizon, source)
    start = json_hr * 60

    rate = np.zeros((horizon, n, n))
    price_sum = np.zeros((horizon, n, n))
    time_sum = np.zeros((horizon, n, n))
    if not isinstance(data["demand"], list):
        raise ScenarioError(f"{source}: 'demand' must be a list of records")
    for k, rec in enumerate(data["demand"]):
        where = f"{source}: demand[{k}]"
        t, o, d, v, tt, p = _fields(rec, DEMAND_FIELDS, where)
        o, d = _region(o, n, "origin", where), _region(d, n, "destination", where)
        if v < 0:
            raise ScenarioError(f"{where}: negative demand rate {v}")
        if p < 0:
            raise ScenarioError(f"{where}: negative price {p}")
        if tt < 0:
            raise ScenarioError(f"{where}: negative travel_time {tt}")
        step = int((t - start) // json_tstep)
        if not 0 <= step < horizon:
            continue
        # Same operation order as the reference, so the sums are bit-identical.
        rate[step, o, d] += v * demand_ratio
        price_sum[step, o, d] += p * v * demand_ratio
        time_sum[step, o, d] += tt * v * demand_ratio / json_tstep
    if rate[:steps].sum() <= 0:
        times = [rec["time_stamp"] for rec in data["demand"] if rec["demand"] > 0]
        span = f"the file's requests span minutes {min(times):g}-{max(times):g}" if times else "the file has none"
        raise ScenarioError(
            f"{source}: no demand between minute {start} and {start + steps * json_tstep} "
            f"(json_hr {json_hr}, json_tstep {json_tstep}, T {steps}, demand_ratio {demand_ratio:g}); {span}"
        )
    last = int(np.nonzero(rate[:steps].sum((1, 2)))[0][-1])
    if last < steps - 1:  # as the reference: past the data, no requests; a longer T only pads the episode
        empty = f"steps {last + 1}..{steps - 1}" if last + 2 < steps else f"step {last + 1}"
        warnings.warn(f"{source}: the demand data ends at minute {start + (last + 1) * json_tstep} (json_hr {json_hr}, "
                      f"json_tstep {json_tstep}): {empty} of every episode of T {steps} steps have no requests",
                      UserWarning, stacklevel=2)
    has = rate > 0
    price = np.where(has, price_sum / np.where(has, rate, 1.0), 0.0)
    mean_time = np.where(has, time_sum / np.where(has, rate, 1.0), 0.0)
    trip_time = np.where(has, np.maximum(np.round(mean_time), 1), 0)  # (float: make_scenario bounds it, then casts)

    reb = np.full((n, n), -1.0)  # (float: make_scenario bounds the times, then casts)
    if not isinstance(data["rebTime"], list):
        raise ScenarioError(f"{source}: 'rebTime' must be a list of records")
    first = {}  # (origin, destination) -> (index, reb_time) of its first record at json_hr
    for k, rec in enumerate(data["rebTime"]):
        where = f"{source}: rebTime[{k}]"
        hr, o, d, rt = _fields(rec, REB_FIELDS, where)
        o, d = _region(o, n, "origin", where), _region(d, n, "destination", where)
        if rt < 0:
            raise ScenarioError(f"{where}: negative reb_time {rt}")
        if hr == json_hr and o != d:
            j, before = first.setdefault((o, d), (k, rt))
            if before != rt:  # which of the two is meant is a guess
                raise ScenarioError(f"{where}: reb_time {rt} for hour {hr}, origin {o}, destination {d}, but "
                                    f"rebTime[{j}] gives {before}")
            reb[o, d] = max(round(rt / json_tstep), 1)
    np.fill_diagonal(reb, 0)  # staying put is free (the reference graph has no self-loops)
    missing = np.argwhere(reb < 0)
    if missing.size:
        i, j = missing[0]
        raise ScenarioError(f"{source}: no rebTime record for hour {json_hr}, origin {i}, destination {j}")

    fleet_hour = json_hr + int(round(json_tstep / 2 * steps / 60))
    acc = None
    if not isinstance(data["totalAcc"], list):
        raise ScenarioError(f"{source}: 'totalAcc' must be a list of records")
    for k, rec in enumerate(data["totalAcc"]):
        hr, a = _fields(rec, ("hour", "acc"), f"{source}: totalAcc[{k}]")
        if a < 0:
            raise ScenarioError(f"{source}: totalAcc[{k}]: negative fleet {a}")
        if a != int(a):  # a count of vehicles; int(acc / N) would floor a fraction away unsaid
            raise ScenarioError(f"{source}: totalAcc[{k}]: a fleet is a whole number of vehicles, got {a}")
        if hr == fleet_hour:
            acc = a
    if acc is None:
        raise ScenarioError(f"{source}: no totalAcc record for hour {fleet_hour}, the initial-fleet hour: json_hr "
                            f"{json_hr} + round(json_tstep / 2 * T / 60) with json_tstep {json_tstep}, T {steps}")
    per_region = int(acc / n)
    if per_region < 1:
        raise ScenarioError(f"{source}: fleet of {acc} vehicles gives 0 per region for {n} regions")

    if "topology_graph" in data:
        if not isinstance(data["topology_graph"], list):
            raise ScenarioError(f"{source}: 'topology_graph' must be a list of {{\"i\": .., \"j\": ..}} edge records, "
                                f"got {json.dumps(data['topology_graph'])} (leave the key out for the grid graph)")
        edges = []
        for k, rec in enumerate(data["topology_graph"]):
            where = f"{source}: topology_graph[{k}]"
            i, j = _fields(rec, ("i", "j"), where)
            edges.append((_region(i, n, "i", where), _region(j, n, "j", where)))
        adjacency = edges_adjacency(n, edges)
        warn_isolated(adjacency, source, "in 'topology_graph'; add its edges, or leave the key out for the grid graph")
        angle = 2 * np.pi * np.arange(n) / n
        coords = np.stack([np.sin(angle), np.cos(angle)], -1)  # no geometry in the files
    else:
        adjacency = grid_adjacency(nlat, nlon)
        coords = grid_coords(nlat, nlon)
    return {
        "poisson_rate": rate,
        "price": price,
        "demand_time_steps": trip_time,
        "reb_time_steps": reb,
        "acc_init": np.full(n, per_region, np.int64),
        "beta_per_step": np.float64(beta * json_tstep),
        "tf": np.int64(steps),
        "adjacency": adjacency,
        "coords": coords,
    }


def read_json(path: str | Path) -> dict:
    path = Path(path)
    try:
        with path.open() as f:
            return json.load(f)
    except FileNotFoundError:
        raise ScenarioError(f"{path}: no such scenario file") from None
    except json.JSONDecodeError as e:
        raise ScenarioError(f"{path}: not valid JSON ({e})") from None


def load_city(
    path: str | Path, demand_ratio: float, json_hr: int, json_tstep: int = 3, beta: float = 0.5,
    steps: int = 20,
) -> Scenario:
    """A :class:`Scenario` from a reference JSON file with the reference's semantics."""
    a = city_arrays(read_json(path), demand_ratio, json_hr, json_tstep, beta, steps, source=str(path))
    return make_scenario(
        demand_rate=a["poisson_rate"], price=a["price"], trip_time=a["demand_time_steps"],
        rebalancing_time=a["reb_time_steps"], initial_idle=a["acc_init"],
        cost_per_step=float(a["beta_per_step"]), steps=steps, adjacency=a["adjacency"],
        coords=a["coords"], source=str(path),
    )
