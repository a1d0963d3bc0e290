"""The corridor `d_L(t) < y < d_U(t)`, switched on at `t_on`, walls removed at `t_off`
(paper, Remark 1)."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._gaussian import log_prob_inside
from ._linalg import is_concrete
from ._walls import AbstractWall, ConstantWall, _float_array, as_wall, value_and_velocity_pair


class WallState(eqx.Module):
    """The walls at one time, as `Corridor.walls_at` returns them (and hazards receive them).

    **Fields:**

    - `lower`, `upper`: the positions `d_L, d_U` (`∓inf` where there is no wall: one-sided,
      not yet switched on, or removed).
    - `lower_velocity`, `upper_velocity`: `ḋ_L, ḋ_U` (0 for a missing wall).
    """

    lower: Float[Array, ""]
    upper: Float[Array, ""]
    lower_velocity: Float[Array, ""]
    upper_velocity: Float[Array, ""]

    def shifted(self, mean_y, mean_y_rate) -> WallState:
        """The walls seen by the zero-mean fluctuation `y - m_y`: `d - m_y` moving at
        `ḋ - ṁ_y` (a known drift or initial mean). Absent walls stay `∓inf` with velocity 0."""
        def one(d, v):
            return d - mean_y, jnp.where(jnp.isfinite(d), v - mean_y_rate, 0.0)

        lower, lower_velocity = one(self.lower, self.lower_velocity)
        upper, upper_velocity = one(self.upper, self.upper_velocity)
        return WallState(lower, upper, lower_velocity, upper_velocity)


def _optional_time(x, name):
    if x is None:
        return None
    x = _float_array(x)
    if x.ndim != 0:
        raise ValueError(f"`{name}` must be a scalar time, got shape {x.shape}")
    return x


class Corridor(eqx.Module):
    """Walls `d_L(t) < y < d_U(t)` (paper, Section 2.1 and Remark 1).

    **Arguments:**

    - `lower`, `upper`: each a float (`-inf` / `+inf` for no wall on that side), an
      `AbstractWall` (e.g. `SinusoidWall`, `InterpolatedWall`) or a callable `t -> scalar`.
      Wall velocities come from autodiff.
    - `t_on`: the time the corridor is switched on (`P_a(t_on) = n(t_on)`); `None` means the
      start of the solve.
    - `t_off`: the time both walls are removed (`P_hit` is frozen afterwards); `None`: never.
    - `t_off_lower`, `t_off_upper`: remove one wall on its own (its terms `C1, C3` or `C2, C4`
      are zero afterwards and the corridor is one-sided). Override `t_off` for that wall.

    A wall exists on `[t_on, t_off)`: switch-on is right-continuous, and at exactly `t_off`
    the wall is gone. `walls_at` is the only place that says so; every engine calls it.
    Switch-on, removal and the jumps of a `PiecewiseWall` are all jumps of the corridor, and
    every engine applies the same jump law to them (`log_jump_factor`).

    **Raises:** `ValueError` for a NaN or non-scalar wall, `d_L ≥ d_U` (constant walls),
    non-scalar or non-finite times, or a removal before `t_on` (concrete values); walls that
    vary in time are checked inside the solves.
    """

    lower: AbstractWall
    upper: AbstractWall
    t_on: Float[Array, ""] | None
    t_off_lower: Float[Array, ""] | None
    t_off_upper: Float[Array, ""] | None

    def __init__(
        self,
        lower: AbstractWall | float | Float[ArrayLike, ""] | Callable,
        upper: AbstractWall | float | Float[ArrayLike, ""] | Callable,
        *,
        t_on: Float[ArrayLike, ""] | None = None,
        t_off: Float[ArrayLike, ""] | None = None,
        t_off_lower: Float[ArrayLike, ""] | None = None,
        t_off_upper: Float[ArrayLike, ""] | None = None,
    ):
        self.lower = as_wall(lower, name="lower")
        self.upper = as_wall(upper, name="upper")
        self.t_on = _optional_time(t_on, "t_on")
        t_off = _optional_time(t_off, "t_off")
        self.t_off_lower = _optional_time(t_off_lower, "t_off_lower")
        self.t_off_upper = _optional_time(t_off_upper, "t_off_upper")
        if self.t_off_lower is None:
            self.t_off_lower = t_off
        if self.t_off_upper is None:
            self.t_off_upper = t_off

    def __check_init__(self):
        for name, wall in (("lower", self.lower), ("upper", self.upper)):
            try:
                shape = jax.eval_shape(wall, jnp.zeros(())).shape
            except Exception:  # noqa: BLE001 - checked again when the solve traces it
                shape = ()
            if shape != ():
                raise ValueError(f"the {name} wall must return a scalar `d(t)`, but it "
                                 f"returns shape {shape}")
            if isinstance(wall, ConstantWall) and is_concrete(wall.value):
                if np.isnan(np.asarray(wall.value)):
                    raise ValueError(f"the {name} wall is NaN")
        lo, up = self.lower, self.upper
        if (isinstance(lo, ConstantWall) and isinstance(up, ConstantWall)
                and is_concrete(lo.value)
                and is_concrete(up.value)):
            if np.any(np.asarray(lo.value) >= np.asarray(up.value)):
                raise ValueError(f"the corridor needs d_L < d_U, got d_L = {lo.value}, "
                                 f"d_U = {up.value}")
        for name in ("t_on", "t_off_lower", "t_off_upper"):
            x = getattr(self, name)
            if x is not None and is_concrete(x):
                if not np.isfinite(np.asarray(x)):
                    raise ValueError(f"`{name}` must be finite (use None for 'never'/'start')")
        if self.t_on is not None and is_concrete(self.t_on):
            for name in ("t_off_lower", "t_off_upper"):
                x = getattr(self, name)
                if x is not None and is_concrete(x):
                    if np.asarray(x) < np.asarray(self.t_on):
                        raise ValueError(f"`{name}` = {x} is before `t_on` = {self.t_on}")

    def walls_at(self, t: Float[ArrayLike, ""], side: str = "right") -> WallState:
        """The walls at time `t` (`side="right"`: the value from `t` on; `"left"`: just
        before `t`), `∓inf` with zero velocity where a wall does not exist: before `t_on`
        and from its removal time on."""
        lower, upper = value_and_velocity_pair(self.lower, self.upper, t, side)
        return self._switched(t, side, lower, upper)

    def walls_around(self, t: Float[ArrayLike, ""]) -> tuple[WallState, WallState]:
        """`(walls_at(t, "left"), walls_at(t, "right"))`, from one evaluation of each wall
        where the wall allows it (`AbstractWall.value_and_velocity_around`)."""
        lower, upper = value_and_velocity_pair(self.lower, self.upper, t, "around")
        return (self._switched(t, "left", lower[0], upper[0]),
                self._switched(t, "right", lower[1], upper[1]))

    def walls_at_either_side(self, t: Float[ArrayLike, ""], left) -> WallState:
        """`walls_at(t, "left")` where the boolean scalar `left` holds, else
        `walls_at(t, "right")`, for a traced `left`: one evaluation site for times seen from
        either side (`vmap` it). Walls that evaluate as a pair take one side per time
        (`AbstractWall.pair_value_and_velocity`); other walls evaluate both and select."""
        lower, upper = value_and_velocity_pair(self.lower, self.upper, t, left)
        return self._switched(t, left, lower, upper)

    def _switched(self, t, side, lower, upper) -> WallState:
        """The walls' `(d, ḋ)` as seen at `t` from `side`: `∓inf` with zero velocity before
        `t_on` and from a wall's removal on."""
        (d_l, v_l), (d_u, v_u) = lower, upper
        on = jnp.ones(jnp.shape(t), bool) if self.t_on is None else _after(t, self.t_on, side)
        lower_on = on if self.t_off_lower is None else on & ~_after(t, self.t_off_lower, side)
        upper_on = on if self.t_off_upper is None else on & ~_after(t, self.t_off_upper, side)
        return WallState(jnp.where(lower_on, d_l, -jnp.inf), jnp.where(upper_on, d_u, jnp.inf),
                         jnp.where(lower_on, v_l, 0.0), jnp.where(upper_on, v_u, 0.0))

    def jump_time_groups(self) -> tuple[Array, ...]:
        """The times where the walls may jump, as 1-D arrays: `t_on`, the removal times, and
        the walls' own jump times (`PiecewiseWall` breaks). Grouped by where they come from,
        so an engine can tell the groups that are constants from those that are traced."""
        groups, seen = [], []
        for x in (self.t_on, self.t_off_lower, self.t_off_upper):
            if x is not None and not any(x is y for y in seen):
                seen.append(x)
                groups.append(jnp.reshape(x, (1,)))
        for wall in (self.lower, self.upper):
            jumps = wall.jump_times()
            if jumps.shape[0]:
                groups.append(jumps)
        return tuple(groups)

    def jump_times(self) -> Float[Array, " jumps"]:
        """All the jump times (`jump_time_groups`, concatenated): `(jumps,)`, maybe empty."""
        groups = self.jump_time_groups()
        return jnp.concatenate(groups) if groups else jnp.zeros((0,))


def _after(t, s, side):
    """`t ≥ s` from the right, `t > s` from the left (`side`: a name, or a traced boolean
    that is true for the left)."""
    if not isinstance(side, str):
        return jnp.where(side, t > s, t >= s)
    return t >= s if side == "right" else t > s


def fluctuation_walls(corridor: Corridor, t, side: str = "right", mean_y=None,
                      mean_y_rate=None) -> WallState:
    """The walls at `t` as seen by the zero-mean fluctuation `y - m_y`: `d - m_y` moving at
    `ḋ - ṁ_y` (a known drift or initial mean; `WallState.shifted`), or the walls themselves
    when `mean_y` is `None` (the paper's zero-mean plant). The one place every ODE engine
    shifts the walls: the hazard, `log n(t0)` and the jump factors (`fluctuation_of`) all go
    through it."""
    return fluctuation_of(corridor.walls_at(t, side), mean_y, mean_y_rate)


def fluctuation_of(walls: WallState, mean_y=None, mean_y_rate=None) -> WallState:
    """`walls` as the fluctuation sees them (`fluctuation_walls`, for walls already
    evaluated)."""
    if mean_y is None:
        return walls
    if mean_y_rate is None:
        mean_y_rate = jnp.zeros_like(mean_y)
    return walls.shifted(mean_y, mean_y_rate)


def log_prob_inside_walls(walls: WallState, cov_y):
    """`log n` (Eq. 5) for the walls `walls`, in the dtype of `cov_y`."""
    dtype = jnp.result_type(cov_y)
    return log_prob_inside(walls.lower.astype(dtype), walls.upper.astype(dtype), cov_y)


def log_jump_factor(corridor: Corridor, t, cov_y, mean_y=None):
    """The log of the fraction of survivors that a jump of the walls at `t` keeps, under the
    truncated Gaussian of the survivors (paper, Remark 1 and 2): they lie inside the old walls,
    and must lie inside the new ones too, so the factor is
    `n(max(d_L−, d_L+), min(d_U−, d_U+)) / n(d_L−, d_U−)`. Switch-on is the jump from no
    walls (`n(t_on)`), removal and outward jumps give exactly 0. With an output mean `m_y`
    (continuous at the jump) both sides are the walls of the fluctuation, `d∓ - m_y`."""
    return log_jump_factor_of_walls(*corridor.walls_around(t), cov_y, mean_y)


def log_jump_factor_of_walls(left: WallState, right: WallState, cov_y, mean_y=None):
    """`log_jump_factor` from the walls just before (`left`) and from (`right`) the jump,
    already evaluated (`Corridor.walls_around`)."""
    left, right = fluctuation_of(left, mean_y), fluctuation_of(right, mean_y)
    both = WallState(jnp.maximum(left.lower, right.lower), jnp.minimum(left.upper, right.upper),
                     right.lower_velocity, right.upper_velocity)
    return log_prob_inside_walls(both, cov_y) - log_prob_inside_walls(left, cov_y)
