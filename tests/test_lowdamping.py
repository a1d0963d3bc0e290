"""Clumping-aware hazards (`"vanmarcke"`, `"envelope"`, `"auto"`) and spectral moments.

References: closed forms (Vanmarcke's SDOF bandwidth, Vanmarcke's stationary hazard), scipy
(`solve_continuous_lyapunov`, `quad` of the autocovariance integral, `expm`), a brute-force
numpy grid integration of the envelope criterion, central differences and a small Monte Carlo.
"""

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import fxjax
from fxjax._hazard import HazardInputs, hazard_rate
from fxjax._lowdamping import AutoHazard, EnvelopeHazard, VanmarckeHazard
from fxjax._spectral import sdof_bandwidth, spectral_moments, stationary_covariance

METHODS = ("vanmarcke", "envelope", "auto")
_moments = jax.jit(spectral_moments)


def sdof(zeta, omega=1.0, g=None):
    g = jnp.sqrt(4 * zeta * omega**3) if g is None else g
    A = jnp.array([[0.0, 1.0], [-omega**2, -2.0 * zeta * omega]])
    return fxjax.LinearSystem(A, jnp.array([[0.0], [g]]), jnp.array([1.0, 0.0]))


def inputs_at(system, cov, t=0.0):
    return HazardInputs.from_covariance(jnp.asarray(t), jnp.asarray(cov), system.A(t), system.C)


def walls(lower, upper):
    z = jnp.zeros(())
    return fxjax.WallState(jnp.asarray(lower, float), jnp.asarray(upper, float), z, z)


def from_rest_cov(system, t):
    """`Σ(t)` from rest, by Van Loan's block exponential (scipy)."""
    A = np.asarray(system.A(0.0))
    G = np.asarray(system.G(0.0))
    q = A.shape[0]
    E = scipy.linalg.expm(np.block([[-A, G @ G.T], [np.zeros((q, q)), A.T]]) * t)
    return E[q:, q:].T @ E[:q, q:]


# --------------------------------------------------------------------------------------
# Spectral moments
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("zeta", [0.005, 0.02, 0.1, 0.5, 0.9])
def test_bandwidth_matches_sdof_closed_form(zeta):
    system = sdof(zeta, omega=7.85)
    m = _moments(system.A(0.0), system.G(0.0), system.C)
    assert bool(m.valid)
    # The trapezoid in log u converges like exp(-π²/h), h < 0.25: round-off level.
    np.testing.assert_allclose(m.bandwidth, sdof_bandwidth(zeta), rtol=1e-11)
    np.testing.assert_allclose(m.mean_frequency, 7.85, rtol=1e-12)


def test_bandwidth_of_critically_damped_oscillator_is_the_closed_form_limit():
    # ζ = 1: a defective (repeated) eigenvalue, where an eigendecomposition would fail; the
    # resolvent quadrature does not care. Closed form at ζ = 1 - 1e-8 is within ~1e-8 of it.
    system = sdof(1.0, omega=2.0)
    m = _moments(system.A(0.0), system.G(0.0), system.C)
    assert bool(m.valid)
    np.testing.assert_allclose(m.bandwidth, sdof_bandwidth(1.0 - 1e-8), rtol=1e-6)


def test_lambda1_matches_autocovariance_quadrature_for_three_state_plant():
    # An oscillator driven by first-order filtered noise (not white: no SDOF closed form).
    A = np.array([[0.0, 1.0, 0.0], [-4.0, -0.3, 1.0], [0.0, 0.0, -0.7]])
    G = np.array([[0.0], [0.0], [1.3]])
    C = np.array([1.0, 0.0, 0.0])
    m = _moments(jnp.asarray(A), jnp.asarray(G), jnp.asarray(C))
    cov = scipy.linalg.solve_continuous_lyapunov(A, -G @ G.T)
    r0 = C @ cov @ C
    lam, V = np.linalg.eig(A)  # R(τ) = C V e^{Λτ} V⁻¹ Σ∞ Cᵀ (distinct eigenvalues here)
    left, right = C @ V, np.linalg.solve(V, cov @ C)

    def integrand(tau):
        r = np.real(np.sum(left * np.exp(lam * tau) * right))
        return (r0 - r) / tau**2

    # λ₁ = (2/π) ∫₀^∞ (R(0) - R(τ)) / τ² dτ; quad's own error estimate is ~1e-9.
    head = scipy.integrate.quad(integrand, 1e-9, 60.0, limit=400)[0]
    tail = r0 / 60.0  # R(τ) ≈ 0 beyond τ = 60 (decay rate ≥ 0.15: e^-9 · r0 / 60 left out)
    lambda1 = 2.0 / np.pi * (head + tail)
    np.testing.assert_allclose(m.lambda1, lambda1, rtol=2e-6)
    np.testing.assert_allclose(m.lambda0, r0, rtol=1e-12)
    np.testing.assert_allclose(m.lambda2, (C @ A) @ cov @ (C @ A), rtol=1e-12)


def test_stationary_covariance_matches_scipy_lyapunov():
    A = np.array([[0.0, 1.0, 0.0], [-4.0, -0.3, 1.0], [0.0, 0.0, -0.7]])
    G = np.array([[0.0, 0.1], [0.0, 0.0], [1.3, 0.2]])
    ref = scipy.linalg.solve_continuous_lyapunov(A, -G @ G.T)
    np.testing.assert_allclose(stationary_covariance(jnp.asarray(A), jnp.asarray(G)), ref,
                               rtol=1e-10, atol=1e-14)


def test_unstable_plant_has_no_stationary_moments():
    A = jnp.array([[0.0, 1.0], [-1.0, 0.1]])  # negative damping
    m = _moments(A, jnp.array([[0.0], [1.0]]), jnp.array([1.0, 0.0]))
    assert not bool(m.valid)
    assert float(m.bandwidth) == 1.0


def test_bandwidth_gradient_matches_closed_form():
    G = jnp.array([[0.0], [1.0]])
    C = jnp.array([1.0, 0.0])

    def q(z):
        return spectral_moments(jnp.array([[0.0, 1.0], [-1.0, -2.0 * z]]), G, C).bandwidth

    np.testing.assert_allclose(jax.jit(jax.grad(q))(0.05), jax.grad(sdof_bandwidth)(0.05),
                               rtol=1e-8)


# --------------------------------------------------------------------------------------
# Hazard values: stationary limits, ordering, start from rest
# --------------------------------------------------------------------------------------


def _prepared(hazard, system):
    return functools.partial(hazard, state=hazard.init(system))


@pytest.mark.parametrize("zeta", [0.02, 0.1])
@pytest.mark.parametrize("two_sided", [True, False])
def test_vanmarcke_stationary_limit_matches_vanmarcke_formula(zeta, two_sided):
    system = sdof(zeta)  # σ∞ = 1, ω̄ = 1
    cov = np.diag([1.0, 1.0])
    r = 3.0
    hz = _prepared(VanmarckeHazard(), system)
    w = walls(-r if two_sided else -jnp.inf, r)
    h = hz(inputs_at(system, cov), w)
    q_e = float(sdof_bandwidth(zeta)) ** 1.2
    nu = np.exp(-r * r / 2) / (2 * np.pi)  # Rice upcrossing rate of one level
    c = np.sqrt(np.pi / 2) if two_sided else np.sqrt(2 * np.pi)
    expected = (2 if two_sided else 1) * nu * (1 - np.exp(-c * q_e * r)) / (1 - np.exp(-r * r / 2))
    # Stationary: the envelope growth g vanishes (up to the Lyapunov residual, ~1e-16).
    np.testing.assert_allclose(h, expected, rtol=1e-10)


def test_asymmetric_walls_far_wall_gives_one_sided_factor():
    system = sdof(0.02)
    hz = _prepared(VanmarckeHazard(), system)
    inp = inputs_at(system, np.eye(2))
    one = hz(inp, walls(-jnp.inf, 3.0))
    far = hz(inp, walls(-12.0, 3.0))  # the lower wall's share of crossings is e^-70
    np.testing.assert_allclose(far, one, rtol=1e-12)
    sym = hz(inp, walls(-3.0, 3.0))
    assert sym < 2 * one  # sharing clumps between two walls lowers the per-wall factor


@functools.cache
def _hazard_fn(method):
    @jax.jit
    def fn(system, cov, lower, upper, t):
        hz = fxjax._hazard.resolve_hazard(method)
        return hazard_rate(hz, hz.init(system), system, fxjax.Corridor(lower, upper), t, cov)
    return fn


@jax.jit
def _three_rates(system, cov, d, v):
    """("rice", "vanmarcke", "envelope") at walls `d` moving at `v`."""
    inp = inputs_at(system, cov, 5.0)
    w = fxjax.WallState(d[0], d[1], v[0], v[1])
    hazards = [fxjax.RiceHazard(), VanmarckeHazard(), EnvelopeHazard()]
    return jnp.stack([h(inp, w, h.init(system)) for h in hazards])


@pytest.mark.parametrize("zeta", [0.02, 0.2])
def test_clumping_hazards_between_zero_and_rice_symmetric_asymmetric_moving_walls(zeta):
    # "auto" is a convex combination of the two. Moving walls enter through the exact Rice
    # flux (with the wall velocity); the clump factors use the current positions.
    system = sdof(zeta)
    walls_ = [(-0.5, 0.5), (-2.0, 2.0), (-4.0, 4.0), (-3.5, 2.0), (-1.0, 4.0)]
    for t in [0.3, 7.0, 60.0]:
        cov = jnp.asarray(from_rest_cov(system, t))
        for d in walls_:
            for v in [(0.0, 0.0), (0.5, -0.5), (-0.5, 0.5), (0.3, 0.3)]:
                r = np.asarray(_three_rates(system, cov, jnp.array(d), jnp.array(v)))
                assert np.all(np.isfinite(r)) and np.all(r >= 0), (t, d, v, r)
                assert np.all(r[1:] <= r[0] * (1 + 1e-12)), (t, d, v, r)
    cov = jnp.asarray(from_rest_cov(system, 10.0))
    g = jax.grad(lambda v: _three_rates(system, cov, jnp.array([-2.0, 2.0]), v).sum())(
        jnp.array([0.2, -0.2]))
    assert np.all(np.isfinite(g))


def test_envelope_equals_rice_before_the_look_back_reaches_the_start():
    # From rest, for t - t0 < τ = π the past state is the (deterministic, zero) initial one:
    # every crossing starts a clump.
    system = sdof(0.02)
    for t in [0.5, 1.5, 3.0]:
        cov = jnp.asarray(from_rest_cov(system, t))
        env = _hazard_fn("envelope")(system, cov, -0.2, 0.2, t)
        rice = _hazard_fn("rice")(system, cov, -0.2, 0.2, t)
        # Gauss-Legendre in the probability coordinate is exact for the point mass.
        np.testing.assert_allclose(env, rice, rtol=1e-8)


def _envelope_brute_force(system, cov_now, cov_past, Phi, b, w_bar):
    """Upper-wall qualified rate E[ẏ⁺ 1{a(t-τ) < b} | y = b] p_y(b), by a numpy grid over
    (ẏ, y_past, ẏ_past) with the conditional Gaussian built from the 4-D joint covariance."""
    C = np.asarray(system.C)
    CA = C @ np.asarray(system.A(0.0))
    Mz = np.stack([C, CA / w_bar])
    M_now = np.stack([C, CA])
    S = np.block([[M_now @ cov_now @ M_now.T, M_now @ Phi @ cov_past @ Mz.T],
                  [Mz @ cov_past @ Phi.T @ M_now.T, Mz @ cov_past @ Mz.T]])
    s_y = S[0, 0]
    p_y = np.exp(-0.5 * b * b / s_y) / np.sqrt(2 * np.pi * s_y)
    # (ẏ, z1, z2) | y = b
    mean = S[1:, 0] * b / s_y
    cond = S[1:, 1:] - np.outer(S[1:, 0], S[1:, 0]) / s_y
    sd = np.sqrt(np.diag(cond))
    n = 141
    axes = [np.linspace(mean[i] - 7 * sd[i], mean[i] + 7 * sd[i], n) for i in range(3)]
    v, z1, z2 = np.meshgrid(*axes, indexing="ij")
    d = np.stack([v - mean[0], z1 - mean[1], z2 - mean[2]], -1)
    inv = np.linalg.inv(cond)
    dens = np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, inv, d))
    dens /= np.sqrt((2 * np.pi) ** 3 * np.linalg.det(cond))
    integrand = np.maximum(v, 0.0) * (z1**2 + z2**2 < b * b) * dens
    cell = np.prod([a[1] - a[0] for a in axes])
    return p_y * integrand.sum() * cell


def test_envelope_stationary_rate_matches_brute_force_integration():
    zeta = 0.05
    system = sdof(zeta)
    b = 2.5
    cov = np.asarray(stationary_covariance(system.A(0.0), system.G(0.0)))
    tau = np.pi  # half a mean period, ω̄ = 1
    Phi = scipy.linalg.expm(np.asarray(system.A(0.0)) * tau)
    ref = _envelope_brute_force(system, cov, cov, Phi, b, 1.0)
    hz = _prepared(EnvelopeHazard(), system)
    inp = inputs_at(system, cov)
    w = walls(-jnp.inf, b)
    n = float(jnp.exp(fxjax._gaussian.log_prob_inside(-jnp.inf, b, inp.cov_y)))
    # The grid integral has an indicator (disk) edge: O(grid step) ≈ 1 % error.
    np.testing.assert_allclose(float(hz(inp, w)) * n, ref, rtol=0.02)
    rice = float(fxjax.RiceHazard()(inp, w))
    assert float(hz(inp, w)) < 0.8 * rice  # a real reduction at ζ = 0.05


# --------------------------------------------------------------------------------------
# Solves: finite values and gradients, jit/vmap/grad, batched path, time-varying plants
# --------------------------------------------------------------------------------------

TS = jnp.array([2.0, 10.0, 50.0])


@functools.cache
def _solve_fn(method, forward=False):
    adjoint = diffrax.ForwardMode() if forward else None

    @eqx.filter_jit
    def fn(zeta, level):
        system = sdof(zeta)
        corridor = fxjax.Corridor(-level, level)
        return fxjax.first_excursion(system, corridor, 0.0, 50.0, ts=TS, method=method,
                                     rtol=1e-8, atol=1e-12, adjoint=adjoint).p_hit
    return fn


def test_auto_hazard_gradients_finite_at_singular_start_and_along_build_up():
    # "auto" evaluates both "envelope" and "vanmarcke" (and their gradients) at every time;
    # gradients with respect to the plant through `init` are tested on the solve below.
    system = sdof(0.03)  # w = s u(q) strictly between 0 and 1 once Σ ≠ 0
    hz = AutoHazard()
    state = hz.init(system)

    def rate(level, cov, t):
        return hazard_rate(hz, state, system, fxjax.Corridor(-level, level), t, cov)

    value_and_grad = jax.jit(jax.value_and_grad(rate, argnums=(0, 1)))
    for t in [0.0, 1e-3, 1.0, 5.0, 30.0]:  # t = 0: Σ = 0, the singular start
        cov = jnp.asarray(from_rest_cov(system, t))
        h, (g_level, g_cov) = value_and_grad(2.5, cov, t)
        assert np.isfinite(h) and h >= 0
        assert np.isfinite(g_level) and np.all(np.isfinite(g_cov)), t
    # (vmap: the batched solve below evaluates the hazard vmapped over candidates and nodes.)


def test_solve_gradients_from_singular_start_match_central_difference():
    fn = _solve_fn("vanmarcke", forward=True)
    x = jnp.array([0.05, 2.5])  # (ζ, level)
    direction = jnp.array([1.0, 1.0])
    p, dp = jax.jvp(lambda x: fn(x[0], x[1]), (x,), (direction,))
    assert np.all(np.isfinite(p)) and np.all(np.diff(p) > 0) and np.all(np.isfinite(dp))
    eps = 1e-4
    hi, lo = x + eps * direction, x - eps * direction
    fd = (fn(hi[0], hi[1]) - fn(lo[0], lo[1])) / (2 * eps)
    # Central difference error O(eps²) plus solver noise ~rtol / eps.
    np.testing.assert_allclose(dp, fd, rtol=1e-3)


def test_batched_path_agrees_with_joint_solve():
    system = sdof(0.05)
    levels = jnp.array([2.5, 3.0])
    batch = fxjax.first_excursion_batch(system, lambda k: fxjax.Corridor(-k, k), levels, 0.0,
                                        50.0, ts=TS, method="auto")
    joint = [_solve_fn("auto")(0.05, k) for k in levels]
    # Quadrature of the batched path vs adaptive joint solve (rtol 1e-8).
    np.testing.assert_allclose(batch.p_hit, np.stack(joint), rtol=2e-5, atol=1e-9)


def test_time_varying_plant_uses_frozen_time_moments():
    # The same constant plant given as a callable: frozen-time moments equal stationary ones.
    const = sdof(0.05)
    A = const.A(0.0)
    tv = fxjax.LinearSystem(lambda t: A + 0.0 * t, const.G(0.0), const.C)
    assert not tv.time_invariant
    corridor = fxjax.Corridor(-2.5, 2.5)
    ts = TS
    a = _solve_fn("vanmarcke", forward=True)(0.05, 2.5)
    b = fxjax.first_excursion(tv, corridor, 0.0, 50.0, ts=TS, method="vanmarcke", rtol=1e-8,
                              atol=1e-12)
    np.testing.assert_allclose(b.p_hit, a, rtol=1e-6)
    with pytest.raises(ValueError, match="time-invariant"):
        fxjax.first_excursion(tv, corridor, 0.0, 50.0, ts=ts, method="envelope")


def test_auto_on_well_damped_time_varying_example2_equals_rice():
    # Example 2: ζ ≈ 0.46-0.91, frozen-time q(t) > 0.3, so u(q) = 0: no clumping correction
    # ("rice" takes the envelope's place for a time-varying plant; "rice" = "paper" for fixed
    # walls).
    ex = fxjax.examples.example2()
    auto = AutoHazard()
    rice = fxjax.RiceHazard()

    @jax.jit
    def rates(t, cov):
        state = auto.init(ex.system)
        return (hazard_rate(auto, state, ex.system, ex.corridor, t, cov),
                hazard_rate(rice, None, ex.system, ex.corridor, t, cov),
                auto.weight(inputs_at(ex.system, cov, t), state))

    cov = jnp.array([[0.02, 0.0], [0.0, 2e-4]])  # any covariance: the weight is what matters
    for t in [5.0, 40.0, 75.0]:
        h_auto, h_rice, w = rates(t, cov)
        assert float(w) == 0.0
        np.testing.assert_allclose(h_auto, h_rice, rtol=1e-12)
        assert float(h_rice) > 0


# --------------------------------------------------------------------------------------
# Agreement with Monte Carlo
# --------------------------------------------------------------------------------------


def test_auto_agrees_with_small_monte_carlo_and_paper_does_not():
    zeta, level = 0.05, 2.5
    mc = fxjax.monte_carlo(sdof(zeta), fxjax.Corridor(-level, level), 0.0, 50.0,
                           ts=jnp.array([50.0]), num_paths=4000, key=jax.random.key(7),
                           chunk_size=4000)
    p_mc, se = float(mc.p_hit[-1]), float(mc.stderr[-1])

    def p(method):
        return float(_solve_fn(method)(zeta, level)[-1])

    # 3 MC standard errors plus the model error published for each method in
    # benchmarks/results/low_damping.md (worst over the goal cases, rounded up).
    assert abs(p("auto") - p_mc) < 3 * se + 0.15 * p_mc
    # Eq. (1) is ~+75 % off here: the tolerance discriminates.
    assert abs(p("paper") - p_mc) > 3 * se + 0.15 * p_mc
