"""Walls `d(t)`: constant, sinusoidal (paper, Eq. 11), interpolated, or any callable.

The wall velocity `ḋ(t)` needed by Eq. (1) comes from forward-mode autodiff of `d(t)`, so
users only ever write `d(t)`.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._linalg import is_concrete
from ._system import AbstractTimeFunction


def _float_array(x) -> Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.inexact):
        x = x.astype(jnp.result_type(float))
    return x


class AbstractWall(AbstractTimeFunction):
    """A wall position `d(t)` (scalar), right-continuous, with finitely many jump times.
    `±inf` means no wall on that side.

    Subclasses implement `__call__(t)` (the value, right-continuous at a jump),
    `left_limit(t)` (the value just before `t`) and `jump_times()`. Smooth walls subclass
    `AbstractSmoothWall`, which supplies the last two.
    """

    # Opt in to `value_and_velocity_pair`'s joint evaluation of a corridor's two walls.
    evaluate_as_pair: ClassVar[bool] = False

    @abc.abstractmethod
    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, ""]:
        """`d(t)`, a scalar."""

    @abc.abstractmethod
    def left_limit(self, t: Float[ArrayLike, ""]) -> Float[Array, ""]:
        """`d(t−)`: equal to `d(t)` except at a jump time."""

    @abc.abstractmethod
    def jump_times(self) -> Float[Array, " jumps"]:
        """The times where `d` may jump (a 1-D array, possibly empty)."""

    def value_and_velocity(self, t: Float[ArrayLike, ""], side: str = "right"
                           ) -> tuple[Float[Array, ""], Float[Array, ""]]:
        """`(d(t), ḋ(t))` (`side="right"`) or `(d(t−), ḋ(t−))` (`side="left"`), the velocity
        by forward-mode autodiff (a jvp in `t`); the velocity of an infinite wall is 0."""
        return value_and_time_derivative(self.__call__ if side == "right" else self.left_limit,
                                         _float_array(t))

    def time_scale(self) -> Float[Array, ""] | None:
        """A time over which the wall changes appreciably (a sinusoid's `period / 2π`, an
        interpolated wall's shortest knot spacing), or `None` when the class knows none. An
        array, so it can be traced (the batch takes the smallest over its candidates). The
        quadrature engine's starting grid resolves it; its error estimate then decides
        whether more panels are needed."""
        return None

    @staticmethod
    def pair_value_and_velocity(lower, upper, t, side):
        """`value_and_velocity_pair` for two walls of this class when they can share work
        (e.g. one path's frame for both clearance walls), or `None` for the generic way.
        `side`: `"right"`, `"left"`, `"around"`, or a traced boolean (true: the left)."""
        return None

    def value_and_velocity_around(self, t: Float[ArrayLike, ""]):
        """`((d(t−), ḋ(t−)), (d(t), ḋ(t)))`: both one-sided values at `t` (a jump law needs
        both). Walls whose two sides share most of their work override it."""
        return self.value_and_velocity(t, "left"), self.value_and_velocity(t, "right")


def value_and_time_derivative(fn, t):
    """`(fn(t), d fn/dt)` by one jvp in `t` (any output shape); the velocity of an infinite
    wall value is 0 (its tangent would be `inf - inf`)."""
    d, v = jax.jvp(fn, (t,), (jnp.ones_like(t),))
    return d, jnp.where(jnp.isfinite(d), v, 0.0)


def value_and_velocity_pair(lower: AbstractWall, upper: AbstractWall, t, side: str = "right"):
    """`(lower's, upper's)` `value_and_velocity(t, side)` (or `value_and_velocity_around(t)`
    for `side="around"`). Walls of one class that sets `evaluate_as_pair` and of identical
    pytree structure (e.g. the two clearance walls of one planar path) are evaluated
    together, in one `vmap` over the pair: the same numbers, with one copy of an expensive
    wall in the compiled program instead of two. `side` may also be a traced boolean, true
    for the left (`Corridor.walls_at_either_side`)."""
    if type(lower) is type(upper):
        pair = type(lower).pair_value_and_velocity(lower, upper, t, side)
        if pair is not None:
            return pair
    if not isinstance(side, str):  # a traced side: both sides, then the one asked for
        around = value_and_velocity_pair(lower, upper, t, "around")
        return jax.tree.map(lambda a, b: jnp.where(side, a, b), *zip(*around))

    def one(w):
        return w.value_and_velocity_around(t) if side == "around" else w.value_and_velocity(
            t, side)

    if getattr(lower, "evaluate_as_pair", False) and _same_layout(lower, upper):
        pair = jax.tree.map(lambda a, b: jnp.stack([a, b]), lower, upper)
        both = jax.vmap(one)(pair)
        return jax.tree.map(lambda x: x[0], both), jax.tree.map(lambda x: x[1], both)
    return one(lower), one(upper)


def _same_layout(a, b) -> bool:
    if type(a) is not type(b) or jax.tree.structure(a) != jax.tree.structure(b):
        return False
    return all(jnp.shape(x) == jnp.shape(y) and jnp.result_type(x) == jnp.result_type(y)
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


class AbstractSmoothWall(AbstractWall):
    """A wall without jumps: subclasses implement only `__call__(t)`."""

    def left_limit(self, t: Float[ArrayLike, ""]) -> Float[Array, ""]:
        return self(t)

    def jump_times(self) -> Float[Array, " jumps"]:
        return jnp.zeros((0,))


class ConstantWall(AbstractSmoothWall):
    """`d(t) = value`; `value = ±inf` for a one-sided corridor.

    **Arguments:**

    - `value`: the wall position, a scalar (a differentiable leaf).
    """

    value: Float[Array, ""]

    def __init__(self, value: ArrayLike):
        self.value = _float_array(value)

    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, ""]:
        return self.value + jnp.zeros_like(t, dtype=self.value.dtype)


class SinusoidWall(AbstractSmoothWall):
    """`d(t) = offset + amplitude · sin(2π t / period + phase)` (the form of Eq. 11).

    **Arguments:**

    - `offset`, `amplitude`, `period`, `phase`: scalars (differentiable leaves); `phase`
      defaults to 0.
    """

    offset: Float[Array, ""]
    amplitude: Float[Array, ""]
    period: Float[Array, ""]
    phase: Float[Array, ""]

    def __init__(self, offset: Float[ArrayLike, ""], amplitude: Float[ArrayLike, ""],
                 period: Float[ArrayLike, ""], phase: Float[ArrayLike, ""] = 0.0):
        self.offset = _float_array(offset)
        self.amplitude = _float_array(amplitude)
        self.period = _float_array(period)
        self.phase = _float_array(phase)

    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, ""]:
        return self.offset + self.amplitude * jnp.sin(2 * jnp.pi * t / self.period + self.phase)

    def time_scale(self) -> Float[Array, ""] | None:
        return jnp.abs(self.period) / (2 * np.pi)


def cubic_hermite(s, h, y0, m0, y1, m1):
    """The cubic Hermite interpolant on an interval of length `h` at `s ∈ [0, 1]` of it, from
    the values `y0`, `y1` and slopes `m0`, `m1` at its ends (shapes broadcast)."""
    h00 = (1 + 2 * s) * (1 - s) ** 2
    h10 = s * (1 - s) ** 2
    h01 = s**2 * (3 - 2 * s)
    h11 = s**2 * (s - 1)
    return h00 * y0 + h10 * h * m0 + h01 * y1 + h11 * h * m1


class InterpolatedWall(AbstractSmoothWall):
    """A C¹ cubic Hermite (Catmull-Rom) curve through samples `(knots[i], values[i])`.

    **Arguments:**

    - `knots`: `(k,)` strictly increasing times, `k ≥ 2`.
    - `values`: `(k,)` wall positions at the knots (differentiable leaves).

    Slopes at interior knots are centred differences, at the ends one-sided differences, so
    `ḋ(t)` is continuous and no `jump_ts` are needed. Outside `[knots[0], knots[-1]]` the
    end segments are extended as straight lines. `values` are differentiable leaves.
    (Hand-written: diffrax's `backward_hermite_coefficients` uses backward differences,
    which lag the data; a wall wants centred slopes.)

    **Raises:** `ValueError` for knots and values of different shapes, fewer than two knots,
    or knots that are not strictly increasing (when concrete).
    """

    knots: Float[Array, " k"]
    values: Float[Array, " k"]

    def __init__(self, knots: Float[ArrayLike, " k"], values: Float[ArrayLike, " k"]):
        self.knots = _float_array(knots)
        self.values = _float_array(values)

    def time_scale(self) -> Float[Array, ""] | None:
        return jnp.min(jnp.diff(self.knots))

    def __check_init__(self):
        if self.knots.ndim != 1 or self.values.shape != self.knots.shape:
            raise ValueError(
                "`knots` and `values` must be 1-D arrays of the same length, got shapes "
                f"{self.knots.shape} and {self.values.shape}"
            )
        if self.knots.shape[0] < 2:
            raise ValueError("an interpolated wall needs at least two knots")
        if is_concrete(self.knots) and bool(
            jnp.any(jnp.diff(self.knots) <= 0)
        ):
            raise ValueError("`knots` must be strictly increasing")

    def _slopes(self):
        dt = jnp.diff(self.knots)
        secant = jnp.diff(self.values) / dt
        inner = (self.values[2:] - self.values[:-2]) / (self.knots[2:] - self.knots[:-2])
        return jnp.concatenate([secant[:1], inner, secant[-1:]])

    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, ""]:
        k, y = self.knots, self.values
        m = self._slopes()
        i = jnp.clip(jnp.searchsorted(k, t, side="right") - 1, 0, k.shape[0] - 2)
        h = k[i + 1] - k[i]
        # Linear extension outside the knots.
        before = t < k[0]
        after = t > k[-1]
        s = jnp.clip((t - k[i]) / h, 0.0, 1.0)
        inside = cubic_hermite(s, h, y[i], m[i], y[i + 1], m[i + 1])
        return jnp.where(
            before, y[0] + m[0] * (t - k[0]), jnp.where(after, y[-1] + m[-1] * (t - k[-1]), inside)
        )


class FunctionWall(AbstractSmoothWall):
    """Wraps a user callable `t -> scalar` (what `Corridor` makes of a plain function). Its
    closure's arrays are constants to JAX; write an `AbstractSmoothWall` subclass to make
    parameters differentiable leaves.

    **Arguments:**

    - `fn`: the callable `t -> d(t)`.
    """

    fn: Callable  # t -> scalar

    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, ""]:
        return jnp.asarray(self.fn(t))


class PiecewiseWall(AbstractWall):
    """A wall that jumps: `pieces[i]` holds on `[breaks[i-1], breaks[i])` (piece 0 before
    `breaks[0]`, the last piece from `breaks[-1]` on).

    At a jump time both engines apply the truncated-Gaussian loss exactly, as at switch-on
    (paper, Remark 1): survivors must lie inside both the old and the new walls, so
    `P_a(t_j+) = P_a(t_j−) · n(max(d_L−, d_L+), min(d_U−, d_U+)) / n(d_L−, d_U−)`, and an
    outward jump loses nothing.

    **Arguments:**

    - `breaks`: `(b,)` strictly increasing jump times; differentiable leaves (the engines
      account for the motion of a jump).
    - `pieces`: `b + 1` pieces, each a float (`±inf`: no wall there), an `AbstractWall` or a
      callable `t -> scalar`.
    """

    breaks: Float[Array, " b"]
    pieces: tuple[AbstractWall, ...]

    def time_scale(self) -> Float[Array, ""] | None:
        scales = [s for s in (piece.time_scale() for piece in self.pieces) if s is not None]
        return jnp.min(jnp.stack(scales)) if scales else None

    def __init__(self, breaks: Float[ArrayLike, " b"],
                 pieces: Sequence[AbstractWall | float | Callable]):
        self.breaks = jnp.atleast_1d(_float_array(breaks))
        self.pieces = tuple(as_wall(p, name=f"pieces[{i}]") for i, p in enumerate(pieces))

    def __check_init__(self):
        if self.breaks.ndim != 1:
            raise ValueError(f"`breaks` must be a 1-D array, got shape {self.breaks.shape}")
        if len(self.pieces) != self.breaks.shape[0] + 1:
            raise ValueError(f"a PiecewiseWall with {self.breaks.shape[0]} breaks needs "
                             f"{self.breaks.shape[0] + 1} pieces, got {len(self.pieces)}")
        if is_concrete(self.breaks):
            b = np.asarray(self.breaks)
            if not np.all(np.isfinite(b)):
                raise ValueError("`breaks` must be finite")
            if np.any(np.diff(b) <= 0):
                raise ValueError("`breaks` must be strictly increasing")

    def _select(self, t, side):
        t = _float_array(t)
        index = jnp.searchsorted(self.breaks, t, side=side)
        fn = (lambda p: p(t)) if side == "right" else (lambda p: p.left_limit(t))
        values = jnp.stack([jnp.broadcast_to(fn(p), jnp.shape(t)) for p in self.pieces])
        return jnp.take(values, index, axis=0)

    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, ""]:
        return self._select(t, "right")

    def left_limit(self, t: Float[ArrayLike, ""]) -> Float[Array, ""]:
        return self._select(t, "left")

    def jump_times(self) -> Float[Array, " jumps"]:
        return jnp.concatenate([self.breaks] + [p.jump_times() for p in self.pieces])


def as_wall(value, *, name: str) -> AbstractWall:
    """Floats (±inf allowed) become `ConstantWall`, callables `FunctionWall`."""
    if isinstance(value, AbstractWall):
        return value
    if callable(value):
        wall = FunctionWall(value)
        try:
            shape = jax.eval_shape(wall, jnp.zeros(())).shape
        except Exception:  # noqa: BLE001 - a wall that cannot be traced alone is checked later
            return wall
        if shape != ():
            raise ValueError(f"the {name} wall must return a scalar `d(t)`, but it returns "
                             f"shape {shape}")
        return wall
    try:
        arr = _float_array(value)
    except TypeError as e:
        raise TypeError(f"`{name}` must be a float, an array scalar, or a callable "
                        f"`t -> scalar`, got {value!r}") from e
    if arr.ndim != 0:
        raise ValueError(f"`{name}` must be a scalar wall position, got shape {arr.shape}; "
                         "for a wall sampled in time use `fxjax.InterpolatedWall(knots, values)`")
    return ConstantWall(arr)
