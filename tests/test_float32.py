"""Every engine works in float32 on a time-varying plant (Example 2), at its dtype-aware
default tolerances (round 1's batched covariance ODE ran at rtol 1e-10 whatever the dtype and
stopped at max_steps in float32)."""

import jax
import jax.numpy as jnp
import numpy as np

import fxjax

EX32 = fxjax.examples.example2(jnp.float32)
EX64 = fxjax.examples.example2(jnp.float64)
TS32 = jnp.linspace(0.0, 100.0, 5, dtype=jnp.float32)


def reference():
    return fxjax.first_excursion(EX64.system, EX64.corridor, 0.0, 100.0,
                                 ts=TS32.astype(jnp.float64), engine="joint", rtol=1e-10,
                                 atol=1e-13).p_hit


def corridor(p):
    return fxjax.Corridor(-p[0], p[0], t_off=jnp.float32(80.0))


def test_joint_and_batched_engines_in_float32_match_float64():
    ref = reference()
    joint = fxjax.first_excursion(EX32.system, EX32.corridor, 0.0, 100.0, ts=TS32)
    batch = fxjax.first_excursion_batch(EX32.system, corridor, jnp.array([[0.5]], jnp.float32),
                                        0.0, 100.0, ts=TS32)
    assert joint.p_hit.dtype == batch.p_hit.dtype == jnp.float32
    # float32 defaults (rtol 1e-5): measured 3e-8 from the float64 reference.
    np.testing.assert_allclose(joint.p_hit, ref, rtol=0, atol=1e-5)
    np.testing.assert_allclose(batch.p_hit[0], ref, rtol=0, atol=1e-5)


def test_monte_carlo_in_float32_agrees_with_the_ode():
    mc = fxjax.monte_carlo(EX32.system, EX32.corridor, 0.0, 100.0, ts=TS32, num_paths=4000,
                           key=jax.random.key(0))
    assert mc.p_hit.dtype == jnp.float32
    # 4 standard errors plus Eq. (1)'s model error on Example 2 (~1e-3, see the README).
    tol = 4 * np.asarray(mc.stderr) + 2e-3
    np.testing.assert_array_less(np.abs(np.asarray(mc.p_hit) - np.asarray(reference())),
                                 tol + 1e-12)
