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
from reference import central_difference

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
    # d - m_y(t) (a FunctionWall of the closed-form m_y). Same key, same grid: the same noise,
    # so Monte Carlo counts must agree exactly (up to the solve's tolerance of m_y).
    m_y = oscillator_mean(0.2, 0.0, 0.8, 0.0)

    def shifted(d):
        return fxjax.FunctionWall(lambda t: d - m_y(t))

    ts = jnp.array([5.0, 10.0])
    kw = dict(ts=ts, num_paths=5000, key=jax.random.key(4), cov0=jnp.eye(2), dt=0.05)
    a = fxjax.monte_carlo(oscillator(0.2), fxjax.Corridor(-2.5, 2.5), 0.0, 10.0,
                          mean0=np.array([0.8, 0.0]), **kw)
    b = fxjax.monte_carlo(oscillator(0.2), fxjax.Corridor(shifted(-2.5), shifted(2.5)), 0.0,
                          10.0, **kw)
    np.testing.assert_array_equal(a.num_hits, b.num_hits)
    assert int(a.num_hits[-1]) > 50


def test_mean0_is_checked_at_the_front_door_of_every_engine():
    system = oscillator(0.2)
    corridor = fxjax.Corridor(-3.0, 3.0)
    kw = dict(ts=jnp.array([1.0]))
    mc = dict(num_paths=10, key=jax.random.key(0))
    batch = lambda s, c, *a, **k: fxjax.first_excursion_batch(s, lambda p: c,  # noqa: E731
                                                              jnp.zeros((1,)), *a, **k)
    for run, extra in ((fxjax.first_excursion, {}), (fxjax.monte_carlo, mc),
                       (fxjax.importance_sampling, mc), (batch, {})):
        with pytest.raises(ValueError, match="mean0"):
            run(system, corridor, 0.0, 1.0, mean0=jnp.zeros(3), **kw, **extra)
        with pytest.raises(ValueError, match="mean0"):
            run(system, corridor, 0.0, 1.0, mean0=jnp.array([0.0, jnp.nan]), **kw, **extra)
    # Traced: the same message from inside jit.
    solve = eqx.filter_jit(lambda m: fxjax.first_excursion(system, corridor, 0.0, 1.0,
                                                           mean0=m, **kw).p_hit)
    with pytest.raises(eqx.EquinoxRuntimeError, match="mean0"):
        solve(jnp.array([0.0, jnp.nan]))


# ---------------------------------------------------------------------------------------
# The joint engine (first_excursion): the mean in the one vector field
# ---------------------------------------------------------------------------------------


def oscillator_mean(zeta, f, m0, v0):
    """The closed-form output mean `m_y(t)` of `oscillator(zeta, drift=[0, f])` from
    `m(0) = (m0, v0)`: `u = m - f` solves `u'' + 2ζu' + u = 0`."""
    omega = math.sqrt(1 - zeta**2)
    u0 = m0 - f

    def mean_y(t):
        return f + jnp.exp(-zeta * t) * (u0 * jnp.cos(omega * t)
                                         + (v0 + zeta * u0) / omega * jnp.sin(omega * t))

    return mean_y


ZETA, F, M0 = 0.3, 0.5, np.array([-0.8, 0.4])
TIGHT = dict(engine="joint", rtol=1e-10, atol=1e-13)


def _corridor(lower, upper_early, upper_late):
    """Switched on at t = 1, the upper wall jumps in at t = 6 (both jump factors count)."""
    upper = fxjax.PiecewiseWall(jnp.array([6.0]), [upper_early, upper_late])
    return fxjax.Corridor(lower, upper, t_on=1.0)


# The wall-flux family ("paper"; "rice" shares its code) and the look-back "envelope":
# hazards see only `WallState`, so the shift is theirs too ("vanmarcke" likewise; left out for
# test time).
@pytest.mark.parametrize("method", ["paper", "envelope"])
def test_drift_equals_the_zero_mean_solve_with_explicitly_shifted_walls(method):
    # m_y in closed form; the zero-mean plant against FunctionWalls `d - m_y` (velocities by
    # autodiff) is the same problem, hazard, switch-on and jump factors included. Both at
    # tight tolerances: they agree to the solver's accuracy.
    m_y = oscillator_mean(ZETA, F, *M0)
    ts = jnp.array([0.5, 1.0, 3.0, 6.0, 10.0])
    drift = fxjax.first_excursion(oscillator(ZETA, drift=jnp.array([0.0, F])),
                                  _corridor(-3.0, 3.0, 2.5), 0.0, 10.0, ts=ts,
                                  cov0=jnp.eye(2), mean0=M0, method=method, **TIGHT)

    def shifted(d):
        return fxjax.FunctionWall(lambda t: d - m_y(t))

    walls = fxjax.first_excursion(oscillator(ZETA), _corridor(shifted(-3.0), shifted(3.0),
                                                              shifted(2.5)),
                                  0.0, 10.0, ts=ts, cov0=jnp.eye(2), method=method, **TIGHT)
    np.testing.assert_allclose(drift.log_reliability, walls.log_reliability, rtol=1e-6,
                               atol=1e-12)
    assert float(drift.p_hit[0]) == 0.0 and float(drift.p_hit[-1]) > 0.05
    np.testing.assert_allclose(drift.mean_y, m_y(ts), rtol=1e-8, atol=1e-10)
    np.testing.assert_array_equal(walls.mean_y, np.zeros(5))


def test_mean_y_follows_the_closed_form_of_a_time_varying_drift():
    # b(t) = [0, f (1 - e^{-t})] on the double integrator: m_y'' = f (1 - e^{-t}), so
    # m_y = m0 + v0 t + f (t²/2 - t + 1 - e^{-t}).
    system = double_integrator(noise=0.3, drift=Push(jnp.asarray(2.0)))
    ts = jnp.array([0.5, 1.0, 2.0])
    sol = fxjax.first_excursion(system, fxjax.Corridor(-20.0, 20.0), 0.0, 2.0, ts=ts,
                                mean0=jnp.array([0.1, -0.2]), **TIGHT)
    t = np.asarray(ts)
    exact = 2.0 * (t**2 / 2 - t + 1 - np.exp(-t)) + 0.1 - 0.2 * t
    np.testing.assert_allclose(sol.mean_y, exact, rtol=1e-8)


def test_zero_drift_and_zero_mean0_change_nothing():
    corridor = fxjax.Corridor(-2.5, 2.5)
    ts = jnp.array([5.0, 10.0])
    base = fxjax.first_excursion(oscillator(ZETA), corridor, 0.0, 10.0, ts=ts, **TIGHT)
    zero = fxjax.first_excursion(oscillator(ZETA, drift=jnp.zeros(2)), corridor, 0.0, 10.0,
                                 ts=ts, mean0=jnp.zeros(2), **TIGHT)
    np.testing.assert_allclose(zero.log_reliability, base.log_reliability, rtol=1e-9)
    # No mean state at all without a drift or mean0 (the paper's problems pay nothing).
    assert base.mean_y.shape == (2,) and not np.any(np.asarray(base.mean_y))


def test_small_noise_p_hit_jumps_to_one_where_the_mean_crosses_the_wall():
    # ÿ = 2 + ε w from rest: m_y = t² reaches the upper wall 0.9 at t* = 0.9487 while
    # σ_y = ε t^{3/2} / √3 ≈ 0.027 there (ε = 0.05). P_hit ≈ 0 before, 1 after, and about
    # one half at t* (the Gaussian's mass beyond the wall; Monte Carlo with 2e4 paths:
    # 0.493 ± 0.004). The shifted wall moves at ṁ_y ≈ 1.9 against a conditional velocity
    # spread σ_c ≈ 0.03: far outside the paper's first-order-in-wall-speed regime, so this
    # limit needs the exact moving-wall flux ("rice"; "paper" stays near 0 here).
    system = double_integrator(noise=0.05, drift=jnp.array([0.0, 2.0]))
    t_star = math.sqrt(0.9)
    ts = jnp.array([0.5, 0.8, t_star, 1.1, 1.5])
    sol = fxjax.first_excursion(system, fxjax.Corridor(-1.0, 0.9), 0.0, 1.5, ts=ts,
                                method="rice")
    p = np.asarray(sol.p_hit)
    assert np.all(np.isfinite(p)) and np.all(np.diff(p) >= 0)
    assert p[0] < 1e-12 and p[1] < 1e-12
    assert 0.45 < p[2] < 0.55
    assert p[3] > 1 - 1e-9 and p[4] > 1 - 1e-9


def test_drift_toward_one_wall_agrees_with_monte_carlo():
    # ζ = 0.3 from the stationary covariance, a push b = [0, 0.5] moves the mean to +0.5
    # (σ∞ = 1) against walls ±3: most excursions go through the upper wall (P_hit(10) = 0.074
    # against 0.036 without the push). Tolerance: K standard errors plus the model error, 5 %
    # of P_hit: on this problem's drift-free twin "paper" is within +3.5 % of a 4e4-path Monte
    # Carlo, and with the push within +2.4 % (docs/drift.md).
    system = oscillator(ZETA, drift=jnp.array([0.0, F]))
    corridor = fxjax.Corridor(-3.0, 3.0)
    ts = jnp.array([5.0, 10.0])
    kw = dict(ts=ts, cov0=jnp.eye(2))
    mc = fxjax.monte_carlo(system, corridor, 0.0, 10.0, num_paths=20_000,
                           key=jax.random.key(6), **kw)
    assert 0.05 < float(mc.p_hit[-1]) < 0.1
    sol = fxjax.first_excursion(system, corridor, 0.0, 10.0, **kw)  # "paper"
    err = np.abs(np.asarray(sol.p_hit) - np.asarray(mc.p_hit))
    assert np.all(err <= K * np.asarray(mc.stderr) + 0.05 * np.asarray(sol.p_hit))
    still = fxjax.first_excursion(oscillator(ZETA), corridor, 0.0, 10.0, **kw)
    assert float(still.p_hit[-1]) < float(mc.p_hit[-1] - K * mc.stderr[-1])  # the push counts


def test_gradients_wrt_drift_and_mean0_match_central_differences():
    # d log P_a(t1) / d(b, mean0) by reverse mode through the one vector field, against
    # central differences (h = 1e-5: truncation ~1e-10, solver noise ~1e-13 / h at TIGHT).
    corridor = _corridor(-3.0, 3.0, 2.5)

    def log_rel(theta):
        b, m0 = theta[:2], theta[2:]
        sol = fxjax.first_excursion(oscillator(ZETA, drift=b), corridor, 0.0, 8.0,
                                    ts=jnp.array([8.0]), cov0=jnp.eye(2), mean0=m0,
                                    method="rice", **TIGHT)
        return sol.log_reliability[-1]

    theta = jnp.array([0.0, F, *M0])
    grad = jax.jit(jax.grad(log_rel))(theta)
    f = jax.jit(log_rel)
    fd = central_difference(f, theta, 1e-5)
    assert np.all(np.isfinite(np.asarray(grad)))
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)
    assert np.all(np.abs(fd) > 1e-3)


# ---------------------------------------------------------------------------------------
# The batched engine (first_excursion_batch) and the quadrature engine: the shared mean, and a
# drift per candidate
# ---------------------------------------------------------------------------------------


def _batch_corridor(p):
    """Walls `p[0]`, `p[1]` switched on at t = 1; the upper wall jumps in by 0.5 at t = 6
    and both are removed at `p[2]` (a per-candidate jump: its panels split, `Σ` and the mean
    interpolated at the moved nodes)."""
    upper = fxjax.PiecewiseWall(jnp.array([6.0]), [p[1], p[1] - 0.5])
    return fxjax.Corridor(p[0], upper, t_on=1.0, t_off=p[2])


BATCH_PARAMS = jnp.array([[-3.0, 3.0, 10.0], [-2.5, 3.2, 8.3]])
BATCH_TS = jnp.array([0.5, 1.0, 3.0, 6.0, 10.0])
BATCH_KW = dict(ts=BATCH_TS, cov0=jnp.eye(2), mean0=M0, num_panels=32)
JOINT_TIGHT = dict(engine="joint", rtol=1e-11, atol=1e-14, max_steps=100_000)


def _joint_per_candidate(system, params, drifts=None, **kw):
    out = []
    for i in range(params.shape[0]):
        s = system if drifts is None else fxjax.LinearSystem(system.A, system.G, system.C,
                                                              drift=drifts[i])
        out.append(fxjax.first_excursion(s, _batch_corridor(params[i]), 0.0, 10.0,
                                         **JOINT_TIGHT, **kw))
    return out


def test_batch_with_a_constant_drift_equals_the_joint_solve_per_candidate():
    # Time-invariant plant, constant push: Σ and m in closed form (the augmented Van Loan
    # exponentials), against the tight joint solve of each candidate. The per-candidate
    # removal moves nodes: the mean there is the panels' interpolant. The quadrature engine of
    # first_excursion is the same code on one corridor.
    system = oscillator(ZETA, drift=jnp.array([0.0, F]))
    sol = fxjax.first_excursion_batch(system, _batch_corridor, BATCH_PARAMS, 0.0, 10.0,
                                      **BATCH_KW)
    assert sol.stats["quadrature_panels"] >= 32  # the closed form ran (no ODE stats)
    assert "num_steps" not in sol.stats
    for i, ref in enumerate(_joint_per_candidate(system, BATCH_PARAMS, ts=BATCH_TS,
                                                 cov0=jnp.eye(2), mean0=M0)):
        np.testing.assert_allclose(sol.p_hit[i], ref.p_hit, rtol=0, atol=1e-8)
        np.testing.assert_allclose(sol.mean_y[i], ref.mean_y, rtol=0, atol=1e-9)
    assert float(sol.p_hit[0, -1]) > 0.05
    np.testing.assert_allclose(sol.mean_y[0], oscillator_mean(ZETA, F, *M0)(BATCH_TS),
                               atol=1e-10)
    one = fxjax.first_excursion(system, _batch_corridor(BATCH_PARAMS[1]), 0.0, 10.0,
                                engine="quadrature", num_panels=32, ts=BATCH_TS,
                                cov0=jnp.eye(2), mean0=M0)
    np.testing.assert_allclose(one.p_hit, sol.p_hit[1], rtol=0, atol=1e-9)
    # The mean's ODE (covariance="ode") agrees with its closed form.
    ode = fxjax.first_excursion_batch(system, _batch_corridor, BATCH_PARAMS, 0.0, 10.0,
                                      covariance="ode", grading=1.0, **BATCH_KW)
    np.testing.assert_allclose(ode.p_hit, sol.p_hit, rtol=0, atol=1e-10)
    np.testing.assert_allclose(ode.mean_y, sol.mean_y, rtol=0, atol=1e-10)


def test_batch_with_a_time_varying_plant_and_drift_equals_the_joint_solve():
    # A(t) of a mass-varying oscillator and the drift [0, f (1 - e^{-t})]: Σ and m from one
    # shared ODE solve, against the joint solve per candidate.
    A = fxjax.examples.MassVaryingOscillator(jnp.asarray(2.0), jnp.asarray(0.05),
                                             jnp.asarray(0.6), jnp.asarray(1.0))
    system = fxjax.LinearSystem(A, jnp.array([[0.0], [0.6]]), jnp.array([1.0, 0.0]),
                                drift=Push(jnp.asarray(0.4)))
    assert not system.time_invariant
    sol = fxjax.first_excursion_batch(system, _batch_corridor, BATCH_PARAMS, 0.0, 10.0,
                                      **BATCH_KW)
    refs = _joint_per_candidate(system, BATCH_PARAMS, ts=BATCH_TS, cov0=jnp.eye(2),
                                mean0=M0)
    for i, ref in enumerate(refs):
        np.testing.assert_allclose(sol.p_hit[i], ref.p_hit, rtol=0, atol=1e-8)
        np.testing.assert_allclose(sol.mean_y[i], ref.mean_y, rtol=0, atol=1e-9)
    assert float(sol.p_hit[0, -1]) > 0.05


def test_a_drift_per_candidate_equals_the_joint_solve_with_that_drift():
    # `drift_fn`: candidate i pushes with its own f_i (p[3]); its mean comes from its own
    # small ODE solve, Σ is shared. f = 0 must reproduce the shared zero-drift solve.
    params = jnp.concatenate([BATCH_PARAMS, jnp.array([[0.5], [-0.3]])], axis=1)

    def drift_fn(p):
        return jnp.stack([jnp.zeros_like(p[3]), p[3]])

    sol = fxjax.first_excursion_batch(oscillator(ZETA), _batch_corridor, params, 0.0, 10.0,
                                      drift_fn=drift_fn, **BATCH_KW)
    refs = _joint_per_candidate(oscillator(ZETA), params,
                                drifts=[jnp.array([0.0, 0.5]), jnp.array([0.0, -0.3])],
                                ts=BATCH_TS, cov0=jnp.eye(2), mean0=M0)
    for i, ref in enumerate(refs):
        np.testing.assert_allclose(sol.p_hit[i], ref.p_hit, rtol=0, atol=1e-8)
        np.testing.assert_allclose(sol.mean_y[i], ref.mean_y, rtol=0, atol=1e-9)
    assert abs(float(sol.mean_y[0, -1] - sol.mean_y[1, -1])) > 0.5  # their means differ
    with pytest.raises(ValueError, match="drift_fn"):
        fxjax.first_excursion_batch(oscillator(ZETA), _batch_corridor, params, 0.0, 10.0,
                                    drift_fn=lambda p: jnp.zeros(3), **BATCH_KW)
    with pytest.raises(TypeError, match="drift_fn"):
        fxjax.first_excursion_batch(oscillator(ZETA), _batch_corridor, params, 0.0, 10.0,
                                    drift_fn=1.0, **BATCH_KW)


def test_batch_gradients_wrt_drift_and_mean0_match_central_differences():
    # d Σ_i log P_a,i(t1) / d(b, mean0) through the closed form (a straight-line program:
    # central differences with h = 1e-5 are good to ~1e-10), and d/d f_i through the
    # per-candidate mean ODE of `drift_fn` (tight tolerances).
    ts = jnp.array([10.0])

    def total(theta):
        b, m0 = theta[:2], theta[2:]
        sol = fxjax.first_excursion_batch(oscillator(ZETA, drift=b), _batch_corridor,
                                          BATCH_PARAMS, 0.0, 10.0, ts=ts, cov0=jnp.eye(2),
                                          mean0=m0, method="rice", num_panels=16)
        return jnp.sum(sol.log_reliability[:, -1])

    theta = jnp.array([0.0, F, *M0])
    # One compiled program each: the differences take its value output (the same operations).
    value_and_grad = jax.jit(jax.value_and_grad(total))
    _, grad = value_and_grad(theta)
    fd = central_difference(lambda x: value_and_grad(x)[0], theta, 1e-5)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)
    assert np.all(np.abs(fd) > 1e-3)

    def per_candidate(forces):
        params = jnp.concatenate([BATCH_PARAMS, forces[:, None]], axis=1)
        sol = fxjax.first_excursion_batch(
            oscillator(ZETA), _batch_corridor, params, 0.0, 10.0, ts=ts, cov0=jnp.eye(2),
            mean0=M0, num_panels=16, rtol=1e-12, atol=1e-15,
            drift_fn=lambda p: jnp.stack([jnp.zeros_like(p[3]), p[3]]))
        return jnp.sum(sol.log_reliability[:, -1])

    forces = jnp.array([0.5, -0.3])
    value_and_grad = jax.jit(jax.value_and_grad(per_candidate))
    _, grad = value_and_grad(forces)
    fd = central_difference(lambda x: value_and_grad(x)[0], forces, 1e-5)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)
    assert np.all(np.abs(fd) > 1e-3)
