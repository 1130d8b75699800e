"""Helpers shared by the benchmark scripts: where the real city data lives, a markdown table."""

from __future__ import annotations

import os
from pathlib import Path

DATA_DIR = Path(os.environ.get("AMODJAX_DATA_DIR", Path(__file__).resolve().parents[2] / "shared" / "data"))


def markdown_table(header: list[str], rows: list[list[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)
