"""The core solve against independent references: a plain scipy transcription of the paper
(`tests/reference.py`), closed forms, and the truncated-Gaussian gate evolution of Section 3.1."""

import functools

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from scipy import integrate
from scipy.stats import norm

import fxjax
from fxjax._first_excursion import _solve
from fxjax._quadrature._engine import solve_single
from reference import central_difference, hazard_paper, reference_p_hit

EX1 = fxjax.examples.example1()
EX2 = fxjax.examples.example2()
TWO_PI = 2 * np.pi
TIGHT = dict(solver=diffrax.Dopri8(), rtol=1e-11, atol=1e-14)


def ex1_walls(t):
    """Eq. (11) and its derivative, written out by hand."""
    return (-0.55 + 0.03 * np.sin(TWO_PI * t / 25), 0.60 - 0.05 * np.sin(TWO_PI * t / 40),
            0.03 * TWO_PI / 25 * np.cos(TWO_PI * t / 25),
            -0.05 * TWO_PI / 40 * np.cos(TWO_PI * t / 40))


def ex1_A(t):
    return np.asarray(EX1.system.A(0.0))


def ex1_G(t):
    return np.asarray(EX1.system.G(0.0))


def ex2_A(t):  # Eq. (12), by hand
    m = 120 - 0.9 * t
    return np.array([[0.0, 1.0], [-1.0 / m, -10.0 / m]])


def ex2_G(t):
    return np.array([[0.0], [0.0125]])


TS1 = np.linspace(0.0, 40.0, 9)
TS2 = np.linspace(0.0, 100.0, 11)


@functools.cache
def ref_ex1():
    return reference_p_hit(ex1_A, ex1_G, np.asarray(EX1.system.C), ex1_walls, 0.0, 40.0, TS1)


def stationary_cov(A, G):
    return scipy.linalg.solve_continuous_lyapunov(A, -G @ G.T)


def corridor_ex1(lower=-0.55, upper=0.60, lower_amp=0.03, upper_amp=-0.05, **kwargs):
    """Corridors of the form of Eq. (11). Every Example-1 test builds its walls this way (fixed
    walls as zero amplitude), so they share one pytree structure and hence one compilation of
    the solve (`first_excursion` caches compilations by structure, not by value)."""
    return fxjax.Corridor(fxjax.SinusoidWall(lower, lower_amp, 25.0),
                          fxjax.SinusoidWall(upper, upper_amp, 40.0), **kwargs)


def solve_ex1(corridor, ts=TS1, cov0=None, method="paper", **kwargs):
    return fxjax.first_excursion(EX1.system, corridor, 0.0, 40.0, ts=ts, cov0=cov0,
                                 method=method, **kwargs)


ZERO4 = jnp.zeros((4, 4))


# --------------------------------------------------------------------------- references


def test_example1_matches_scipy_reference_tight():
    sol = solve_ex1(corridor_ex1(), **TIGHT)
    np.testing.assert_allclose(sol.p_hit, ref_ex1(), atol=1e-9, rtol=0)


def test_example1_defaults_accurate_to_1e6():
    sol = fxjax.first_excursion(EX1.system, EX1.corridor, 0.0, 40.0, ts=TS1)
    np.testing.assert_allclose(sol.p_hit, ref_ex1(), atol=1e-7, rtol=0)
    np.testing.assert_array_equal(sol.p_hit, solve_ex1(corridor_ex1()).p_hit)
    assert 0.05 < float(sol.p_hit[-1]) < 0.055  # Fig. 2: P_hit(40) ≈ 0.052


def test_example2_matches_scipy_reference_and_freezes_after_removal():
    def walls(t):
        return (-0.5, 0.5, 0.0, 0.0) if t < 80 else (-np.inf, np.inf, 0.0, 0.0)

    ref = reference_p_hit(ex2_A, ex2_G, np.array([1.0, 0.0]), walls, 0.0, 100.0, TS2)
    sol = fxjax.first_excursion(EX2.system, EX2.corridor, 0.0, 100.0, ts=TS2, **TIGHT)
    np.testing.assert_allclose(sol.p_hit, ref, atol=1e-9, rtol=0)
    default = fxjax.first_excursion(EX2.system, EX2.corridor, 0.0, 100.0, ts=TS2)
    np.testing.assert_allclose(default.p_hit, ref, atol=1e-7, rtol=0)
    # Removal at t = 80 (Remark 1): no further losses, exactly.
    after = TS2 >= 80
    assert np.all(np.asarray(sol.p_hit)[after] == np.asarray(sol.p_hit)[after][0])


def test_switch_on_starts_at_n_and_matches_reference():
    t_on = 10.0
    ts = np.array([0.0, 5.0, 10.0, 20.0, 40.0])
    corridor = corridor_ex1(t_on=t_on)
    ref = reference_p_hit(ex1_A, ex1_G, np.asarray(EX1.system.C), ex1_walls, 0.0, 40.0, ts,
                          t_on=t_on)
    sol = solve_ex1(corridor, ts=ts, **TIGHT)
    np.testing.assert_allclose(sol.p_hit, ref, atol=1e-9, rtol=0)
    assert np.all(np.asarray(sol.p_hit)[:2] == 0.0)
    # Right-continuous: at exactly t_on, P_hit is already 1 - n(t_on), from Σ(t_on).
    cov_y = float(sol.cov_y[2])
    dl, du, _, _ = ex1_walls(t_on)
    n = norm.cdf(du / np.sqrt(cov_y)) - norm.cdf(dl / np.sqrt(cov_y))
    np.testing.assert_allclose(float(sol.p_hit[2]), 1 - n, rtol=1e-10)
    assert float(sol.p_hit[2]) > 1e-6


def test_single_wall_removal_matches_reference():
    corridor = corridor_ex1(t_off_lower=15.0)

    def walls(t):
        dl, du, vl, vu = ex1_walls(t)
        return (-np.inf, du, 0.0, vu) if t >= 15.0 else (dl, du, vl, vu)

    ref = reference_p_hit(ex1_A, ex1_G, np.asarray(EX1.system.C), walls, 0.0, 40.0, TS1)
    sol = solve_ex1(corridor, **TIGHT)
    np.testing.assert_allclose(sol.p_hit, ref, atol=1e-9, rtol=0)
    # Still losing through the upper wall after the lower one is gone.
    assert float(sol.p_hit[-1]) > float(sol.p_hit[4]) + 1e-3


def test_one_sided_wall_matches_reference():
    corridor = corridor_ex1(lower=-jnp.inf, lower_amp=0.0)

    def walls(t):
        _, du, _, vu = ex1_walls(t)
        return -np.inf, du, 0.0, vu

    ref = reference_p_hit(ex1_A, ex1_G, np.asarray(EX1.system.C), walls, 0.0, 40.0, TS1)
    sol = solve_ex1(corridor)
    np.testing.assert_allclose(sol.p_hit, ref, atol=1e-7, rtol=0)
    both = solve_ex1(corridor_ex1())
    assert np.all(np.asarray(sol.p_hit) <= np.asarray(both.p_hit) + 1e-12)


# --------------------------------------------------------------------------- limits


def test_fixed_walls_paper_equals_rice():
    corridor = corridor_ex1(-0.4, 0.45, 0.0, 0.0)
    paper = solve_ex1(corridor, method="paper")
    rice = solve_ex1(corridor, method="rice")
    np.testing.assert_allclose(paper.log_reliability, rice.log_reliability, rtol=1e-12,
                               atol=1e-15)


def test_rice_differs_from_paper_only_at_second_order_in_wall_speed():
    # The paper's C1 + C3 is the first-order expansion of the Rice flux in ḋ: the
    # difference must shrink like the square of the wall speed.
    def gap(amplitude):
        corridor = corridor_ex1(-0.5, 0.5, amplitude, amplitude)
        p = solve_ex1(corridor, method="paper").p_hit[-1]
        r = solve_ex1(corridor, method="rice").p_hit[-1]
        return abs(float(r - p))

    g1, g2 = gap(0.04), gap(0.02)
    assert g1 > 0
    np.testing.assert_allclose(g1 / g2, 4.0, rtol=0.15)


def test_zero_noise_after_switch_on_keeps_p_hit_at_one_minus_n():
    # Nothing moves (A = 0, G = 0): the only loss is the truncation at switch-on.
    system = fxjax.LinearSystem(jnp.zeros((2, 2)), jnp.zeros((2, 1)), jnp.array([1.0, 0.0]))
    cov0 = jnp.diag(jnp.array([0.25, 0.0]))
    corridor = fxjax.Corridor(-0.3, 0.6, t_on=1.0)
    ts = jnp.array([0.0, 0.5, 1.0, 2.0, 5.0])
    sol = fxjax.first_excursion(system, corridor, 0.0, 5.0, ts=ts, cov0=cov0)
    n = norm.cdf(0.6 / 0.5) - norm.cdf(-0.3 / 0.5)
    np.testing.assert_allclose(sol.p_hit, [0, 0, 1 - n, 1 - n, 1 - n], rtol=1e-12, atol=0)


def test_far_walls_p_hit_vanishes_but_stays_positive_and_exact():
    # Stationary start, fixed walls: Σ constant, hazard constant, so
    # log P_a(t) = log n - C t exactly, with C from the reference transcription of Eq. (1).
    A = np.asarray(EX1.system.A(0.0))
    G = np.asarray(EX1.system.G(0.0))
    cov_inf = stationary_cov(A, G)
    sigma = np.sqrt(cov_inf[2, 2])
    for k in (6.0, 8.0):
        d = k * sigma
        rate = hazard_paper(cov_inf, A, np.asarray(EX1.system.C), -d, d, 0.0, 0.0)
        log_n = np.log1p(-2 * norm.cdf(-k))
        expected = -np.expm1(log_n - rate * np.asarray(TS1))
        sol = solve_ex1(corridor_ex1(-d, d, 0.0, 0.0), cov0=jnp.asarray(cov_inf))
        np.testing.assert_allclose(sol.p_hit, expected, rtol=1e-6)
        assert float(sol.p_hit[-1]) > 0
    assert 1e-16 < expected[-1] < 1e-9  # k = 8: P_hit ~ 1e-13 is resolved, not rounded to 0


def test_stationary_start_has_constant_hazard():
    A = np.asarray(EX1.system.A(0.0))
    cov_inf = stationary_cov(A, np.asarray(EX1.system.G(0.0)))
    sol = solve_ex1(corridor_ex1(-0.1, 0.12, 0.0, 0.0), cov0=jnp.asarray(cov_inf))
    np.testing.assert_allclose(sol.cov_y, cov_inf[2, 2], rtol=1e-7)
    log_rel = np.asarray(sol.log_reliability)
    slopes = np.diff(log_rel) / np.diff(TS1)
    np.testing.assert_allclose(slopes, slopes[0], rtol=1e-6)


def test_hazard_matches_truncated_gaussian_gate_evolution():
    """Section 3.1 (Eq. 13-18), checked numerically: truncate the exact Gaussian of y(t) to the
    corridor at a gate, evolve the exact joint Gaussian of (y(t), y(t+Δt)) for a small Δt, and
    compare the fraction lost by t + Δt (with the walls moved to t + Δt) divided by Δt with the
    hazard. The gate loss is C Δt + O(Δt²): Richardson extrapolation over Δt, 2Δt removes the
    first-order error."""
    A = np.asarray(EX1.system.A(0.0))
    G = np.asarray(EX1.system.G(0.0))
    C = np.asarray(EX1.system.C)
    cov = scipy.linalg.expm(A * 6.0) @ stationary_cov(A, G) @ scipy.linalg.expm(A * 6.0).T
    cov = cov + 0.5 * stationary_cov(A, G)  # a generic, non-stationary Σ
    dl, du, vl, vu = -0.1, 0.12, 0.006, -0.004  # moving walls

    def loss_rate(dt):
        # Exact covariance of (x(t), x(t+dt)) by Van Loan for the noise over [t, t+dt].
        q = len(C)
        M = np.block([[-A, G @ G.T], [np.zeros((q, q)), A.T]]) * dt
        E = scipy.linalg.expm(M)
        Phi = E[q:, q:].T
        Q = Phi @ E[:q, q:]
        s_yy = C @ cov @ C
        s_y1y = C @ Phi @ cov @ C
        s_11 = C @ (Phi @ cov @ Phi.T + Q) @ C
        mean_slope = s_y1y / s_yy
        cond_sd = np.sqrt(s_11 - s_y1y**2 / s_yy)
        n = norm.cdf(du / np.sqrt(s_yy)) - norm.cdf(dl / np.sqrt(s_yy))
        lo1, up1 = dl + vl * dt, du + vu * dt

        def integrand(y):
            m = mean_slope * y
            out = norm.cdf((lo1 - m) / cond_sd) + norm.sf((up1 - m) / cond_sd)
            return norm.pdf(y, scale=np.sqrt(s_yy)) / n * out

        pts = [dl, dl + 1e-4, du - 1e-4, du]
        lost, _ = integrate.quad(integrand, dl, du, points=pts[1:3], epsabs=1e-16,
                                 epsrel=1e-12, limit=400)
        return lost / dt

    dt = 2e-3
    gate = 2 * loss_rate(dt) - loss_rate(2 * dt)
    walls = fxjax.WallState(*map(jnp.asarray, (dl, du, vl, vu)))
    inputs = fxjax.HazardInputs.from_covariance(0.0, jnp.asarray(cov), jnp.asarray(A),
                                                jnp.asarray(C))
    rice = float(fxjax.RiceHazard()(inputs, walls))
    paper = float(fxjax.PaperHazard()(inputs, walls))
    # The Rice flux is exact for the truncated Gaussian: agreement to the extrapolation error.
    np.testing.assert_allclose(rice, gate, rtol=2e-3)
    # The paper's Eq. (1) linearises in ḋ: off by O(ḋ²), here still within 2 %.
    np.testing.assert_allclose(paper, gate, rtol=2e-2)
    # And the library's Eq. (1) equals the plain transcription of the paper.
    np.testing.assert_allclose(paper, hazard_paper(cov, A, C, dl, du, vl, vu), rtol=1e-10)


def test_hazard_is_zero_and_finite_at_singular_start():
    inputs = fxjax.HazardInputs.from_covariance(0.0, ZERO4, jnp.asarray(EX1.system.A(0.0)),
                                                EX1.system.C)
    walls = EX1.corridor.walls_at(0.0)
    for hazard in (fxjax.PaperHazard(), fxjax.RiceHazard()):
        value, grad = jax.value_and_grad(lambda c: hazard(
            fxjax.HazardInputs.from_covariance(0.0, c, inputs.A, inputs.C), walls))(ZERO4)
        assert float(value) == 0.0
        assert np.all(np.isfinite(np.asarray(grad)))


# --------------------------------------------------------------------------- transforms


def make_ex1_corridor(params):
    return corridor_ex1(*params)


P0 = jnp.array([-0.55, 0.60, 0.03, -0.05])


def test_vmap_over_corridors_equals_loop():
    params = P0 + jnp.array([[0.0, 0.0, 0.0, 0.0], [0.05, -0.1, 0.01, 0.02],
                             [-0.1, 0.05, -0.02, 0.0]])
    batched = jax.vmap(lambda p: solve_ex1(make_ex1_corridor(p)).p_hit)(params)
    loop = np.stack([np.asarray(solve_ex1(make_ex1_corridor(p)).p_hit) for p in params])
    np.testing.assert_allclose(batched, loop, rtol=1e-7, atol=1e-12)


def test_vmap_over_plants_equals_loop():
    def solve_plant(b):
        system = fxjax.LinearSystem(
            fxjax.examples.MassVaryingOscillator(jnp.asarray(120.0), jnp.asarray(0.9), b,
                                                 jnp.asarray(1.0)),
            EX2.system.G, EX2.system.C)
        return fxjax.first_excursion(system, EX2.corridor, 0.0, 100.0, ts=TS2).p_hit

    bs = jnp.array([8.0, 10.0, 14.0])
    np.testing.assert_allclose(jax.vmap(solve_plant)(bs),
                               np.stack([solve_plant(b) for b in bs]), rtol=1e-7, atol=1e-12)


@functools.partial(jax.jit, static_argnames=("method",))
def log_cost_ex1(cov0, params, method="paper"):
    """log J of Example 1's plant from `cov0` (zero: the singular start) for walls `params`."""
    sol = solve_ex1(make_ex1_corridor(params), ts=jnp.array([40.0]), cov0=cov0, method=method,
                    engine="joint", rtol=1e-10, atol=1e-13)
    return fxjax.risk_cost(sol, log=True)


grad_log_cost_ex1 = jax.jit(jax.grad(log_cost_ex1, argnums=(0, 1)),
                            static_argnames=("method",))


def test_gradient_wrt_walls_matches_central_difference_from_singular_start():
    # (The primal is compiled apart from the gradient: 8 evaluations of a tight reverse-mode
    # solve cost more than that compile; measured.)
    g_cov, grad = grad_log_cost_ex1(ZERO4, P0)
    h = 1e-5
    fd = np.array([(float(log_cost_ex1(ZERO4, P0.at[i].add(h)))
                    - float(log_cost_ex1(ZERO4, P0.at[i].add(-h)))) / (2 * h) for i in range(4)])
    # Central differences: O(h²) ≈ 1e-10 truncation plus solver noise ~1e-12 / h.
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(fd) > 1e-3)
    assert np.all(np.isfinite(np.asarray(g_cov)))


def test_gradients_finite_at_singular_start_for_rice():
    g_cov, g_p = grad_log_cost_ex1(ZERO4, P0, method="rice")
    assert np.all(np.isfinite(np.asarray(g_cov)))
    assert np.all(np.isfinite(np.asarray(g_p))) and np.all(np.asarray(g_p) != 0)


def test_gradient_wrt_plant_matches_central_difference():
    def log_cost(theta):
        b, k = theta
        system = fxjax.LinearSystem(
            fxjax.examples.MassVaryingOscillator(jnp.asarray(120.0), jnp.asarray(0.9), b, k),
            EX2.system.G, EX2.system.C)
        sol = fxjax.first_excursion(system, EX2.corridor, 0.0, 100.0, ts=jnp.array([100.0]),
                                    rtol=1e-10, atol=1e-13)
        return fxjax.risk_cost(sol, log=True)

    theta = jnp.array([10.0, 1.0])
    # One compiled program: the differences take its value output (the same operations).
    value_and_grad = jax.jit(jax.value_and_grad(log_cost))
    _, grad = value_and_grad(theta)
    fd = central_difference(lambda x: value_and_grad(x)[0], theta, 1e-5)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)


def test_new_values_of_the_same_shapes_reuse_the_compiled_solve():
    def run(amp, t1, t_on, cov_scale, num_ts=TS1.shape[0]):
        corridor = fxjax.Corridor(fxjax.SinusoidWall(-0.55, amp, 25.0),
                                  fxjax.SinusoidWall(0.6, -0.05, 40.0), t_on=t_on)
        fxjax.first_excursion(EX1.system, corridor, 0.0, t1,
                              ts=jnp.linspace(0.0, t1, num_ts), cov0=cov_scale * jnp.eye(4))
        # The default engine (quadrature) and the joint solve: whichever ran, no retrace.
        return _solve.cache_size() + solve_single._cached._cache_size()

    first = run(0.01, 40.0, 1.0, 1e-4)
    assert run(0.02, 39.0, 2.0, 2e-4) == first
    assert run(0.03, 38.0, 0.5, 3e-4) == first
    # The count does see a new compilation: a different number of report times.
    assert run(0.03, 38.0, 0.5, 0.0, num_ts=7) == first + 1


# --------------------------------------------------------------------------- cost, dtype


def test_risk_cost_is_log_space_exact():
    T = 40.0
    for p in (1e-12, 1e-3, 0.5, 1 - 1e-9):
        np.testing.assert_allclose(float(fxjax.risk_cost(T, p_hit=p)), T / (1 - p), rtol=1e-6)
    # From a solution: J = T / P_a(T).
    sol = solve_ex1(corridor_ex1())
    np.testing.assert_allclose(float(fxjax.risk_cost(sol)),
                               40.0 / float(sol.reliability[-1]), rtol=1e-12)
    # Huge P_hit: finite in log form.
    assert np.isfinite(float(fxjax.risk_cost(T, jnp.asarray(-800.0), log=True)))


def test_float32_is_finite_and_close_to_float64():
    ex32 = fxjax.examples.example1(jnp.float32)
    sol = fxjax.first_excursion(ex32.system, ex32.corridor, 0.0, 40.0, ts=TS1)
    assert sol.p_hit.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(sol.p_hit)))
    # At its default tolerances (1e-5, 1e-8) float32 gives P_hit to ~2e-8 absolute here
    # (docs/accuracy.md): allow 1e-6, float32's resolution of log P_a ~ 0.05 times a few eps.
    np.testing.assert_allclose(np.asarray(sol.p_hit, np.float64), ref_ex1(), atol=1e-6, rtol=0)
    assert int(sol.stats["num_steps"]) < 60


def test_p_hit_is_not_rounded_for_tiny_values():
    # Early in Example 1's build-up from rest P_hit is ~3e-11: the log-survival form keeps it
    # to the adaptive solver's relative accuracy (reference: the same solve at tight
    # tolerances). The quadrature engine (the default) keeps it positive, to its absolute
    # accuracy: Gauss-Legendre panels of fixed width integrate a hazard rising like
    # exp(-c/t³) to ~1e-11 absolute on this plant (not relative, at 3e-11).
    ts = jnp.linspace(0.0, 4.0, 9)
    corridor = corridor_ex1(-0.3, 0.3, 0.0, 0.0)
    sol = solve_ex1(corridor, ts=ts, engine="joint")
    tight = solve_ex1(corridor, ts=ts, **TIGHT)
    p, p_tight = np.asarray(sol.p_hit), np.asarray(tight.p_hit)
    assert p[0] == 0.0 and 1e-12 < p[4] < 1e-9  # t = 2
    np.testing.assert_allclose(p[4:], p_tight[4:], rtol=1e-3)
    quad = np.asarray(solve_ex1(corridor, ts=ts).p_hit)
    assert quad[0] == 0.0 and np.all(quad[4:] > 0.0)
    np.testing.assert_allclose(quad, p_tight, rtol=1e-3, atol=1e-10)
