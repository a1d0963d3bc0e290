"""`fxjax.monte_carlo` against closed forms, against `first_excursion`, and its contracts
(reproducibility, chunk invariance, bad inputs).

Statistical tolerances are `K = 4.5` binomial standard errors (a false failure once in
~150,000 runs per comparison, with fixed keys: the tests are deterministic), plus, where
`first_excursion` is the reference, its model error measured at 10^6 paths (docs/accuracy.md)."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.stats import norm

import fxjax
from fxjax._montecarlo import _cubic_max, _transitions
from fxjax._system import van_loan

K = 4.5
# Statistical tests share one chunk shape (and, where they can, one grid length) so that
# they share compiled code: N paths in chunks of CHUNK, with NUM_TRAJ sample paths.
N, CHUNK, NUM_TRAJ = 20_000, 10_000, 20


def double_integrator(noise=0.0):
    """`ÿ = noise · w`: state `[y, ẏ]`."""
    A = jnp.array([[0.0, 1.0], [0.0, 0.0]])
    G = jnp.array([[0.0], [noise]])
    return fxjax.LinearSystem(A, G, jnp.array([1.0, 0.0]))


@functools.cache
def example_runs(name):
    ex = getattr(fxjax.examples, name)()
    ts = ex.ts(11)
    ode = fxjax.first_excursion(ex.system, ex.corridor, ex.t0, ex.t1, ts=ts)
    mc = fxjax.monte_carlo(ex.system, ex.corridor, ex.t0, ex.t1, ts=ts, num_paths=N,
                           key=jax.random.key(3), chunk_size=CHUNK, num_trajectories=NUM_TRAJ)
    return ex, ode, mc


# ---------------------------------------------------------------------------------------
# Exact discretisation
# ---------------------------------------------------------------------------------------


def test_van_loan_matches_closed_form_of_integrated_noise():
    # ẏ = v, v̇ = w: Φ = [[1, h], [0, 1]], Q = [[h³/3, h²/2], [h²/2, h]].
    h = 0.7
    phi, Q = van_loan(jnp.array([[0.0, 1.0], [0.0, 0.0]]), jnp.array([[0.0], [1.0]]), h)
    np.testing.assert_allclose(phi, [[1, h], [0, 1]], atol=1e-14)
    np.testing.assert_allclose(Q, [[h**3 / 3, h**2 / 2], [h**2 / 2, h]], rtol=1e-12)


def test_time_varying_transitions_match_van_loan_for_a_constant_plant():
    # The ODE route (used for callables A(t)) against the expm route on the same plant.
    ex = fxjax.examples.example1()
    A, G = ex.system.A(0.0), ex.system.G(0.0)
    tv = fxjax.LinearSystem(lambda t: A + 0 * t, lambda t: G + 0 * t, ex.system.C)
    assert not tv.time_invariant
    grid = jnp.array([0.0, 0.3, 1.0, 3.5])
    transitions = eqx.filter_jit(_transitions)
    phi_tv, L_tv = transitions(tv, grid, 1e-11, 1e-14)
    phi, L = transitions(ex.system, grid, 1e-11, 1e-14)
    np.testing.assert_allclose(phi_tv, phi, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(L_tv @ jnp.swapaxes(L_tv, 1, 2), L @ jnp.swapaxes(L, 1, 2),
                               rtol=1e-7, atol=1e-14)


def test_cubic_max_matches_dense_evaluation_of_the_hermite_cubic():
    # Random values/slopes; the reference is the cubic's maximum over 10,001 points
    # (sampling error <= max|p''| · Δs² / 8 < 2e-7 here, as |p''| < 160).
    rng = np.random.default_rng(0)
    g0, g1, m0, m1 = rng.normal(size=(4, 500)) * np.array([[1], [1], [3], [3]])
    s = np.linspace(0.0, 1.0, 10_001)[:, None]
    p = ((2 * s**3 - 3 * s**2 + 1) * g0 + (s**3 - 2 * s**2 + s) * m0
         + (-2 * s**3 + 3 * s**2) * g1 + (s**3 - s**2) * m1)
    np.testing.assert_allclose(_cubic_max(g0, g1, m0, m1), p.max(axis=0), atol=2e-6)
    # Degenerate cases: a straight line and a parabola (a3 = 0) stay finite and exact.
    assert float(_cubic_max(0.0, 1.0, 1.0, 1.0)) == pytest.approx(1.0)
    assert float(_cubic_max(0.0, 0.0, 1.0, -1.0)) == pytest.approx(0.25)


# ---------------------------------------------------------------------------------------
# Closed forms
# ---------------------------------------------------------------------------------------


def test_zero_noise_from_rest_hits_exactly_when_the_wall_reaches_zero():
    # y ≡ 0; the upper wall 1 - t reaches it at t = 1: P_hit = 0 before, 1 from t = 1 on.
    system = double_integrator(0.0)
    corridor = fxjax.Corridor(-5.0, fxjax.FunctionWall(lambda t: 1.0 - t))
    ts = jnp.array([0.0, 0.5, 0.999, 1.0, 1.5, 2.0])
    mc = fxjax.monte_carlo(system, corridor, 0.0, 2.0, ts=ts, num_paths=N, chunk_size=CHUNK,
                           key=jax.random.key(0))
    np.testing.assert_array_equal(mc.p_hit, [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(mc.stderr, 0.0)


def test_random_initial_velocity_matches_exact_first_passage_law():
    # Zero noise, v(0) ~ N(0, s²): y = v t leaves |y| < 1 by t iff |v| t >= 1, so
    # P_hit(t) = 2 Φ(-1 / (s t)) exactly (a first-passage law over the whole horizon).
    s = 0.5
    ts = jnp.linspace(0.0, 10.0, 6)
    mc = fxjax.monte_carlo(double_integrator(0.0), fxjax.Corridor(-1.0, 1.0), 0.0, 10.0,
                           ts=ts, num_paths=N, chunk_size=CHUNK, key=jax.random.key(1),
                           cov0=jnp.diag(jnp.array([0.0, s**2])))
    exact = np.where(ts > 0, 2 * norm.cdf(-1.0 / (s * np.maximum(ts, 1e-300))), 0.0)
    se = np.sqrt(exact * (1 - exact) / N)
    assert np.all(np.abs(mc.p_hit - exact) <= K * se + 1e-12)


def test_removing_one_wall_matches_exact_first_passage_law():
    # As above with the lower wall removed at t = 3 (between report times): the lower wall
    # only catches v < -1/3, the upper one v >= 1/t, so
    # P_hit(t) = Φ(-1 / (s t)) + Φ(-1 / (s min(t, 3))).
    s = 0.5
    ts = jnp.linspace(0.0, 10.0, 6)
    corridor = fxjax.Corridor(-1.0, 1.0, t_off_lower=3.0)
    mc = fxjax.monte_carlo(double_integrator(0.0), corridor, 0.0, 10.0, ts=ts, num_paths=N,
                           chunk_size=CHUNK, key=jax.random.key(6),
                           cov0=jnp.diag(jnp.array([0.0, s**2])))
    t = np.maximum(np.asarray(ts), 1e-300)
    exact = np.where(ts > 0, norm.cdf(-1 / (s * t)) + norm.cdf(-1 / (s * np.minimum(t, 3))), 0)
    se = np.sqrt(exact * (1 - exact) / N)
    assert np.all(np.abs(mc.p_hit - exact) <= K * se + 1e-12)


@pytest.mark.parametrize("crossing", ["hermite", "grid"])
def test_random_phase_oscillator_hits_iff_amplitude_exceeds_wall(crossing):
    # ÿ = -y from x(0) ~ N(0, I): y = R cos(t - θ) with R Rayleigh. Over a full period the
    # maximum of |y| is R, so P_hit(t >= 2π) = P(R >= d) = exp(-d²/2) exactly. A coarse grid
    # (dt = 1, 6 steps per period) misses peaks by up to 1 - cos(1/2) = 12 %; the Hermite
    # test finds them (its peak error is h⁴/384 ≈ 0.3 % of R, i.e. ≈ 2e-3 in P_hit).
    d = 1.5
    system = fxjax.LinearSystem(jnp.array([[0.0, 1.0], [-1.0, 0.0]]), jnp.zeros((2, 1)),
                                jnp.array([1.0, 0.0]))
    ts = jnp.array([7.0])
    mc = fxjax.monte_carlo(system, fxjax.Corridor(-d, d), 0.0, 7.0, ts=ts, num_paths=N,
                           chunk_size=CHUNK, key=jax.random.key(2), cov0=jnp.eye(2), dt=1.0,
                           crossing=crossing)
    exact = np.exp(-(d**2) / 2)
    se = np.sqrt(exact * (1 - exact) / N)
    if crossing == "hermite":
        assert abs(float(mc.p_hit[0]) - exact) <= K * se + 2.5e-3
    else:
        assert float(mc.p_hit[0]) < exact - K * se  # the grid alone is visibly biased low


def test_fraction_outside_at_switch_on_is_one_minus_n():
    # Example 1's plant, a one-sided wall switched on at t = 20: P_hit(t_on) = 1 - n(t_on),
    # with n(t_on) = P(y(20) < d) for y(20) ~ N(0, C Σ(20) Cᵀ); Σ(20) = ∫_0^20 e^{As} G Gᵀ
    # e^{Aᵀs} ds from scipy's expm (Van Loan), independent of fxjax.
    # (Horizon and report times chosen so the grid has as many steps as Example 1's.)
    ex = fxjax.examples.example1()
    A, G, C = (np.asarray(m) for m in (ex.system.A(0.0), ex.system.G(0.0), ex.system.C))
    E = scipy.linalg.expm(20.0 * np.block([[-A, G @ G.T], [np.zeros((4, 4)), A.T]]))
    cov20 = E[4:, 4:].T @ E[:4, 4:]
    exact = 1 - norm.cdf(0.3 / np.sqrt(C @ cov20 @ C))
    corridor = fxjax.Corridor(-jnp.inf, 0.3, t_on=20.0)
    ts = jnp.array([10.0, 19.9, 20.0, 40.0])
    mc = fxjax.monte_carlo(ex.system, corridor, 0.0, 40.0, ts=ts, num_paths=N,
                           chunk_size=CHUNK, key=jax.random.key(4), num_trajectories=NUM_TRAJ)
    np.testing.assert_array_equal(mc.p_hit[:2], 0.0)  # nothing counts before t_on
    assert abs(float(mc.p_hit[2]) - exact) <= K * np.sqrt(exact * (1 - exact) / N)
    assert 0.05 < exact < 0.15
    assert float(mc.p_hit[3]) > float(mc.p_hit[2])  # and paths keep leaving afterwards


# ---------------------------------------------------------------------------------------
# Against first_excursion on the paper's examples
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_matches_first_excursion_on_paper_examples(name):
    # Model error of Eq. (1) measured at 10^6 paths (docs/accuracy.md): max over t of |ODE - MC| was
    # 7.7e-4 (SE 2.2e-4) on Example 1 and 1.09e-3 (SE 4.0e-4) on Example 2; plus 3 of those
    # SEs: 1.5e-3 and 2.5e-3. 20,000 paths give SE <= 3.1e-3.
    ex, ode, mc = example_runs(name)
    model_error = {"example1": 1.5e-3, "example2": 2.5e-3}[name]
    assert np.all(np.abs(mc.p_hit - ode.p_hit) <= K * mc.stderr + model_error)
    assert float(mc.p_hit[-1]) > 0.03  # a non-trivial probability is being compared


def test_halving_dt_on_time_varying_plant_changes_p_hit_within_noise():
    # Example 2 (time-varying A): the grid states are exact for any step, so halving dt may
    # only change how many excursions between grid points are found. At 2e5 paths the
    # change was -6e-4 with a combined SE of 1.35e-3 (docs/accuracy.md); here it must stay within
    # K combined standard errors of two independent 20,000-path runs.
    ex, _, coarse = example_runs("example2")
    fine = fxjax.monte_carlo(ex.system, ex.corridor, ex.t0, ex.t1, ts=coarse.ts, num_paths=N,
                             chunk_size=CHUNK, key=jax.random.key(8), dt=coarse.dt / 2)
    assert fine.num_steps >= 2 * coarse.num_steps
    se = np.sqrt(coarse.stderr**2 + fine.stderr**2)
    assert np.all(np.abs(fine.p_hit - coarse.p_hit) <= K * se)


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_output_std_matches_covariance_ode(name):
    # The sample std of y (all paths) against sqrt(Σ_y) from the Riccati ODE: the relative
    # standard error of a sample std is 1/sqrt(2 N) = 0.5 %.
    ex, ode, mc = example_runs(name)
    rel = K / np.sqrt(2 * mc.num_paths)
    np.testing.assert_allclose(mc.std_y[1:], ode.std_y[1:], rtol=rel)
    assert np.all(np.abs(mc.mean_y[1:]) <= K * ode.std_y[1:] / np.sqrt(mc.num_paths))


# ---------------------------------------------------------------------------------------
# Contracts
# ---------------------------------------------------------------------------------------


def _example1_run(**kw):
    ex = fxjax.examples.example1()
    kw = {"num_paths": N, "chunk_size": CHUNK, "key": jax.random.key(3),
          "num_trajectories": NUM_TRAJ, **kw}
    return fxjax.monte_carlo(ex.system, ex.corridor, ex.t0, ex.t1, ts=ex.ts(11), **kw)


def test_results_are_reproducible_from_the_key_and_independent_of_chunk_size():
    _, _, a = example_runs("example1")
    b = _example1_run()
    c = _example1_run(chunk_size=4096)  # 5 chunks, the last one padded
    np.testing.assert_array_equal(a.num_hits, b.num_hits)
    np.testing.assert_array_equal(a.num_hits, c.num_hits)
    np.testing.assert_array_equal(a.sample_y, c.sample_y)
    np.testing.assert_allclose(a.std_y, c.std_y, rtol=1e-12)
    assert not np.array_equal(a.num_hits, _example1_run(key=jax.random.key(5)).num_hits)


def test_sample_trajectories_are_the_first_simulated_paths():
    ex, _, mc = example_runs("example1")
    assert mc.sample_y.shape == (NUM_TRAJ, mc.num_steps + 1)
    assert mc.sample_ts.shape == (mc.num_steps + 1,)
    assert mc.sample_hit.dtype == bool
    # A sample path that is outside the corridor at a grid point is flagged as a hit.
    walls = jax.vmap(ex.corridor.walls_at)(mc.sample_ts)
    outside = np.any((mc.sample_y <= walls.lower) | (mc.sample_y >= walls.upper), axis=1)
    assert np.all(mc.sample_hit[outside])
    np.testing.assert_array_equal(mc.sample_y[:, 0], 0.0)  # from rest


def test_removed_walls_stop_hits_and_grid_contains_removal_time():
    # Example 2's walls are removed at t = 80: no new hits afterwards.
    ex, ode, mc = example_runs("example2")
    after = np.asarray(ex.ts(11)) >= 80.0
    np.testing.assert_array_equal(mc.num_hits[after], mc.num_hits[after][0])


def test_bad_inputs_raise_clear_errors():
    ex = fxjax.examples.example1()
    args = (ex.system, ex.corridor, 0.0, 40.0)
    kw = dict(ts=ex.ts(3), num_paths=10, key=jax.random.key(0))
    with pytest.raises(ValueError, match="num_paths"):
        fxjax.monte_carlo(*args, **{**kw, "num_paths": 0})
    with pytest.raises(TypeError, match="num_paths"):
        fxjax.monte_carlo(*args, **{**kw, "num_paths": 10.5})
    with pytest.raises(TypeError, match="key"):
        fxjax.monte_carlo(*args, **{**kw, "key": 0})
    with pytest.raises(ValueError, match="dt"):
        fxjax.monte_carlo(*args, **kw, dt=-0.1)
    with pytest.raises(ValueError, match="num_trajectories"):
        fxjax.monte_carlo(*args, **kw, num_trajectories=11)
    with pytest.raises(ValueError, match="crossing"):
        fxjax.monte_carlo(*args, **kw, crossing="bridge")
    with pytest.raises(ValueError, match="ts"):
        fxjax.monte_carlo(*args, **{**kw, "ts": jnp.array([0.0, 50.0])})
    with pytest.raises(ValueError, match="cov0"):
        fxjax.monte_carlo(*args, **kw, cov0=jnp.eye(3))
    with pytest.raises(TypeError, match="system"):
        fxjax.monte_carlo("system", ex.corridor, 0.0, 40.0, **kw)
    with pytest.raises(TypeError, match="concrete"):
        jax.jit(lambda t1: fxjax.monte_carlo(ex.system, ex.corridor, 0.0, t1, **kw).p_hit)(40.0)


def test_results_keep_the_dtype_of_the_system():
    _, _, mc = example_runs("example1")
    assert mc.p_hit.dtype == mc.std_y.dtype == mc.stderr.dtype == jnp.float64
    np.testing.assert_allclose(mc.p_hit, np.asarray(mc.num_hits) / N, rtol=1e-15)


def test_float32_time_varying_plant_runs_in_float32_and_agrees_with_float64():
    # The per-step transition ODEs need dtype-aware tolerances (1e-10 is not reachable in
    # float32). Independent noise streams: agreement within K combined standard errors.
    ex32 = fxjax.examples.example2(jnp.float32)
    _, _, mc64 = example_runs("example2")
    mc32 = fxjax.monte_carlo(ex32.system, ex32.corridor, ex32.t0, ex32.t1,
                             ts=jnp.asarray(mc64.ts, jnp.float32), num_paths=N,
                             chunk_size=CHUNK, key=jax.random.key(3))
    assert mc32.p_hit.dtype == mc32.std_y.dtype == jnp.float32
    se = np.sqrt(np.asarray(mc64.stderr) ** 2 + np.asarray(mc32.stderr, np.float64) ** 2)
    assert np.all(np.abs(np.asarray(mc32.p_hit, np.float64) - mc64.p_hit) <= K * se + 1e-6)


def test_switch_on_at_a_time_not_representable_in_the_dtype_still_counts_at_t_on():
    # A float32 plant with t_on = 0.7 given in float64 (float32(0.7) < 0.7): the grid point
    # at t_on must see the corridor on, so P_hit(t_on) = P(|y| >= 1) for y ~ N(0, 1) (the
    # zero-noise double integrator from x(0) ~ N(0, I) has y(0.7) = y0 + 0.7 v0, var 1.49).
    system = fxjax.LinearSystem(jnp.array([[0.0, 1.0], [0.0, 0.0]], jnp.float32),
                                jnp.zeros((2, 1), jnp.float32), jnp.array([1.0, 0.0], jnp.float32))
    corridor = fxjax.Corridor(-1.0, 1.0, t_on=jnp.asarray(0.7, jnp.float64))
    mc = fxjax.monte_carlo(system, corridor, 0.0, 2.0, ts=jnp.array([0.7, 2.0]), num_paths=N,
                           chunk_size=CHUNK, key=jax.random.key(9),
                           cov0=jnp.eye(2, dtype=jnp.float32))
    assert mc.p_hit.dtype == jnp.float32
    exact = 2 * norm.cdf(-1 / np.sqrt(1.49))
    assert abs(float(mc.p_hit[0]) - exact) <= K * np.sqrt(exact * (1 - exact) / N)
