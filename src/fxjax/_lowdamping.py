"""Clumping-aware hazards for lightly damped plants (ζ < 0.2), where Eq. (1) counts every
crossing of a clump as a new excursion (paper, Remark 2). See `docs/low_damping.md`.

- `"vanmarcke"` (`VanmarckeHazard`): Vanmarcke's (1975) correction of the Rice rate by the
  fraction of crossings that start a new clump, made nonstationary.
- `"envelope"` (`EnvelopeHazard`): count a crossing only if the analytic-signal envelope
  `|y + iŷ|` a look-back `τ` earlier was inside the wall's level, from the exact joint
  Gaussian of the state now and then (`ŷ`: the Hilbert partner of `y`, a linear functional of
  the state); no empirical constant; time-invariant and time-varying plants.
- `"lookback"` (`LookbackHazard`): the envelope look-back made per wall and per mode: count
  a crossing only if the envelope was inside at the previous crossing opportunity of the
  opposite wall and of the same wall, look-backs from the analytic signal's coherence and
  the autocovariance (several modes: where their phases realign); no empirical constant.
- `"depletion"` (`DepletionHazard`): `"lookback"` times the factor by which the survivors'
  depleted envelope lowers it, from a Markov chain of envelope samples (Rician transitions,
  killed at the walls) over the last 20 periods, its memory that of the exact coherences
  over the window (a time-varying plant: in units of the true past envelope variance); no
  empirical constant.
- `"auto"`: the recommended method, `"depletion"` (see `AutoHazard`).

All are pure functions of `(HazardInputs, WallState)` and the plant constants returned by
`init(system)` (computed once per solve), so the joint and the batched solves use them
unchanged. No LAPACK custom call is compiled (see `fxjax._spectral.solve_small`).
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._corridor import WallState
from ._gaussian import expected_positive_part, log_prob_inside, variance_floor
from ._hazard import (
    AbstractHazard,
    AbstractKinkedHazard,
    HazardInputs,
    RiceHazard,
    register_hazard,
)
from ._linalg import expm
from ._spectral import SpectralMoments, spectral_moments
from ._system import LinearSystem, covariance_rhs, van_loan

_SQRT_2PI = float(np.sqrt(2.0 * np.pi))


def _safe_div(a, b, floor):
    ok = jnp.abs(b) > floor
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


class _PlantConstants(eqx.Module):
    """What Vanmarcke's hazard needs from the plant: the stationary spectral moments (None for
    a time-varying plant: frozen at `t`) and `G(t)`."""

    moments: SpectralMoments | None
    G: Callable

    def at(self, inputs: HazardInputs, C) -> tuple[SpectralMoments, Array]:
        G = self.G(inputs.t)
        if self.moments is not None:
            return self.moments, G
        return spectral_moments(inputs.A, G, C), G  # frozen-time moments


def _plant_constants(system: LinearSystem) -> _PlantConstants:
    if system.time_invariant:
        A = system.A.value
        G = system.G.value
        return _PlantConstants(spectral_moments(A, G, system.C), system.G)
    return _PlantConstants(None, system.G)


def _envelope_growth(inputs: HazardInputs, G, mean_frequency):
    """`g = σ̇_E / σ_E` of the energy-envelope scale `σ_E² = (Σ_y + Σ_ẏ / ω̄²) / 2`, from
    `Σ' = AΣ + ΣAᵀ + GGᵀ` (0 at stationarity; free of the `2ω` ripple of `Σ_y` alone)."""
    dcov = covariance_rhs(inputs.A, G, inputs.cov)
    CA = inputs.C @ inputs.A
    w2 = mean_frequency**2
    var_e = inputs.cov_y + inputs.cov_ydot / w2
    dvar_e = inputs.C @ dcov @ inputs.C + CA @ dcov @ CA / w2
    return 0.5 * _safe_div(dvar_e, var_e, variance_floor(var_e.dtype)), var_e


class VanmarckeHazard(AbstractHazard):
    r"""Vanmarcke's (1975) clumping correction of the Rice rate, made nonstationary.

    For each wall `w` at distance `r_w = |d_w| / σ_y(t)` (in standard deviations):

    $h = \sum_w \nu_w \min(F_w, 1/n)$, $F_w = [1 - e^{-x_w}] / [1 - e^{-r_w^2/2}]$,

    where `ν_w` is the exact (moving-wall) Rice out-crossing rate of wall `w`, `n` the
    probability of being inside (Eq. 5), and `x_w = ν_{a,w} / Σ_v ν_v` the number of envelope
    upcrossings of level `|d_w|` per crossing of the barrier (the inverse mean clump size),
    with the envelope rate of a Rayleigh envelope with bandwidth `q_e = q^{1.2}`:

    $\nu_{a,w} = r_w e^{-r_w^2/2} E[(q_e ω̄ Z + r_w g)^+]$, `Z ~ N(0, 1)`.

    `g = σ̇_E/σ_E` is the relative growth rate of the energy envelope (`growth=True`), which
    counts the new clumps made by a growing variance (the build-up from rest); with
    `growth=False` (`g = 0`) and symmetric fixed walls in stationarity this is exactly
    Vanmarcke's two-sided `x = √(π/2) q_e r`, and his one-sided `√(2π) q_e r` for one wall.
    The cap `1/n` keeps `h` at or below `"rice"` (it binds only for `r ≲ 2.5 q_e`).

    `q` and `ω̄ = sqrt(λ₂/λ₀)` are the stationary ones of a time-invariant plant (computed once
    in `init`), frozen-time ones of a time-varying plant; where the (frozen) plant has no
    stationary covariance (unstable), `q = 1` is used: the correction is then mild.
    """

    exponent: float = eqx.field(static=True, default=1.2)
    growth: bool = eqx.field(static=True, default=True)

    def init(self, system: LinearSystem) -> _PlantConstants:
        return _plant_constants(system)

    def __call__(self, inputs: HazardInputs, walls: WallState,
                 state: _PlantConstants) -> Float[Array, ""]:
        moments, G = state.at(inputs, inputs.C)
        dtype = inputs.cov_y.dtype
        floor = variance_floor(dtype)
        rice_l, rice_u = RiceHazard().wall_terms(inputs, walls)  # ν_w / n
        n = jnp.exp(log_prob_inside(walls.lower, walls.upper, inputs.cov_y))
        q_e = moments.bandwidth ** self.exponent
        w_bar = moments.mean_frequency
        if self.growth:
            g, _ = _envelope_growth(inputs, G, w_bar)
        else:
            g = jnp.zeros((), dtype)
        cov_y = jnp.where(inputs.degenerate, 1.0, inputs.cov_y)
        sd_y = jnp.sqrt(cov_y)

        def wall(d, velocity, sign):
            present = jnp.isfinite(d) & ~inputs.degenerate
            d = jnp.where(present, d, 1.0)
            r = jnp.abs(d) / sd_y
            h = d * inputs.cov_rho / cov_y  # Eq. (8), (9)
            flux = RiceHazard().flux(sign * h, -sign * velocity, inputs.cov_c)
            return present, r, flux

        sides = (wall(walls.lower, walls.lower_velocity, -1.0),
                 wall(walls.upper, walls.upper_velocity, 1.0))

        def factor(side, rice):
            present, r, _ = side
            # x_w = ν_a,w / Σ_v ν_v with ν_v = e^{-r_v²/2} flux_v / (√(2π) σ_y): the Gaussian
            # factors are taken relative to wall w's, so nothing underflows at the start.
            nu_a = r * expected_positive_part(r * g, (q_e * w_bar) ** 2) * _SQRT_2PI * sd_y
            den_total = sum(
                jnp.where(p_v, jnp.exp(jnp.minimum(0.5 * (r * r - r_v * r_v), 700.0)) * f_v,
                          0.0)
                for p_v, r_v, f_v in sides)
            x = _safe_div(nu_a, den_total, floor)
            den = -jnp.expm1(-0.5 * r * r)
            nF = n * -jnp.expm1(-x) / jnp.maximum(den, floor)
            return jnp.where(present, rice * jnp.minimum(nF, 1.0), 0.0)

        return factor(sides[0], rice_l) + factor(sides[1], rice_u)


register_hazard("vanmarcke", VanmarckeHazard)


def _gauss_legendre(num: int):
    x, w = np.polynomial.legendre.leggauss(num)
    return x, w


class _LookBack(eqx.Module):
    """Plant constants of the look-back for a time-invariant plant: the stationary moments
    (with the Hilbert projection), `τ`, `Φ(τ) = e^{Aτ}`, `Ψ = e^{-Aτ}` and `Q(τ)`."""

    moments: SpectralMoments
    tau: Float[Array, ""]
    Phi: Float[Array, "q q"]
    Psi: Float[Array, "q q"]
    Q: Float[Array, "q q"]


class _TimeVaryingPlant(eqx.Module):
    """A time-varying plant's `A(t)`, `G(t)`: the look-back is integrated at each `t`."""

    A: Callable
    G: Callable


def _look_back_time(moments: SpectralMoments, lag: float):
    """`τ = 2π lag / ω_c`, `ω_c = λ₁/λ₀` the mean instantaneous frequency (a clump's crossings
    of one wall are one period apart)."""
    return 2.0 * jnp.pi * lag / moments.centroid_frequency


_NUM_TAU = 64


def _opportunity_lags(A, G, C, moments: SpectralMoments, num=_NUM_TAU):
    """`(τ_o, τ_s)`: the look-backs to the previous crossing opportunity of the opposite wall
    and of the same wall. On `τ ∈ [T/2, 3T]`, `T = 2π/ω_c`: `τ_o` maximises the analytic
    signal's coherence `|E[z(t) z̄(t-τ)]|` (the envelope remembers most; half a period for one
    mode, the next realignment of the modes' phases for several), `τ_s` the autocovariance
    `E[y(t) y(t-τ)]` (the same sign: a full period for one mode)."""
    from ._spectral import stationary_covariance

    dtype = A.dtype
    T = 2.0 * jnp.pi / moments.centroid_frequency
    cov = stationary_covariance(A, G)
    ell = moments.quadrature
    taus = T * (0.5 + 2.5 * jnp.asarray(np.linspace(0.0, 1.0, num), dtype))
    R = jax.vmap(lambda tt: expm(A * tt))(taus) @ cov  # Cov(x(t), x(t-τ))
    r_yy = jnp.einsum("i,kij,j->k", C, R, C)
    r_hh = jnp.einsum("i,kij,j->k", ell, R, ell)
    r_hy = jnp.einsum("i,kij,j->k", ell, R, C)
    r_yh = jnp.einsum("i,kij,j->k", C, R, ell)
    coh = (r_yy + r_hh) ** 2 + (r_hy - r_yh) ** 2
    tau_o = jnp.where(moments.valid, taus[jnp.argmax(coh)], 0.5 * T)
    tau_s = jnp.where(moments.valid, taus[jnp.argmax(r_yy)], T)
    return tau_o, tau_s


def _backward_transition(A_fn, G_fn, t, tau, cov, num_steps):
    """`Σ(t - τ)` and `Φ(t, t - τ)` of a time-varying plant from `Σ(t)`: classical RK4 in
    `s` from `t` down to `t - τ` on `dΣ/ds = AΣ + ΣAᵀ + GGᵀ` and `∂Φ(t, s)/∂s = -Φ(t, s) A(s)`
    (the exact inverse of the forward propagation, so exact up to the RK4 error
    `O((ω h)⁴)`, `h = τ/num_steps`). Matmul only."""
    q = cov.shape[0]
    h = -tau / num_steps

    def f(s, S, P):
        A = A_fn(s)
        G = G_fn(s)
        return covariance_rhs(A, G, S), -P @ A

    S = cov
    P = jnp.eye(q, dtype=cov.dtype)
    s = t
    for _ in range(num_steps):
        k1 = f(s, S, P)
        k2 = f(s + 0.5 * h, S + 0.5 * h * k1[0], P + 0.5 * h * k1[1])
        k3 = f(s + 0.5 * h, S + 0.5 * h * k2[0], P + 0.5 * h * k2[1])
        k4 = f(s + h, S + h * k3[0], P + h * k3[1])
        S = S + h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        P = P + h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        s = s + h
    return S, P


def _disk_regulariser(dtype) -> float:
    """`reg` of `_disk_probability(_radial)`: a variance floor relative to `radius²`,
    `1e-2 · √eps` of the dtype (the envelope and look-back hazards share it)."""
    return float(np.sqrt(np.finfo(dtype).eps)) * 1e-2


def _disk_probability(mean, cov, radius, nodes, weights, reg):
    """`P(|z| < radius)` for `z ~ N(mean, cov)` in 2-D: `P = ∫ P(|z₂| < √(ρ² - z₁²) | z₁)
    dΦ(z₁)`, Gauss-Legendre in the probability coordinate `u = Φ((z₁ - mean₁)/sd₁)` over the
    disk's range (so the Gaussian weight needs no resolving: exact for a point mass), exact
    normal cdf in `z₂ | z₁`. `reg` (a variance, relative to `radius²`) regularises a
    (near-)deterministic `z`."""
    from jax.scipy.special import ndtr, ndtri

    dtype = mean.dtype
    r2 = radius * radius
    # Clamped so that an indefinite reconstruction (other starts) gives no NaN.
    v11 = jnp.maximum(cov[0, 0], 0.0) + reg * r2
    v22 = jnp.maximum(cov[1, 1], 0.0) + reg * r2
    v12 = jnp.clip(cov[0, 1], -jnp.sqrt(v11 * v22), jnp.sqrt(v11 * v22))
    s1 = jnp.sqrt(v11)
    cond_var = jnp.maximum(v22 - v12 * v12 / v11, reg * r2)
    s2 = jnp.sqrt(cond_var)
    u_lo = ndtr((-radius - mean[0]) / s1)
    u_hi = ndtr((radius - mean[0]) / s1)
    eps = jnp.finfo(dtype).eps
    u = jnp.clip(0.5 * (u_hi + u_lo) + 0.5 * (u_hi - u_lo) * nodes, eps, 1.0 - eps)
    z1 = mean[0] + s1 * ndtri(u)
    m2 = mean[1] + v12 / v11 * (z1 - mean[0])
    width = jnp.sqrt(jnp.maximum(r2 - z1 * z1, 0.0))
    inner = ndtr((width - m2) / s2) - ndtr((-width - m2) / s2)
    return jnp.clip(0.5 * (u_hi - u_lo) * jnp.sum(weights * inner), 0.0, 1.0)


class EnvelopeHazard(AbstractHazard):
    r"""Count a crossing only if it starts a new clump: the Rice flux through each wall,
    restricted to paths whose analytic-signal envelope `a = |y + iŷ|` a look-back `τ` earlier
    was below the wall's level `|d_w|`:

    $h = \sum_w \frac{1}{n} E[(u_w)^+ ; y = d_w, a(t-τ) < |d_w|]\, p_y(d_w)$,

    from the exact joint Gaussian of `x(t)` and `x(t-τ)`, `Cov(x(t), x(t-τ)) = Φ Σ(t-τ)`.
    `u_w` is the outward speed relative to the wall (as in `"rice"`), so `0 ≤ h ≤ "rice"`.

    - `ŷ ≈ ℓᵀ x`, `ℓ = Σ∞⁻¹ Cov(x, ŷ)`, the projection of the Hilbert transform of `y` on the
      state (`fxjax._spectral`): for a sum of lightly damped modes `≈ -ẏ_k/ω_k` per mode, so
      the envelope follows each mode's own phase (the energy envelope `y² + ẏ²/ω̄²` with one
      `ω̄` mixes modes and ripples).
    - `τ = 2π lag / ω_c`, `ω_c = λ₁/λ₀` the mean instantaneous frequency; `lag` in periods
      (default 1/2: the previous crossing opportunity, the opposite wall half a period ago).
    - Past covariance from `Σ(t)` alone (the hazard stays pure): for a time-invariant plant
      `Σ(t) = Φ Σ(t-τ) Φᵀ + Q(τ)`, so `M = Ψ (Σ(t) - Q) Ψᵀ`, `Ψ = e^{-Aτ}`; for a
      time-varying plant `M` and `Φ(t, t-τ)` by RK4 backwards over `[t-τ, t]` with the true
      `A(s), G(s)` (`num_steps`), and `ℓ`, `ω_c` frozen at `t`. From rest, `M` is PSD once
      `t - t0 ≥ τ` (then exact) and NSD before (the look-back reaches before the start, where
      the plant was at rest: `Σ(t-τ) = 0`, every crossing is new), so `Σ(t-τ) = M` if
      `ρ = tr M / |M|_F ≥ 1`, 0 if `ρ ≤ -1`, `M (ρ + 1)/2` between (keeps `h` continuous).
      Exact for a start from rest and from stationarity.

    A (frozen) plant without a stationary spectrum (unstable) gets no correction (`"rice"`).
    """

    lag: float = eqx.field(static=True, default=0.5)
    num_velocity_nodes: int = eqx.field(static=True, default=8)
    num_position_nodes: int = eqx.field(static=True, default=8)
    num_steps: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        if not self.lag > 0:
            raise ValueError(f"`lag` must be positive, got {self.lag}")
        for name in ("num_velocity_nodes", "num_position_nodes", "num_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"`{name}` must be at least 1")

    def init(self, system: LinearSystem) -> _LookBack | _TimeVaryingPlant:
        if not system.time_invariant:
            return _TimeVaryingPlant(system.A, system.G)
        A = system.A.value
        G = system.G.value
        moments = spectral_moments(A, G, system.C)
        tau = _look_back_time(moments, self.lag)
        Phi, Q = van_loan(A, G, tau)
        Psi, _ = van_loan(-A, jnp.zeros_like(G), tau)
        return _LookBack(moments, tau, Phi, Psi, Q)

    def __call__(self, inputs: HazardInputs, walls: WallState,
                 state: _LookBack | _TimeVaryingPlant) -> Float[Array, ""]:
        dtype = inputs.cov_y.dtype
        floor = variance_floor(dtype)
        reg = _disk_regulariser(dtype)
        rice_l, rice_u = RiceHazard().wall_terms(inputs, walls)
        C = inputs.C
        CA = C @ inputs.A

        # ---- past covariance M = Σ(t-τ) (unramped) and Φ(t, t-τ) ----
        if isinstance(state, _LookBack):
            moments = state.moments
            M = state.Psi @ (inputs.cov - state.Q) @ state.Psi.T
            Phi = state.Phi
        else:
            moments = spectral_moments(inputs.A, state.G(inputs.t), C)  # frozen at t
            tau = _look_back_time(moments, self.lag)
            M, Phi = _backward_transition(state.A, state.G, inputs.t, tau, inputs.cov,
                                          self.num_steps)
        M = 0.5 * (M + M.T)
        # M is PSD (ρ = tr M / |M| ≥ 1) or NSD (ρ ≤ -1) from rest; a ramp between keeps the
        # hazard continuous for an indefinite M (starts other than rest or stationarity).
        norm2 = jnp.sum(M * M)
        nonzero = norm2 > jnp.finfo(dtype).tiny
        rho = jnp.trace(M) / jnp.sqrt(jnp.where(nonzero, norm2, 1.0))
        past = M * jnp.where(nonzero, jnp.clip(0.5 * (rho + 1.0), 0.0, 1.0), 0.0)
        Mz = jnp.stack([C, moments.quadrature])  # z = (y, ŷ) at t - τ
        cov_z = Mz @ past @ Mz.T
        cross = Mz @ past @ Phi.T  # Cov(z, x(t))
        c_zy = cross @ C
        c_zv = cross @ CA

        cov_y = jnp.where(inputs.degenerate, 1.0, inputs.cov_y)
        cov_c = inputs.cov_c
        c_ok = cov_c > floor * cov_y
        sd_c = jnp.sqrt(jnp.where(c_ok, cov_c, cov_y))
        # Condition z on y = d (scalar), then on ẏ = h + sd_c ξ.
        cov_z1 = cov_z - jnp.outer(c_zy, c_zy) / cov_y
        c_zv1 = c_zv - c_zy * inputs.cov_rho / cov_y
        k = jnp.where(c_ok, c_zv1 / sd_c, 0.0)
        cov_z2 = cov_z1 - jnp.outer(k, k)

        xv, wv = _gauss_legendre(self.num_velocity_nodes)
        xp, wp = _gauss_legendre(self.num_position_nodes)
        xv, wv, xp, wp = (jnp.asarray(a, dtype) for a in (xv, wv, xp, wp))

        def fraction(d, velocity, sign):
            present = jnp.isfinite(d) & ~inputs.degenerate
            d = jnp.where(present, d, 1.0)  # a dummy wall at 1: no 0-radius disk
            h = d * inputs.cov_rho / cov_y  # Eq. (8), (9)
            # Outward speed u = sign (ẏ - ḋ) > 0  <=>  sign ξ > sign ξ0; the weight
            # (t - sign ξ0)⁺ φ(t) in t = sign ξ, on its range to 6 standard deviations.
            xi0 = jnp.where(c_ok, (velocity - h) / sd_c, 0.0)
            t0 = jnp.maximum(sign * xi0, -6.0)
            t1 = jnp.maximum(t0, 0.0) + 6.0
            half = 0.5 * (t1 - t0)
            t = 0.5 * (t1 + t0) + half * xv
            weight = wv * half * (t - sign * xi0) * jnp.exp(-0.5 * t * t)
            xi = sign * t
            mean1 = c_zy * d / cov_y
            means = mean1[None, :] + xi[:, None] * k[None, :]
            radius = jnp.maximum(jnp.abs(d), floor)
            inside = jax.vmap(lambda m: _disk_probability(m, cov_z2, radius, xp, wp, reg))(means)
            frac = _safe_div(jnp.sum(weight * inside), jnp.sum(weight), floor)
            return jnp.where(present, jnp.clip(frac, 0.0, 1.0), 0.0)

        f_l = fraction(walls.lower, walls.lower_velocity, -1.0)
        f_u = fraction(walls.upper, walls.upper_velocity, 1.0)
        ok = moments.valid
        f_l = jnp.where(ok, f_l, 1.0)
        f_u = jnp.where(ok, f_u, 1.0)
        return rice_l * f_l + rice_u * f_u


register_hazard("envelope", EnvelopeHazard)


# ======================================================================================
# Look-back to the previous crossing opportunities (issue 12, round 2)
# ======================================================================================


def _disk_probability_radial(means, cov, radius, reg):
    """`P(|z| < radius)`, `z ~ N(mean, cov)` in 2-D, for a batch of `means` `(n, 2)`, in
    closed form along the mean's direction `u`: `|z|² = z_u² + z_v²`, with `z_v²` replaced by
    its mean, so `P ≈ Φ((ρ' - μ_u)/s_u) - Φ((-ρ' - μ_u)/s_u)`, `ρ' = sqrt(ρ² - E z_v²)`,
    `μ_u = |mean|`. Exact for `cov → 0` (the look-back from rest) and along the axis; the
    error is second order in the spread across the axis relative to the radius (which is
    small here: the past envelope given the present lies near the radius, the past value of
    `ŷ` near 0 at the previous extreme)."""
    from jax.scipy.special import ndtr

    dtype = means.dtype
    r2 = radius * radius
    norm2 = jnp.sum(means * means, axis=-1)
    ok = norm2 > jnp.finfo(dtype).tiny * r2
    inv = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, norm2, 1.0)), 0.0)
    u = jnp.where(ok[:, None], means * inv[:, None], jnp.array([1.0, 0.0], dtype))
    v = jnp.stack([-u[:, 1], u[:, 0]], axis=-1)
    mu = jnp.where(ok, jnp.sqrt(jnp.where(ok, norm2, 1.0)), 0.0)  # double-where: no sqrt'(0)
    var_u = jnp.maximum(jnp.einsum("ni,ij,nj->n", u, cov, u), 0.0) + reg * r2
    var_v = jnp.maximum(jnp.einsum("ni,ij,nj->n", v, cov, v), 0.0)
    rho = jnp.sqrt(jnp.maximum(r2 - var_v, reg * r2))
    s = jnp.sqrt(var_u)
    return jnp.clip(ndtr((rho - mu) / s) - ndtr((-rho - mu) / s), 0.0, 1.0)


def _ramp(M, dtype):
    """A past covariance from its reconstruction `M` (PSD when the look-back stays after
    the start, NSD from rest before it, where `Σ(t-τ) = 0`): `M (ρ + 1)/2` clipped to
    `[0, 1]`, `ρ = tr M / |M|_F` (as in `EnvelopeHazard`)."""
    M = 0.5 * (M + M.T)
    norm2 = jnp.sum(M * M)
    nonzero = norm2 > jnp.finfo(dtype).tiny
    rho = jnp.trace(M) / jnp.sqrt(jnp.where(nonzero, norm2, 1.0))
    return M * jnp.where(nonzero, jnp.clip(0.5 * (rho + 1.0), 0.0, 1.0), 0.0)


class _OpportunityTI(eqx.Module):
    """Time-invariant constants of `LookbackHazard`: moments and, per look-back
    `τ_k ∈ (τ_o, τ_s)`, `Φ_k = e^{Aτ_k}`, `Ψ_k = e^{-Aτ_k}`, `Q_k = Q(τ_k)`."""

    moments: SpectralMoments
    tau: Float[Array, " 2"]
    Phi: Float[Array, "2 q q"]
    Psi: Float[Array, "2 q q"]
    Q: Float[Array, "2 q q"]


class LookbackHazard(AbstractHazard):
    r"""Count a crossing of wall `w` only if the path had no crossing at its *previous
    crossing opportunities*: the opposite wall a look-back `τ_o` earlier and wall `w` itself
    `τ_s` earlier, judged by the analytic-signal envelope `a = |y + iŷ|` there:

    $h = \sum_w \frac{1}{n} p_y(d_w) E[(u_w)^+ \min(P_o, P_s) | y = d_w]$,
    $P_o = P(a(t-τ_o) < |d_{w'}| \mid x(t))$, $P_s = P(a(t-τ_s) < |d_w| \mid x(t))$,

    from the exact joint Gaussian of `x(t)` and `x(t-τ)` (as `EnvelopeHazard`); `w'` the
    other wall (none: `P_o = 1`), `u_w` the outward speed relative to the wall, so
    `0 ≤ h ≤ "rice"`. The two events are nearly comonotone for a slowly varying envelope,
    so their joint probability is taken as the smaller one (the Fréchet upper bound).

    - Look-backs (time-invariant plant, once in `init`): on `τ ∈ [T/2, 3T]`, `T = 2π/ω_c`,
      `τ_o` maximises the coherence `|E[z(t) z̄(t-τ)]|` of `z = y + iŷ` and `τ_s` the
      autocovariance `E[y(t) y(t-τ)]`. One lightly damped mode: `τ_o = T/2` (the opposite
      extreme), `τ_s = T` (the same extreme, one period back). Several modes: the lags at
      which the modes' phases realign, so the envelope sample is that of the clump (the
      Hilbert envelope of a sum of far modes beats, and half a mean period back samples a
      beat minimum). No fitted constant.
    - Time-varying plant: `τ_o = T/2`, `τ_s = T` of the frozen plant at `t`, `Σ(t-τ)` and
      `Φ(t, t-τ)` by RK4 backwards with the true `A(s), G(s)` (`num_steps` per half period).
    - The disk probability `P(a < ρ)` of the 2-D Gaussian `(y, ŷ)(t-τ) | x(t)` is taken in
      closed form along its mean's direction (`radial=True`, `_disk_probability_radial`;
      within 0.2 % in `P` of the 2-D quadrature `radial=False` on Au & Beck), the outward
      speed by `num_velocity_nodes` Gauss-Laguerre nodes in `(u/σ)²/2`.

    A (frozen) plant without a stationary spectrum (unstable) gets no correction (`"rice"`).
    """

    num_velocity_nodes: int = eqx.field(static=True, default=3)
    num_position_nodes: int = eqx.field(static=True, default=8)
    num_steps: int = eqx.field(static=True, default=8)
    radial: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        for name in ("num_velocity_nodes", "num_position_nodes", "num_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"`{name}` must be at least 1")

    def init(self, system: LinearSystem):
        if not system.time_invariant:
            return _TimeVaryingPlant(system.A, system.G)
        A = system.A.value
        G = system.G.value
        moments = spectral_moments(A, G, system.C)
        taus = jnp.stack(_opportunity_lags(A, G, system.C, moments))
        Phi, Q = jax.vmap(lambda tt: van_loan(A, G, tt))(taus)
        Psi = jax.vmap(lambda tt: expm(-A * tt))(taus)
        return _OpportunityTI(moments, taus, Phi, Psi, Q)

    def _pasts(self, inputs, state):
        """`(moments, [(Σ(t-τ_k), Φ(t, t-τ_k))])`, `k = o, s`."""
        dtype = inputs.cov_y.dtype
        if isinstance(state, _OpportunityTI):
            return state.moments, [
                (_ramp(state.Psi[k] @ (inputs.cov - state.Q[k]) @ state.Psi[k].T, dtype),
                 state.Phi[k]) for k in range(2)]
        moments = spectral_moments(inputs.A, state.G(inputs.t), inputs.C)  # frozen at t
        half = jnp.pi / moments.centroid_frequency
        S1, P1 = _backward_transition(state.A, state.G, inputs.t, half, inputs.cov,
                                      self.num_steps)
        S2, P2 = _backward_transition(state.A, state.G, inputs.t - half, half, S1,
                                      self.num_steps)
        return moments, [(_ramp(S1, dtype), P1), (_ramp(S2, dtype), P1 @ P2)]

    def __call__(self, inputs: HazardInputs, walls: WallState, state) -> Float[Array, ""]:
        lower, upper, _ = self.wall_terms(inputs, walls, state)
        return lower + upper

    def wall_terms(self, inputs: HazardInputs, walls: WallState, state):
        """`(lower, upper, moments)`: each wall's term of the hazard and the (frozen)
        spectral moments used."""
        dtype = inputs.cov_y.dtype
        floor = variance_floor(dtype)
        reg = _disk_regulariser(dtype)
        rice_l, rice_u = RiceHazard().wall_terms(inputs, walls)
        C = inputs.C
        CA = C @ inputs.A
        moments, pasts = self._pasts(inputs, state)
        Mz = jnp.stack([C, moments.quadrature])  # z = (y, ŷ) at t - τ
        cov_y = jnp.where(inputs.degenerate, 1.0, inputs.cov_y)
        sd_y = jnp.sqrt(cov_y)
        cov_c = inputs.cov_c
        c_ok = cov_c > floor * cov_y
        sd_c = jnp.sqrt(jnp.where(c_ok, cov_c, cov_y))

        def conditioned(past, Phi):
            cov_z = Mz @ past @ Mz.T
            cross = Mz @ past @ Phi.T  # Cov(z, x(t))
            c_zy = cross @ C
            c_zv = cross @ CA
            cov_z1 = cov_z - jnp.outer(c_zy, c_zy) / cov_y
            c_zv1 = c_zv - c_zy * inputs.cov_rho / cov_y
            k = jnp.where(c_ok, c_zv1 / sd_c, 0.0)
            return c_zy, k, cov_z1 - jnp.outer(k, k)

        lags = [conditioned(*p) for p in pasts]  # opposite wall's, same wall's
        xl, wl = np.polynomial.laguerre.laggauss(self.num_velocity_nodes)
        xp, wp = _gauss_legendre(self.num_position_nodes)
        xl, wl, xp, wp = (jnp.asarray(a, dtype) for a in (xl, wl, xp, wp))
        big = 40.0 * sd_y

        def level(d):
            return jnp.where(jnp.isfinite(d), jnp.minimum(jnp.abs(d), big), big)

        def fraction(d, velocity, sign, d_opp):
            present = jnp.isfinite(d) & ~inputs.degenerate
            d = jnp.where(present, d, 1.0)
            h = d * inputs.cov_rho / cov_y
            xi0 = jnp.where(c_ok, (velocity - h) / sd_c, 0.0)
            # Outward speed u ∝ t - t0 > 0, t = sign ξ ~ N(0, 1): the weight (t - t0) φ(t)
            # on t > t0 is, in s = (t - t0)²/2, e^{-s} e^{-t0 √(2s) - t0²/2}/√(2π) ds:
            # Gauss-Laguerre in s (exact for a fixed wall at the stationary state, t0 = 0).
            t0 = jnp.clip(sign * xi0, -6.0, 6.0)
            t = t0 + jnp.sqrt(2.0 * xl)
            weight = wl * jnp.exp(-t0 * (t - t0) - 0.5 * t0 * t0)
            xi = sign * t
            total = jnp.sum(weight)

            def frac(lag, radius):
                c_zy, k, cov_z2 = lag
                means = (c_zy * d / cov_y)[None, :] + xi[:, None] * k[None, :]
                radius = jnp.maximum(radius, floor)
                if self.radial:
                    inside = _disk_probability_radial(means, cov_z2, radius, reg)
                else:
                    inside = jax.vmap(
                        lambda m: _disk_probability(m, cov_z2, radius, xp, wp, reg))(means)
                return _safe_div(jnp.sum(weight * inside), total, floor)

            # No crossing at either previous opportunity: the events are nearly comonotone
            # (a slow envelope), so their joint probability is taken as the smaller one.
            f = jnp.minimum(frac(lags[0], level(d_opp)), frac(lags[1], level(d)))
            return jnp.where(present, jnp.clip(f, 0.0, 1.0), 0.0)

        f_l = fraction(walls.lower, walls.lower_velocity, -1.0, walls.upper)
        f_u = fraction(walls.upper, walls.upper_velocity, 1.0, walls.lower)
        ok = moments.valid
        return rice_l * jnp.where(ok, f_l, 1.0), rice_u * jnp.where(ok, f_u, 1.0), moments


register_hazard("lookback", LookbackHazard)


# ======================================================================================
# The survivors' depleted envelope: a Markov chain of envelope samples (issue 12, round 3)
# ======================================================================================


def _coherence(A, G, C, moments: SpectralMoments, tau, num_samples: int):
    """`(ρ, σ²)`: the one-step coherence of the envelope chain and `σ² = E|z|²/2` (the
    Rayleigh scale of the envelope `|z|`) of the analytic signal `z = y + iŷ` of the
    stationary plant, for samples `τ` apart.

    The exact coherences `γ_k = |E[z(t) z̄(t-kτ)]| / E|z|²` over the window (`k = 1…m`) are
    not a geometric sequence for several modes (their phases drift apart and realign, their
    decay rates differ); the chain's `ρ^k` is. `γ_k²` is the correlation of the squared
    envelope `|z|²` at lag `kτ` (exact for a circular complex Gaussian `z`), `ρ^{2k}` the
    chain's, so `ρ` is taken such that the two have the same sum over the window,
    `Σ_k ρ^{2k} = Σ_k γ_k²` (the squared envelope's memory over the window; the integral
    time scale matched, as in fitting an AR(1) model). One lightly damped mode: `γ_k ≈ γ_1^k`,
    so `ρ ≈ γ_1 ≈ e^{-ζωτ}`. Differentiable: the root by bisection, then one Newton step
    (the implicit-function gradient)."""
    from ._spectral import stationary_covariance

    dtype = A.dtype
    cov = stationary_covariance(A, G)
    ell = moments.quadrature
    Phi = expm(A * tau)
    power = C @ cov @ C + ell @ cov @ ell  # E|z|²
    R, total = cov, jnp.zeros((), dtype)
    for _ in range(num_samples):
        R = Phi @ R  # Cov(x(t), x(t - kτ))
        re = C @ R @ C + ell @ R @ ell
        im = ell @ R @ C - C @ R @ ell
        total = total + (re * re + im * im)
    ok = power > jnp.finfo(dtype).tiny
    power_s = jnp.where(ok, power, 1.0)
    x_max = (1.0 - 1e-6) ** 2
    ks = jnp.arange(1, num_samples + 1, dtype=dtype)
    target = jnp.clip(jnp.where(ok, total / (power_s * power_s), 0.0), 0.0,
                      jnp.sum(x_max**ks))

    def f(x):  # Σ_k x^k, x = ρ²
        return jnp.sum(x ** ks)

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        below = f(mid) < target
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 60, bisect, (jnp.zeros((), dtype), jnp.asarray(x_max, dtype)))
    x0 = jax.lax.stop_gradient(0.5 * (lo + hi))
    df = jnp.sum(ks * x0 ** (ks - 1.0))
    x = jnp.clip(x0 - (f(x0) - target) / df, 0.0, x_max)
    rho = jnp.sqrt(jnp.maximum(x, jnp.finfo(dtype).tiny))
    return rho, 0.5 * power


def _cell_edges(num_cells: int, span: float, dtype):
    return jnp.asarray(np.linspace(0.0, span, num_cells + 1), dtype)


def _rician_kernel(rho, edges):
    """`K[i, j] = P(a' ∈ cell j | a = mid_i)` of the envelope of a circular complex Gaussian
    Markov signal one step on (`z' = ρ e^{iθ} z + √(1-ρ²) ξ`, unit scale): the Rice
    density `a'/v exp(-(a'² + ρ²a²)/2v) I₀(ρ a a'/v)`, `v = 1 - ρ²`, at the cell
    midpoints, times the cell width, rows normalised."""
    from jax.scipy.special import i0e

    x = 0.5 * (edges[1:] + edges[:-1])
    width = edges[1:] - edges[:-1]
    v = jnp.maximum(1.0 - rho * rho, 1e-6)
    xi, xj = x[:, None], x[None, :]
    K = (xj / v) * jnp.exp(-0.5 * (xj - rho * xi) ** 2 / v) * i0e(rho * xi * xj / v) * width
    return K / jnp.sum(K, axis=1, keepdims=True)


def _rayleigh_cells(edges, s):
    """Cell masses of the Rayleigh law of scale² `s` (0: all mass in the first cell);
    broadcasts, the cells on the last axis."""
    pos = s > 0
    inv = jnp.where(pos, 1.0 / jnp.where(pos, s, 1.0), 0.0)
    cdf = -jnp.expm1(-0.5 * edges * edges * inv)
    cdf = jnp.where(pos, cdf, jnp.where(edges > 0, 1.0, 0.0))
    return jnp.diff(cdf, axis=-1)


def _inside_cells(edges, r):
    """The fraction of each cell below level `r` (a linear, differentiable indicator)."""
    return jnp.clip((r - edges[:-1]) / (edges[1:] - edges[:-1]), 0.0, 1.0)


class _ChainConstants(eqx.Module):
    """Plant constants of `DepletionHazard` (time-invariant plant): the look-back's, the
    coherence `ρ` over one step `τ_o` and the envelope scale `σ²` of the stationary plant,
    and the one-step kernel on the cells."""

    lookback: _OpportunityTI
    rho: Float[Array, ""]
    scale: Float[Array, ""]
    kernel: Float[Array, "n n"]


class DepletionHazard(AbstractKinkedHazard):
    r"""`"lookback"` corrected for the depletion of the survivors' envelope: the look-back
    sees one previous crossing opportunity, a Markov chain of envelope samples sees the last
    `num_samples` of them.

    Survivors at `t` are the paths whose envelope stayed inside at *every* earlier
    opportunity; their envelope law is depleted near the walls, so fewer of them cross next
    than the one-step look-back counts (the over-count of `"lookback"` near stationarity).
    The envelope `a = |z|`, `z = y + iŷ`, sampled every `τ_o` (the previous opportunity of
    the opposite wall), is modelled as the Markov chain of the envelope of a circular
    complex Gaussian Markov signal, `z_{k+1} = ρ e^{iθ} z_k + √(1-ρ²) σ ξ` (`ρ`: the
    window's memory of the exact coherences, `_coherence`; Rician transitions), killed
    when a sample exceeds its wall's level
    (the walls alternate from sample to sample; a missing wall kills nothing). With
    `c_m = P(a_0 > r_w | a_1 < r_{w'}, a_2 < r_w, …, a_m inside)` (the chain's crossing
    probability of wall `w` now, given the last `m` samples inside) the hazard of wall `w` is

    $h_w = h_w^{\rm lookback} \, c_m / c_1$,

    the look-back's term (one opportunity back, the exact Gaussian geometry: moving walls,
    several modes) times the factor by which the longer history lowers it. `c_m ≤ c_1`
    in effect; the factor is clipped to `[0, 1]`, so `0 ≤ h ≤ "rice"`.

    - History: the samples at `t - kτ_o`, `k = 1…m`; one before the start `t0` kills
      nothing and does not move (linear ramps over one step keep `h` continuous in `t`),
      and the chain starts from the Rayleigh law of the envelope variance at
      `max(t0, t - mτ_o)` (from `Σ(t)` through the chain's own variance recursion). Without
      `t0` (`HazardInputs.t0 = None`) the whole window counts.
    - Time-varying plant: the cells of sample `j` in units of the true envelope variance
      `P_j` there (the true past covariance, RK4 backwards over the window), so each
      sample kills at its own level `|d|/√P_j`, every start law is the unit Rayleigh, and
      the move from sample `j + 1` to `j` has the coherence `ρ √(P_{j+1}/P_j)` (`ρ`, `τ`
      frozen at `t`; `_past_chain`). For a constant plant it is the chain above.
    - Numerics: `num_cells` cells on `[0, span]` (in `σ`), the kernel once in `init`
      (`num_samples` kernels per evaluation for a time-varying plant).
      The chain is evaluated in its backward (function) form: the products of the kernel
      and the walls' kills over the window depend on neither `t` nor `Σ(t)`, so for a
      time-invariant plant and fixed walls they are loop invariants of the solve (computed
      once by XLA's loop-invariant code motion); an evaluation adds a gather and three
      reductions of length `num_cells` (the same values as the forward chain).
    - Broad band (`ρ → 0`): `c_m = c_1`, so `h = "lookback"` (which tends to `"rice"`).
    """

    num_samples: int = eqx.field(static=True, default=40)
    num_cells: int = eqx.field(static=True, default=64)
    span: float = eqx.field(static=True, default=8.0)
    lookback: LookbackHazard = LookbackHazard()

    def __check_init__(self):
        for name in ("num_samples", "num_cells"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"`{name}` must be at least 1")
        if not self.span > 0:
            raise ValueError(f"`span` must be positive, got {self.span}")

    def init(self, system: LinearSystem):
        state = self.lookback.init(system)
        if not isinstance(state, _OpportunityTI):
            return state
        A = system.A.value
        rho, scale = _coherence(A, system.G.value, system.C, state.moments, state.tau[0],
                                 self.num_samples)
        edges = _cell_edges(self.num_cells, self.span, A.dtype)
        return _ChainConstants(state, rho, scale, _rician_kernel(rho, edges))

    def kinks(self, state, t0) -> Float[Array, " kinks"] | None:
        """Where the window's linear ramps (and the look-back's start) bend, for a
        time-invariant plant: `t0 + kτ_o`, `k = 0…m + 1`, and `t0 + τ_s`. A time-varying
        plant's `τ` follows the frozen plant at `t`: None."""
        if not isinstance(state, _ChainConstants):
            return None
        tau = state.lookback.tau
        k = jnp.arange(self.num_samples + 2, dtype=tau.dtype)
        return jnp.concatenate([t0 + k * tau[0], t0 + tau[1:]])

    def __call__(self, inputs: HazardInputs, walls: WallState, state) -> Float[Array, ""]:
        dtype = inputs.cov_y.dtype
        if isinstance(state, _ChainConstants):
            h_l, h_u, moments = self.lookback.wall_terms(inputs, walls, state.lookback)
            rho, scale, K, tau = state.rho, state.scale, state.kernel, state.lookback.tau[0]
            past = None
        else:
            h_l, h_u, moments = self.lookback.wall_terms(inputs, walls, state)
            A, G = inputs.A, state.G(inputs.t)
            tau = jnp.pi / moments.centroid_frequency  # frozen: half a period
            rho, scale = _coherence(A, G, inputs.C, moments, tau, self.num_samples)
            K = _rician_kernel(rho, _cell_edges(self.num_cells, self.span, dtype))
            past = self._past_chain(inputs, state, moments, tau, rho)
        edges = _cell_edges(self.num_cells, self.span, dtype)
        ok = moments.valid & jnp.isfinite(rho) & (scale > 0)
        scale = jnp.where(ok, scale, 1.0)
        rho = jnp.where(ok, rho, 0.0)
        m = self.num_samples

        # ---- the window: samples k = 1…m at t - kτ; `active[k-1]`: sample k after t0 ----
        if inputs.t0 is None:
            age = jnp.asarray(jnp.inf, dtype)
        else:
            age = (inputs.t - inputs.t0) / tau  # in steps
        k = jnp.arange(1, m + 1, dtype=dtype)
        active = jnp.clip(age - k + 1.0, 0.0, 1.0)
        # Envelope variance (in σ²) at the window's start, from now by the chain's recursion
        # s(t - jτ) = 1 - (1 - s(t)) ρ^{-2j} (exact for the Markov signal), clipped at 0.
        ell = moments.quadrature
        s_now = 0.5 * (inputs.cov_y + ell @ inputs.cov @ ell) / scale
        back = jnp.minimum(jnp.where(jnp.isfinite(age), age, float(m)), float(m))
        log_rho = jnp.log(jnp.maximum(rho, jnp.finfo(dtype).tiny))
        s_start = jnp.maximum(1.0 - (1.0 - s_now) * jnp.exp(jnp.minimum(-2.0 * log_rho * back,
                                                                          30.0)), 0.0)

        def s_chain(j):  # the chain's own (unkilled) variance at sample j
            return 1.0 - (1.0 - s_start) * jnp.exp(2.0 * log_rho * jnp.maximum(back - j, 0.0))

        big = jnp.asarray(2.0 * self.span, dtype)
        tiny = jnp.finfo(dtype).tiny

        def keeps_for(var):  # the kept fractions of the cells, own and opposite wall, (n, 2)
            pos = var > tiny
            inv_sd = jnp.where(pos, jax.lax.rsqrt(jnp.where(pos, var, 1.0)), 0.0)

            def level(d):
                r = jnp.where(jnp.isfinite(d), jnp.abs(d), 0.0) * inv_sd
                return jnp.where(jnp.isfinite(d) & pos, jnp.minimum(r, big), big)

            r_l, r_u = level(walls.lower), level(walls.upper)
            own = jnp.stack([r_l, r_u])  # wall w's level; rows: lower, upper
            opp = jnp.stack([r_u, r_l])
            return (jax.vmap(lambda r: _inside_cells(edges, r))(own).T,
                    jax.vmap(lambda r: _inside_cells(edges, r))(opp).T)

        # Time-invariant plant: cells in units of the stationary envelope scale, one kernel,
        # the chain's own variance from the start law. Time-varying plant: cells at sample j
        # in units of the true envelope variance there, `P_j` (from the true past
        # covariance), so every start law is the unit Rayleigh, sample j kills at
        # `|d| / √P_j`, and the move from sample j + 1 to j has the coherence
        # `ρ √(P_{j+1}/P_j)` (the same Markov signal, changed variables: a growing variance
        # is partly new, so the normalised envelope remembers less).
        if past is None:
            keep_own, keep_opp = keeps_for(scale)
            own_at = [keep_own] * (m + 1)
            opp_at = [keep_opp] * (m + 1)
            kernels = [K] * m
        else:
            P, K_steps = past
            own_all, opp_all = jax.vmap(keeps_for)(P)  # (m + 1, n, 2)
            own_at = [own_all[j] for j in range(m + 1)]
            opp_at = [opp_all[j] for j in range(m + 1)]
            keep_own, keep_opp = own_at[0], opp_at[0]
            kernels = [K_steps[j] for j in range(m)]

        def keep4(j):  # sample j's kill (odd j: the opposite wall), for V and U: (n, 4)
            kp = opp_at[j] if j % 2 == 1 else own_at[j]
            return jnp.concatenate([kp, kp], axis=1)

        # ---- the chain in its backward (function) form. With `G_j = diag(keep at sample
        # j)` (the opposite wall's at odd j, wall w's at even j) the survivors' law now is
        # `π G_m K G_{m-1} … K G_1`, so `c_m = ⟨π, V⟩/⟨π, U⟩` with `V_L = G_L K V_{L-1}`,
        # `V_0 = K(1 - keep_own)` (a crossing now) and `U` the same from `U_0 = 1`. These
        # depend on the plant and the walls only, not on `t` or `Σ(t)`: no `t`-dependent
        # operand enters the recursion, so for a time-invariant plant and fixed walls it is
        # invariant across the solve (XLA's loop-invariant code motion takes it out of the
        # solver's loop), and what each evaluation adds is one gather and a few vectors. ----
        # (n, 2): P(a_0 beyond wall w's level | a_1 = cell)
        exit_now = kernels[0] @ (1.0 - keep_own)
        ones = jnp.ones_like(exit_now)
        VU0 = jnp.concatenate([exit_now, ones], axis=1)  # (n, 4): V, U per wall

        # Unrolled (a static Python loop: no loop in the compiled vector field that would
        # keep the invariant products inside the solver's loop).
        moved, kept, VU = [], [], VU0
        for j in range(1, m + 1):  # from sample j - 1 to sample j
            move = VU if j == 1 else kernels[j - 1] @ VU  # none between sample 1 and its kill
            VU = keep4(j) * move  # odd j: the opposite wall
            moved.append(move)
            kept.append(VU)
        # Window of `age` steps: samples 1…L fully active, sample J = L + 1 a fraction f,
        # its kill and its move each weighted by f (the forward chain's linear ramps):
        # `((1 - f) + f G_J) ∘ ((1 - f) V_L + f K V_L)`, a quadratic in f with the
        # coefficients `(V_L, G_J V_L + K V_L, G_J K V_L)` (also invariant); beyond the
        # window nothing more.
        prevs = [VU0] + kept[:-1]
        table = jnp.stack([jnp.concatenate(
            [p, keep4(j + 1) * p + mv, kp], axis=1)
            for j, (p, mv, kp) in enumerate(zip(prevs, moved, kept, strict=True))])
        # What "lookback" conditions on, in the chain: sample 1 (opposite wall) inside, or
        # sample 2 (wall w) inside and moved on (each weighted by its active fraction).
        Kexit = kernels[1 % m] @ exit_now
        k1, k2 = opp_at[1 % (m + 1)], own_at[2 % (m + 1)]
        lag_o = jnp.concatenate([VU0, k1 * exit_now, k1], axis=1)
        lag_s = jnp.concatenate([VU0, k2 * exit_now + Kexit, 1.0 + k2, k2 * Kexit, k2], axis=1)

        # ---- what depends on t: the window's length and the chain's start laws ----
        age_c = jnp.clip(jnp.where(jnp.isfinite(age), age, float(m)), 0.0, float(m))
        L = jnp.minimum(jnp.floor(age_c).astype(jnp.int32), m - 1)
        f = age_c - L.astype(dtype)
        a1, a2 = active[0], active[1]
        starts = (jnp.stack([s_start, s_chain(1), s_chain(2)]) if past is None
                  else jnp.ones((3,), dtype))  # time-varying: unit (true-variance cells)
        pis = _rayleigh_cells(edges[None, :], starts[:, None])  # (3, n)

        def given(num, w):  # Σ_k w_k ⟨π, V_k⟩ / Σ_k w_k ⟨π, U_k⟩ per wall
            num = w @ num.reshape(w.shape[0], 4)
            return num[:2] / jnp.maximum(num[2:], tiny)

        def quad(x):
            return jnp.stack([(1.0 - x) ** 2, x * (1.0 - x), x * x])

        def dot(pi, V):  # ⟨π, V⟩ as a reduction (fused: no small matrix product per call)
            return jnp.sum(pi[:, None] * V, axis=0)

        c_m = given(dot(pis[0], table[L]), quad(f))
        c_o = given(dot(pis[1], lag_o), jnp.stack([1.0 - a1, a1]))
        c_s = given(dot(pis[2], lag_s), quad(a2))
        c_1 = jnp.minimum(c_o, c_s)
        pos = c_1 > tiny
        ratio = jnp.where(pos, c_m / jnp.where(pos, c_1, 1.0), 1.0)
        factor = jnp.clip(a1 * ratio + (1.0 - a1), 0.0, 1.0)
        factor = jnp.where(ok, factor, 1.0)
        return h_l * factor[0] + h_u * factor[1]


    def _past_chain(self, inputs: HazardInputs, state: _TimeVaryingPlant, moments, tau,
                    rho):
        """`(P, K)` of a time-varying plant: the envelope variance `P_j = E|z|²/2` at the
        samples `t - jτ`, `j = 0…m`, from the true past covariance (RK4 backwards from
        `Σ(t)` with the true `A(s), G(s)`, as `"lookback"`; `ŷ`'s projection frozen at
        `t`; the times clamped to the solve's start `t0`, before which samples kill
        nothing), and the kernels `K_j` of the moves from sample `j + 1` to `j`
        (coherence `ρ √(P_{j+1}/P_j)`, clipped to `[0, 1)`)."""
        dtype = inputs.cov_y.dtype
        m = self.num_samples
        ell = moments.quadrature
        C = inputs.C
        tiny = jnp.finfo(dtype).tiny
        edges = _cell_edges(self.num_cells, self.span, dtype)

        def env(S):
            return jnp.maximum(0.5 * (C @ S @ C + ell @ S @ ell), 0.0)

        def clamp(s):
            return s if inputs.t0 is None else jnp.maximum(s, inputs.t0)

        def step(S, j):
            s_hi = clamp(inputs.t - j * tau)
            s_lo = clamp(inputs.t - (j + 1.0) * tau)
            S, _ = _backward_transition(state.A, state.G, s_hi, s_hi - s_lo, S,
                                        self.lookback.num_steps)
            S = (0.5 * (S + S.T)).astype(dtype)  # a plant of another dtype: Σ's
            return S, env(S)

        _, P_past = jax.lax.scan(step, inputs.cov, jnp.arange(m, dtype=dtype))
        P = jnp.concatenate([env(inputs.cov)[None], P_past])
        later, earlier = P[:-1], P[1:]
        ok = (later > tiny) & (earlier > tiny)
        ratio = jnp.where(ok, earlier / jnp.where(ok, later, 1.0), 0.0)
        kappa = jnp.clip(rho * jnp.sqrt(jnp.where(ok, ratio, 1.0)), 0.0, 1.0 - 1e-6)
        kappa = jnp.where(ok, kappa, 0.0)
        return P, jax.vmap(lambda r: _rician_kernel(r, edges))(kappa)


register_hazard("depletion", DepletionHazard)


class AutoHazard(AbstractKinkedHazard):
    r"""`"auto"`: the recommended clumping hazard, today `DepletionHazard()` with its
    defaults: within 15 % of Monte Carlo on all 47 goal rows of
    `benchmarks/low_damping_accuracy.py`, including the part `held-aside-4`, drawn by a
    committed rule and run once after the method was frozen (worst 4.2 % there; 14.2 % over
    all parts), with no constant fitted to them. It costs about twice `"lookback"` (which
    was `"auto"` until round 6, and is 26 % to 41 % off on lightly damped two-wall rows near
    stationarity); see `docs/low_damping.md`."""

    depletion: DepletionHazard = DepletionHazard()

    def init(self, system: LinearSystem):
        return self.depletion.init(system)

    def kinks(self, state, t0) -> Float[Array, " kinks"] | None:
        return self.depletion.kinks(state, t0)

    def __call__(self, inputs: HazardInputs, walls: WallState, state) -> Float[Array, ""]:
        return self.depletion(inputs, walls, state)


register_hazard("auto", AutoHazard)
