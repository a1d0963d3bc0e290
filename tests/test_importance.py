"""`fxjax.importance_sampling` against closed forms, against `monte_carlo` on the same grid
event, the ODE hazards against it on rare events, and its contracts.

Statistical tolerances are `K = 4.5` standard errors (fixed keys: deterministic tests). The IS
standard error comes from the sample variance of weights bounded in `[P_sum / N_max, P_sum]`,
so it is itself accurate to a few percent at these sample sizes."""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from scipy.stats import norm

import fxjax

K = 4.5


def double_integrator():
    """`ÿ = 0`, state `[y, ẏ]`: with `v(0) ~ N(μ, s²)`, `y = v t` exactly."""
    A = jnp.array([[0.0, 1.0], [0.0, 0.0]])
    return fxjax.LinearSystem(A, jnp.zeros((2, 1)), jnp.array([1.0, 0.0]))


def scaled_example1(s, dtype=None):
    """Example 1's plant, its walls (Eq. 11) scaled by `s` about `y = 0`."""
    ex = fxjax.examples.example1(dtype)
    c = ex.corridor
    corridor = eqx.tree_at(
        lambda c: (c.lower.offset, c.lower.amplitude, c.upper.offset, c.upper.amplitude), c,
        (c.lower.offset * s, c.lower.amplitude * s, c.upper.offset * s, c.upper.amplitude * s))
    return ex.system, corridor


def oscillator(zeta):
    """`ẍ + 2ζ ẋ + x = sqrt(4ζ) ξ` (stationary `σ_x = 1`)."""
    A = jnp.array([[0.0, 1.0], [-1.0, -2.0 * zeta]])
    G = jnp.array([[0.0], [math.sqrt(4 * zeta)]])
    return fxjax.LinearSystem(A, G, jnp.array([1.0, 0.0]))


def within(estimate, exact, stderr, extra=0.0):
    return np.all(np.abs(np.asarray(estimate) - exact) <= K * np.asarray(stderr) + extra)


# ---------------------------------------------------------------------------------------
# Closed forms
# ---------------------------------------------------------------------------------------


def test_one_report_time_with_walls_only_there_is_exact():
    # Walls switched on at t1 only: the two elementary events (above, below) are disjoint,
    # every sample triggers exactly one, and the estimator is P_sum with zero variance:
    # Φ(-(d_U - m)/σ) + Φ((d_L - m)/σ), σ² = C Σ(t1) Cᵀ from scipy's expm (Van Loan).
    system = oscillator(0.1)
    A, G, C = (np.asarray(x) for x in (system.A(0.0), system.G(0.0), system.C))
    E = scipy.linalg.expm(3.0 * np.block([[-A, G @ G.T], [np.zeros((2, 2)), A.T]]))
    Phi = E[2:, 2:].T
    cov0 = np.diag([0.2, 0.3])
    cov = Phi @ cov0 @ Phi.T + Phi @ E[:2, 2:]
    mean0 = np.array([0.5, -0.2])
    m, sigma = C @ Phi @ mean0, np.sqrt(C @ cov @ C)
    corridor = fxjax.Corridor(-3.5, 4.0, t_on=3.0)
    r = fxjax.importance_sampling(system, corridor, 0.0, 3.0, ts=jnp.array([1.5, 3.0]),
                                  num_paths=1000, key=jax.random.key(0), cov0=cov0,
                                  mean0=mean0, dt=0.03)
    exact = norm.sf((4.0 - m) / sigma) + norm.cdf((-3.5 - m) / sigma)
    assert 1e-6 < exact < 1e-4
    np.testing.assert_allclose(r.p_hit, [0.0, exact], rtol=1e-9)
    np.testing.assert_allclose(r.p_sum, [0.0, exact], rtol=1e-9)
    assert float(r.stderr[1]) <= 1e-12 * exact
    assert float(r.mean_count) == 1.0


def test_one_step_two_sided_case_matches_bivariate_normal_integral():
    # One grid step (dt = t1 - t0) from a random start: y0 = y(t0), y1 = y(t1) are jointly
    # Gaussian with correlation ρ. P_hit(t1) = P(y0 outside) + P(y1 outside) - P(both),
    # P(both) by quadrature of φ(x) Φ(...) over each pair of sides (scipy, to ~1e-12).
    system = oscillator(0.3)
    A, C = np.asarray(system.A(0.0)), np.asarray(system.C)
    G = np.asarray(system.G(0.0))
    h = 0.8
    E = scipy.linalg.expm(h * np.block([[-A, G @ G.T], [np.zeros((2, 2)), A.T]]))
    Phi, Q = E[2:, 2:].T, E[2:, 2:].T @ E[:2, 2:]
    P0 = np.array([[1.0, 0.2], [0.2, 0.7]])
    s0, s1 = np.sqrt(C @ P0 @ C), np.sqrt(C @ (Phi @ P0 @ Phi.T + Q) @ C)
    rho = (C @ Phi @ P0 @ C) / (s0 * s1)
    lo, up = -4.2, 4.4

    def both(a0, up0, a1, up1):
        # P(±y0/s0 >= a0, ±y1/s1 >= a1) with signs +1 for "above".
        sg0, sg1 = (1 if up0 else -1), (1 if up1 else -1)
        r = sg0 * sg1 * rho
        f = lambda x: norm.pdf(x) * norm.sf((a1 - r * x) / np.sqrt(1 - r * r))  # noqa: E731
        return scipy.integrate.quad(f, a0, np.inf, epsabs=0, epsrel=1e-12)[0]

    sides = [(up / s0, True, up / s1, True), (-lo / s0, False, -lo / s1, False),
             (up / s0, True, -lo / s1, False), (-lo / s0, False, up / s1, True)]
    singles = norm.sf(up / s0) + norm.cdf(lo / s0) + norm.sf(up / s1) + norm.cdf(lo / s1)
    exact = singles - sum(both(*x) for x in sides)
    assert 1e-6 < exact < 1e-4 and 0.3 < rho < 0.9
    r = fxjax.importance_sampling(system, fxjax.Corridor(lo, up), 0.0, h, num_paths=1000,
                                  key=jax.random.key(1), cov0=P0, dt=h)
    assert r.num_steps == 1
    assert within(r.p_hit, exact, r.stderr)
    assert float(r.coefficient_of_variation[0]) < 0.02  # N ∈ {1, 2}: a nearly exact weight


@pytest.mark.parametrize("mu", [0.0, 0.01])
def test_random_initial_velocity_matches_exact_law_far_in_the_tail(mu):
    # Zero noise, v(0) ~ N(μ, s²): y = v t leaves |y| < 1 at a grid point t_k <= t iff
    # |v| t_k >= 1, and t is a grid point, so P_hit(t) = Φ(-(1/t - μ)/s) + Φ(-(1/t + μ)/s)
    # exactly, ~1e-7 here: out of reach of plain Monte Carlo. Every output is a multiple of
    # the same v, so a sample triggers every later event too (N up to ~40).
    s = 0.02
    ts = jnp.array([9.6, 10.0])
    r = fxjax.importance_sampling(double_integrator(), fxjax.Corridor(-1.0, 1.0), 0.0, 10.0,
                                  ts=ts, num_paths=1000, key=jax.random.key(2), dt=0.1,
                                  cov0=jnp.diag(jnp.array([0.0, s**2])),
                                  mean0=jnp.array([0.0, mu]))
    t = np.asarray(ts)
    exact = norm.sf((1 / t - mu) / s) + norm.sf((1 / t + mu) / s)
    assert np.all((exact > 1e-9) & (exact < 1e-5))
    assert int(r.num_used[-1]) == 1000 and int(r.num_used[0]) > 100
    assert within(r.p_hit, exact, r.stderr)
    assert float(r.coefficient_of_variation[-1]) < 0.05
    assert float(r.mean_count) > 5


def test_no_possible_event_gives_zero_and_a_certain_one_gives_one():
    # Zero noise from a fixed state: y is deterministic. Inside all along: P_hit = 0 with no
    # NaN; outside from t0 on: every sample triggers every (certain) event, P_hit = 1.
    system = double_integrator()
    corridor = fxjax.Corridor(-1.0, 1.0)
    kw = dict(ts=jnp.array([0.5, 1.0]), num_paths=1000, key=jax.random.key(3), dt=0.01)
    inside = fxjax.importance_sampling(system, corridor, 0.0, 1.0, mean0=[0.2, 0.1], **kw)
    np.testing.assert_array_equal(inside.p_hit, 0.0)
    np.testing.assert_array_equal(inside.stderr, 0.0)
    out = fxjax.importance_sampling(system, corridor, 0.0, 1.0, mean0=[1.5, 0.0], **kw)
    np.testing.assert_allclose(out.p_hit, 1.0, rtol=1e-14)
    np.testing.assert_allclose(out.stderr, 0.0, atol=1e-14)


# ---------------------------------------------------------------------------------------
# Against monte_carlo on the same (grid) event
# ---------------------------------------------------------------------------------------


@functools.cache
def example1_runs():
    system, corridor = scaled_example1(1.15)
    ts = jnp.array([20.0, 30.0, 40.0])
    is_ = fxjax.importance_sampling(system, corridor, 0.0, 40.0, ts=ts, num_paths=1000,
                                    key=jax.random.key(4))
    return system, corridor, ts, is_


def test_agrees_with_monte_carlo_grid_crossing_where_both_are_cheap():
    # Example 1 with walls widened 15 %: P_hit ~ 5e-3 ... 1.5e-2. Monte Carlo with
    # `crossing="grid"` on the same grid estimates the same event; independent estimators,
    # K combined standard errors.
    system, corridor, ts, is_ = example1_runs()
    mc = fxjax.monte_carlo(system, corridor, 0.0, 40.0, ts=ts, num_paths=10_000,
                           key=jax.random.key(5), crossing="grid")
    assert mc.num_steps == is_.num_steps
    assert 3e-3 < float(is_.p_hit[0]) and float(is_.p_hit[-1]) < 3e-2
    se = np.sqrt(np.asarray(mc.stderr) ** 2 + np.asarray(is_.stderr) ** 2)
    assert np.all(np.abs(np.asarray(mc.p_hit) - np.asarray(is_.p_hit)) <= K * se)


# ---------------------------------------------------------------------------------------
# The ODE hazards on rare events (docs/rare_events.md)
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("s", [1.8, 2.4])
def test_paper_hazard_is_accurate_on_rare_events_of_a_well_damped_plant(s):
    # Example 1, P_hit ~ 1e-5 (s = 1.8) and ~ 3e-9 (s = 2.4). Measured (rare_events.md):
    # the paper's hazard is within 2 % of IS; the grid bias of IS at the default step was
    # < 1 % (dt vs dt / 2). Tolerance: K IS standard errors plus 3 %.
    system, corridor = scaled_example1(s)
    ts = jnp.array([20.0, 30.0, 40.0])
    r = fxjax.importance_sampling(system, corridor, 0.0, 40.0, ts=ts, num_paths=1000,
                                  key=jax.random.key(6))
    ode = fxjax.first_excursion(system, corridor, 0.0, 40.0, ts=ts)
    assert 1e-9 < float(r.p_hit[-1]) < 1e-4
    assert within(ode.p_hit, r.p_hit, r.stderr, extra=0.03 * np.asarray(r.p_hit))


def test_lightly_damped_rare_events_paper_overcounts_clumps_envelope_does_not():
    # ζ = 0.02, |x| < 5 over 50 time units from rest: P_hit ~ 1e-6. Eq. (1) counts every
    # crossing of a clump (paper, Remark 2): measured (rare_events.md) "paper" is 1.3x IS
    # and "envelope" 1.04x. Tolerances: K IS standard errors, plus 10 % for "envelope".
    system, corridor = oscillator(0.02), fxjax.Corridor(-5.0, 5.0)
    r = fxjax.importance_sampling(system, corridor, 0.0, 50.0, num_paths=1000,
                                  key=jax.random.key(7))
    p, se = float(r.p_hit[0]), float(r.stderr[0])
    assert 1e-7 < p < 1e-5
    ts = jnp.array([50.0])
    paper = float(fxjax.first_excursion(system, corridor, 0.0, 50.0, ts=ts).p_hit[0])
    envelope = float(fxjax.first_excursion(system, corridor, 0.0, 50.0, ts=ts,
                                           method="envelope").p_hit[0])
    assert paper > p + K * se
    assert abs(envelope - p) <= K * se + 0.1 * p


# ---------------------------------------------------------------------------------------
# Contracts
# ---------------------------------------------------------------------------------------


def test_results_are_reproducible_from_the_key_and_independent_of_chunk_size():
    system, corridor, ts, a = example1_runs()
    run = functools.partial(fxjax.importance_sampling, system, corridor, 0.0, 40.0, ts=ts,
                            num_paths=1000)
    b = run(key=jax.random.key(4), chunk_size=300)  # 4 chunks, the last one padded
    np.testing.assert_allclose(a.p_hit, b.p_hit, rtol=1e-12)
    np.testing.assert_allclose(a.stderr, b.stderr, rtol=1e-9)
    np.testing.assert_array_equal(a.num_used, b.num_used)
    assert not np.allclose(a.p_hit, run(key=jax.random.key(5)).p_hit, rtol=1e-6)
    assert a.p_hit.dtype == a.stderr.dtype == jnp.float64


def test_float32_system_runs_in_float32_and_agrees_with_float64():
    system32, corridor32 = scaled_example1(1.8, jnp.float32)
    system64, corridor64 = scaled_example1(1.8)
    ts = jnp.array([20.0, 30.0, 40.0])  # the grid of `example1_runs`: shared compilation
    r32 = fxjax.importance_sampling(system32, corridor32, 0.0, 40.0, ts=ts, num_paths=1000,
                                    key=jax.random.key(8))
    r64 = fxjax.importance_sampling(system64, corridor64, 0.0, 40.0, ts=ts, num_paths=1000,
                                    key=jax.random.key(9))
    assert r32.p_hit.dtype == r32.stderr.dtype == jnp.float32
    se = np.hypot(np.asarray(r32.stderr, np.float64), r64.stderr)
    assert 1e-7 < float(r64.p_hit[-1]) < 1e-3
    assert within(np.asarray(r32.p_hit, np.float64), r64.p_hit, se)


def test_bad_inputs_raise_the_same_errors_as_monte_carlo():
    ex = fxjax.examples.example1()
    args = (ex.system, ex.corridor, 0.0, 40.0)
    kw = dict(num_paths=10, key=jax.random.key(0))
    with pytest.raises(ValueError, match="num_paths"):
        fxjax.importance_sampling(*args, **{**kw, "num_paths": 0})
    with pytest.raises(TypeError, match="num_paths"):
        fxjax.importance_sampling(*args, **{**kw, "num_paths": 10.5})
    with pytest.raises(TypeError, match="key"):
        fxjax.importance_sampling(*args, **{**kw, "key": 0})
    with pytest.raises(ValueError, match="dt"):
        fxjax.importance_sampling(*args, **kw, dt=-0.1)
    with pytest.raises(ValueError, match="ts"):
        fxjax.importance_sampling(*args, **kw, ts=jnp.array([0.0, 50.0]))
    with pytest.raises(ValueError, match="cov0"):
        fxjax.importance_sampling(*args, **kw, cov0=jnp.eye(3))
    with pytest.raises(ValueError, match="mean0"):
        fxjax.importance_sampling(*args, **kw, mean0=jnp.zeros(3))
    with pytest.raises(ValueError, match="mean0"):
        fxjax.importance_sampling(*args, **kw, mean0=jnp.array([0.0, jnp.nan, 0.0, 0.0]))
    with pytest.raises(TypeError, match="system"):
        fxjax.importance_sampling("system", ex.corridor, 0.0, 40.0, **kw)
    with pytest.raises(TypeError, match="corridor"):
        fxjax.importance_sampling(ex.system, None, 0.0, 40.0, **kw)
    with pytest.raises(TypeError, match="concrete"):
        jax.jit(lambda t1: fxjax.importance_sampling(ex.system, ex.corridor, 0.0, t1,
                                                     **kw).p_hit)(40.0)
