"""Comparing configurations: the fields of two nested JSON-like dicts that differ, named for an error message."""

from __future__ import annotations

import json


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
