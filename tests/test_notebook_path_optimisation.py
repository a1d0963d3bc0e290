"""`notebooks/path_optimisation.ipynb` runs end to end at a small size (`FXJAX_QUICK=1`)."""

import os
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK = pathlib.Path(__file__).parent.parent / "notebooks" / "path_optimisation.ipynb"


@pytest.mark.slow
@pytest.mark.timeout(1200)  # eight compiled programs (batch, optimisers, speed, current)
def test_path_optimisation_notebook_executes_and_lowers_the_cost(tmp_path):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), (
        "commit the notebook without outputs")
    os.environ["FXJAX_QUICK"] = "1"
    os.environ["MPLBACKEND"] = "Agg"
    try:
        NotebookClient(nb, timeout=600, kernel_name="python3",
                       resources={"metadata": {"path": str(tmp_path)}}).execute()
    finally:
        os.environ.pop("FXJAX_QUICK", None)
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []))
    line = next(s for s in text.splitlines() if s.startswith("J: "))
    before, after = (float(x) for x in line.split(";")[0][3:].split("->"))
    assert after < before  # three Adam steps already lower J from the straight route
