"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The shared real-data folder beside the repository (or ``$AMODJAX_DATA_DIR``).

    Tests that use it skip with a reason when the folder is absent.
    """
    env = os.environ.get("AMODJAX_DATA_DIR")
    path = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"
    if not path.is_dir():
        pytest.skip(f"real-data folder not found: {path} (set AMODJAX_DATA_DIR)")
    return path
