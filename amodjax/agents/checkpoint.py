"""Checkpoints: a training state plus the configuration it was trained with, written atomically.

A checkpoint is one msgpack file (flax.serialization) holding the state dict of a
:class:`amodjax.agents.a2c.TrainState` (PRNG keys as raw key data) and a JSON string of metadata
(A2C config, environment config, scenario options).  It is written to a temporary file in the
same directory, flushed and fsynced, then moved over the old one with ``os.replace``: a crash
while saving leaves the previous checkpoint intact.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
from flax import serialization

from amodjax.io import atomic_write_bytes

LAST, BEST = "checkpoint_last.msgpack", "checkpoint_best.msgpack"


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def keys_to_data(tree):
    """``tree`` with its PRNG key arrays as their raw key data (what NumPy and msgpack can hold)."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def save(path: Path, train_state, meta: dict) -> None:
    """Write ``train_state`` (a pytree) and ``meta`` (JSON-able) atomically to ``path``."""
    state = serialization.to_state_dict(keys_to_data(train_state))
    blob = serialization.msgpack_serialize({"state": state, "meta": json.dumps(meta)})
    atomic_write_bytes(path, blob)


def load_meta(path: Path) -> dict:
    return _read(path)[1]


def load(path: Path, target) -> tuple[object, dict]:
    """Restore a checkpoint into the structure of ``target`` (a freshly initialised state).

    Raises ``ValueError`` naming the file when its arrays do not fit ``target`` (another network).
    """
    state, meta = _read(path)
    return _restore(path, state, target), meta


def load_params(path: Path, params) -> dict:
    """Only the networks of a checkpoint, restored into the structure of ``params`` (a state's ``params``),
    whatever optimiser its run had (e.g. a decaying learning rate, whose Adam state holds one more counter).

    Raises ``ValueError`` naming the file when its arrays do not fit ``params`` (another network).
    """
    state, _ = _read(path)
    return _restore(path, state.get("params", {}), params)


def _restore(path: Path, state: dict, target):
    """``state`` (a state dict read from ``path``) in the structure of ``target``; ``ValueError`` if it does not fit."""
    try:
        restored = serialization.from_state_dict(keys_to_data(target), state)
        restored = jax.tree.map(lambda t, r: jax.random.wrap_key_data(r) if _is_key(t) else jax.numpy.asarray(r),
                                target, restored)  # PRNG keys back where the target has them
        shapes = [(a.shape, b.shape) for a, b in zip(jax.tree.leaves(keys_to_data(target)),
                                                      jax.tree.leaves(keys_to_data(restored)), strict=True)]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: its parameters do not fit this network ({type(e).__name__}: {e})") from None
    bad = [(a, b) for a, b in shapes if a != b]
    if bad:
        raise ValueError(f"{path}: its parameters do not fit this network (shape {bad[0][1]} where {bad[0][0]} "
                         "is needed)")
    return restored


def seed_runs(path: str | Path) -> list[Path]:
    """The ``seed_<s>/`` runs of a train.py ``--seeds K`` directory, by seed; ``[]`` for anything else
    (a single run, a file, a path that does not exist)."""
    path = Path(path)
    if not path.is_dir() or (path / BEST).exists():
        return []
    runs = [p for p in path.glob("seed_*") if p.is_dir() and p.name.removeprefix("seed_").isdigit()]
    return sorted(runs, key=lambda p: int(p.name.removeprefix("seed_")))


def resolve(path: str | Path, name: str = BEST) -> Path:
    """A checkpoint file: ``path`` itself, or checkpoint ``name`` (default: the best) inside a run directory.

    A directory of several seeds' runs (``seed_<s>/``) is ambiguous: the error lists them.
    """
    path = Path(path)
    if path.is_dir():
        seeds = seed_runs(path)
        if not (path / name).exists() and seeds:
            raise FileNotFoundError(f"{path} holds the runs of several seeds ({', '.join(p.name for p in seeds)}): "
                                    f"pick one, e.g. {seeds[0]}")
        if not (path / name).is_file() and name == BEST and (path / LAST).is_file():
            raise FileNotFoundError(f"no checkpoint at {path / name}: the run stopped before its first validation; "
                                    f"its last policy is {path / LAST} (give that file to use it)")
        path = path / name
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    return path


def _read(path: Path) -> tuple[dict, dict]:
    """(state dict, metadata) of a checkpoint file; ``ValueError`` naming the file if it is not one."""
    with open(path, "rb") as f:
        blob = f.read()
    try:
        raw = serialization.msgpack_restore(blob)
        state, meta = raw["state"], json.loads(raw["meta"])
        if not isinstance(meta, dict):
            raise TypeError("metadata is not a record")
        return state, meta
    except Exception as e:  # truncated, random bytes, another msgpack file: all mean "not a checkpoint"
        raise ValueError(f"{path}: not a readable amodjax checkpoint (truncated or corrupt? "
                         f"{type(e).__name__})") from None
