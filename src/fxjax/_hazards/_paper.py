"""The truncated-Gaussian wall-flux hazards of the paper (see `_base.py` for the model).

- `"paper"` (`PaperHazard`): `flux = E[(u₀)⁺] + w P(u₀ > 0)` with `u₀ ~ N(μ₀, Σ_c)`: Eq. (1)
  exactly (`C3`, `C4` are the first part, `C1`, `C2` the second: first order in `w`).
- `"rice"` (`RiceHazard`): `flux = E[(u₀ + w)⁺]`, the exact Rice flux through a moving wall;
  equal to `"paper"` for fixed walls, never negative.
"""

from __future__ import annotations

from jaxtyping import Array, Float

from .._gaussian import expected_positive_part, expected_positive_part_and_cdf
from ._base import AbstractWallFluxHazard


class PaperHazard(AbstractWallFluxHazard):
    """Eq. (1) as published: `C = C1 + C2 + C3 + C4`. First order in the wall velocity, so
    for a wall receding faster than the diffusion `C1 + C3` (or `C2 + C4`) can turn
    negative; use `RiceHazard` if that matters."""

    def flux(self, mu0: Float[Array, ""], w: Float[Array, ""],
             cov_c: Float[Array, ""]) -> Float[Array, ""]:
        # C3/C4: Σ_c N(h : 0, Σ_c) ∓ h E(h : 0, Σ_c) = E[u₀⁺]; C1/C2: ḋ-terms = w P(u₀ > 0).
        positive, prob = expected_positive_part_and_cdf(mu0, cov_c)
        return positive + w * prob


class RiceHazard(AbstractWallFluxHazard):
    """The exact Rice flux through a moving wall, `E[(u₀ + w)⁺]`: the same truncated-Gaussian
    model as `PaperHazard`, without linearising in the wall velocity. Never negative."""

    def flux(self, mu0: Float[Array, ""], w: Float[Array, ""],
             cov_c: Float[Array, ""]) -> Float[Array, ""]:
        return expected_positive_part(mu0 + w, cov_c)
