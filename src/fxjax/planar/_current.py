"""A uniform current (or cross-wind) acting on a vehicle that follows a planar path.

**The model.** The vehicle's dynamics are written in the water (or air): its velocity relative
to the fluid is what the hull's forces and the controller act on, so a *uniform, steady*
current `c = (c_x, c_y)` exerts no force and leaves the relative dynamics (sway `v`, yaw `r`
of Example 1) unchanged. It only adds to the velocity over ground (the usual kinematics with
a current, e.g. Fossen's relative-velocity formulation): the vehicle is carried with the
current. Its component along the path's left normal `n(t)`, `c_n(t) = c · n(t)`, adds to the
rate of the cross-track error,

    ẏ = (the plant's own terms) + c_n(t),

so the plant gains the known drift `b(t) = c_n(t) e`, with `e` the input direction of a
cross-track velocity: by default `e = Cᵀ / (C Cᵀ)`, the minimum-norm `e` with `C e = 1`
(for Example 1, `C = e_y` and `e = e_y`: `dy/dt += c_n`). The along-path component is
neglected: the speed `U` is taken over ground (held by the speed controller), so `t = s / U`
is unchanged. `Σ` does not depend on the current; the mean `m' = A m + b` does, and since `n`
turns along the path, each candidate path has its own mean.
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._system import AbstractTimeFunction, LinearSystem
from ._path import BSplinePath
from ._path_geometry import PathGeometry, path_geometry


class CurrentDrift(AbstractTimeFunction):
    """The drift `b(t) = (c · n(t)) e` of a uniform current `c` on a vehicle following a path
    (module docstring): a `LinearSystem(..., drift=...)`.

    **Fields:**

    - `geometry`: the path in time (`n(t)`, the unit left normal at `t = s / U`; held at the
      end of the path after arrival).
    - `current`: `(2,)` the current's velocity `(c_x, c_y)` in the plane (a leaf).
    - `direction`: `(q,)` `e`, the plant's input direction of a cross-track velocity.
    """

    geometry: PathGeometry
    current: Float[Array, " 2"]
    direction: Float[Array, " q"]

    def normal_component(self, t) -> Float[Array, ""]:
        """`c_n(t) = c · n(t)`."""
        _, normal = self.geometry.frame(jnp.asarray(t, self.current.dtype))
        return jnp.dot(self.current, normal)

    def __call__(self, t) -> Float[Array, " q"]:
        return self.normal_component(t) * self.direction


def current_direction(system: LinearSystem, direction=None) -> Float[Array, " q"]:
    """`e`: `direction` as an array, or the default `Cᵀ / (C Cᵀ)`."""
    C = system.C
    if direction is None:
        return C / jnp.sum(C * C)
    direction = jnp.asarray(direction, C.dtype)
    if direction.shape != C.shape:
        raise ValueError(f"`current_input` must have shape {C.shape} (one entry per state), "
                         f"got {direction.shape}")
    return direction


def check_current(current, dtype) -> Float[Array, " 2"]:
    current = jnp.asarray(current, dtype)
    if current.shape != (2,):
        raise ValueError(f"`current` must be a velocity (c_x, c_y) of shape (2,), got "
                         f"{current.shape}")
    return current


def current_drift(path: BSplinePath, current: Float[ArrayLike, " 2"], system: LinearSystem, *,
                  num_samples: int = 256,
                  current_input: Float[ArrayLike, " q"] | None = None) -> CurrentDrift:
    """The drift of a uniform current `current = (c_x, c_y)` on a vehicle following `path`
    with the plant `system`: `b(t) = (c · n(t)) e` (see the module docstring for the model).

    **Arguments:**

    - `path`: one `BSplinePath`; `current`: `(2,)`, the current's velocity in the plane.
    - `system`: the plant (its `C` sets the default `e = Cᵀ / (C Cᵀ)`).
    - `num_samples`: samples of the path's time map (as in `corridor_from_path`).
    - `current_input`: `(q,)` `e`, if the cross-track velocity enters the plant elsewhere.

    **Returns:** a `CurrentDrift`, differentiable in the control points, `U` and `current`.
    Use it as `fxjax.LinearSystem(A, G, C, drift=current_drift(...))` with `first_excursion`.

    **Raises:** `TypeError` for a `path` that is not a `BSplinePath` or a `system` that is
    not a `LinearSystem`; `ValueError` for a `current` not of shape `(2,)` or a
    `current_input` not of shape `(q,)`.
    """
    if not isinstance(path, BSplinePath):
        raise TypeError(f"`path` must be a fxjax.planar.BSplinePath, got {type(path).__name__}")
    if not isinstance(system, LinearSystem):
        raise TypeError(f"`system` must be a fxjax.LinearSystem, got {type(system).__name__}")
    dtype = path.control_points.dtype
    return CurrentDrift(path_geometry(path, (), num_samples), check_current(current, dtype),
                        current_direction(system, current_input))


class SumDrift(AbstractTimeFunction):
    """`b(t) = first(t) + second(t)`: a plant's own drift plus a current's."""

    first: Callable
    second: Callable

    def __call__(self, t):
        return self.first(t) + self.second(t)


def with_current(system: LinearSystem, drift) -> LinearSystem:
    """`system` with the drift `drift` added to its own."""
    total = drift if system.drift is None else SumDrift(system.drift, drift)
    return LinearSystem(system.A, system.G, system.C, drift=total)
