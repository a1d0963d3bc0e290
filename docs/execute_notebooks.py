"""Execute the notebooks and write the copies that the documentation site renders.

`notebooks/*.ipynb` are the sources, committed without outputs; this script runs each one top
to bottom at full size with nbclient and writes the executed copy, figures included, to
`docs/notebooks/` (rendered by mkdocs-jupyter with `execute: false`). Run it after changing a
notebook or what it shows, and commit both:

    PYTHONPATH=src python docs/execute_notebooks.py                    # every notebook
    PYTHONPATH=src python docs/execute_notebooks.py paper_examples     # one of them

(`PYTHONPATH=src` is not needed where fxjax is installed.) `--quick` runs at the notebooks'
small size (`FXJAX_QUICK=1`), for a check; `--out DIR` writes elsewhere.
"""

import argparse
import os
import pathlib
import sys
import time

import nbformat
from nbclient import NotebookClient

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCES = ROOT / "notebooks"
RENDERED = ROOT / "docs" / "notebooks"


def execute(source: pathlib.Path, out: pathlib.Path, *, quick: bool = False,
            timeout: int = 1200) -> float:
    """Run `source` in a fresh python3 kernel (working directory `notebooks/`) and write the
    executed notebook to `out`. Returns the wall time in seconds; raises nbclient's
    `CellExecutionError` if a cell fails."""
    nb = nbformat.read(source, as_version=4)
    env = {**os.environ, "MPLBACKEND": "module://matplotlib_inline.backend_inline"}
    env.pop("FXJAX_QUICK", None)
    if quick:
        env["FXJAX_QUICK"] = "1"
    src = str(ROOT / "src")
    if (ROOT / "src" / "fxjax").is_dir() and src not in env.get("PYTHONPATH", "").split(os.pathsep):
        env["PYTHONPATH"] = os.pathsep.join(p for p in (src, env.get("PYTHONPATH")) if p)
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3", record_timing=False,
                            resources={"metadata": {"path": str(source.parent)}})
    start = time.perf_counter()
    client.execute(env=env)
    seconds = time.perf_counter() - start
    out.parent.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, out)
    return seconds


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="notebook names (default: all)")
    parser.add_argument("--quick", action="store_true", help="FXJAX_QUICK=1 (small sizes)")
    parser.add_argument("--out", type=pathlib.Path, default=RENDERED,
                        help="output folder (default: docs/notebooks)")
    args = parser.parse_args(argv)
    names = args.names or sorted(p.stem for p in SOURCES.glob("*.ipynb"))
    for name in names:
        source = SOURCES / f"{name}.ipynb"
        if not source.exists():
            sys.exit(f"no notebook {source}")
        seconds = execute(source, args.out / source.name, quick=args.quick)
        print(f"{source.relative_to(ROOT)} -> {args.out / source.name} ({seconds:.0f} s)")


if __name__ == "__main__":
    main()
