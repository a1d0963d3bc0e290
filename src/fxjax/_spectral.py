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

The Hilbert transform `ŷ(t) = (1/π) ∫₀^∞ [y(t-u) - y(t+u)] / u du` (the quadrature partner of
`y` in the analytic signal `y + iŷ`) has, with `Cov(x(t), y(t∓u)) = e^{Au}Σ∞Cᵀ, Σ∞e^{Aᵀu}Cᵀ`
and Frullani's integral, the stationary cross-covariance with the state

    h = Cov(x, ŷ) = (1/π) [Σ∞ log(-Aᵀ) - log(-A) Σ∞] Cᵀ
                  = (1/π) ∫₀^∞ [(uI - A)⁻¹ Σ∞ Cᵀ - Σ∞ (uI - Aᵀ)⁻¹ Cᵀ] du

(same quadrature); `Cov(y, ŷ) = 0` and `Cov(ẏ, ŷ) = -λ₁`. Its projection on the state,
`ŷ ≈ hᵀ Σ∞⁻¹ x`, is the quadrature signal of `fxjax`'s envelope hazard: for a sum of lightly
damped modes it is `≈ -ẏ_k/ω_k` per mode, so its envelope `sqrt(y² + ŷ²)` does not mix modes.

Everything here is LAPACK-free (XLA's CPU runtime can deadlock when batched LAPACK custom
calls run concurrently): the small linear solves are an unrolled Gauss-Jordan elimination
with partial pivoting (`solve_small`), plain array operations.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._gaussian import variance_floor

# Trapezoidal nodes in `v = log u`; with the range below the step is < 0.35, so the
# quadrature error `~exp(-π²/h)` is far below float64 round-off.
_NUM_NODES = 256
# Margin (in `v`) beyond the spectrum where the integrand `~u` or `~1/u` has decayed: e^-36.
_MARGIN = 36.0


def solve_small(M: Float[Array, "*b n n"], B: Float[Array, "*b n k"]) -> Float[Array, "*b n k"]:
    """`M⁻¹ B` for small `n`, batched over leading axes: Gauss-Jordan elimination with partial
    pivoting, unrolled over the `n` columns (plain array ops, no LAPACK custom call; `n` is
    the state dimension, or its square for a Kronecker-form Lyapunov equation)."""
    n = M.shape[-1]
    aug = jnp.concatenate([M, B], axis=-1)
    rows = jnp.arange(n)
    for j in range(n):
        col = jnp.abs(aug[..., :, j])
        col = jnp.where(rows >= j, col, -1.0)
        piv = jnp.argmax(col, axis=-1)  # (*b,)
        # swap rows j and piv
        row_j = aug[..., j, :]
        row_p = jnp.take_along_axis(aug, piv[..., None, None], axis=-2)[..., 0, :]
        is_p = rows == piv[..., None]  # (*b, n)
        aug = jnp.where(is_p[..., None], row_j[..., None, :], aug)
        aug = aug.at[..., j, :].set(row_p)
        pivot = aug[..., j, j]
        tiny = jnp.finfo(aug.dtype).tiny
        pivot = jnp.where(jnp.abs(pivot) > tiny, pivot, tiny)
        aug = aug.at[..., j, :].set(aug[..., j, :] / pivot[..., None])
        factor = jnp.where((rows == j), 0.0, aug[..., :, j])  # (*b, n)
        aug = aug - factor[..., :, None] * aug[..., j, None, :]
    return aug[..., :, n:]


def min_pivot(S: Float[Array, "n n"]) -> Float[Array, ""]:
    """The smallest pivot of symmetric Gaussian elimination without pivoting: `> 0` iff `S`
    is positive definite (Sylvester), `< 0` if it is indefinite or negative (LAPACK-free
    stand-in for the smallest eigenvalue's sign)."""
    n = S.shape[-1]
    pivots = []
    for j in range(n):
        p = S[j, j]
        pivots.append(p)
        safe = jnp.where(jnp.abs(p) > jnp.finfo(S.dtype).tiny, p, 1.0)
        S = S - jnp.outer(S[:, j], S[j, :]) / safe * (jnp.abs(p) > jnp.finfo(S.dtype).tiny)
    return jnp.min(jnp.stack(pivots))


def stationary_covariance(A: Float[Array, "q q"], G: Float[Array, "q m"]) -> Float[Array, "q q"]:
    """`Σ∞` solving `A Σ + Σ Aᵀ + G Gᵀ = 0` (Kronecker form, `solve_small`; the plants here
    are small).

    **Arguments:**

    - `A`: `(q, q)` the plant matrix; `G`: `(q, m)` the noise input matrix.

    **Returns:** `(q, q)` the symmetric solution. For a Hurwitz `A` this is the stationary
    covariance; otherwise the solution, if any, is not a covariance (see `spectral_moments`,
    which checks).
    """
    q = A.shape[0]
    eye = jnp.eye(q, dtype=A.dtype)
    lyap = jnp.kron(A, eye) + jnp.kron(eye, A)  # row-major vec(AΣ + ΣAᵀ)
    GG = G @ G.T
    rhs = -(0.5 * (GG + GG.T)).reshape(q * q, 1)
    cov = solve_small(lyap, rhs).reshape(q, q)
    return 0.5 * (cov + cov.T)


class SpectralMoments(eqx.Module):
    """One-sided spectral moments `λ₀, λ₁, λ₂` of a stationary output, and `valid` (False when
    the plant has no stationary covariance: unstable or marginal `A`, or `λ₀ = 0`, `λ₂ = 0`).

    Where `valid` is False the moments are replaced by those of a white-noise-like broadband
    process (`q = 1`), so downstream formulas stay finite.

    **Fields:**

    - `lambda0`, `lambda1`, `lambda2`: `λ₀, λ₁, λ₂`.
    - `valid`: a bool, whether the plant has a stationary covariance.
    - `hilbert`: `(q,)` `Cov(x, ŷ)` of the state with the Hilbert transform of `y`.
    - `quadrature`: `(q,)` `ℓ` with `ŷ ≈ ℓᵀ x`.
    """

    lambda0: Float[Array, ""]
    lambda1: Float[Array, ""]
    lambda2: Float[Array, ""]
    valid: Array
    hilbert: Float[Array, " q"]  # h = Cov(x, ŷ) (module docstring); 0 where not valid
    quadrature: Float[Array, " q"]  # ŷ ≈ quadratureᵀ x, = Σ∞⁻¹ h; 0 where not valid

    @property
    def mean_frequency(self) -> Float[Array, ""]:
        """`ω̄ = sqrt(λ₂ / λ₀)` (rad per unit time): `2π` times the zero-upcrossing rate."""
        return jnp.sqrt(self.lambda2 / self.lambda0)

    @property
    def centroid_frequency(self) -> Float[Array, ""]:
        """`ω_c = λ₁ / λ₀`: the mean instantaneous frequency of the analytic signal (the
        phase rate `φ̇` weighted by `|y + iŷ|²`), 1 where not `valid`."""
        return jnp.where(self.valid, self.lambda1 / self.lambda0, self.mean_frequency)

    @property
    def bandwidth(self) -> Float[Array, ""]:
        """Vanmarcke's `q = sqrt(1 - λ₁²/(λ₀λ₂))` in `[0, 1]` (1 where not `valid`)."""
        q2 = 1.0 - self.lambda1**2 / (self.lambda0 * self.lambda2)
        q2 = jnp.clip(q2, 0.0, 1.0)
        floor = variance_floor(q2.dtype)
        positive = q2 > floor
        return jnp.where(positive, jnp.sqrt(jnp.where(positive, q2, 1.0)), 0.0)


def spectral_moments(A: Float[ArrayLike, "q q"], G: Float[ArrayLike, "q m"],
                     C: Float[ArrayLike, " q"]) -> SpectralMoments:
    """`λ₀, λ₁, λ₂` of `y = C x` for the stationary plant `dx = A x dt + G dw` (module
    docstring). Differentiable in `A`, `G`, `C`; jit- and vmap-compatible.

    **Arguments:**

    - `A`: `(q, q)` a stable plant matrix.
    - `G`: `(q, m)` the noise input matrix.
    - `C`: `(q,)` the output row.

    **Returns:** the `SpectralMoments` (`bandwidth` `q`, `mean_frequency` `ω̄`).
    """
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
    psd = min_pivot(cov_safe + 1e-8 * scale * eye) > 0.0
    floor = variance_floor(dtype)
    valid = finite & psd & (lambda0 > floor * scale) & (lambda2 > floor * scale)
    lambda0 = jnp.where(valid, lambda0, 1.0)
    lambda2 = jnp.where(valid, lambda2, 1.0)
    cov = jnp.where(valid, cov, eye)
    A_safe = jnp.where(valid, A, -eye)

    # λ₁ = -(2/π) ∫₀^∞ C A (uI - A)⁻¹ Σ∞ Cᵀ du, trapezoid in v = log u over the spectrum's
    # range (bounded without eigenvalues by |A| and 1/|A⁻¹|) plus a margin each side.
    norm_a = jnp.sqrt(jnp.sum(A_safe * A_safe))
    A_inv = solve_small(A_safe, eye)
    norm_inv = jnp.sqrt(jnp.sum(A_inv * A_inv))
    v_lo = -jnp.log(norm_inv) - _MARGIN
    v_hi = jnp.log(norm_a) + _MARGIN
    v = jnp.linspace(v_lo, v_hi, _NUM_NODES, dtype=dtype)
    h = (v_hi - v_lo) / (_NUM_NODES - 1)
    u = jnp.exp(v)
    rhs = cov @ C  # Σ∞ Cᵀ
    shifted = u[:, None, None] * eye - A_safe
    both = solve_small(shifted, jnp.broadcast_to(rhs[:, None], (_NUM_NODES, q, 1)))[..., 0]
    left = solve_small(jnp.swapaxes(shifted, -1, -2),
                       jnp.broadcast_to(C[:, None], (_NUM_NODES, q, 1)))[..., 0]
    integrand = -(both @ CA) * u  # du = u dv
    lambda1 = (2.0 / jnp.pi) * h * jnp.sum(integrand)
    lambda1 = jnp.where(valid, lambda1, 0.0)
    # h = Cov(x, ŷ) = (1/π) ∫₀^∞ [(uI - A)⁻¹ Σ∞ Cᵀ - Σ∞ (uI - Aᵀ)⁻¹ Cᵀ] du (module docstring)
    hilbert = (h / jnp.pi) * jnp.sum((both - left @ cov) * u[:, None], axis=0)
    hilbert = jnp.where(valid, hilbert, 0.0)
    reg = 1e3 * jnp.finfo(dtype).eps * jnp.trace(cov) / q
    quadrature = solve_small(cov + reg * eye, hilbert[:, None])[:, 0]
    return SpectralMoments(lambda0, lambda1, lambda2, valid, hilbert, quadrature)


def sdof_bandwidth(zeta) -> Float[Array, ""]:
    """Closed-form `q` of `ẍ + 2ζω ẋ + ω² x = white noise` (Vanmarcke 1972), `0 < ζ < 1`:
    `q² = 1 - (1 - (2/π) atan(ζ / sqrt(1-ζ²)))² / (1 - ζ²)`."""
    zeta = jnp.asarray(zeta)
    s = jnp.sqrt(1.0 - zeta**2)
    q2 = 1.0 - (1.0 - (2.0 / jnp.pi) * jnp.arctan(zeta / s)) ** 2 / (1.0 - zeta**2)
    return jnp.sqrt(q2)
