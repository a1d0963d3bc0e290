"""The corridor seen by the cross-track error of a vehicle following a planar path.

At each sample of the path, rays along the left normal `n` and along `-n` meet the first
obstacle boundary at distances `λ_U` and `λ_L`: the walls are `d_U = λ_U` and `d_L = -λ_L`
(`±inf` where a ray meets nothing), as functions of time `t = s / U`.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax.core import Tracer
from jaxtyping import Array, ArrayLike, Bool, Float

from .._corridor import Corridor
from .._walls import AbstractSmoothWall
from ._obstacles import AbstractObstacle, _cross
from ._path import BSplinePath


class ClearanceWall(AbstractSmoothWall):
    """A C¹ cubic Hermite wall through samples `(knots[i], values[i])` in which samples may be
    infinite (no obstacle): on a segment touching an infinite sample the wall is infinite.

    Slopes are centred differences where both neighbours are finite, one-sided differences
    where one is, 0 otherwise. Beyond the last knot the wall holds its last value.
    (`InterpolatedWall` needs finite values; a planar wall is one-sided where a ray meets
    nothing, so it gets its own subclass.) Made by `corridor_from_path`.

    **Fields:**

    - `knots`: `(k,)` increasing times `s_i / U`; `values`: `(k,)` clearances, `±inf` where a
      ray meets nothing.
    - `sign`: `+1` for an upper wall (missing samples are `+inf`), `-1` for a lower one.
    """

    knots: Float[Array, " k"]
    values: Float[Array, " k"]
    sign: float = eqx.field(static=True)  # +1: upper wall (missing = +inf), -1: lower

    def _slopes(self, y, finite):
        k = self.knots
        dt = jnp.diff(k)
        sec = jnp.diff(y) / dt
        sec_ok = finite[1:] & finite[:-1]
        left = jnp.concatenate([jnp.zeros((1,), y.dtype), sec])
        left_ok = jnp.concatenate([jnp.zeros((1,), bool), sec_ok])
        right = jnp.concatenate([sec, jnp.zeros((1,), y.dtype)])
        right_ok = jnp.concatenate([sec_ok, jnp.zeros((1,), bool)])
        # Non-uniform centred difference (weighted mean of the two secants).
        dl = jnp.concatenate([dt[:1], dt])
        dr = jnp.concatenate([dt, dt[-1:]])
        centred = (left * dr + right * dl) / (dl + dr)
        return jnp.where(left_ok & right_ok, centred,
                         jnp.where(left_ok, left, jnp.where(right_ok, right, 0.0)))

    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, ""]:
        k, y_raw = self.knots, self.values
        finite = jnp.isfinite(y_raw)
        y = jnp.where(finite, y_raw, 0.0)
        m = self._slopes(y, finite)
        i = jnp.clip(jnp.searchsorted(k, t, side="right") - 1, 0, k.shape[0] - 2)
        h = k[i + 1] - k[i]
        s = jnp.clip((t - k[i]) / jnp.where(h > 0, h, 1.0), 0.0, 1.0)
        h00 = (1 + 2 * s) * (1 - s) ** 2
        h10 = s * (1 - s) ** 2
        h01 = s**2 * (3 - 2 * s)
        h11 = s**2 * (s - 1)
        value = h00 * y[i] + h10 * h * m[i] + h01 * y[i + 1] + h11 * h * m[i + 1]
        ok = finite[i] & finite[i + 1]
        return jnp.where(ok, value, self.sign * jnp.inf)


def clearances(
    path: BSplinePath, obstacles: Sequence[AbstractObstacle], num_samples: int = 512
) -> tuple[Float[Array, "N 2"], Float[Array, " N"], Float[Array, " N"], Float[Array, " N"]]:
    """The lateral clearances along `path` at `num_samples` (`N`) points.

    **Arguments:**

    - `path`: the `BSplinePath`; `obstacles`: a sequence of `AbstractObstacle`s.
    - `num_samples`: `N`, equal steps of the spline parameter.

    **Returns:** `(points, s, d_lower, d_upper)`: the points `(N, 2)`, their arclengths `(N,)`,
    and the signed lateral clearances `(N,)` to the first obstacle on the right (`≤ 0`, `-inf`
    if none) and on the left (`≥ 0`, `+inf` if none).
    """
    points, tangents, s = path.sample(num_samples)
    normals = jnp.stack([-tangents[:, 1], tangents[:, 0]], axis=-1)  # left normal
    up = jnp.full(points.shape[:1], jnp.inf, points.dtype)
    down = jnp.full(points.shape[:1], jnp.inf, points.dtype)
    for obstacle in obstacles:
        up = jnp.minimum(up, obstacle.ray_distance(points, normals))
        down = jnp.minimum(down, obstacle.ray_distance(points, -normals))
    return points, s, -down, up


def _crossings(points, obstacles):
    """`(N,)` whether sample `i` is inside an obstacle or the chord `i-1 → i` crosses a
    boundary segment."""
    bad = jnp.zeros(points.shape[:1], bool)
    a0, a1 = points[:-1], points[1:]
    for obstacle in obstacles:
        bad = bad | obstacle.contains(points)
        segs = obstacle.segments()
        if segs is None:
            continue
        b0, b1 = segs

        def orient(p, q, r):
            return jnp.sign(_cross(q - p, r - p))

        p0, p1 = a0[:, None], a1[:, None]
        q0, q1 = b0[None], b1[None]
        o1, o2 = orient(p0, p1, q0), orient(p0, p1, q1)
        o3, o4 = orient(q0, q1, p0), orient(q0, q1, p1)
        cross = jnp.any((o1 * o2 < 0) & (o3 * o4 < 0), axis=-1)
        bad = bad | jnp.concatenate([jnp.zeros((1,), bool), cross])
    return bad


def path_is_clear(path: BSplinePath, obstacles: Sequence[AbstractObstacle], *,
                  num_samples: int = 512) -> Bool[Array, ""]:
    """Whether `path` stays outside every obstacle and crosses no boundary.

    **Arguments:**

    - `path`, `obstacles`, `num_samples`: as in `corridor_from_path`.

    **Returns:** a scalar bool array; `vmap` it to filter candidate paths before a batched
    solve.
    """
    points, _, _ = path.sample(num_samples)
    return ~jnp.any(_crossings(points, tuple(obstacles))) & (path.speed > 0)


def corridor_from_path(path: BSplinePath, obstacles: Sequence[AbstractObstacle], *,
                       num_samples: int = 512, t_on: Float[ArrayLike, ""] | None = None,
                       remove_at_end: bool = True) -> Corridor:
    """The corridor of lateral clearances along `path` among `obstacles`.

    **Arguments:**

    - `path`: a `BSplinePath` (control points and speed `U`).
    - `obstacles`: a sequence of `Polyline`, `Polygon`, `Disc` (any `AbstractObstacle`).
    - `num_samples`: samples of the path; the walls are `ClearanceWall`s on this arclength grid
      (time knots `s_i / U`).
    - `t_on`: switch-on time (default: from the start).
    - `remove_at_end`: remove both walls at arrival `T = L / U` (`t_off = T`), so `P_hit` is
      frozen afterwards and a solve to any `t1 ≥ T` reports `P_hit(T)`.

    **Returns:** a `Corridor` that `first_excursion` and `first_excursion_batch` accept.

    Differentiable almost everywhere in the control points and `U`. Where a ray switches from
    one obstacle to another (it slides off a disc or round a polygon's corner) the clearance
    is the hard minimum over obstacles, so it jumps; the wall interpolates the jump over one
    grid step `L / (num_samples - 1)` with a steep but finite C¹ segment, and the gradient is
    that of the obstacle hit at each sample.

    **Raises:** `TypeError` for a `path` that is not a `BSplinePath` or an obstacle that is not
    an `AbstractObstacle`; `ValueError` for a path starting inside an obstacle, or entering or
    crossing one (concrete inputs; else an `eqx.error_if` runtime error).
    """
    if not isinstance(path, BSplinePath):
        raise TypeError(f"`path` must be a fxjax.planar.BSplinePath, got {type(path).__name__}")
    obstacles = tuple(obstacles)
    for o in obstacles:
        if not isinstance(o, AbstractObstacle):
            raise TypeError(f"obstacles must be Polyline, Polygon or Disc, got "
                            f"{type(o).__name__}")
    if not isinstance(num_samples, (int, np.integer)) or num_samples < 4:
        raise ValueError(f"`num_samples` must be an integer >= 4, got {num_samples!r}")
    points, s, d_lower, d_upper = clearances(path, obstacles, num_samples)
    bad = _crossings(points, obstacles)
    speed = path.speed
    concrete = not any(isinstance(x, Tracer) for x in (bad, speed))
    if concrete:
        bad_np = np.asarray(bad)
        if bad_np[0]:
            raise ValueError(f"the path starts inside an obstacle (at {np.asarray(points[0])})")
        if bad_np.any():
            i = int(np.argmax(bad_np))
            raise ValueError(f"the path enters or crosses an obstacle near s = "
                             f"{float(s[i]):.4g} (point {np.asarray(points[i])})")
        if not float(speed) > 0:
            raise ValueError(f"the speed U must be positive, got U = {float(speed)}")
    else:
        s = eqx.error_if(s, bad[0], "the path starts inside an obstacle")
        s = eqx.error_if(s, jnp.any(bad), "the path enters or crosses an obstacle")
        s = eqx.error_if(s, ~(speed > 0), "the speed U must be positive")
    speed_safe = jnp.where(speed > 0, speed, 1.0)
    knots = s / speed_safe
    lower = ClearanceWall(knots, d_lower, sign=-1.0)
    upper = ClearanceWall(knots, d_upper, sign=1.0)
    t_off = knots[-1] if remove_at_end else None
    return Corridor(lower, upper, t_on=t_on, t_off=t_off)
