"""`"envelope"`: count a crossing only if the analytic-signal envelope `|y + iŷ|` a look-back
`τ` earlier was inside the wall's level (`EnvelopeHazard`), from the exact joint Gaussian of
the state now and then; no empirical constant. See `docs/low_damping.md`."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._corridor import WallState
from .._gaussian import variance_floor
from .._spectral import SpectralMoments, spectral_moments
from .._system import LinearSystem, van_loan
from .._validation import check_int
from ._base import AbstractHazard, HazardInputs
from ._common import (
    TimeVaryingPlant,
    backward_transition,
    disk_probability,
    disk_regulariser,
    gauss_legendre,
    ramp_past_covariance,
    safe_div,
)
from ._paper import RiceHazard


class _LookBack(eqx.Module):
    """Plant constants of the look-back for a time-invariant plant: the stationary moments
    (with the Hilbert projection), `τ`, `Φ(τ) = e^{Aτ}`, `Ψ = e^{-Aτ}` and `Q(τ)`."""

    moments: SpectralMoments
    tau: Float[Array, ""]
    Phi: Float[Array, "q q"]
    Psi: Float[Array, "q q"]
    Q: Float[Array, "q q"]


def _look_back_time(moments: SpectralMoments, lag: float):
    """`τ = 2π lag / ω_c`, `ω_c = λ₁/λ₀` the mean instantaneous frequency (a clump's crossings
    of one wall are one period apart)."""
    return 2.0 * jnp.pi * lag / moments.centroid_frequency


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
            check_int(name, getattr(self, name))

    def init(self, system: LinearSystem) -> _LookBack | TimeVaryingPlant:
        if not system.time_invariant:
            return TimeVaryingPlant(system.A, system.G)
        A = system.A.value
        G = system.G.value
        moments = spectral_moments(A, G, system.C)
        tau = _look_back_time(moments, self.lag)
        Phi, Q = van_loan(A, G, tau)
        Psi, _ = van_loan(-A, jnp.zeros_like(G), tau)
        return _LookBack(moments, tau, Phi, Psi, Q)

    def __call__(self, inputs: HazardInputs, walls: WallState,
                 state: _LookBack | TimeVaryingPlant) -> Float[Array, ""]:
        dtype = inputs.cov_y.dtype
        floor = variance_floor(dtype)
        reg = disk_regulariser(dtype)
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
            M, Phi = backward_transition(state.A, state.G, inputs.t, tau, inputs.cov,
                                          self.num_steps)
        # M is PSD (ρ = tr M / |M| ≥ 1) or NSD (ρ ≤ -1) from rest; a ramp between keeps the
        # hazard continuous for an indefinite M (starts other than rest or stationarity).
        past = ramp_past_covariance(M, dtype)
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

        xv, wv = gauss_legendre(self.num_velocity_nodes)
        xp, wp = gauss_legendre(self.num_position_nodes)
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
            inside = jax.vmap(lambda m: disk_probability(m, cov_z2, radius, xp, wp, reg))(means)
            frac = safe_div(jnp.sum(weight * inside), jnp.sum(weight), floor)
            return jnp.where(present, jnp.clip(frac, 0.0, 1.0), 0.0)

        f_l = fraction(walls.lower, walls.lower_velocity, -1.0)
        f_u = fraction(walls.upper, walls.upper_velocity, 1.0)
        ok = moments.valid
        f_l = jnp.where(ok, f_l, 1.0)
        f_u = jnp.where(ok, f_u, 1.0)
        return rice_l * f_l + rice_u * f_u
