"""The hazard interface: `C(t)` of `P_a' = -C P_a` (paper, Eq. 1) as a pluggable `eqx.Module`.

A hazard is a pure function of the output moments at `t` (from `Σ(t)`, `A(t)`, `C`) and the
walls at `t`. The joint solve (`first_excursion`) and the shared-covariance batched solve
both call `hazard_rate`, so adding a hazard never touches them.

Under the truncated-Gaussian assumption (paper, Remark 2) the surviving density is
`N(y : 0, Σ_y) / n` on `d_L < y < d_U`, and given `y` the output velocity is
`ẏ | y ~ N(y Σ_ρ / Σ_y, Σ_c)` (paper, Eq. 14, Table 2; `ẏ = C A x` because `C G = 0`).
At the lower wall the conditional mean is `h_L` (Eq. 8), at the upper wall `h_U` (Eq. 9).
With `u` the speed of the particle *out through* a wall relative to the wall:

- lower wall: `u = ḋ_L - ẏ ~ N(μ₀ + w, Σ_c)` with `μ₀ = -h_L`, `w = ḋ_L`;
- upper wall: `u = ẏ - ḋ_U ~ N(μ₀ + w, Σ_c)` with `μ₀ = h_U`, `w = -ḋ_U`;

and the hazard is `Σ_walls N(d : 0, Σ_y) / n · flux(μ₀, w, Σ_c)` (`AbstractWallFluxHazard`;
`"paper"` and `"rice"` in `_paper.py`).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.typing import DTypeLike
from jaxtyping import Array, ArrayLike, Float, PyTree

from .._corridor import Corridor, WallState, fluctuation_of, fluctuation_walls
from .._gaussian import log_prob_inside, max_exponent, variance_floor
from .._system import LinearSystem, output_moments


class HazardInputs(eqx.Module):
    """What a hazard may use at time `t`: the state covariance and plant at `t`, and the
    output moments of Table 2.

    **Fields:**

    - `t`: the time; `cov`: `(q, q)` the state covariance `Σ(t)`; `A`: `(q, q)` `A(t)`;
      `C`: `(q,)` the output row.
    - `cov_y`, `cov_rho`, `cov_ydot`: `Σ_y = CΣCᵀ`, `Σ_ρ = CΣAᵀCᵀ`, `Σ_ẏ = CAΣAᵀCᵀ`.
    - `cov_c`: `Σ_c = Σ_ẏ − Σ_ρ²/Σ_y` (Eq. 7), clamped at 0.
    - `degenerate`: a bool, `Σ_y ≈ 0` (e.g. the start from zero covariance).
    - `t0`: the start of the solve (`Σ(t0)` given), or None where unknown (a hazard with a
      memory then takes the process to have run with its present dynamics before `t`).
    """

    t: Float[Array, ""]
    cov: Float[Array, "q q"]
    A: Float[Array, "q q"]
    C: Float[Array, " q"]
    cov_y: Float[Array, ""]
    cov_rho: Float[Array, ""]
    cov_ydot: Float[Array, ""]
    cov_c: Float[Array, ""]
    degenerate: Array  # bool: Σ_y ≈ 0 (e.g. the start from zero covariance)
    t0: Float[Array, ""] | None = None

    @classmethod
    def from_covariance(cls, t, cov, A, C, t0=None) -> HazardInputs:
        cov_y, cov_rho, cov_ydot = output_moments(A, C, cov)
        degenerate = cov_y <= variance_floor(cov_y.dtype)
        cov_y_safe = jnp.where(degenerate, 1.0, cov_y)
        cov_c = jnp.maximum(cov_ydot - cov_rho**2 / cov_y_safe, 0.0)  # Eq. (7)
        cov_c = jnp.where(degenerate, 0.0, cov_c)
        return cls(t, cov, A, C, cov_y, cov_rho, cov_ydot, cov_c, degenerate, t0)


class AbstractHazard(eqx.Module):
    """The hazard `C(t) ≥ 0` of `P_a' = -C P_a`.

    Subclasses implement `init(system) -> state` (plant-dependent constants, e.g. a spectral
    bandwidth; `None` if there are none), which every engine calls once per solve inside jit,
    and `__call__(inputs, walls, state)`, the hazard at one time (the shape of diffrax's
    `solver.init` / `solver.step(state)`). Both are pure; a hazard holds only its options.
    """

    @abc.abstractmethod
    def init(self, system: LinearSystem) -> PyTree:
        """Plant-dependent constants, computed once per solve and passed back to `__call__`."""

    @abc.abstractmethod
    def __call__(self, inputs: HazardInputs, walls: WallState, state: PyTree
                 ) -> Float[Array, ""]:
        """The hazard at one time, for walls `walls` (`∓inf` where there is none)."""


class AbstractKinkedHazard(AbstractHazard):
    """A hazard whose rate has kinks (jumps of its time derivative) at times known from its
    state and the solve's start `t0`, e.g. the edges of a memory window that slides in from
    `t0`. The joint solve steps exactly to them (diffrax's `step_times`, through
    `ClipStepSizeController(step_ts=...)`), so the adaptive solver neither rejects steps to
    find them nor loses its order across them; the result changes only within the solver's
    tolerance.

    Subclasses implement `kinks` besides `init` and `__call__`."""

    @abc.abstractmethod
    def kinks(self, state: PyTree, t0: Float[Array, ""]) -> Float[Array, " kinks"] | None:
        """The kink times (any order, some may lie past the solve's end), or None where the
        hazard has none known in advance (e.g. a time-varying plant)."""


class AbstractWallFluxHazard(AbstractHazard):
    """A hazard of the form `Σ_walls N(d : 0, Σ_y) / n · flux(μ₀, w, Σ_c)` (see module
    docstring). Subclasses implement `flux`; missing walls and the singular start
    (`Σ_y = 0`, where the hazard's limit is 0) are handled here, gradient-safely."""

    @abc.abstractmethod
    def flux(self, mu0: Float[Array, ""], w: Float[Array, ""],
             cov_c: Float[Array, ""]) -> Float[Array, ""]:
        """Mean outward flux per unit density at the wall.

        **Arguments:**

        - `mu0`: the fixed-wall mean outward speed of the output at the wall (`−h_L` at the
          lower wall, `h_U` at the upper one; Eq. 8, 9).
        - `w`: the wall's inward speed (`ḋ_L`, resp. `−ḋ_U`).
        - `cov_c`: the conditional velocity variance `Σ_c` (Eq. 7).

        **Returns:** the expected outward speed through the wall, a scalar.
        """

    def init(self, system: LinearSystem) -> None:
        return None

    def wall_terms(self, inputs: HazardInputs, walls: WallState
                   ) -> tuple[Float[Array, ""], Float[Array, ""]]:
        """`(lower, upper)`: the lower wall's `C1 + C3` and the upper wall's `C2 + C4`."""
        dtype = inputs.cov_y.dtype
        cov_y_safe = jnp.where(inputs.degenerate, 1.0, inputs.cov_y)
        log_n = log_prob_inside(walls.lower, walls.upper, inputs.cov_y)  # Eq. (5)
        limit = max_exponent(dtype)
        # N(d : 0, Σ_y) / n = exp(-d²/2Σ_y - log n) / sqrt(2π Σ_y)  (Eq. 2)
        inv_norm = jax.lax.rsqrt(2 * jnp.pi * cov_y_safe)

        def one_wall(d, velocity, sign):
            # sign = -1 for the lower wall, +1 for the upper wall.
            present = jnp.isfinite(d) & ~inputs.degenerate
            d_safe = jnp.where(present, d, 0.0)
            present = present & (d_safe * d_safe < limit * cov_y_safe)
            d_safe = jnp.where(present, d_safe, 0.0)
            h = d_safe * inputs.cov_rho / cov_y_safe  # Eq. (8), (9)
            mu0 = sign * h
            w = -sign * velocity
            density = jnp.exp(-0.5 * d_safe * d_safe / cov_y_safe - log_n) * inv_norm
            term = density * self.flux(mu0, w, inputs.cov_c)
            return jnp.where(present, term, 0.0)

        lower = one_wall(walls.lower, walls.lower_velocity, -1.0)
        upper = one_wall(walls.upper, walls.upper_velocity, 1.0)
        return lower, upper

    def __call__(self, inputs: HazardInputs, walls: WallState, state: None = None
                 ) -> Float[Array, ""]:
        lower, upper = self.wall_terms(inputs, walls)
        return lower + upper



_HAZARDS: dict[str, Callable[[], AbstractHazard]] = {}


def register_hazard(name: str, factory: Callable[[], AbstractHazard]) -> None:
    """Make `method=name` available in every engine (`first_excursion`,
    `first_excursion_batch`).

    **Arguments:**

    - `name`: the method name; an existing name is replaced.
    - `factory`: a function of no arguments returning the hazard (e.g. the hazard's class).
    """
    _HAZARDS[name] = factory


def available_methods() -> tuple[str, ...]:
    """The registered method names (`"paper"`, `"rice"`, the low-damping hazards and any
    added with `register_hazard`)."""
    return tuple(_HAZARDS)


def resolve_hazard(method) -> AbstractHazard:
    """A hazard from a `method` name or an `AbstractHazard` instance."""
    if isinstance(method, AbstractHazard):
        return method
    if isinstance(method, str):
        try:
            return _HAZARDS[method]()
        except KeyError:
            raise ValueError(f"unknown method {method!r}; choose one of "
                             f"{sorted(_HAZARDS)} or pass an AbstractHazard") from None
    raise TypeError(f"`method` must be a name or an AbstractHazard, got {method!r}")


def hazard_rate(
    hazard: AbstractHazard,
    state: PyTree,
    system: LinearSystem,
    corridor: Corridor,
    t: Float[ArrayLike, ""],
    cov: Float[Array, "q q"],
    *,
    dtype: DTypeLike | None = None,
    side: Literal["right", "left"] = "right",
    mean_y: Float[ArrayLike, ""] | None = None,
    mean_y_rate: Float[ArrayLike, ""] | None = None,
    t0: Float[ArrayLike, ""] | None = None,
    walls: WallState | None = None,
) -> Float[Array, ""]:
    """`C(t)` for the corridor given `Σ(t)` and the hazard's `state = hazard.init(system)`
    (`side="left"`: with the walls just before `t`; `dtype`: the walls cast to it). The one
    place every engine evaluates the hazard; where no wall exists (before `t_on`, after
    removal) it is 0.

    With a known output mean `m_y(t)` and its rate `ṁ_y(t)` (a drift or an initial mean),
    the hazard is that of the zero-mean fluctuation against the walls `d - m_y` moving at
    `ḋ - ṁ_y` (`fluctuation_walls`): every hazard works unchanged, since it sees only
    `WallState`. `t0`: the start of the solve (for hazards with a memory of the path).
    `walls`: `corridor.walls_at(t, side)`, where the caller has evaluated it already."""
    A = system.A(t)
    cov = 0.5 * (cov + cov.T)
    inputs = HazardInputs.from_covariance(t, cov, A, system.C, t0)
    if walls is None:
        walls = fluctuation_walls(corridor, t, side, mean_y, mean_y_rate)
    else:
        walls = fluctuation_of(walls, mean_y, mean_y_rate)
    if dtype is not None:
        walls = WallState(*(jnp.asarray(x, dtype) for x in (
            walls.lower, walls.upper, walls.lower_velocity, walls.upper_velocity)))
    return hazard(inputs, walls, state)
