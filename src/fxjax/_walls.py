"""Walls `d(t)`: constant, sinusoidal (paper, Eq. 11), interpolated, or any callable.

The wall velocity `ḋ(t)` needed by Eq. (1) comes from forward-mode autodiff of `d(t)`, so
users only ever write `d(t)`.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._system import AbstractTimeFunction


def _float_array(x) -> Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.inexact):
        x = x.astype(jnp.result_type(float))
    return x


class AbstractWall(AbstractTimeFunction):
    """A wall position `d(t)` (scalar). `±inf` means no wall on that side."""

    def value_and_velocity(self, t) -> tuple[Array, Array]:
        """`(d(t), ḋ(t))`, the velocity by forward-mode autodiff (a jvp in `t`)."""
        t = jnp.asarray(t)
        if not jnp.issubdtype(t.dtype, jnp.inexact):
            t = t.astype(jnp.result_type(float))
        d, v = jax.jvp(self.__call__, (t,), (jnp.ones_like(t),))
        # An infinite wall has no velocity; avoid inf - inf in its tangent.
        v = jnp.where(jnp.isfinite(d), v, 0.0)
        return d, v


class ConstantWall(AbstractWall):
    """`d(t) = value`; `value = ±inf` for a one-sided corridor."""

    value: Float[Array, ""]

    def __init__(self, value: ArrayLike):
        self.value = _float_array(value)

    def __call__(self, t):
        return self.value + jnp.zeros_like(t, dtype=self.value.dtype)

    def value_and_velocity(self, t):
        d = self(t)
        return d, jnp.zeros_like(d)


class SinusoidWall(AbstractWall):
    """`d(t) = offset + amplitude · sin(2π t / period + phase)` (the form of Eq. 11)."""

    offset: Float[Array, ""]
    amplitude: Float[Array, ""]
    period: Float[Array, ""]
    phase: Float[Array, ""]

    def __init__(self, offset, amplitude, period, phase=0.0):
        self.offset = _float_array(offset)
        self.amplitude = _float_array(amplitude)
        self.period = _float_array(period)
        self.phase = _float_array(phase)

    def __call__(self, t):
        return self.offset + self.amplitude * jnp.sin(2 * jnp.pi * t / self.period + self.phase)


class InterpolatedWall(AbstractWall):
    """A C¹ cubic Hermite (Catmull-Rom) curve through samples `(knots[i], values[i])`.

    Slopes at interior knots are centred differences, at the ends one-sided differences, so
    `ḋ(t)` is continuous and no `jump_ts` are needed. Outside `[knots[0], knots[-1]]` the
    end segments are extended as straight lines. `values` are differentiable leaves.
    (Hand-written: diffrax's `backward_hermite_coefficients` uses backward differences,
    which lag the data; a wall wants centred slopes.)
    """

    knots: Float[Array, " k"]
    values: Float[Array, " k"]

    def __init__(self, knots: ArrayLike, values: ArrayLike):
        self.knots = _float_array(knots)
        self.values = _float_array(values)

    def __check_init__(self):
        if self.knots.ndim != 1 or self.values.shape != self.knots.shape:
            raise ValueError(
                "`knots` and `values` must be 1-D arrays of the same length, got shapes "
                f"{self.knots.shape} and {self.values.shape}"
            )
        if self.knots.shape[0] < 2:
            raise ValueError("an interpolated wall needs at least two knots")
        if not isinstance(self.knots, jax.core.Tracer) and bool(
            jnp.any(jnp.diff(self.knots) <= 0)
        ):
            raise ValueError("`knots` must be strictly increasing")

    def _slopes(self):
        dt = jnp.diff(self.knots)
        secant = jnp.diff(self.values) / dt
        inner = (self.values[2:] - self.values[:-2]) / (self.knots[2:] - self.knots[:-2])
        return jnp.concatenate([secant[:1], inner, secant[-1:]])

    def __call__(self, t):
        k, y = self.knots, self.values
        m = self._slopes()
        i = jnp.clip(jnp.searchsorted(k, t, side="right") - 1, 0, k.shape[0] - 2)
        h = k[i + 1] - k[i]
        # Linear extension outside the knots.
        before = t < k[0]
        after = t > k[-1]
        s = jnp.clip((t - k[i]) / h, 0.0, 1.0)
        h00 = (1 + 2 * s) * (1 - s) ** 2
        h10 = s * (1 - s) ** 2
        h01 = s**2 * (3 - 2 * s)
        h11 = s**2 * (s - 1)
        inside = h00 * y[i] + h10 * h * m[i] + h01 * y[i + 1] + h11 * h * m[i + 1]
        return jnp.where(
            before, y[0] + m[0] * (t - k[0]), jnp.where(after, y[-1] + m[-1] * (t - k[-1]), inside)
        )


class FunctionWall(AbstractWall):
    """Wraps a user callable `t -> scalar`. Its closure's arrays are constants to JAX; write
    an `AbstractWall` subclass to make parameters differentiable leaves."""

    fn: Callable

    def __call__(self, t):
        return jnp.asarray(self.fn(t))


def as_wall(value, *, name: str) -> AbstractWall:
    """Floats (±inf allowed) become `ConstantWall`, callables `FunctionWall`."""
    if isinstance(value, AbstractWall):
        return value
    if isinstance(value, AbstractTimeFunction):
        return FunctionWall(value)
    if callable(value):
        return FunctionWall(value)
    try:
        arr = _float_array(value)
    except TypeError as e:
        raise TypeError(f"`{name}` must be a float, an array scalar, or a callable "
                        f"`t -> scalar`, got {value!r}") from e
    if arr.ndim != 0:
        raise ValueError(f"`{name}` must be a scalar wall position, got shape {arr.shape}; "
                         "for a wall sampled in time use `fxjax.InterpolatedWall(knots, values)`")
    return ConstantWall(arr)
