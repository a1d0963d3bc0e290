"""XLA options that shorten the compile time of fxjax's loop-heavy programs on CPU.

A diffrax solve (the joint engine) and a planar value and gradient are programs of many small
scalar kernels. On CPU, XLA's compile time for them goes mostly to generating code kernel by
kernel with its MLIR fusion emitters; its classic emitters compile the joint solve of Example 1
in 2.0 s instead of 5.1 s, and run it faster (7.2 ms instead of 12.7 ms; 2-core AMD EPYC,
float64). Vectorised programs (the quadrature engine, the batch, Monte Carlo) run up to 3.5×
slower with them, so they keep XLA's defaults. These are documented XLA debug options
(`xla_cpu_use_fusion_emitters`, `xla_backend_optimization_level`); an XLA that does not know
them gets none (probed once), and other backends get none. An option that the environment's
`XLA_FLAGS` sets already is left to it: the user's choice wins.
"""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Callable
from typing import Any, TypeVar

import equinox as eqx
import jax

from ._linalg import is_concrete

_F = TypeVar("_F", bound=Callable[..., Any])

# The joint engines: the classic emitters at XLA's default LLVM optimisation level.
LOOP_OPTIONS = (("xla_cpu_use_fusion_emitters", False),)
# The planar programs: also LLVM optimisation level 1 (half the compile, the same run time).
PLANAR_OPTIONS = LOOP_OPTIONS + (("xla_backend_optimization_level", 1),)


@functools.cache
def _supported(options: tuple) -> bool:
    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(options)).lower(1.0).compile()
    except Exception:  # an XLA (or a JAX) without these options: compile with the defaults
        return False
    return True


def chosen_in_xla_flags() -> frozenset[str]:
    """The XLA options that the environment's `XLA_FLAGS` sets (`--name=value`)."""
    return frozenset(re.findall(r"--(\w+)", os.environ.get("XLA_FLAGS", "")))


def cpu_compiler_options(options: tuple = PLANAR_OPTIONS) -> dict:
    """`dict(options)` where the default backend is CPU and XLA accepts them, less those that
    `XLA_FLAGS` sets (the user's choice wins), else `{}`."""
    if jax.default_backend() != "cpu":
        return {}
    chosen = chosen_in_xla_flags()
    options = tuple((name, value) for name, value in options if name not in chosen)
    if not options or not _supported(options):
        return {}
    return dict(options)


def filter_jit_on_cpu(options: tuple) -> Callable[[_F], _F]:
    """`equinox.filter_jit` that compiles with the XLA `options` on CPU (decided at the first
    call, not at import, so that importing fxjax starts no backend). Under a transformation
    (`jax.jit`, `vmap`, `grad` of the caller) it is a plain `filter_jit`: the caller's program
    and its options apply."""

    def decorator(fun: _F) -> _F:
        compiled: dict[tuple, Callable] = {}

        @functools.wraps(fun)
        def call(*args, **kwargs):
            traced = not is_concrete(*jax.tree.leaves((args, kwargs)))
            key = () if traced else tuple(sorted(cpu_compiler_options(options).items()))
            if key not in compiled:
                compiled[key] = eqx.filter_jit(fun, compiler_options=dict(key))  # pyright: ignore[reportCallIssue]
            if not key:
                return compiled[key](*args, **kwargs)
            try:
                return compiled[key](*args, **kwargs)
            except ValueError as error:  # under a trace that holds none of the arguments
                if "compiler_options" not in str(error):
                    raise
                compiled.setdefault((), eqx.filter_jit(fun))
                return compiled[()](*args, **kwargs)

        def cache_size() -> int:  # compiled programs held, over both variants
            return sum(f._cached._cache_size() for f in compiled.values())  # pyright: ignore[reportAttributeAccessIssue]

        call.cache_size = cache_size  # pyright: ignore[reportAttributeAccessIssue]
        return call  # pyright: ignore[reportReturnType]

    return decorator
