"""`"lookback"`: count a crossing only if the analytic-signal envelope was inside at the
previous crossing opportunities of the opposite wall and of the same wall (`LookbackHazard`),
look-backs from the analytic signal's coherence and the autocovariance; no empirical constant.
See `docs/low_damping.md`."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr
from jaxtyping import Array, Float

from .._corridor import WallState
from .._gaussian import variance_floor
from .._linalg import expm
from .._spectral import SpectralMoments, spectral_moments, stationary_covariance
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

_NUM_TAU = 64


def _opportunity_lags(A, G, C, moments: SpectralMoments, num=_NUM_TAU):
    """`(τ_o, τ_s)`: the look-backs to the previous crossing opportunity of the opposite wall
    and of the same wall. On `τ ∈ [T/2, 3T]`, `T = 2π/ω_c`: `τ_o` maximises the analytic
    signal's coherence `|E[z(t) z̄(t-τ)]|` (the envelope remembers most; half a period for one
    mode, the next realignment of the modes' phases for several), `τ_s` the autocovariance
    `E[y(t) y(t-τ)]` (the same sign: a full period for one mode)."""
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


def _disk_probability_radial(means, cov, radius, reg):
    """`P(|z| < radius)`, `z ~ N(mean, cov)` in 2-D, for a batch of `means` `(n, 2)`, in
    closed form along the mean's direction `u`: `|z|² = z_u² + z_v²`, with `z_v²` replaced by
    its mean, so `P ≈ Φ((ρ' - μ_u)/s_u) - Φ((-ρ' - μ_u)/s_u)`, `ρ' = sqrt(ρ² - E z_v²)`,
    `μ_u = |mean|`. Exact for `cov → 0` (the look-back from rest) and along the axis; the
    error is second order in the spread across the axis relative to the radius (which is
    small here: the past envelope given the present lies near the radius, the past value of
    `ŷ` near 0 at the previous extreme)."""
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


class LookbackConstants(eqx.Module):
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
            check_int(name, getattr(self, name))

    def init(self, system: LinearSystem):
        if not system.time_invariant:
            return TimeVaryingPlant(system.A, system.G)
        A = system.A.value
        G = system.G.value
        moments = spectral_moments(A, G, system.C)
        taus = jnp.stack(_opportunity_lags(A, G, system.C, moments))
        Phi, Q = jax.vmap(lambda tt: van_loan(A, G, tt))(taus)
        Psi = jax.vmap(lambda tt: expm(-A * tt))(taus)
        return LookbackConstants(moments, taus, Phi, Psi, Q)

    def _pasts(self, inputs, state):
        """`(moments, [(Σ(t-τ_k), Φ(t, t-τ_k))])`, `k = o, s`."""
        dtype = inputs.cov_y.dtype
        if isinstance(state, LookbackConstants):
            return state.moments, [
                (ramp_past_covariance(
                    state.Psi[k] @ (inputs.cov - state.Q[k]) @ state.Psi[k].T, dtype),
                 state.Phi[k]) for k in range(2)]
        moments = spectral_moments(inputs.A, state.G(inputs.t), inputs.C)  # frozen at t
        half = jnp.pi / moments.centroid_frequency
        S1, P1 = backward_transition(state.A, state.G, inputs.t, half, inputs.cov,
                                      self.num_steps)
        S2, P2 = backward_transition(state.A, state.G, inputs.t - half, half, S1,
                                      self.num_steps)
        return moments, [(ramp_past_covariance(S1, dtype), P1),
                         (ramp_past_covariance(S2, dtype), P1 @ P2)]

    def __call__(self, inputs: HazardInputs, walls: WallState, state) -> Float[Array, ""]:
        lower, upper, _ = self.wall_terms(inputs, walls, state)
        return lower + upper

    def wall_terms(self, inputs: HazardInputs, walls: WallState, state):
        """`(lower, upper, moments)`: each wall's term of the hazard and the (frozen)
        spectral moments used."""
        dtype = inputs.cov_y.dtype
        floor = variance_floor(dtype)
        reg = disk_regulariser(dtype)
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
        xp, wp = gauss_legendre(self.num_position_nodes)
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
                        lambda m: disk_probability(m, cov_z2, radius, xp, wp, reg))(means)
                return safe_div(jnp.sum(weight * inside), total, floor)

            # No crossing at either previous opportunity: the events are nearly comonotone
            # (a slow envelope), so their joint probability is taken as the smaller one.
            f = jnp.minimum(frac(lags[0], level(d_opp)), frac(lags[1], level(d)))
            return jnp.where(present, jnp.clip(f, 0.0, 1.0), 0.0)

        f_l = fraction(walls.lower, walls.lower_velocity, -1.0, walls.upper)
        f_u = fraction(walls.upper, walls.upper_velocity, 1.0, walls.lower)
        ok = moments.valid
        return rice_l * jnp.where(ok, f_l, 1.0), rice_u * jnp.where(ok, f_u, 1.0), moments
