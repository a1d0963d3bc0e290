"""The documentation site builds with `mkdocs build --strict`: every page in the nav exists,
every link and anchor resolves, every `::: fxjax.name` API entry and `[name][fxjax.name]`
cross-reference points at a real object, and the notebooks render without being executed.
A warning fails the build (and the test). Skipped where the `docs` extra is not installed; CI
installs it (`.ci/run`)."""

import os
import pathlib
import re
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


def test_readme_is_short_and_its_test_command_is_ci_s():
    """README.md: at most 150 lines; each feature row at most three lines of ~110 characters
    of text (links' targets not counted); every file it links to (pages, figures, notebooks)
    exists; the set-up's test command is the one `.ci/run` runs after installing the same
    extras."""
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 150
    features = readme[readme.index("## Features"):].split("\n## ")[0]
    table = [line for line in features.splitlines() if line.startswith("| ")][1:]
    assert len(table) >= 8
    long = [row[:40] for row in table if len(re.sub(r"\]\([^)]*\)", "]", row)) > 330]
    assert not long, f"feature rows longer than three lines: {long}"
    targets = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", readme)
    missing = [t for t in targets if "://" not in t and not (ROOT / t).exists()]
    assert not missing, f"README links to missing files: {missing}"
    ci = (ROOT / ".ci" / "run").read_text()
    command = "python -m pytest -n 2 -q"
    assert f'pip install -e ".[test,docs]" && {command}\n' in readme
    assert f"\n{command}\n" in ci and 'pip install --quiet -e ".[test,docs]"' in ci


def _build(config, site_dir):
    """`mkdocs build --strict` (not `--quiet`, which in mkdocs 1.6 hides the warnings that
    `--strict` counts and lets the build exit 0). Returns the exit code and the log."""
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict",
         "--config-file", str(config), "--site-dir", str(site_dir)],
        cwd=config.parent, env=env, capture_output=True, text=True, timeout=240,
    )
    return result.returncode, result.stdout + result.stderr


def _warnings(log):
    return [line for line in log.splitlines() if "WARNING" in line or "ERROR" in line]


def test_site_builds_strictly(tmp_path):
    returncode, log = _build(ROOT / "mkdocs.yml", tmp_path / "site")
    assert returncode == 0 and not _warnings(log), "\n".join(_warnings(log)) or log
    site = tmp_path / "site"
    assert (site / "api" / "index.html").exists()
    api = (site / "api" / "index.html").read_text()
    assert 'id="fxjax.first_excursion"' in api and 'id="fxjax.planar.optimise_path"' in api
    for notebook in ("paper_examples", "path_optimisation"):
        assert (site / "notebooks" / notebook / "index.html").exists()


def test_strict_build_fails_on_a_broken_anchor(tmp_path):
    """The check above can fail: a two-page site under mkdocs.yml's own `strict` and
    `validation` settings, one page linking to an anchor the other lacks, does not build."""
    import yaml

    settings = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "index.md").write_text("# Home\n\nSee [there](other.md#no-such-heading).\n")
    (docs / "other.md").write_text("# Other\n\n## A heading\n")
    config = tmp_path / "mkdocs.yml"
    config.write_text(yaml.safe_dump({
        "site_name": "broken", "docs_dir": "docs", "strict": settings["strict"],
        "validation": settings["validation"], "markdown_extensions": ["toc"],
        "nav": ["index.md", "other.md"],
    }))
    returncode, log = _build(config, tmp_path / "site")
    assert returncode != 0
    assert any("no-such-heading" in line for line in _warnings(log)), log
