"""`notebooks/path_optimisation.ipynb` runs end to end at a small size (`FXJAX_QUICK=1`), lowers
the cost, and the optimum it reports is the cost of its path: recomputed by the adaptive joint
engine, independently of the batched engine the optimiser descends with."""

import os
import pathlib

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

NOTEBOOK = pathlib.Path(__file__).parent.parent / "notebooks" / "path_optimisation.ipynb"

# Appended to the notebook in memory, after its last cell: `J` of the optimiser's best path
# (`optimise_path` from the straight route) by the joint engine. The corridor and the 101
# report times are those of the notebook's `P_hit(t)` plot, so the programs are compiled
# already and the check costs a run, not a compilation.
REFERENCE_CELL = """\
corridor = planar.corridor_from_path(result.path, obstacles, num_samples=NUM_SAMPLES)
T_opt = float(result.path.duration(NUM_SAMPLES))
joint = fxjax.first_excursion(system, corridor, 0.0, T_opt, ts=jnp.linspace(0.0, T_opt, 101),
                              engine="joint")
print(f"reference: {float(result.cost[result.best_step])!r} {float(fxjax.risk_cost(joint))!r}")
print("costs:", np.asarray(result.cost).tolist())
"""


@pytest.mark.slow
@pytest.mark.timeout(1200)  # eight compiled programs (batch, optimisers, speed, current)
def test_path_optimisation_notebook_reports_the_joint_engines_cost_of_its_optimum(tmp_path):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), (
        "commit the notebook without outputs")
    nb.cells.append(nbformat.v4.new_code_cell(REFERENCE_CELL))
    os.environ["FXJAX_QUICK"] = "1"
    os.environ["MPLBACKEND"] = "Agg"
    try:
        NotebookClient(nb, timeout=600, kernel_name="python3",
                       resources={"metadata": {"path": str(tmp_path)}}).execute()
    finally:
        os.environ.pop("FXJAX_QUICK", None)
    lines = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                    for o in c.get("outputs", [])).splitlines()
    line = next(s for s in lines if s.startswith("J: "))
    before, after = (float(x) for x in line.split(";")[0][3:].split("->"))
    assert after < before  # Adam lowers J from the straight route
    reported, joint = (float(x) for x in
                       next(s for s in lines if s.startswith("reference: ")).split()[1:])
    # The optimiser's J (batched engine, fixed panels) against the joint solve at its default
    # tolerances, `atol + rtol P_hit` = 1e-10 + 1e-7 P_hit on P_hit: about 1.5e-10 at the
    # optimum's P_hit ~ 5e-4, and `|ΔJ| / J = |ΔP_hit| / (1 - P_hit)`. The batched engine's
    # error on this channel is below 1e-9 (`path_risk_cost`). 1e-8 allows for both (measured:
    # 4e-13); the nearest other iterate's J differs by 1.8e-6, so a cost reported for another
    # path than `result.path` fails.
    costs = next(s for s in lines if s.startswith("costs: "))
    np.testing.assert_allclose(reported, joint, rtol=1e-8, err_msg=costs)
    # The printed optimum is that value to its three decimals.
    assert abs(after - joint) <= 5e-4 + 1e-6 * joint
