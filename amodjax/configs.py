"""Configurations: the fields of two nested JSON-like dicts that differ, named for an error message; what an
integer option or a seed may be."""

from __future__ import annotations

import json
import numbers


def is_integer(value) -> bool:
    """An ``int`` or NumPy integer, not a ``bool`` (``True`` would pass as 1)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_seed(value) -> bool:
    """An integer in [0, 2**63): what :func:`amodjax.core.episode.seed_key` and NumPy's seeding take."""
    return is_integer(value) and 0 <= value < 2**63


def flatten(d: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out = {}
    for k, v in d.items():
        out.update(flatten(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def differences(ours: dict, theirs: dict) -> list[str]:
    """``field: ours vs theirs`` for every (flattened) field that differs; tuples and lists compare equal."""
    a, b = flatten(json.loads(json.dumps(ours))), flatten(json.loads(json.dumps(theirs)))
    return [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
