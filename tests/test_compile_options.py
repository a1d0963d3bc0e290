"""Compiler options change how fast a program compiles, never what it computes.

Two choices of XLA's CPU options meet here: the suite's own (the classic emitters at LLVM
level 1, `tests/conftest.py`) and the one `first_excursion`'s joint engine makes for itself when
called from Python (`fxjax._compile.LOOP_OPTIONS`), which must give way to the caller's
program under `jit`, `vmap` and `grad`."""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fxjax
from conftest import SUITE_XLA_FLAGS
from fxjax import planar
from fxjax._compile import LOOP_OPTIONS, PLANAR_OPTIONS, cpu_compiler_options
from reference import json_from_python

EX1 = fxjax.examples.example1()
TS = EX1.ts(5)

# Example 1 three ways: the default engine, the joint engine, and a batch of two corridors,
# each P_hit at t1; and d P_hit / d(wall offset) of the joint engine.
PROGRAMS = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import fxjax
    ex = fxjax.examples.example1()
    ts = ex.ts(5)
    def joint(a):
        return fxjax.first_excursion(ex.system, fxjax.Corridor(-a, a), ex.t0, ex.t1, ts=ts,
                                     engine="joint").p_hit[-1]
    out = dict(
        default=float(fxjax.first_excursion(ex.system, ex.corridor, ex.t0, ex.t1,
                                            ts=ts).p_hit[-1]),
        joint=float(joint(0.6)),
        batch=[float(p) for p in fxjax.first_excursion_batch(
            ex.system, lambda a: fxjax.Corridor(-a, a), jnp.array([0.5, 0.6]), ex.t0, ex.t1,
            ts=ts).p_hit[:, -1]],
        grad=float(jax.grad(joint)(0.6)))
    print(json.dumps(out))
""")


def _run_programs(xla_flags: str) -> dict:
    return json_from_python(PROGRAMS, dict(XLA_FLAGS=xla_flags), timeout=240)


@pytest.mark.timeout(300)
def test_xla_defaults_and_the_suites_options_agree_to_rounding():
    defaults = _run_programs("")  # XLA's own emitters and level, as a user's process has them
    classic = _run_programs(SUITE_XLA_FLAGS)
    for name in ("default", "joint", "grad"):
        np.testing.assert_allclose(classic[name], defaults[name], rtol=1e-12)
    np.testing.assert_allclose(classic["batch"], defaults["batch"], rtol=1e-12)


def test_options_that_xla_flags_sets_are_left_to_it(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "")
    assert cpu_compiler_options(PLANAR_OPTIONS) == dict(PLANAR_OPTIONS)
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")
    assert planar.compiler_options() == {"xla_cpu_use_fusion_emitters": False}
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true "
                       "--xla_backend_optimization_level=2")
    assert planar.compiler_options() == {}


def test_joint_engine_options_give_way_under_transformations(monkeypatch):
    # On CPU the eager call compiles with the loop options (the suite's XLA_FLAGS, which
    # would take their place, set aside); under the caller's jit, vmap and grad the same
    # solve is part of the caller's program: the same numbers either way.
    monkeypatch.setenv("XLA_FLAGS", "")
    assert cpu_compiler_options(LOOP_OPTIONS) == dict(LOOP_OPTIONS)

    def p_hit(a):
        return fxjax.first_excursion(EX1.system, fxjax.Corridor(-a, a), EX1.t0, EX1.t1,
                                     ts=TS, engine="joint").p_hit[-1]

    eager = jnp.stack([p_hit(0.5), p_hit(0.6)])
    np.testing.assert_allclose(jax.jit(jax.vmap(p_hit))(jnp.array([0.5, 0.6])), eager,
                               rtol=1e-13)
    np.testing.assert_allclose(jax.grad(p_hit)(0.6), jax.jit(jax.grad(p_hit))(0.6),
                               rtol=1e-13)

    def closing_over(a):  # a traced offset that reaches the solve only inside a wall function
        corridor = fxjax.Corridor(lambda t: -a + 0.0 * t, 0.6)
        return fxjax.first_excursion(EX1.system, corridor, EX1.t0, EX1.t1, ts=TS,
                                     engine="joint").p_hit[-1]

    np.testing.assert_allclose(jax.jit(closing_over)(0.6), eager[1], rtol=1e-13)
