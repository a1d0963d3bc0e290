"""A planar path in time among obstacle primitives: the point and unit left normal at time `t`,
with the spline parameter `u(t)` a quintic Hermite interpolant, so the walls are `C²` between
jumps."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._path import BSplinePath
from ._rays import Primitives, primitives
from ._spline import point_and_derivatives, span_coefficients


class PathGeometry(eqx.Module):
    """A path travelled at speed `U` among obstacle primitives: `frame(t)` gives the point and
    the unit left normal at time `t`.

    The spline parameter `u(t)` is the quintic Hermite interpolant of `u` and its first two
    time derivatives (`U / |p'|` and `-U² p'·p'' / |p'|⁴`, exact) at the sample times
    `t_i = s_i / U`, so the motion is `C²` and at speed `U` up to the interpolation error."""

    spans: Float[Array, "n-3 4 2"]  # `span_coefficients` of the control points
    knots: Float[Array, " N"]
    # Interval i's row: its ends `knots[i]`, `knots[i + 1]` and the quintic's coefficients
    # (`_quintic_hermite`), so that an evaluation gathers one row.
    intervals: Float[Array, "N-1 8"]
    prims: Primitives

    def spline_parameter(self, t, interval=None):
        """`u(t)`; `interval`: the sample interval `i` with `knots[i] ≤ t ≤ knots[i + 1]`
        where the caller knows it (a bisection inside one interval), else searched."""
        k = self.knots
        if interval is None:
            # "compare_all": no while loop per evaluation (the default scan's loops
            # dominated the compile time of the many ray evaluations); N compares are cheap.
            i = jnp.searchsorted(k, t, side="right", method="compare_all")
            i = jnp.clip(i - 1, 0, k.shape[0] - 2)
        else:
            i = interval
        row = self.intervals[i]
        h = row[1] - row[0]
        h = jnp.where(h > 0, h, 1.0)
        s = jnp.clip((t - row[0]) / h, 0.0, 1.0)
        c = row[2:]
        return c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5]))))

    def frame(self, t, interval=None):
        u = self.spline_parameter(t, interval)
        p, dp, _ = point_and_derivatives(self.spans, u)
        norm2 = dp[0] * dp[0] + dp[1] * dp[1]
        ok = norm2 > jnp.finfo(dp.dtype).tiny
        tangent = jnp.where(ok, dp / jnp.sqrt(jnp.where(ok, norm2, 1.0)),
                            jnp.array([1.0, 0.0], dp.dtype))
        normal = jnp.stack([-tangent[1], tangent[0]])
        return p, normal

    def ray(self, t, sign, interval=None):
        p, normal = self.frame(t, interval)
        return self.prims.ray(p, sign * normal)

    def disc_q(self, t, sign, disc):
        """The tangency measure `q` (`Primitives.ray`'s `exist`) of disc number `disc` alone
        for the ray at `t`."""
        p, normal = self.frame(t)
        oc = p - self.prims.centres[disc]
        b = sign * (oc[0] * normal[0] + oc[1] * normal[1])
        r = self.prims.radii[disc]
        r_safe = jnp.maximum(r, jnp.finfo(r.dtype).tiny)
        return (b * b - (oc[0] * oc[0] + oc[1] * oc[1]) + r * r) / r_safe**2


def _quintic_hermite(knots, u, du, ddu):
    """`(N - 1, 6)` monomial coefficients, in `s = (t - knots[i]) / h_i`, of the quintics that
    match `u`, `du`, `ddu` at both ends of each interval (the quintic Hermite basis expanded
    once, so an evaluation is one gather and a Horner sum)."""
    h = jnp.diff(knots)
    h = jnp.where(h > 0, h, 1.0)
    y0, y1 = u[:-1], u[1:]
    v0, v1 = h * du[:-1], h * du[1:]
    a0, a1 = h * h * ddu[:-1], h * h * ddu[1:]
    d = y1 - y0
    c3 = 10.0 * d - 6.0 * v0 - 4.0 * v1 - 1.5 * a0 + 0.5 * a1
    c4 = -15.0 * d + 8.0 * v0 + 7.0 * v1 + 1.5 * a0 - a1
    c5 = 6.0 * d - 3.0 * (v0 + v1) - 0.5 * a0 + 0.5 * a1
    return jnp.stack([y0, v0, 0.5 * a0, c3, c4, c5], axis=-1)


def path_geometry(path: BSplinePath, obstacles, num_samples: int) -> PathGeometry:
    cp = path.control_points
    dtype = cp.dtype
    _, _, s = path.sample(num_samples)
    u = jnp.linspace(0.0, 1.0, num_samples, dtype=dtype)

    spans = span_coefficients(cp)
    _, dp, ddp = jax.vmap(lambda v: point_and_derivatives(spans, v))(u)
    speed = path.speed
    norm2 = jnp.sum(dp * dp, axis=-1)
    ok = norm2 > jnp.finfo(dtype).tiny
    norm2_safe = jnp.where(ok, norm2, 1.0)
    du = jnp.where(ok, speed / jnp.sqrt(norm2_safe), 0.0)
    ddu = jnp.where(ok, -speed**2 * jnp.sum(dp * ddp, axis=-1) / norm2_safe**2, 0.0)
    speed_safe = jnp.where(speed > 0, speed, 1.0)
    knots = s / speed_safe
    intervals = jnp.concatenate([knots[:-1, None], knots[1:, None],
                                 _quintic_hermite(knots, u, du, ddu)], axis=1)
    return PathGeometry(spans, knots, intervals, primitives(obstacles, dtype))
