"""The documentation site builds with `mkdocs build --strict`: every page in the nav exists,
every link and anchor resolves, every `::: fxjax.name` API entry and `[name][fxjax.name]`
cross-reference points at a real object, and the notebooks render without being executed.
Skipped where the `docs` extra is not installed; CI installs it (`.ci/run`)."""

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).parents[1]

for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python",
               "mkdocs_jupyter", "pymdownx"):
    pytest.importorskip(module, reason="the docs extra is not installed")


def _public_names():
    """`fxjax.X`, `fxjax.planar.X` and `fxjax.examples.X` for every public name."""
    import fxjax
    import fxjax.planar

    names = []
    for package in (fxjax, fxjax.planar):
        for name in dir(package):
            obj = getattr(package, name)
            if name.startswith("_") or isinstance(obj, type(sys)):
                continue
            names.append(f"{package.__name__}.{name}")
    names += [f"fxjax.examples.{name}" for name in fxjax.examples.__all__]
    return names


def test_api_reference_lists_every_public_name():
    api = (ROOT / "docs" / "api.md").read_text()
    missing = [name for name in _public_names() if f"::: {name}\n" not in api]
    assert not missing, f"docs/api.md has no `::: name` entry for {missing}"


def test_site_builds_strictly(tmp_path):
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet",
         "--config-file", str(ROOT / "mkdocs.yml"), "--site-dir", str(tmp_path / "site")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    site = tmp_path / "site"
    assert (site / "api" / "index.html").exists()
    api = (site / "api" / "index.html").read_text()
    assert 'id="fxjax.first_excursion"' in api and 'id="fxjax.planar.optimise_path"' in api
    for notebook in ("paper_examples", "path_optimisation"):
        assert (site / "notebooks" / notebook / "index.html").exists()
