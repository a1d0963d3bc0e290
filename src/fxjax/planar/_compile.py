"""The XLA options of the planar programs (`fxjax._compile`), for users who jit them."""

from __future__ import annotations

from .._compile import PLANAR_OPTIONS, cpu_compiler_options


def compiler_options() -> dict:
    """XLA compiler options for `jax.jit(..., compiler_options=...)` of a planar program
    (`path_risk_cost` and its gradient): on CPU, the classic fusion emitters at LLVM
    optimisation level 1, which halve the compile time at the same run time; `{}` on other
    backends or where XLA does not accept them; an option that the environment's `XLA_FLAGS`
    sets is left out (the user's choice wins). `optimise_path(s)` use them already."""
    return cpu_compiler_options(PLANAR_OPTIONS)
