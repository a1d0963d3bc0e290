"""The benchmark suite runs end to end at tiny sizes (so it cannot rot); no timings are
asserted."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


# The subprocess's own timeout fires first, with its message, inside the test's.
@pytest.mark.timeout(360)
def test_benchmark_suite_runs_and_writes_reports(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run.py"), "--quick",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads((tmp_path / "latest.json").read_text())
    for section in ("single", "batch", "gradient", "monte_carlo", "scipy", "float32", "memory"):
        assert section in res
    assert res["single"]["error"] < 1e-6 and res["batch"][0]["batch_error"] < 1e-6
    md = (tmp_path / "latest.md").read_text()
    assert md.startswith("# fxjax benchmarks") and "Machine:" in md
