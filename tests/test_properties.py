"""Property-based checks over random stable plants with `C G = 0` and random walls:
`P_hit` non-decreasing for `"rice"` (its hazard is never negative), the start `P_hit(0) =
1 - n(0)` (Eq. 5, here by scipy), finite values and gradients, float32 agreeing with float64.

All examples share one compiled solve (fixed shapes: q = 3, Eq. 11-type walls)."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st

import fxjax

Q = 3
TS = jnp.linspace(0.0, 20.0, 11)


def random_plant(seed):
    """A random stable plant whose noise enters everything but the output (y = x_0)."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(Q, Q))
    shift = np.max(np.linalg.eigvals(M).real) + rng.uniform(0.1, 1.0)
    A = M - shift * np.eye(Q)
    G = rng.normal(size=(Q, 2)) * rng.uniform(0.05, 0.5)
    G[0] = 0.0
    C = np.zeros(Q)
    C[0] = 1.0
    return A, G, C


def corridor(params):
    lo, up, a_lo, a_up, p_lo, p_up = params
    return fxjax.Corridor(fxjax.SinusoidWall(lo, a_lo, p_lo), fxjax.SinusoidWall(up, a_up, p_up))


def solve(A, G, params, cov0, method, dtype):
    system = fxjax.LinearSystem(A.astype(dtype), G.astype(dtype), jnp.eye(Q, dtype=dtype)[0])
    return fxjax.first_excursion(system, corridor(params.astype(dtype)), 0.0, 20.0,
                                 ts=TS.astype(dtype), cov0=cov0.astype(dtype), method=method,
                                 solver=diffrax.Tsit5(), rtol=1e-6, atol=1e-9, max_steps=8192)


@jax.jit
def rice_and_grad(A, G, params, cov0):
    def loss(A, params):
        sol = solve(A, G, params, cov0, "rice", jnp.float64)
        return sol.log_reliability[-1], sol

    (value, sol), grads = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(A, params)
    return sol.p_hit, grads


@jax.jit
def paper32(A, G, params, cov0):
    return solve(A, G, params, cov0, "paper", jnp.float32).p_hit


@jax.jit
def paper64(A, G, params, cov0):
    return solve(A, G, params, cov0, "paper", jnp.float64).p_hit


plants = st.integers(0, 2**31 - 1)
walls = st.tuples(
    st.floats(-2.0, -0.05), st.floats(0.05, 2.0),  # offsets
    st.floats(0.0, 0.04), st.floats(0.0, 0.04),  # amplitudes (walls never cross)
    st.floats(5.0, 50.0), st.floats(5.0, 50.0),  # periods
)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=plants, wall_params=walls, stationary=st.booleans())
def test_random_plants_give_valid_probabilities_and_finite_gradients(seed, wall_params,
                                                                      stationary):
    import scipy.linalg

    A, G, _ = random_plant(seed)
    cov0 = (scipy.linalg.solve_continuous_lyapunov(A, -G @ G.T) if stationary
            else np.zeros((Q, Q)))
    cov0 = 0.5 * (cov0 + cov0.T)
    params = jnp.asarray(wall_params, jnp.float64)
    p_hit, (gA, gp) = rice_and_grad(jnp.asarray(A), jnp.asarray(G), params, jnp.asarray(cov0))
    import scipy.stats

    p = np.asarray(p_hit)
    assert np.all(np.diff(p) >= -1e-12)  # the Rice hazard is never negative
    lo, up = wall_params[0], wall_params[1]  # sinusoids with zero phase: d(0) = offset
    s0 = np.sqrt(cov0[0, 0])
    n0 = (scipy.stats.norm.cdf(up / s0) - scipy.stats.norm.cdf(lo / s0)) if s0 > 0 else 1.0
    np.testing.assert_allclose(p[0], 1.0 - n0, rtol=1e-9, atol=1e-15)
    assert np.all(np.isfinite(np.asarray(gA))) and np.all(np.isfinite(np.asarray(gp)))
    p32 = np.asarray(paper32(jnp.asarray(A), jnp.asarray(G), params, jnp.asarray(cov0)))
    p64 = np.asarray(paper64(jnp.asarray(A), jnp.asarray(G), params, jnp.asarray(cov0)))
    assert p32.dtype == np.float32
    # float32 (rtol 1e-6 solve, eps 1.2e-7, erfc tails) agrees with float64 to 1e-4.
    np.testing.assert_allclose(p32, p64, rtol=0, atol=1e-4)
