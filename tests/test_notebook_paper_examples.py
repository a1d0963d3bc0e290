"""`notebooks/paper_examples.ipynb` runs top to bottom at a small size (`FXJAX_QUICK=1`), is
committed without outputs, and its figures and table come out."""

import os
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK = pathlib.Path(__file__).parents[1] / "notebooks" / "paper_examples.ipynb"


def test_notebook_is_committed_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None


@pytest.mark.slow
@pytest.mark.timeout(360)  # a cell's own timeout (300 s) fires first
def test_notebook_runs_at_quick_size(monkeypatch):
    monkeypatch.setenv("FXJAX_QUICK", "1")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(nb, timeout=300, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    client.execute(env={**os.environ, "FXJAX_QUICK": "1"})
    outputs = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs]
    assert not [out for out in outputs if out.output_type == "error"]
    images = [out for out in outputs if "image/png" in out.get("data", {})]
    assert len(images) == 2  # Fig. 2 and Fig. 3
    tables = [out for out in outputs if "text/markdown" in out.get("data", {})]
    assert len(tables) == 1 and "example2" in tables[0]["data"]["text/markdown"]
