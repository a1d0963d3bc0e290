"""A known drift `dx = (A x + b) dt + G dw` and an initial mean `mean0`: the plant's field,
Monte Carlo and importance sampling against closed forms and against each other.

Statistical tolerances: `K = 4.5` standard errors with fixed keys (deterministic tests)."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import fxjax

K = 4.5


def double_integrator(noise=0.0, drift=None):
    """`ÿ = a + noise · w`, state `[y, ẏ]`, drift `b = [0, a]`."""
    A = jnp.array([[0.0, 1.0], [0.0, 0.0]])
    G = jnp.array([[0.0], [noise]])
    return fxjax.LinearSystem(A, G, jnp.array([1.0, 0.0]), drift=drift)


def oscillator(zeta, drift=None):
    """`ẍ + 2ζ ẋ + x = sqrt(4ζ) ξ + f`, `σ∞ = 1`; drift `b = [0, f]`."""
    A = jnp.array([[0.0, 1.0], [-1.0, -2.0 * zeta]])
    G = jnp.array([[0.0], [math.sqrt(4 * zeta)]])
    return fxjax.LinearSystem(A, G, jnp.array([1.0, 0.0]), drift=drift)


class Push(eqx.Module):
    """A drift `b(t) = [0, f (1 - e^{-t})]` with `f` a differentiable leaf."""

    f: jax.Array

    def __call__(self, t):
        return jnp.stack([jnp.zeros_like(t), self.f * (1 - jnp.exp(-t))])


# ---------------------------------------------------------------------------------------
# The plant
# ---------------------------------------------------------------------------------------


def test_drift_is_an_array_or_a_callable_and_is_checked():
    assert not double_integrator().has_drift
    np.testing.assert_array_equal(double_integrator().drift_at(1.0), [0.0, 0.0])
    s = double_integrator(drift=jnp.array([0.0, 2.0]))
    assert s.has_drift and s.time_invariant  # Σ is unchanged: still closed form
    np.testing.assert_array_equal(s.drift_at(3.0), [0.0, 2.0])
    p = double_integrator(drift=Push(jnp.asarray(2.0)))
    np.testing.assert_allclose(p.drift_at(1.0), [0.0, 2.0 * (1 - math.exp(-1))])
    leaves = jax.tree_util.tree_leaves(p)
    assert any(x is p.drift.f for x in leaves)  # a differentiable leaf
    with pytest.raises(ValueError, match="drift"):
        double_integrator(drift=jnp.zeros(3))
    with pytest.raises(ValueError, match="drift"):
        double_integrator(drift=jnp.array([0.0, jnp.nan]))
    with pytest.raises(TypeError, match="drift"):
        double_integrator(drift="wind")


# ---------------------------------------------------------------------------------------
# Monte Carlo and importance sampling
# ---------------------------------------------------------------------------------------


def test_zero_noise_mean_crossing_the_wall_makes_p_hit_jump_to_one():
    # ÿ = 2 from rest: y = t², which reaches the upper wall 0.9 at t = 0.9487 (the lower
    # one at -1 never). P_hit = 0 before and 1 after, in both simulators (report times
    # are grid points; the Hermite cubic of a quadratic is exact).
    system = double_integrator(drift=jnp.array([0.0, 2.0]))
    corridor = fxjax.Corridor(-1.0, 0.9)
    ts = jnp.array([0.5, 0.94, 0.96, 1.5])
    mc = fxjax.monte_carlo(system, corridor, 0.0, 1.5, ts=ts, num_paths=100,
                           key=jax.random.key(0))
    np.testing.assert_array_equal(mc.p_hit, [0, 0, 1, 1])
    np.testing.assert_allclose(mc.mean_y, np.asarray(ts) ** 2, rtol=1e-8)
    is_ = fxjax.importance_sampling(system, corridor, 0.0, 1.5, ts=ts, num_paths=100,
                                    key=jax.random.key(0))
    np.testing.assert_allclose(is_.p_hit, [0, 0, 1, 1], atol=1e-14)


def test_monte_carlo_mean_follows_the_closed_form_of_a_constant_drift():
    # m(t) = e^{At} m0 + ∫_0^t e^{As} b ds, from one expm of [[A, b], [0, 0]] t (scipy).
    # The sample mean of y is m_y plus the mean of the zero-mean fluctuation: within K SEs.
    b = np.array([0.0, 0.3])
    m0 = np.array([0.4, -0.2])
    system = oscillator(0.3, drift=jnp.asarray(b))
    A = np.asarray(system.A(0.0))
    ts = np.array([1.0, 4.0, 10.0])

    def mean(t):
        E = scipy.linalg.expm(t * np.block([[A, np.c_[b]], [np.zeros((1, 3))]]))
        return E[:2, :2] @ m0 + E[:2, 2]

    exact = np.array([mean(t)[0] for t in ts])
    mc = fxjax.monte_carlo(system, fxjax.Corridor(-50.0, 50.0), 0.0, 10.0, ts=ts,
                           num_paths=4000, key=jax.random.key(1), mean0=m0)
    assert np.all(np.abs(mc.mean_y - exact) <= K * mc.std_y / np.sqrt(4000))
    # Zero noise: the "sample" mean is the exact mean (to the solve's tolerance).
    quiet = fxjax.LinearSystem(system.A, jnp.zeros((2, 1)), system.C, drift=jnp.asarray(b))
    mc0 = fxjax.monte_carlo(quiet, fxjax.Corridor(-50.0, 50.0), 0.0, 10.0, ts=ts,
                            num_paths=10, key=jax.random.key(1), mean0=m0)
    np.testing.assert_allclose(mc0.mean_y, exact, rtol=1e-8, atol=1e-10)


def test_importance_sampling_and_monte_carlo_agree_with_a_drift_toward_one_wall():
    # A constant push f = 0.25 holds the oscillator's mean at +0.25 (σ∞ = 1) against walls
    # ±3: the upper wall takes almost all the excursions. Grid event for both (same
    # grid); independent estimators, K combined standard errors. A drift-free run, whose
    # walls are then 3 away, must be visibly smaller (the push matters).
    system = oscillator(0.2, drift=jnp.array([0.0, 0.25]))
    corridor = fxjax.Corridor(-3.0, 3.0)
    ts = jnp.array([10.0, 20.0])
    kw = dict(ts=ts, dt=0.05)
    is_ = fxjax.importance_sampling(system, corridor, 0.0, 20.0, num_paths=1000,
                                    key=jax.random.key(2), **kw)
    mc = fxjax.monte_carlo(system, corridor, 0.0, 20.0, num_paths=20_000,
                           key=jax.random.key(3), crossing="grid", **kw)
    se = np.hypot(np.asarray(is_.stderr), np.asarray(mc.stderr))
    assert np.all(np.abs(np.asarray(is_.p_hit) - np.asarray(mc.p_hit)) <= K * se)
    assert 5e-3 < float(mc.p_hit[-1]) < 0.2
    still = fxjax.importance_sampling(oscillator(0.2), corridor, 0.0, 20.0, num_paths=1000,
                                      key=jax.random.key(2), **kw)
    assert float(still.p_hit[-1] + K * still.stderr[-1]) < float(is_.p_hit[-1])


def test_mean0_shifts_like_moving_the_walls():
    # No drift, a random start shifted by mean0: the same problem as mean0 = 0 with walls
    # d - m_y(t), m_y(t) = C e^{At} mean0 (a FunctionWall). Same key, same grid: the same
    # noise, so Monte Carlo counts must agree exactly (up to the solve's tolerance of m_y).
    system = oscillator(0.2)
    A = np.asarray(system.A(0.0))
    m0 = np.array([0.8, 0.0])

    def shifted(sign):
        def wall(t):
            e = jax.scipy.linalg.expm(jnp.asarray(A) * t)  # scalar t: unbatched
            return sign * 2.5 - (e @ jnp.asarray(m0))[0]
        return fxjax.FunctionWall(wall)

    ts = jnp.array([5.0, 10.0])
    kw = dict(ts=ts, num_paths=5000, key=jax.random.key(4), cov0=jnp.eye(2), dt=0.05)
    a = fxjax.monte_carlo(system, fxjax.Corridor(-2.5, 2.5), 0.0, 10.0, mean0=m0, **kw)
    b = fxjax.monte_carlo(system, fxjax.Corridor(shifted(-1), shifted(1)), 0.0, 10.0, **kw)
    np.testing.assert_array_equal(a.num_hits, b.num_hits)
    assert int(a.num_hits[-1]) > 50


def test_the_ode_engines_refuse_a_drift_instead_of_ignoring_it():
    # Until the mean joins the joint and batched solves, a drift must not be dropped
    # silently (that would report the zero-mean P_hit).
    system = oscillator(0.2, drift=jnp.array([0.0, 0.25]))
    corridor = fxjax.Corridor(-3.0, 3.0)
    with pytest.raises(NotImplementedError, match="drift"):
        fxjax.first_excursion(system, corridor, 0.0, 1.0, ts=jnp.array([1.0]))
    with pytest.raises(NotImplementedError, match="drift"):
        fxjax.first_excursion_batch(system, lambda p: corridor, jnp.zeros((2,)), 0.0, 1.0,
                                    ts=jnp.array([1.0]))
