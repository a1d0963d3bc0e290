"""Clumping-aware hazards (`"vanmarcke"`, `"envelope"`, `"lookback"`, `"depletion"`, `"auto"`)
and spectral moments.

References: closed forms (Vanmarcke's SDOF bandwidth, Vanmarcke's stationary hazard), scipy
(`solve_continuous_lyapunov`, `quad` of the autocovariance integral, `expm`), a brute-force
numpy grid integration of the envelope criterion, central differences and a small Monte Carlo.
"""

import functools
import importlib.util
import pathlib

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import fxjax
from fxjax import DepletionHazard, EnvelopeHazard, LookbackHazard, VanmarckeHazard
from fxjax._hazards import HazardInputs, hazard_rate
from fxjax._hazards._lookback import _opportunity_lags
from fxjax._spectral import sdof_bandwidth, spectral_moments, stationary_covariance

METHODS = ("vanmarcke", "envelope", "lookback", "depletion", "auto")
_moments = jax.jit(spectral_moments)
_ROOT = pathlib.Path(__file__).parents[1]


def _benchmark():
    """`benchmarks/low_damping_accuracy.py` (its plants and rows: one definition of each)."""
    spec = importlib.util.spec_from_file_location(
        "low_damping_accuracy", _ROOT / "benchmarks" / "low_damping_accuracy.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_BENCH = _benchmark()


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


# Test time: hazards are evaluated through these two compiled functions (one program per
# hazard and plant structure, shared by every test). Eagerly, `init` (spectral moments, look-back
# lags, the chain's kernel) runs op by op and costs tens of seconds per hazard; inside every
# test's own jitted function it would be compiled again each time. Python scalars must be passed
# as arrays (`eqx.filter_jit` makes them static: one compile per value).


@eqx.filter_jit
def _init(hazard, system):
    """`hazard.init(system)`, compiled."""
    return hazard.init(system)


@eqx.filter_jit
def _call(hazard, inputs, w, state):
    """`hazard(inputs, w, state)`, compiled."""
    return hazard(inputs, w, state)


def _bound(hazard, system):
    """`hazard` with its plant constants bound: `f(inputs, walls)`."""
    state = _init(hazard, system)
    return lambda inputs, w: _call(hazard, inputs, w, state)


@pytest.mark.parametrize("zeta", [0.02, 0.1])
@pytest.mark.parametrize("two_sided", [True, False])
def test_vanmarcke_stationary_limit_matches_vanmarcke_formula(zeta, two_sided):
    system = sdof(zeta)  # σ∞ = 1, ω̄ = 1
    cov = np.diag([1.0, 1.0])
    r = 3.0
    hz = _bound(VanmarckeHazard(), system)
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
    hz = _bound(VanmarckeHazard(), system)
    inp = inputs_at(system, np.eye(2))
    one = hz(inp, walls(-jnp.inf, 3.0))
    far = hz(inp, walls(-12.0, 3.0))  # the lower wall's share of crossings is e^-70
    np.testing.assert_allclose(far, one, rtol=1e-12)
    sym = hz(inp, walls(-3.0, 3.0))
    assert sym < 2 * one  # sharing clumps between two walls lowers the per-wall factor


def _hazard_fn(method, system):
    """`f(cov, lower, upper, t)`: the hazard `method` of `system` at `Σ(t) = cov`."""
    hz = fxjax._hazards.resolve_hazard(method)
    state = _init(hz, system)
    return lambda cov, lower, upper, t: _rate(hz, state, system, *(
        jnp.asarray(x, float) for x in (lower, upper, t)), cov)


@eqx.filter_jit
def _rate(hazard, state, system, lower, upper, t, cov):
    return hazard_rate(hazard, state, system, fxjax.Corridor(lower, upper), t, cov)


CLUMP_HAZARDS = (fxjax.RiceHazard(), VanmarckeHazard(), EnvelopeHazard(), LookbackHazard(),
                 DepletionHazard())


@eqx.filter_jit
def _three_rates(states, system, cov, d, v):
    """("rice", "vanmarcke", "envelope", "lookback", "depletion") at walls `d` moving at `v`
    (`"depletion"` with the start 5 back: `t0 = 0`), `states` their `init`s; and the gradient
    of their sum in `v` (one compiled program for both)."""
    inp = HazardInputs.from_covariance(jnp.asarray(5.0), cov, system.A(5.0), system.C,
                                       jnp.asarray(0.0))

    def rates(v):
        w = fxjax.WallState(d[0], d[1], v[0], v[1])
        return jnp.stack([h(inp, w, s) for h, s in zip(CLUMP_HAZARDS, states)])

    r, pullback = jax.vjp(rates, v)
    return r, pullback(jnp.ones_like(r))[0]


@pytest.mark.parametrize("zeta", [0.02, 0.2])
def test_clumping_hazards_between_zero_and_rice_symmetric_asymmetric_moving_walls(zeta):
    # ("auto" is "depletion".) Moving walls enter through the exact Rice
    # flux (with the wall velocity); the clump factors use the current positions.
    system = sdof(zeta)
    states = tuple(_init(h, system) for h in CLUMP_HAZARDS)
    walls_ = [(-0.5, 0.5), (-2.0, 2.0), (-4.0, 4.0), (-3.5, 2.0), (-1.0, 4.0), (-np.inf, 2.5)]
    for t in [0.3, 7.0, 60.0]:
        cov = jnp.asarray(from_rest_cov(system, t))
        for d in walls_:
            for v in [(0.0, 0.0), (0.5, -0.5), (0.3, 0.3)]:
                r = np.asarray(_three_rates(states, system, cov, jnp.array(d), jnp.array(v))[0])
                assert np.all(np.isfinite(r)) and np.all(r >= 0), (t, d, v, r)
                assert np.all(r[1:] <= r[0] * (1 + 1e-12)), (t, d, v, r)
                assert r[4] <= r[3] * (1 + 1e-12), (t, d, v, r)  # depletion ≤ lookback
    cov = jnp.asarray(from_rest_cov(system, 10.0))
    _, g = _three_rates(states, system, cov, jnp.array([-2.0, 2.0]), jnp.array([0.2, -0.2]))
    assert np.all(np.isfinite(g))


@pytest.mark.parametrize("method", ["envelope", "lookback"])
def test_look_backs_equal_rice_before_the_look_back_reaches_the_start(method):
    # From rest, for t - t0 < τ = π the past state is the (deterministic, zero) initial one:
    # every crossing starts a clump.
    system = sdof(0.02)
    look_back, rice_ = _hazard_fn(method, system), _hazard_fn("rice", system)
    for t in [0.5, 1.5, 3.0]:
        cov = jnp.asarray(from_rest_cov(system, t))
        env = look_back(cov, -0.2, 0.2, t)
        rice = rice_(cov, -0.2, 0.2, t)
        # Exact for the point mass (Gauss-Legendre in the probability coordinate; radial).
        np.testing.assert_allclose(env, rice, rtol=1e-8)


_lags = eqx.filter_jit(_opportunity_lags)


def test_lookback_lags_one_mode_and_two_far_modes():
    # One light mode: the opposite extreme half a period back, the same one a period back.
    system = sdof(0.02, omega=2.0)
    A, G = system.A(0.0), system.G(0.0)
    m = _moments(A, G, system.C)
    T = 2 * np.pi / float(m.centroid_frequency)
    tau_o, tau_s = (float(x) for x in _lags(A, G, system.C, m))
    step = 2.5 * T / 63  # the grid
    assert tau_o == pytest.approx(0.5 * T, abs=1e-12)
    assert tau_s == pytest.approx(2 * np.pi / 2.0, abs=step)
    # Two far modes (1, 3): the modes realign (anti-phase) after π and (in phase) after 2π;
    # half the mean period (π/2) would sample a beat minimum of the envelope.
    A = np.zeros((4, 4))
    A[0, 1] = A[2, 3] = 1.0
    A[1, 0], A[1, 1], A[3, 2], A[3, 3] = -1.0, -0.04, -9.0, -0.12
    G = np.zeros((4, 2))
    G[1, 0], G[3, 1] = np.sqrt(0.5 * 0.08), np.sqrt(0.5 * 4 * 0.02 * 27)
    C = np.array([1.0, 0.0, 1.0, 0.0])
    m = _moments(A, G, C)
    tau_o, tau_s = (float(x) for x in _lags(jnp.asarray(A), jnp.asarray(G), jnp.asarray(C),
                                            m))
    T = 2 * np.pi / float(m.centroid_frequency)
    step = 2.5 * T / 63
    assert tau_o == pytest.approx(np.pi, abs=step) and tau_s == pytest.approx(2 * np.pi, abs=step)


def test_lookback_radial_disk_close_to_quadrature():
    # The closed-form disk probability against the 2-D Gauss-Legendre one (16 nodes), and
    # the 3 Gauss-Laguerre speed nodes against 12, on the build-up and in stationarity.
    system = sdof(0.02)
    fine = LookbackHazard(radial=False, num_velocity_nodes=12, num_position_nodes=16)
    coarse = LookbackHazard()
    coarse_rate, fine_rate = _bound(coarse, system), _bound(fine, system)
    for t in [8.0, 20.0, 200.0]:
        cov = jnp.asarray(from_rest_cov(system, t))
        for d in [(-2.5, 2.5), (-3.5, 2.0), (-np.inf, 3.0)]:
            inp = inputs_at(system, cov, t)
            w = walls(*d)
            a = float(coarse_rate(inp, w))
            b = float(fine_rate(inp, w))
            np.testing.assert_allclose(a, b, rtol=0.03)


def _hilbert_reference(A, G, C):
    """`Cov(x, ŷ) = (1/π)[Σ∞ log(-Aᵀ) - log(-A) Σ∞]Cᵀ` with scipy's `logm` and Lyapunov
    solver (an independent route to `SpectralMoments.hilbert`), and `ℓ = Σ∞⁻¹ Cov(x, ŷ)`."""
    cov = scipy.linalg.solve_continuous_lyapunov(A, -G @ G.T)
    log = np.real(scipy.linalg.logm(-A))
    h = (cov @ log.T - log @ cov) @ C / np.pi
    return h, np.linalg.solve(cov, h), cov


def test_hilbert_cross_covariance_matches_scipy_logm_for_two_mode_plant():
    A = np.zeros((4, 4))
    A[0, 1] = A[2, 3] = 1.0
    A[1, :2] = [-1.0, -0.04]
    A[3, 2:] = [-9.0, -0.3]
    G = np.zeros((4, 2))
    G[1, 0], G[3, 1] = 0.3, 1.1
    C = np.array([1.0, 0.0, 1.0, 0.0])
    m = _moments(jnp.asarray(A), jnp.asarray(G), jnp.asarray(C))
    h, ell, cov = _hilbert_reference(A, G, C)
    np.testing.assert_allclose(m.hilbert, h, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(m.quadrature, ell, rtol=1e-8, atol=1e-12)
    # Cov(y, ŷ) = 0 and Cov(ẏ, ŷ) = -λ₁ (the Hilbert pair's defining moments).
    assert abs(C @ h) < 1e-12
    np.testing.assert_allclose(-(C @ A) @ h, m.lambda1, rtol=1e-9)


def _envelope_brute_force(system, cov_now, cov_past, Phi, b, ell):
    """Upper-wall qualified rate E[ẏ⁺ 1{y_past² + ŷ_past² < b²} | y = b] p_y(b), ŷ = ℓᵀx, by
    a numpy grid over (ẏ, y_past, ŷ_past) with the conditional Gaussian built from the 4-D
    joint covariance."""
    C = np.asarray(system.C)
    CA = C @ np.asarray(system.A(0.0))
    Mz = np.stack([C, ell])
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


@pytest.mark.parametrize("start", ["stationary", "build-up"])
def test_envelope_rate_matches_brute_force_integration(start):
    zeta = 0.05
    system = sdof(zeta)
    b = 2.5
    A, G, C = (np.asarray(x) for x in (system.A(0.0), system.G(0.0), system.C))
    h, ell, cov_inf = _hilbert_reference(A, G, C)
    tau = np.pi * (C @ cov_inf @ C) / (-(C @ A) @ h)  # half a period of ω_c = λ₁/λ₀
    Phi = scipy.linalg.expm(A * tau)
    t = 1e3 if start == "stationary" else 6.0
    cov_past = from_rest_cov(system, t - tau) if t < 100 else cov_inf
    cov = from_rest_cov(system, t) if t < 100 else cov_inf
    ref = _envelope_brute_force(system, cov, cov_past, Phi, b, ell)
    hz = _bound(EnvelopeHazard(), system)
    inp = inputs_at(system, cov)
    w = walls(-jnp.inf, b)
    n = float(jnp.exp(fxjax._gaussian.log_prob_inside(-jnp.inf, b, inp.cov_y)))
    # The grid integral has an indicator (disk) edge: O(grid step) ≈ 1 % error; the
    # 8 x 8 node rule of the hazard is within ~0.3 % of 16 x 16.
    np.testing.assert_allclose(float(hz(inp, w)) * n, ref, rtol=0.02)
    rice = float(_call(fxjax.RiceHazard(), inp, w, None))
    if start == "stationary":
        assert float(hz(inp, w)) < 0.8 * rice  # a real reduction at ζ = 0.05


def test_envelope_quadrature_defaults_close_to_fine_rule():
    system = sdof(0.02)
    cov = jnp.asarray(from_rest_cov(system, 20.0))
    inp = inputs_at(system, cov, 20.0)
    w = walls(-2.5, 3.0)
    coarse = _bound(EnvelopeHazard(), system)(inp, w)
    fine = _bound(EnvelopeHazard(num_velocity_nodes=24, num_position_nodes=24), system)(inp, w)
    np.testing.assert_allclose(coarse, fine, rtol=1e-2)


def test_invalid_envelope_options_raise():
    with pytest.raises(ValueError, match="lag"):
        EnvelopeHazard(lag=0.0)
    with pytest.raises(ValueError, match="num_steps"):
        EnvelopeHazard(num_steps=0)


def test_hazards_compile_without_lapack_calls():
    # XLA's CPU runtime can deadlock on concurrent batched LAPACK custom calls: neither the
    # spectral moments nor a hazard evaluation (time-invariant and time-varying, vmapped)
    # may contain one. (`init`'s Van Loan exponential is the core's `fxjax._system.van_loan`.)
    const = sdof(0.05)
    A = const.A(0.0)
    tv = fxjax.LinearSystem(lambda t: A * (1.0 + 0.01 * t), const.G(0.0), const.C)
    covs = jnp.stack([jnp.eye(2)] * 3)
    for system in (const, tv):
        for hz in (EnvelopeHazard(), VanmarckeHazard(), LookbackHazard()):
            state = _init(hz, system)

            def rates(covs, hz=hz, state=state, system=system):
                return jax.vmap(lambda S: hazard_rate(hz, state, system,
                                                      fxjax.Corridor(-2.0, 2.5), 1.0, S))(covs)
            text = jax.jit(rates).lower(covs).as_text()
            assert "lapack" not in text.lower()
    text = jax.jit(spectral_moments).lower(A, const.G(0.0), const.C).as_text()
    assert "lapack" not in text.lower()


# --------------------------------------------------------------------------------------
# Solves: finite values and gradients, jit/vmap/grad, batched path, time-varying plants
# --------------------------------------------------------------------------------------

TS = jnp.array([2.0, 10.0, 50.0])


@functools.cache
def _solve_fn(method, forward=False):
    """`P_hit` at `TS` of `sdof(zeta)` between `±level`: one compiled program per method
    (`jax.jit`: `zeta` and `level` are traced, so every value shares it)."""
    adjoint = diffrax.ForwardMode() if forward else None

    @jax.jit
    def fn(zeta, level):
        system = sdof(zeta)
        corridor = fxjax.Corridor(-level, level)
        return fxjax.first_excursion(system, corridor, 0.0, 50.0, ts=TS, method=method,
                                     engine="joint", rtol=1e-8, atol=1e-12,
                                     adjoint=adjoint).p_hit
    return fn


DIRECTION = jnp.array([1.0, 1.0])


@functools.cache
def _solve_jvp(method):
    """`x = (ζ, level) ↦ (P_hit, its derivative along DIRECTION)` by forward mode, one compiled
    program: its primal output is the solve's `P_hit` (the same operations), so the central
    differences and the time-invariant references below use it too instead of compiling the
    solve again."""
    fn = _solve_fn(method, forward=True)
    return jax.jit(lambda x: jax.jvp(lambda x: fn(x[0], x[1]), (x,), (DIRECTION,)))


@eqx.filter_jit
def _rate_value_and_grad(hazard, state, system, level, cov, t):
    """The hazard at walls `±level` and its gradient in `(level, cov)` (start `t0 = 0`)."""
    def rate(level, cov):
        return hazard_rate(hazard, state, system, fxjax.Corridor(-level, level), t, cov,
                           t0=0.0)

    return jax.value_and_grad(rate, argnums=(0, 1))(level, cov)


@pytest.mark.parametrize("method", ["envelope", "vanmarcke", "lookback", "depletion"])
def test_hazard_gradients_finite_at_singular_start_and_along_build_up(method):
    # Gradients with respect to the plant through `init` are tested on the solves below.
    system = sdof(0.03)
    hz = fxjax._hazards.resolve_hazard(method)
    state = _init(hz, system)
    for t in [0.0, 1e-3, 1.0, 5.0, 30.0]:  # t = 0: Σ = 0, the singular start
        cov = jnp.asarray(from_rest_cov(system, t))
        h, (g_level, g_cov) = _rate_value_and_grad(hz, state, system, jnp.asarray(2.5), cov,
                                                   jnp.asarray(t))
        assert np.isfinite(h) and h >= 0
        assert np.isfinite(g_level) and np.all(np.isfinite(g_cov)), t
    # (vmap: the batched solve below evaluates the hazard vmapped over candidates and nodes.)


@pytest.mark.parametrize("method", ["envelope", "vanmarcke", "lookback"])
def test_solve_gradients_from_singular_start_match_central_difference(method):
    fn = _solve_jvp(method)
    x = jnp.array([0.05, 2.5])  # (ζ, level)
    p, dp = fn(x)
    assert np.all(np.isfinite(p)) and np.all(np.diff(p) > 0) and np.all(np.isfinite(dp))
    eps = 1e-4
    hi, lo = x + eps * DIRECTION, x - eps * DIRECTION
    fd = (fn(hi)[0] - fn(lo)[0]) / (2 * eps)
    # Central difference error O(eps²) plus solver noise ~rtol / eps.
    np.testing.assert_allclose(dp, fd, rtol=1e-3)


def test_batched_path_agrees_with_joint_solve():
    system = sdof(0.05)
    levels = jnp.array([2.5, 3.0])
    # A converged grid, so that what is compared is the hazard on the batched path, not the
    # quadrature: the default grid (16 equal panels for a time-invariant plant) is off by
    # -3.4e-8 at t = 2 (P = 4.5e-8, the exp(-c/t³) rise from rest) for every method, and by
    # 4e-8 to 1.2e-7 at t = 10 for "lookback" and "paper" alike; 64 panels: ≤ 1e-11
    # (measured against a joint solve at rtol 1e-10).
    # "lookback" (smooth in t after its look-backs reach the start): "depletion"'s window
    # bends every τ_o, which the joint solve steps to (its kinks) but the batched engine's
    # panels straddle, so its Gauss-Legendre sums converge only algebraically there
    # (1.5e-5 relative at t = 10 with 64 panels; see test_depletion_against_cached_...).
    batch = fxjax.first_excursion_batch(system, lambda k: fxjax.Corridor(-k, k), levels, 0.0,
                                        50.0, ts=TS, method="lookback", num_panels=64)
    joint = [_solve_fn("lookback")(0.05, k) for k in levels]
    # Adaptive joint solve at rtol 1e-8, atol 1e-12: P to ~1e-12 absolute.
    np.testing.assert_allclose(batch.p_hit, np.stack(joint), rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("method", ["vanmarcke", "envelope", "lookback"])
def test_time_varying_form_of_a_constant_plant_matches_time_invariant_solve(method):
    # The same constant plant given as a callable: frozen-time moments equal stationary ones;
    # the look-backs are integrated (RK4, 8 steps per half period: ~1e-4); "lookback"'s
    # time-varying form uses T/2 and T, its time-invariant one the grid's argmax (≈ T).
    const = sdof(0.05)
    A = const.A(0.0)
    tv = fxjax.LinearSystem(lambda t: A + 0.0 * t, const.G(0.0), const.C)
    assert not tv.time_invariant
    corridor = fxjax.Corridor(-2.5, 2.5)
    a = _solve_jvp(method)(jnp.array([0.05, 2.5]))[0]  # the time-invariant solve
    b = fxjax.first_excursion(tv, corridor, 0.0, 50.0, ts=TS, method=method, rtol=1e-8,
                              atol=1e-12)
    rtol = dict(vanmarcke=1e-6, envelope=2e-3, lookback=1e-2)[method]
    np.testing.assert_allclose(b.p_hit, a, rtol=rtol)


@pytest.mark.parametrize("method", ["envelope", "lookback"])
def test_look_backs_on_time_varying_example2_between_zero_and_rice_and_float32(method):
    # Example 2 (well damped, ζ ≈ 0.46-0.72 on [0, 80]): a mild correction; float32 agrees
    # with float64.
    # From rest a look-back that reaches before the start gives h = "rice" exactly (every
    # crossing is new), and the frozen plant's T = 2π/ω_c is 88 at t = 0, 62 at t = 80: the
    # look-backs (T/2, T) start to bite only from t ≈ 40, so the horizon runs to the walls'
    # removal at t = 80 (both methods then correct "rice" by ~1.2 %).
    out = {}
    for dtype in (jnp.float64, jnp.float32):
        ex = fxjax.examples.example2(dtype)
        ts = jnp.asarray([40.0, 60.0, 80.0], dtype)  # shorter than the example's: test time
        # ("rice" only in float64: the float32 check is on `method`.)
        out[dtype] = [fxjax.first_excursion(ex.system, ex.corridor, ex.t0, 80.0, ts=ts,
                                            method=m).p_hit
                      for m in ((method, "rice") if dtype == jnp.float64 else (method,))]
    env, rice = (np.asarray(x) for x in out[jnp.float64])
    # h ≤ "rice" pointwise; the two adaptive solves (rtol 1e-7) differ by round-off and step
    # choice, so P ≤ P_rice up to 1e-6 relative (where h = "rice" they agree to ~1e-15).
    assert np.all(env > 0) and np.all(env <= rice * (1 + 1e-6)) and np.all(env > 0.7 * rice)
    assert env[-1] < (1 - 5e-3) * rice[-1]  # the correction is active by t = 80
    # The library's float32 accuracy (1e-4 to 1e-3 relative on the paper's hazards; measured
    # here ≤ 6e-5).
    np.testing.assert_allclose(out[jnp.float32][0], env, rtol=1e-3)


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

    # 3 MC standard errors plus the 15 % goal, which "auto" ("depletion") meets on
    # all 47 goal rows of benchmarks/results/low_damping.md (+1 % on this row).
    assert abs(p("auto") - p_mc) < 3 * se + 0.15 * p_mc
    # Eq. (1) is ~+75 % off here: the tolerance discriminates.
    assert abs(p("paper") - p_mc) > 3 * se + 0.15 * p_mc


def _cached_mc():
    import json

    path = _ROOT / "benchmarks/results/low_damping_mc.json"
    return json.loads(path.read_text())


@pytest.mark.parametrize("row", ["modes_far_k3", "ho_onesided_z0.02"])
def test_lookback_against_cached_monte_carlo_rows(row):
    # Two rows of benchmarks/low_damping_accuracy.py (cached MC, SE ≤ 3 %), where "envelope"
    # is +71 % (two far modes: its half-mean-period look-back samples a beat minimum) and
    # -23 % (one-sided wall: the previous opportunity is a period back, not half).
    mc = _cached_mc()[row]
    if row == "modes_far_k3":
        system = _BENCH.modes((1.0, 0.02, 0.5), (3.0, 0.02, 0.5))
        corridor = fxjax.Corridor(-3.0, 3.0)
    else:
        system = sdof(0.02)
        corridor = fxjax.Corridor(-np.inf, 3.0)
    p = fxjax.first_excursion(system, corridor, 0.0, 50.0, ts=jnp.array([50.0]),
                              method="lookback", rtol=1e-6, atol=1e-10).p_hit[-1]
    # The benchmark's errors: +16 % and +1 %; 20 % leaves room for the solver tolerance.
    assert abs(float(p) / mc["p"] - 1.0) < 0.2


def test_lookback_float32_and_batched_engine():
    out = {}
    for dtype in (jnp.float64, jnp.float32):
        system = fxjax.LinearSystem(jnp.array([[0.0, 1.0], [-1.0, -0.04]], dtype),
                                    jnp.array([[0.0], [np.sqrt(0.08)]], dtype),
                                    jnp.array([1.0, 0.0], dtype))
        corridor = fxjax.Corridor(jnp.asarray(-3.0, dtype), jnp.asarray(3.0, dtype))
        out[dtype] = fxjax.first_excursion(system, corridor, 0.0, 50.0,
                                           ts=jnp.asarray([10.0, 50.0], dtype),
                                           method="lookback").p_hit
        assert out[dtype].dtype == dtype
    # The library's float32 accuracy, 1e-4 to 1e-3 relative (measured here ≤ 8e-5).
    np.testing.assert_allclose(out[jnp.float32], out[jnp.float64], rtol=1e-3)
    batch = fxjax.first_excursion_batch(sdof(0.02), lambda k: fxjax.Corridor(-k, k),
                                        jnp.array([3.0]), 0.0, 50.0,
                                        ts=jnp.asarray([10.0, 50.0]), method="lookback",
                                        num_panels=32)
    # The default grid is off by 1.1e-9 at t = 10 (P = 3.6e-7, the steep rise from rest:
    # 0.3 %), identically for "paper" and "rice"; 32 panels: ≤ 1e-13. The joint solve here
    # (default rtol 1e-7) is good to ~1e-7 relative.
    np.testing.assert_allclose(batch.p_hit[0], out[jnp.float64], rtol=1e-6, atol=1e-12)


# --------------------------------------------------------------------------------------
# "depletion": the look-back times the depletion factor of a Markov chain of envelope samples
# --------------------------------------------------------------------------------------


@eqx.filter_jit
def _rates_depletion_lookback(system, state, cov, t, t0, lower, upper):
    """`("depletion", "lookback", "depletion" with t0 unknown)`: one compiled program for both
    kinds of start (test time)."""
    w = walls(lower, upper)
    inp = HazardInputs.from_covariance(t, cov, system.A(t), system.C, t0)
    unknown = HazardInputs.from_covariance(t, cov, system.A(t), system.C, None)
    # `DepletionHazard().init` holds `LookbackHazard().init` (for a time-varying plant it is
    # that state itself).
    lookback = getattr(state, "lookback", state)
    dep = DepletionHazard()
    return dep(inp, w, state), LookbackHazard()(inp, w, lookback), dep(unknown, w, state)


def _depletion_and_lookback(system, cov, t, t0, lower, upper):
    """`("depletion", "lookback")` at `Σ(t) = cov` (`t0` None: `"depletion"` with the start
    unknown, `"lookback"` from `t0 = 0`), one compiled function per plant structure."""
    dep, lb, dep_unknown = _rates_depletion_lookback(
        system, _init(DepletionHazard(), system), jnp.asarray(cov, float), jnp.asarray(t, float),
        jnp.asarray(0.0 if t0 is None else t0, float), jnp.asarray(lower, float),
        jnp.asarray(upper, float))
    return float(dep_unknown if t0 is None else dep), float(lb)


def test_depletion_is_lookback_until_a_previous_opportunity_is_after_the_start():
    # The chain's samples before t0 kill nothing: with none after it the factor is 1.
    system = sdof(0.02)  # τ_o = π
    cov = np.eye(2)
    dep, lb = _depletion_and_lookback(system, cov, 2.0, 0.0, -2.5, 2.5)
    np.testing.assert_allclose(dep, lb, rtol=1e-12)
    # A long-stationary start (t0 far back) equals t0 unknown (the whole window counts), and
    # the depletion is then a real reduction at ζ = 0.02.
    far, lb = _depletion_and_lookback(system, cov, 500.0, 0.0, -2.5, 2.5)
    unknown, _ = _depletion_and_lookback(system, cov, 500.0, None, -2.5, 2.5)
    np.testing.assert_allclose(far, unknown, rtol=1e-12)
    assert far < 0.8 * lb


def _numpy_chain_factor(rho, levels, m=40, cells=200, span=8.0):
    """`c_m / min(c_o, c_s)` of the stationary killed envelope chain with Rician transitions
    (scipy's `rice` cdf for exact cell masses, a finer grid), for the upper wall."""
    import scipy.stats

    lower, upper = levels
    e = np.linspace(0.0, span, cells + 1)
    x = 0.5 * (e[1:] + e[:-1])
    sd = np.sqrt(1.0 - rho**2)
    K = np.diff(scipy.stats.rice.cdf(e[None, :] / sd, rho * x[:, None] / sd), axis=1)
    K /= K.sum(axis=1, keepdims=True)

    def inside(r):
        return np.clip((r - e[:-1]) / (e[1:] - e[:-1]), 0.0, 1.0)

    own, opp = inside(upper), inside(lower)
    exit_now = K @ (1.0 - own)
    stationary = np.diff(1.0 - np.exp(-0.5 * e * e))

    def hazard(phi):
        return (phi * exit_now).sum() / phi.sum()

    phi = stationary.copy()
    for j in range(m, 0, -1):
        phi = phi * (opp if j % 2 == 1 else own)
        if j > 1:
            phi = phi @ K
    c_o = hazard(stationary * opp)
    c_s = hazard((stationary * own) @ K)
    return hazard(phi) / min(c_o, c_s)


@pytest.mark.parametrize("levels", [(3.0, 3.0), (3.5, 2.8), (np.inf, 3.0)])
def test_depletion_factor_matches_numpy_markov_chain_in_stationarity(levels):
    zeta = 0.02
    system = sdof(zeta)
    state = _init(DepletionHazard(), system)
    rho = float(state.rho)
    # The coherence of a light oscillator's analytic signal over half a period: e^{-ζωτ}.
    np.testing.assert_allclose(rho, np.exp(-zeta * float(state.lookback.tau[0])), rtol=1e-2)
    dep, lb = _depletion_and_lookback(system, np.eye(2), 500.0, 0.0, -levels[0], levels[1])
    # With symmetric or one-sided walls the hazard is one factor times "lookback".
    if levels[0] == levels[1] or not np.isfinite(levels[0]):
        ref = _numpy_chain_factor(rho, levels)
        # 64 midpoint cells against 200 exact-mass cells: ~1 % on the ratio.
        np.testing.assert_allclose(dep / lb, ref, rtol=0.03)
        assert ref < 0.95  # a real correction, not a ratio of ones
    else:
        assert 0.0 < dep < lb


def _symmetric(k):
    return fxjax.Corridor(-k, k)


@eqx.filter_jit
def _batch_p(system, levels, T, cov0, method):
    # A fixed grid of 64 panels (T is traced: no refinement), its error estimate not enforced:
    # these tests measure the hazards' model error (percent), far above the quadrature's.
    return fxjax.first_excursion_batch(system, _symmetric, levels, 0.0, T, ts=T[None],
                                       method=method, cov0=cov0, num_panels=64,
                                       throw=False).p_hit[:, -1]


@pytest.mark.parametrize("row", ["aubeck_b1.2", "stat_z0.02_k3.5"])
def test_depletion_against_cached_monte_carlo_rows(row):
    # Two rows of benchmarks/low_damping_accuracy.py (cached MC, SE 1.5 % and 3 %) where
    # "lookback" over-counts by +35 % and +24 % (benchmarks/results/low_damping.md: near
    # stationarity); the benchmark measures "depletion" at -0.4 % and +0.2 % there (joint
    # engine). Here the batched engine, and a 10 % tolerance (3 SE of the second row plus the
    # engine's quadrature): it fails for "lookback".
    case = next(c for c in _BENCH.cases() if c["name"] == row)
    system, corridor, cov0 = _BENCH.build(case)
    cov0 = jnp.zeros((2, 2)) if cov0 is None else cov0
    mc = _cached_mc()[row]["p"]
    p = float(_batch_p(system, jnp.array([case["upper"]]), jnp.asarray(case["T"]), cov0,
                       "depletion")[0])
    assert abs(p / mc - 1.0) < 0.10


def _unit(dtype):
    return fxjax.LinearSystem(jnp.array([[0.0, 1.0], [-1.0, -0.04]], dtype),
                              jnp.array([[0.0], [np.sqrt(0.08)]], dtype),
                              jnp.array([1.0, 0.0], dtype))


@eqx.filter_jit
def _unit_batch(levels):
    dtype = levels.dtype
    return fxjax.first_excursion_batch(
        _unit(dtype), _symmetric, levels, 0.0, 50.0, ts=jnp.asarray([20.0, 50.0], dtype),
        method="depletion", num_panels=32, throw=False).p_hit  # a fixed grid (as above)


def test_depletion_float32_and_vmap_on_the_batched_engine():
    # The batched engine vmaps the hazard over candidates and nodes (gradients: the
    # hazard-level test above, with "depletion" among its methods).
    levels = jnp.array([2.5, 3.0])
    p64 = _unit_batch(levels)
    p32 = _unit_batch(levels.astype(jnp.float32))
    assert p32.dtype == jnp.float32 and np.all(np.diff(p64[:, -1]) < 0)
    # The library's float32 accuracy, 1e-4 to 1e-3 relative.
    np.testing.assert_allclose(p32, p64, rtol=2e-3)


def test_depletion_time_varying_plant_between_zero_and_lookback():
    # The frozen-time chain (kernel per evaluation) of a constant plant given as a callable
    # equals the time-invariant one up to its half-period look-back (the time-invariant one
    # takes the coherence maximum on a grid, within a grid step of it).
    const = sdof(0.02)
    A = const.A(0.0)
    tv = fxjax.LinearSystem(lambda t: A + 0.0 * t, const.G(0.0), const.C)
    for t in (5.0, 30.0, 200.0):
        cov = jnp.asarray(from_rest_cov(const, t))
        d_tv, lb_tv = _depletion_and_lookback(tv, cov, t, 0.0, -2.5, 3.0)
        d_ti, _ = _depletion_and_lookback(const, cov, t, 0.0, -2.5, 3.0)
        assert 0.0 <= d_tv <= lb_tv * (1 + 1e-12)
        np.testing.assert_allclose(d_tv, d_ti, rtol=0.05)


def _forward_chain_factor(hazard, state, inputs, walls):
    """The depletion factor of the lower wall by the forward chain (round 3's order: the
    survivors' law moved from the oldest sample to now), in numpy."""
    m, edges = hazard.num_samples, np.linspace(0.0, hazard.span, hazard.num_cells + 1)
    K, rho, scale, tau = (np.asarray(x) for x in (state.kernel, state.rho, state.scale,
                                                  state.lookback.tau[0]))
    age = float((inputs.t - inputs.t0) / tau)
    active = np.clip(age - np.arange(1, m + 1) + 1.0, 0.0, 1.0)
    ell = np.asarray(state.lookback.moments.quadrature)
    s_now = 0.5 * (float(inputs.cov_y) + ell @ np.asarray(inputs.cov) @ ell) / scale
    back = min(age, m)
    s_start = max(1.0 - (1.0 - s_now) * rho ** (-2.0 * back), 0.0)

    def cells(j):  # the chain's Rayleigh law at sample j (j = back: the start)
        s = 1.0 - (1.0 - s_start) * rho ** (2.0 * max(back - j, 0.0))
        cdf = -np.expm1(-0.5 * edges**2 / s) if s > 0 else (edges > 0).astype(float)
        return np.diff(cdf)

    def inside(d):
        r = min(abs(d) / np.sqrt(scale), 2.0 * hazard.span) if np.isfinite(d) else 99.0
        return np.clip((r - edges[:-1]) / np.diff(edges), 0.0, 1.0)

    own, opp = inside(float(walls.lower)), inside(float(walls.upper))
    exit_now = K @ (1.0 - own)

    def kill(phi, j):
        return phi * (1.0 - active[j - 1] * (1.0 - (opp if j % 2 else own)))

    def move(phi, j):
        return active[j - 1] * (phi @ K) + (1.0 - active[j - 1]) * phi

    phi = cells(back)
    for j in range(m, 1, -1):
        phi = move(kill(phi, j), j)
    c_m = kill(phi, 1) @ exit_now / kill(phi, 1).sum()
    one = kill(cells(1), 1)
    two = move(kill(cells(2), 2), 2)
    c_1 = min(one @ exit_now / one.sum(), two @ exit_now / two.sum())
    return np.clip(active[0] * c_m / c_1 + 1.0 - active[0], 0.0, 1.0)


@pytest.mark.parametrize("age_steps", [0.4, 1.7, 7.3, 25.5, 80.0])
def test_depletion_backward_form_matches_forward_chain(age_steps):
    # `DepletionHazard` evaluates the chain backwards (functions of the cells, invariant in
    # a solve); the forward chain moves the survivors' law. The same products in another
    # order: equal to round-off, for a partly active oldest sample (fractional age), a
    # window that reaches the start and a full one (one-sided: the factor is the ratio).
    system = _unit(jnp.float64)
    dep = DepletionHazard()
    state = _init(dep, system)
    t = jnp.asarray(age_steps * float(state.lookback.tau[0]))
    cov = 0.8 * stationary_covariance(system.A.value, system.G.value)
    inputs = HazardInputs.from_covariance(t, cov, system.A.value, system.C, jnp.asarray(0.0))
    walls = fxjax.Corridor(-2.5, jnp.inf).walls_at(t)
    ratio = _call(dep, inputs, walls, state) / _call(LookbackHazard(), inputs, walls,
                                                      state.lookback)
    ref = _forward_chain_factor(dep, state, inputs, walls)
    assert age_steps < 5.0 or ref < 0.99  # a real correction once the window is long
    np.testing.assert_allclose(float(ratio), ref, rtol=1e-12)


def _numpy_window_coherence(system, tau, m=40):
    """The chain's `ρ` by an independent route: the analytic signal's exact coherences
    `γ_k` at lags `kτ` (scipy `expm`, scipy's Lyapunov solve, scipy `logm` for the Hilbert
    partner) and the root of `Σ_k ρ^{2k} = Σ_k γ_k²` by `brentq`; and `γ_1`."""
    import scipy.optimize

    A = np.asarray(system.A(0.0))
    G = np.asarray(system.G(0.0))
    C = np.asarray(system.C)
    cov = scipy.linalg.solve_continuous_lyapunov(A, -G @ G.T)
    h = (cov @ scipy.linalg.logm(-A.T) - scipy.linalg.logm(-A) @ cov).real @ C / np.pi
    ell = np.linalg.solve(cov, h)
    power = C @ cov @ C + ell @ cov @ ell
    gamma = []
    for k in range(1, m + 1):
        R = scipy.linalg.expm(A * k * tau) @ cov
        re, im = C @ R @ C + ell @ R @ ell, ell @ R @ C - C @ R @ ell
        gamma.append(np.hypot(re, im) / power)
    gamma = np.asarray(gamma)
    ks = np.arange(1, m + 1)
    root = scipy.optimize.brentq(lambda r: np.sum(r ** (2 * ks)) - np.sum(gamma**2), 0.0, 1.0,
                                 xtol=1e-14)
    return root, gamma[0]


@pytest.mark.parametrize("row", ["stat_z0.02_k3.5", "fr_modes_three_stat", "ho_modes_close"])
def test_depletion_chain_coherence_matches_the_window_memory(row):
    # The chain's one-step coherence is such that its squared-envelope correlations ρ^{2k}
    # sum over the window to the analytic signal's exact Σ_k γ_k² (independent numpy/scipy
    # route). One mode: γ_k is nearly geometric, ρ = γ_1. Three modes (1, 1.6, 3.5): the
    # phases realign, γ_k falls far slower than γ_1^k, so the chain remembers longer; two
    # close modes beat (γ_7 ≈ 0), so it remembers less.
    case = next(c for c in _BENCH.cases() if c["name"] == row)
    system, _, _ = _BENCH.build(case)
    state = DepletionHazard().init(system)
    ref, gamma1 = _numpy_window_coherence(system, float(state.lookback.tau[0]))
    np.testing.assert_allclose(float(state.rho), ref, rtol=1e-7)
    if row.startswith("stat"):
        np.testing.assert_allclose(ref, gamma1, rtol=1e-4)
    elif row == "fr_modes_three_stat":
        assert ref > gamma1 + 0.1
    else:
        assert ref < gamma1 - 0.01


def test_depletion_chain_coherence_gradient_matches_central_difference():
    # The root is found by bisection (no gradient) and one Newton step (the implicit-function
    # gradient): d ρ / d ζ of the second mode of a two-mode plant against central differences.
    def rho(z):
        A = (jnp.zeros((4, 4)).at[0, 1].set(1.0).at[1, 0].set(-1.0).at[1, 1].set(-0.04)
             .at[2, 3].set(1.0).at[3, 2].set(-1.6**2).at[3, 3].set(-3.2 * z))
        G = (jnp.zeros((4, 2)).at[1, 0].set(np.sqrt(0.04))
             .at[3, 1].set(jnp.sqrt(2.0 * z * 1.6**3)))
        system = fxjax.LinearSystem(A, G, jnp.array([1.0, 0.0, 1.0, 0.0]))
        return DepletionHazard().init(system).rho

    z = jnp.asarray(0.03)
    g = float(jax.grad(rho)(z))
    eps = 1e-5
    fd = (float(rho(z + eps)) - float(rho(z - eps))) / (2 * eps)
    assert np.isfinite(g) and abs(g) > 1e-3
    np.testing.assert_allclose(g, fd, rtol=1e-4)


def _mass_varying(name):
    case = next(c for c in _BENCH.cases() if c["name"] == name)
    return _BENCH.build(case)[0]


def _scipy_cov_path(system, t):
    """`Σ(s)` from rest on `[0, t]` (dense), scipy DOP853 on `Σ' = AΣ + ΣAᵀ + GGᵀ`."""
    GG = np.asarray(system.G(0.0)) @ np.asarray(system.G(0.0)).T

    def rhs(s, x):
        A = np.asarray(system.A(s))
        S = x.reshape(2, 2)
        return (A @ S + S @ A.T + GG).ravel()

    sol = scipy.integrate.solve_ivp(rhs, (0.0, t), np.zeros(4), method="DOP853",
                                    rtol=1e-11, atol=1e-13, dense_output=True)
    return lambda s: sol.sol(s).reshape(2, 2)


@pytest.mark.parametrize("name", ["ho_massvar_b", "massvar_a"])
def test_depletion_time_varying_past_variance_matches_scipy(name):
    # A time-varying plant's chain is in units of the true envelope variance at each sample
    # t - jτ (clamped to t0), from Σ(t) by RK4 backwards (8 steps per half period): against
    # scipy's forward solve from rest, on the growing- and decreasing-mass plants of the
    # benchmark, a window that reaches the start (t = 60 < mτ).
    system = _mass_varying(name)
    t = 60.0
    path = _scipy_cov_path(system, t)
    dep = DepletionHazard()
    inputs = HazardInputs.from_covariance(jnp.asarray(t), jnp.asarray(path(t)), system.A(t),
                                          system.C, jnp.asarray(0.0))
    moments = spectral_moments(system.A(t), system.G(t), system.C)
    tau = float(np.pi / moments.centroid_frequency)
    rho = 0.9
    P, K = dep._past_chain(inputs, dep.init(system), moments, jnp.asarray(tau), rho)
    ell, C = np.asarray(moments.quadrature), np.asarray(system.C)
    times = np.maximum(t - tau * np.arange(dep.num_samples + 1), 0.0)
    ref = np.array([0.5 * (C @ path(s) @ C + ell @ path(s) @ ell) for s in times])
    assert ref[-1] == 0.0 and np.all(np.asarray(P) >= 0.0)
    # RK4 at ωh = π/8, backwards over up to 60 time units (the backward flow amplifies its
    # error by up to e^{2ζωΔt} ≈ 5): measured 1.9e-3 of the present variance; the frozen
    # stationary scale instead is off by 30 % to 50 % at ten samples back.
    np.testing.assert_allclose(P, ref, rtol=0, atol=5e-3 * ref[0])
    # Rows of the per-step kernels are distributions.
    np.testing.assert_allclose(np.asarray(K).sum(axis=-1), 1.0, rtol=1e-12)


def test_depletion_time_varying_gradients_finite_and_float32():
    # The growing-mass plant from rest: the hazard and its gradients (walls, Σ) are finite
    # along the build-up and before the window reaches back a full sample; float32 agrees.
    system = _mass_varying("ho_massvar_b")
    dep = DepletionHazard()
    state = dep.init(system)
    path = _scipy_cov_path(system, 60.0)

    def rate(level, cov, t):
        return hazard_rate(dep, state, system, fxjax.Corridor(-level, level), t, cov,
                           t0=jnp.zeros((), cov.dtype))

    value_and_grad = jax.jit(jax.value_and_grad(rate, argnums=(0, 1)))
    lb = LookbackHazard()
    lb_state = lb.init(system)
    f32 = jnp.float32
    system32 = fxjax.LinearSystem(  # the same plant in float32 (benchmark: mass_varying)
        fxjax.examples.MassVaryingOscillator(*(jnp.asarray(x, f32)
                                               for x in (0.6, -0.008, 0.03, 1.0))),
        jnp.array([[0.0], [np.sqrt(0.06) / 0.6]], f32), jnp.array([1.0, 0.0], f32))
    state32 = dep.init(system32)

    @jax.jit
    def rate32(level, cov, t):
        return hazard_rate(dep, state32, system32, fxjax.Corridor(-level, level), t, cov,
                           t0=jnp.zeros((), f32))

    for t in [0.0, 1.0, 20.0, 60.0]:
        cov = jnp.asarray(path(t))
        h, (g_level, g_cov) = value_and_grad(jnp.asarray(5.0), cov, jnp.asarray(t))
        assert np.isfinite(h) and h >= 0
        assert np.isfinite(g_level) and np.all(np.isfinite(g_cov)), t
        h_lb = hazard_rate(lb, lb_state, system, fxjax.Corridor(-5.0, 5.0), t, cov, t0=0.0)
        assert h <= h_lb * (1 + 1e-12)
        h32 = rate32(jnp.asarray(5.0, jnp.float32), cov.astype(jnp.float32),
                     jnp.asarray(t, jnp.float32))
        assert h32.dtype == jnp.float32
        np.testing.assert_allclose(h32, h, rtol=2e-3, atol=1e-7)


def test_depletion_steps_to_its_window_kinks_same_probability_fewer_rejections():
    # The window's ramps bend at t0 + kτ_o (AbstractKinkedHazard.kinks): the joint solve
    # steps to them (step_ts). Reference: the same solve with a ClipStepSizeController of
    # its own (no step_ts), which the engine leaves alone. The two differ by the solver's
    # error only (rtol 1e-8: P to ~1e-9 relative on this row), and the adaptive solver no
    # longer rejects steps to find the kinks.
    case = next(c for c in _BENCH.cases() if c["name"] == "aubeck_b1.2")
    system, corridor, _ = _BENCH.build(case)
    T = case["T"]
    state = DepletionHazard().init(system)
    kinks = np.asarray(DepletionHazard().kinks(state, jnp.asarray(0.0)))
    tau = np.asarray(state.lookback.tau)
    np.testing.assert_allclose(kinks[:41], tau[0] * np.arange(41), rtol=1e-12)

    @jax.jit
    def both(system, corridor):
        def solve(controller):
            tolerances = {} if controller is not None else dict(rtol=1e-8, atol=1e-12)
            sol = fxjax.first_excursion(system, corridor, 0.0, T, ts=jnp.array([T]),
                                        method="depletion", engine="joint", **tolerances,
                                        stepsize_controller=controller, max_steps=100_000)
            return sol.p_hit[-1], sol.stats["num_rejected_steps"]
        own = diffrax.ClipStepSizeController(diffrax.PIDController(rtol=1e-8, atol=1e-12))
        return solve(None), solve(own)

    (p, rejected), (p_own, rejected_own) = both(system, corridor)
    np.testing.assert_allclose(float(p), float(p_own), rtol=1e-7)
    assert int(rejected) < int(rejected_own)
