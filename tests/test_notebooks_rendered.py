"""The site renders `docs/notebooks/*.ipynb`, the executed copies that
`python docs/execute_notebooks.py` writes from the sources in `notebooks/`: one per source,
with the source's code, every code cell run without an error, and a PNG figure from every
cell that shows one. (That the sources still run is `tests/test_notebook_*.py`.)"""

import pathlib

import nbformat
import pytest

ROOT = pathlib.Path(__file__).parents[1]
SOURCES = sorted((ROOT / "notebooks").glob("*.ipynb"))


def _code_cells(path):
    return [c for c in nbformat.read(path, as_version=4).cells if c.cell_type == "code"]


def test_every_notebook_has_a_rendered_copy_and_the_site_renders_it():
    rendered = sorted((ROOT / "docs" / "notebooks").glob("*.ipynb"))
    assert [p.name for p in rendered] == [p.name for p in SOURCES] and SOURCES
    nav = (ROOT / "mkdocs.yml").read_text()
    assert all(f"notebooks/{p.name}" in nav for p in SOURCES)


@pytest.mark.parametrize("source", SOURCES, ids=lambda p: p.stem)
def test_rendered_copy_is_the_executed_source(source):
    rendered = _code_cells(ROOT / "docs" / "notebooks" / source.name)
    assert [c.source for c in rendered] == [c.source for c in _code_cells(source)], (
        "docs/notebooks is stale: run `python docs/execute_notebooks.py` and commit it")
    for cell in rendered:
        assert cell.execution_count is not None, cell.source[:60]
        assert not [o for o in cell.outputs if o.output_type == "error"], cell.source[:60]


@pytest.mark.parametrize("source", SOURCES, ids=lambda p: p.stem)
def test_rendered_copy_shows_every_figure(source):
    cells = _code_cells(ROOT / "docs" / "notebooks" / source.name)
    figure_cells = [c for c in cells if "plt.show()" in c.source]
    assert figure_cells
    for cell in figure_cells:
        images = [o for o in cell.outputs if "image/png" in o.get("data", {})]
        assert images, f"no image/png output from the cell {cell.source[:60]!r}"
