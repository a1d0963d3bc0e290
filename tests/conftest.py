"""Tests run in float64 (the library never turns it on itself; tests do, like diffrax's).

Each compiled XLA CPU program holds a few hundred memory mappings (jaxlib 0.10: ~450 for a
`first_excursion`), and Linux's default `vm.max_map_count` (65530) then allows only ~140
live programs per process; past it the compiler segfaults (`mmap` fails inside LLVM). A test
worker compiles many more than that over the suite, so after any test that leaves the process
near the limit, the compilation caches are cleared (`jax.clear_caches()` releases the
mappings; the next use of a shared compiled function recompiles it)."""

import gc
import os

# The suite compiles with XLA's classic CPU emitters at LLVM optimisation level 1, the options
# of `planar.compiler_options()`: the same results to rounding (`tests/test_compile_options.py`
# compares a default process), in less time over a suite that is mostly compilation
# (`tests/test_batch.py` on 2 cores: 130 s at level 2, 116 s at level 1). Not level 0: with
# the classic emitters one planar program computed a cost 0.057 off in `log J`, every time;
# the same program is right at levels 1 and 2 and with XLA's own emitters at level 0
# (`tests/test_planar_jumps.py`'s central differences caught it). fxjax's own options give way to
# `XLA_FLAGS` (`fxjax._compile.cpu_compiler_options`). Set before any backend starts;
# subprocesses (the notebooks, the benchmark smoke test, the stress test) inherit it. An
# XLA_FLAGS that chooses already wins.
SUITE_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=1"
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {SUITE_XLA_FLAGS}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

_MAPS = "/proc/self/maps"


def _map_limit():
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return None


_LIMIT = _map_limit()


def _num_maps():
    with open(_MAPS) as f:
        return sum(1 for _ in f)


@pytest.fixture(autouse=True)
def _release_compiled_programs_near_the_map_limit():
    yield
    if _LIMIT is not None and os.path.exists(_MAPS) and _num_maps() > 0.4 * _LIMIT:
        gc.collect()
        jax.clear_caches()
        gc.collect()
