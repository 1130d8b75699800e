"""Re-execute notebooks with their default settings and save them with their outputs.

    python notebooks/execute.py [01_quickstart 02_train_a2c_gnn 03_evaluation_sweeps]

Prints each notebook's run time.  (The tests run them in small settings: tests/test_notebooks.py.)
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import nbclient
import nbformat

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ("01_quickstart", "02_train_a2c_gnn", "03_evaluation_sweeps")


def main(names: list[str]) -> None:
    for name in names or DEFAULT:
        path = ROOT / "notebooks" / f"{name}.ipynb"
        nb = nbformat.read(path, as_version=4)
        t0 = time.perf_counter()
        nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                resources={"metadata": {"path": str(ROOT)}}).execute()
        nbformat.write(nb, path)
        print(f"{name}: {time.perf_counter() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
