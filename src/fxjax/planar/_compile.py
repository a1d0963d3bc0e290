"""XLA options that shorten the compile time of the planar programs on CPU.

A planar value and gradient is a large program of small scalar kernels (the ray evaluations of
the exact walls, their located jumps and their reverse pass). On CPU, XLA's compile time for
it goes mostly to generating code kernel by kernel with its MLIR fusion emitters and LLVM;
the classic emitters at LLVM optimisation level 1 compile it in about half the time with the
same run time (`benchmarks/planning.py` measures both). These are documented XLA debug options
(`xla_cpu_use_fusion_emitters`, `xla_backend_optimization_level`): an XLA that does not know
them gets none (probed once).
"""

from __future__ import annotations

import functools

import jax

_CPU_OPTIONS = (("xla_cpu_use_fusion_emitters", False), ("xla_backend_optimization_level", 1))


@functools.cache
def _supported(options: tuple) -> bool:
    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(options)).lower(1.0).compile()
    except Exception:  # an XLA (or a JAX) without these options: compile with the defaults
        return False
    return True


def compiler_options() -> dict:
    """XLA compiler options for `jax.jit(..., compiler_options=...)` of a planar program
    (`path_risk_cost` and its gradient): on CPU, the classic fusion emitters at LLVM
    optimisation level 1, which halve the compile time at the same run time; `{}` on other
    backends or where XLA does not accept them. `optimise_path(s)` use them already."""
    if jax.default_backend() != "cpu" or not _supported(_CPU_OPTIONS):
        return {}
    return dict(_CPU_OPTIONS)
