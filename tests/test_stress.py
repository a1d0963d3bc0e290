"""The full-size planar batch that deadlocked round 1 (see `tests/test_no_lapack.py`), run as a
user would, in fresh processes, several times, each under a timeout."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parent / "scripts" / "planar_batch_scene.py"
RUNS = 3
TIMEOUT_S = 240  # ~20 s alone on a 2-core CPU; a hang used to last for ever


@pytest.mark.slow
@pytest.mark.timeout(TIMEOUT_S + 60)
@pytest.mark.parametrize("seed", range(RUNS))
def test_full_size_planar_batch_completes(seed):
    env = dict(os.environ, PYTHONFAULTHANDLER="1")
    try:
        out = subprocess.run([sys.executable, str(SCRIPT), "400", "192", "512", str(seed)],
                             capture_output=True, text=True, timeout=TIMEOUT_S, env=env)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"the full-size batched solve did not finish in {TIMEOUT_S} s "
                    f"(a hang?):\n{e.stdout}\n{e.stderr}")
    assert out.returncode == 0, out.stderr[-4000:]
    words = out.stdout.split()
    assert words[0] == "ok", out.stdout
    num, j_min = int(words[1]), float(words[3])
    assert num > 50 and j_min > 40.0  # J = T / P_a ≥ T ≥ 40 for a 40 m channel at U = 1
