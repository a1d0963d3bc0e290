"""Stationary covariance and spectral moments of the output of a stable linear plant.

For `dx = A x dt + G dw`, `y = C x` with `A` Hurwitz, the stationary covariance `Σ∞` solves the
Lyapunov equation `A Σ∞ + Σ∞ Aᵀ + G Gᵀ = 0` and the output autocovariance is
`R(τ) = C e^{Aτ} Σ∞ Cᵀ` (`τ ≥ 0`). The one-sided spectral moments of `y` are

- `λ₀ = R(0) = C Σ∞ Cᵀ`, `λ₂ = -R''(0) = C A Σ∞ Aᵀ Cᵀ` (the variances of `y` and `ẏ`);
- `λ₁ = (2/π) ∫₀^∞ (R(0) - R(τ)) / τ² dτ`.

With `∫₀^∞ (1 - e^{-sτ} - sτ e^{-τ}) / τ² dτ = s - s log s` (Frullani) and `C A Σ∞ Cᵀ = 0`
(stationarity and `C G = 0`), the functional calculus gives the exact
`λ₁ = (2/π) C A log(-A) Σ∞ Cᵀ`, and with `log M = ∫₀^∞ [(1+u)⁻¹ I - (uI + M)⁻¹] du`:

    λ₁ = -(2/π) ∫₀^∞ C A (uI - A)⁻¹ Σ∞ Cᵀ du.

The integrand is analytic in `log u` on a strip of half-width `π/2` (the poles are the
eigenvalues of a Hurwitz `A`), so the trapezoidal rule in `v = log u` converges exponentially
(error `~exp(-π²/h)`); it needs only linear solves (no eigendecomposition: defective and
repeated eigenvalues are fine, every backend, differentiable).

The bandwidth factor (Vanmarcke 1972) is `q = sqrt(1 - λ₁² / (λ₀ λ₂))`, 0 for a pure sine,
`→ 1` for a broadband process.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._gaussian import variance_floor

# Trapezoidal nodes in `v = log u`; with the range below the step is < 0.25, so the
# quadrature error `~exp(-π²/h)` is far below float64 round-off.
_NUM_NODES = 512
# Margin (in `v`) beyond the spectrum where the integrand `~u` or `~1/u` has decayed: e^-36.
_MARGIN = 36.0


def stationary_covariance(A: Float[Array, "q q"], G: Float[Array, "q m"]) -> Float[Array, "q q"]:
    """`Σ∞` solving `A Σ + Σ Aᵀ + G Gᵀ = 0` (Kronecker form; the plants here are small).

    For a Hurwitz `A` this is the stationary covariance; otherwise the solution, if any, is
    not a covariance (see `spectral_moments`, which checks)."""
    q = A.shape[0]
    eye = jnp.eye(q, dtype=A.dtype)
    lyap = jnp.kron(A, eye) + jnp.kron(eye, A)  # row-major vec(AΣ + ΣAᵀ)
    GG = G @ G.T
    cov = jnp.linalg.solve(lyap, -(0.5 * (GG + GG.T)).reshape(q * q)).reshape(q, q)
    return 0.5 * (cov + cov.T)


class SpectralMoments(eqx.Module):
    """One-sided spectral moments `λ₀, λ₁, λ₂` of a stationary output, and `valid` (False when
    the plant has no stationary covariance: unstable or marginal `A`, or `λ₀ = 0`, `λ₂ = 0`).

    Where `valid` is False the moments are replaced by those of a white-noise-like broadband
    process (`q = 1`), so downstream formulas stay finite."""

    lambda0: Float[Array, ""]
    lambda1: Float[Array, ""]
    lambda2: Float[Array, ""]
    valid: Array

    @property
    def mean_frequency(self) -> Float[Array, ""]:
        """`ω̄ = sqrt(λ₂ / λ₀)` (rad per unit time): `2π` times the zero-upcrossing rate."""
        return jnp.sqrt(self.lambda2 / self.lambda0)

    @property
    def bandwidth(self) -> Float[Array, ""]:
        """Vanmarcke's `q = sqrt(1 - λ₁²/(λ₀λ₂))` in `[0, 1]` (1 where not `valid`)."""
        q2 = 1.0 - self.lambda1**2 / (self.lambda0 * self.lambda2)
        q2 = jnp.clip(q2, 0.0, 1.0)
        floor = variance_floor(q2.dtype)
        positive = q2 > floor
        return jnp.where(positive, jnp.sqrt(jnp.where(positive, q2, 1.0)), 0.0)


def spectral_moments(A: Float[Array, "q q"], G: Float[Array, "q m"],
                     C: Float[Array, " q"]) -> SpectralMoments:
    """`λ₀, λ₁, λ₂` of `y = C x` for the stationary plant `dx = A x dt + G dw` (module
    docstring). Differentiable in `A`, `G`, `C`; jit- and vmap-compatible."""
    dtype = jnp.result_type(A, G, C)
    A = jnp.asarray(A, dtype)
    G = jnp.asarray(G, dtype)
    C = jnp.asarray(C, dtype)
    q = A.shape[0]
    eye = jnp.eye(q, dtype=dtype)
    cov = stationary_covariance(A, G)
    CA = C @ A
    lambda0 = C @ cov @ C
    lambda2 = CA @ cov @ CA

    # A Lyapunov solution is a covariance only for a stable plant (inertia theorem); an
    # unstable or marginal plant gives an indefinite, singular or non-finite solution.
    scale = jnp.maximum(jnp.max(jnp.abs(jnp.where(jnp.isfinite(cov), cov, 0.0))),
                        jnp.finfo(dtype).tiny)
    finite = jnp.all(jnp.isfinite(cov))
    cov_safe = jnp.where(finite, cov, eye)
    psd = jnp.min(jnp.linalg.eigvalsh(cov_safe)) >= -1e-8 * scale
    floor = variance_floor(dtype)
    valid = finite & psd & (lambda0 > floor * scale) & (lambda2 > floor * scale)
    lambda0 = jnp.where(valid, lambda0, 1.0)
    lambda2 = jnp.where(valid, lambda2, 1.0)
    cov = jnp.where(valid, cov, eye)
    A_safe = jnp.where(valid, A, -eye)

    # λ₁ = -(2/π) ∫₀^∞ C A (uI - A)⁻¹ Σ∞ Cᵀ du, trapezoid in v = log u over the spectrum's
    # range (bounded without eigenvalues by |A| and 1/|A⁻¹|) plus a margin each side.
    norm_a = jnp.linalg.norm(A_safe)
    norm_inv = jnp.linalg.norm(jnp.linalg.inv(A_safe))
    v_lo = -jnp.log(norm_inv) - _MARGIN
    v_hi = jnp.log(norm_a) + _MARGIN
    v = jnp.linspace(v_lo, v_hi, _NUM_NODES, dtype=dtype)
    h = (v_hi - v_lo) / (_NUM_NODES - 1)
    u = jnp.exp(v)
    rhs = cov @ C  # Σ∞ Cᵀ
    resolvent = jnp.linalg.solve(u[:, None, None] * eye - A_safe, jnp.broadcast_to(
        rhs, (_NUM_NODES, q))[..., None])[..., 0]
    integrand = -(resolvent @ CA) * u  # du = u dv
    lambda1 = (2.0 / jnp.pi) * h * jnp.sum(integrand)
    lambda1 = jnp.where(valid, lambda1, 0.0)
    return SpectralMoments(lambda0, lambda1, lambda2, valid)


def sdof_bandwidth(zeta) -> Float[Array, ""]:
    """Closed-form `q` of `ẍ + 2ζω ẋ + ω² x = white noise` (Vanmarcke 1972), `0 < ζ < 1`:
    `q² = 1 - (1 - (2/π) atan(ζ / sqrt(1-ζ²)))² / (1 - ζ²)`."""
    zeta = jnp.asarray(zeta)
    s = jnp.sqrt(1.0 - zeta**2)
    q2 = 1.0 - (1.0 - (2.0 / jnp.pi) * jnp.arctan(zeta / s)) ** 2 / (1.0 - zeta**2)
    return jnp.sqrt(q2)
