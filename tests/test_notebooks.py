"""The notebooks run top to bottom in a fresh kernel (small settings through environment variables)."""

from __future__ import annotations

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
SMALL = {
    "01_quickstart": {"AMODJAX_NB_EPISODES": "20"},
    "02_train_a2c_gnn": {"AMODJAX_NB_EPISODES": "32", "AMODJAX_NB_EVAL_EPISODES": "20"},
    "03_evaluation_sweeps": {"AMODJAX_NB_EPISODES": "8", "AMODJAX_NB_SEEDS": "2", "AMODJAX_NB_TRAIN_EPISODES": "32"},
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SMALL))
def test_notebook_runs(name, monkeypatch):
    for key, value in SMALL[name].items():
        monkeypatch.setenv(key, value)  # the kernel inherits this environment
    nb = nbformat.read(ROOT / "notebooks" / f"{name}.ipynb", as_version=4)
    client = nbclient.NotebookClient(nb, timeout=180, kernel_name="python3",
                                     resources={"metadata": {"path": str(ROOT)}})
    client.execute()  # raises CellExecutionError on the first failing cell
    errors = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs if o.output_type == "error"]
    assert not errors
    images = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs
              if "image/png" in o.get("data", {})]
    assert images, "the notebook draws no pictures"
