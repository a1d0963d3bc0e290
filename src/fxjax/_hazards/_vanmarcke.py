"""`"vanmarcke"`: Vanmarcke's (1975) clumping correction of the Rice rate, made
nonstationary (`VanmarckeHazard`). See `docs/low_damping.md`."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._corridor import WallState
from .._gaussian import expected_positive_part, log_prob_inside, variance_floor
from .._spectral import SpectralMoments, spectral_moments
from .._system import LinearSystem, covariance_rhs
from ._base import AbstractHazard, HazardInputs
from ._common import safe_div
from ._paper import RiceHazard

_SQRT_2PI = float(np.sqrt(2.0 * np.pi))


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
    return 0.5 * safe_div(dvar_e, var_e, variance_floor(var_e.dtype)), var_e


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
            x = safe_div(nu_a, den_total, floor)
            den = -jnp.expm1(-0.5 * r * r)
            nF = n * -jnp.expm1(-x) / jnp.maximum(den, floor)
            return jnp.where(present, rice * jnp.minimum(nF, 1.0), 0.0)

        return factor(sides[0], rice_l) + factor(sides[1], rice_u)
