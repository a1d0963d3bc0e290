"""A planar reference path: a clamped cubic B-spline through differentiable control points,
travelled at a constant speed `U`, so `t = s / U` and the manoeuvre time is `T = L / U`."""

from __future__ import annotations

import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._linalg import is_concrete
from .._walls import _float_array
from ._spline import DEGREE, bspline_basis


@functools.cache
def _design_matrices(num_control: int, num_samples: int):
    """`(B, dB)` at `u = linspace(0, 1, num_samples)` (hand-written: no runtime scipy)."""
    return bspline_basis(num_control, np.linspace(0.0, 1.0, num_samples))


ARCLENGTH_NODES = 4


@functools.cache
def _arclength_matrices(num_control: int, num_samples: int):
    """`(dB, w)`: parameter-derivatives of the basis at `ARCLENGTH_NODES` Gauss-Legendre nodes
    in each of the `num_samples - 1` sample intervals, `((num_samples - 1) · nodes, n)`, and the
    weights `(nodes,)` scaled to one interval."""
    x, w = np.polynomial.legendre.leggauss(ARCLENGTH_NODES)
    du = 1.0 / (num_samples - 1)
    starts = np.linspace(0.0, 1.0, num_samples)[:-1]
    u = (starts[:, None] + 0.5 * du * (x + 1.0)).reshape(-1)
    _, dB = bspline_basis(num_control, u)
    return dB, 0.5 * du * w


class BSplinePath(eqx.Module):
    """A clamped cubic B-spline `p(u)`, `u ∈ [0, 1]`, through `control_points[0]` and
    `control_points[-1]`, travelled at constant speed `speed` (`U`).

    **Arguments:**

    - `control_points`: `(n, 2)`, `n ≥ 4`; differentiable leaves. `(B, n, 2)` holds a batch
      of paths (the starts of `optimise_paths`); the methods below take one path.
    - `speed`: `U > 0`; a differentiable leaf (`(B,)` or scalar for a batch). Time along the
      path is `t = s / U`.
    """

    control_points: Float[Array, "n 2"]
    speed: Float[Array, ""]

    def __init__(self, control_points, speed):
        self.control_points = _float_array(control_points)
        self.speed = _float_array(speed)

    def __check_init__(self):
        cp = self.control_points
        if cp.ndim not in (2, 3) or cp.shape[-1] != 2:
            raise ValueError(f"`control_points` must have shape (n, 2) (or (B, n, 2) for a "
                             f"batch of paths), got {cp.shape}")
        if cp.shape[-2] < DEGREE + 1:
            raise ValueError(f"a cubic B-spline needs at least 4 control points, got "
                             f"{cp.shape[-2]}")
        if self.speed.ndim > cp.ndim - 2 or (self.speed.ndim == 1
                                              and self.speed.shape[0] != cp.shape[0]):
            raise ValueError(f"`speed` must be a scalar (or (B,) for a batch of paths), got "
                             f"shape {self.speed.shape}")
        if is_concrete(self.speed) and not np.all(np.asarray(self.speed) > 0):
            raise ValueError(f"the speed U must be positive, got U = {np.asarray(self.speed)}")
        if is_concrete(cp) and not np.all(np.isfinite(np.asarray(cp))):
            raise ValueError("`control_points` contain NaN or inf")

    def sample(self, num_samples: int = 512):
        """`(points, tangents, arclength)` at `num_samples` equal steps of `u`: `(N, 2)`,
        unit tangents `(N, 2)`, and `s (N,)` by Gauss-Legendre quadrature of `|p'(u)|`."""
        B, dB = _design_matrices(self.control_points.shape[0], num_samples)
        dtype = self.control_points.dtype
        points = jnp.asarray(B, dtype) @ self.control_points
        deriv = jnp.asarray(dB, dtype) @ self.control_points
        norm2 = jnp.sum(deriv * deriv, axis=-1)
        ok = norm2 > jnp.finfo(dtype).tiny
        norm = jnp.sqrt(jnp.where(ok, norm2, 1.0))
        tangents = jnp.where(ok[:, None], deriv / norm[:, None], jnp.array([1.0, 0.0], dtype))
        # Arclength: Gauss-Legendre on |p'(u)| in each sample interval (the speed is a smooth
        # function of u between the spline's knots; error ~1e-10 relative at 9 control points
        # and 64 samples).
        dB_gl, w_gl = _arclength_matrices(self.control_points.shape[0], num_samples)
        d_gl = jnp.asarray(dB_gl, dtype) @ self.control_points
        n2 = jnp.sum(d_gl * d_gl, axis=-1)
        ok_gl = n2 > jnp.finfo(dtype).tiny
        speed_gl = jnp.where(ok_gl, jnp.sqrt(jnp.where(ok_gl, n2, 1.0)), 0.0)
        increments = speed_gl.reshape(num_samples - 1, -1) @ jnp.asarray(w_gl, dtype)
        s = jnp.concatenate([jnp.zeros((1,), dtype), jnp.cumsum(increments)])
        return points, tangents, s

    def length(self, num_samples: int = 512):
        """`L`, the arclength."""
        return self.sample(num_samples)[2][-1]

    def duration(self, num_samples: int = 512):
        """`T = L / U`, the manoeuvre time."""
        return self.length(num_samples) / self.speed
