"""The corridor seen by the cross-track error of a vehicle following a planar path.

At each sample of the path, rays along the left normal `n` and along `-n` meet the first
obstacle boundary at distances `λ_U` and `λ_L`: the walls are `d_U = λ_U` and `d_L = -λ_L`
(`±inf` where a ray meets nothing), as functions of time `t = s / U`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._corridor import Corridor
from .._linalg import cross_2d, is_concrete
from .._validation import require_all
from .._walls import AbstractSmoothWall, cubic_hermite
from ._obstacles import AbstractObstacle
from ._path import BSplinePath
from ._ray_wall import RayClearanceWall, ray_clearance_walls
from ._switches import tangent_slots


class ClearanceWall(AbstractSmoothWall):
    """A C¹ cubic Hermite wall through samples `(knots[i], values[i])` in which samples may be
    infinite (no obstacle): on a segment touching an infinite sample the wall is infinite.

    Slopes are centred differences where both neighbours are finite, one-sided differences
    where one is, 0 otherwise. Beyond the last knot the wall holds its last value.
    (`InterpolatedWall` needs finite values; a planar wall is one-sided where a ray meets
    nothing, so it gets its own subclass.)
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

    def __call__(self, t):
        k, y_raw = self.knots, self.values
        finite = jnp.isfinite(y_raw)
        y = jnp.where(finite, y_raw, 0.0)
        m = self._slopes(y, finite)
        i = jnp.clip(jnp.searchsorted(k, t, side="right") - 1, 0, k.shape[0] - 2)
        h = k[i + 1] - k[i]
        s = jnp.clip((t - k[i]) / jnp.where(h > 0, h, 1.0), 0.0, 1.0)
        value = cubic_hermite(s, h, y[i], m[i], y[i + 1], m[i + 1])
        ok = finite[i] & finite[i + 1]
        return jnp.where(ok, value, self.sign * jnp.inf)


def clearances(path: BSplinePath, obstacles, num_samples: int = 512):
    """`(points, s, d_lower, d_upper)` along the path: `(N, 2)`, `(N,)`, and the signed lateral
    clearances `(N,)` to the first obstacle on the right (`≤ 0`, `-inf` if none) and on the
    left (`≥ 0`, `+inf` if none)."""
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
            return jnp.sign(cross_2d(q - p, r - p))

        p0, p1 = a0[:, None], a1[:, None]
        q0, q1 = b0[None], b1[None]
        o1, o2 = orient(p0, p1, q0), orient(p0, p1, q1)
        o3, o4 = orient(q0, q1, p0), orient(q0, q1, p1)
        cross = jnp.any((o1 * o2 < 0) & (o3 * o4 < 0), axis=-1)
        bad = bad | jnp.concatenate([jnp.zeros((1,), bool), cross])
    return bad


def path_is_clear(path: BSplinePath, obstacles, *, num_samples: int = 512):
    """Whether `path` stays outside every obstacle and crosses no boundary (a bool array;
    vmap it to filter candidate paths before a batched solve)."""
    points, _, _ = path.sample(num_samples)
    return ~jnp.any(_crossings(points, tuple(obstacles))) & (path.speed > 0)


def _corridor_parts(path: BSplinePath, obstacles: tuple, num_samples: int, walls: str,
                    max_jumps: int, sample_checks: bool = True):
    """The samples, their clearances and crossings, and (`walls="exact"`) the two
    `RayClearanceWall`s with their switch and tangency counts (`None`, 0 otherwise).
    `sample_checks=False` (exact walls whose path is not checked here): no clearances or
    crossings at the samples (`d_lower`, `d_upper`, `bad` then say nothing)."""
    if sample_checks or walls != "exact":
        points, s, d_lower, d_upper = clearances(path, obstacles, num_samples)
        bad = _crossings(points, obstacles)
    else:
        points, _, s = path.sample(num_samples)
        d_lower = d_upper = jnp.zeros_like(s)
        bad = jnp.zeros(s.shape, bool)
    lower = upper = None
    count = tangencies = jnp.zeros((), jnp.int32)
    if walls == "exact":
        lower, upper, count, tangencies = ray_clearance_walls(path, obstacles, num_samples,
                                                              max_jumps)
    return points, s, d_lower, d_upper, bad, lower, upper, count, tangencies


_corridor_parts_compiled = eqx.filter_jit(_corridor_parts)


def corridor_from_path(path: BSplinePath, obstacles: Sequence[AbstractObstacle], *,
                       num_samples: int = 512, t_on: float | Float[ArrayLike, ""] | None = None,
                       remove_at_end: bool = True,
                       walls: Literal["exact", "interpolated"] = "exact",
                       max_jumps: int = 8) -> Corridor:
    """The corridor of lateral clearances along `path` among `obstacles`.

    **Arguments:**

    - `path`: a `BSplinePath` (control points and speed `U`).
    - `obstacles`: a sequence of `Polyline`, `Polygon`, `Disc` (any `AbstractObstacle`).
    - `num_samples`: samples of the path (equal steps of the spline parameter, times
      `t_i = s_i / U`). With `walls="exact"` they set the resolution at which changes of the
      first obstacle hit are detected (at most one per sample interval) and the knots of the
      `C²` time map `u(t)`; with `"interpolated"` they are the walls' interpolation knots.
    - `t_on`: switch-on time (default: from the start).
    - `remove_at_end`: remove both walls at arrival `T = L / U` (`t_off = T`), so `P_hit` is
      frozen afterwards and a solve to any `t1 ≥ T` reports `P_hit(T)`.
    - `walls`: `"exact"` (default): `RayClearanceWall`s, the exact ray distance to the
      primitive (segment or disc) hit first, which jumps where that primitive changes, the
      jump times located to solver precision (bisection, then a Newton step that carries the
      implicit-function gradient). `J` is then continuous in the control points wherever the
      geometry is, and the engines apply the truncated-Gaussian jump law at each switch.
      `"interpolated"`: the former `ClearanceWall`s, C¹ Hermite curves through the samples
      that take each switch over one sample interval as a steep ramp.
    - `max_jumps`: switch slots per wall (static; unused slots sit at `T`, where they do
      nothing). A path with more switches on one side raises at run time. The switches
      where a disc's edge appears or vanishes get refined panels beside the tangency, two
      per disc for the path (both walls together: passing a disc, the ray on its side
      grazes it twice); a path that winds round a disc or passes one twice, so that its
      rays graze discs more often, raises (use `walls="interpolated"` for it).

    **Returns:** a `Corridor` that `first_excursion` and `first_excursion_batch` accept.

    **Raises:** `TypeError` for a `path` that is not a `BSplinePath` or an obstacle that is
    not an `AbstractObstacle`; `ValueError` for `num_samples < 4`, an unknown `walls`,
    `max_jumps < 1`, and (concrete inputs) a path that starts inside an obstacle, enters or
    crosses one, has a speed `U ≤ 0`, switches obstacle more than `max_jumps` times on one
    side or grazes discs more than twice per disc (`walls="exact"`); under `jit` the same
    path conditions raise at run time (`eqx.error_if`).
    """
    return path_corridor(path, obstacles, num_samples=num_samples, t_on=t_on,
                         remove_at_end=remove_at_end, walls=walls, max_jumps=max_jumps,
                         check=True)


def path_corridor(path: BSplinePath, obstacles: Sequence[AbstractObstacle], *,
                  num_samples: int, t_on: float | Float[ArrayLike, ""] | None,
                  remove_at_end: bool, walls: Literal["exact", "interpolated"],
                  max_jumps: int, check: bool) -> Corridor:
    """`corridor_from_path`; `check=False` skips the run-time checks of a traced path (the
    optimiser, which checks its iterates itself). Concrete inputs are always checked."""
    if not isinstance(path, BSplinePath):
        raise TypeError(f"`path` must be a fxjax.planar.BSplinePath, got {type(path).__name__}")
    obstacles = tuple(obstacles)
    for o in obstacles:
        if not isinstance(o, AbstractObstacle):
            raise TypeError(f"obstacles must be Polyline, Polygon or Disc, got "
                            f"{type(o).__name__}")
    if not isinstance(num_samples, (int, np.integer)) or num_samples < 4:
        raise ValueError(f"`num_samples` must be an integer >= 4, got {num_samples!r}")
    if walls not in ("exact", "interpolated"):
        raise ValueError(f"`walls` must be 'exact' or 'interpolated', got {walls!r}")
    if not isinstance(max_jumps, (int, np.integer)) or max_jumps < 1:
        raise ValueError(f"`max_jumps` must be a positive integer, got {max_jumps!r}")
    # Called on concrete values (a notebook), the construction is one compiled program, not
    # an XLA compile per operation; inside a trace it is inlined as it stands.
    # (Numbers become arrays first: `filter_jit` would hold a Python float, e.g. `U = 1.0`, as
    # static and compile again for every other value.)
    eager = is_concrete(*jax.tree.leaves((path, obstacles)))
    build = _corridor_parts
    if eager:
        build = _corridor_parts_compiled
        path, obstacles = jax.tree.map(
            lambda x: jnp.asarray(x) if isinstance(x, (int, float, np.ndarray, np.generic))
            else x, (path, obstacles))
    points, s, d_lower, d_upper, bad, lower, upper, count, tangencies = build(
        path, tuple(obstacles), num_samples, walls, max_jumps, check or eager)
    speed = path.speed
    concrete = is_concrete(bad, speed, count)
    slots = 0
    if walls == "exact":
        assert lower is not None and upper is not None
        slots = tangent_slots(lower.geometry.prims, max_jumps)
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
        if walls == "exact" and int(count) > max_jumps:
            raise ValueError(f"a wall switches obstacle {int(count)} times, more than "
                             f"`max_jumps` = {max_jumps}; raise `max_jumps`")
        if walls == "exact" and int(count) <= max_jumps and int(tangencies) > slots:
            raise ValueError(f"the path's rays graze discs {int(tangencies)} times, more "
                             f"than two per disc ({slots}, both walls together): the path "
                             f"winds round a disc or passes one more than once, which exact "
                             f"walls do not support; use `walls='interpolated'` for this "
                             f"path")
    checks = []
    if check and not concrete:
        checks = [(~bad[0], "the path starts inside an obstacle"),
                  (~jnp.any(bad), "the path enters or crosses an obstacle"),
                  (speed > 0, "the speed U must be positive")]
        if walls == "exact":
            checks += [(count <= max_jumps, "a clearance wall switches obstacle more times "
                        "than `max_jumps`; raise `max_jumps`"),
                       ((count > max_jumps) | (tangencies <= slots),
                        "the path's rays graze discs more than twice per disc (both walls "
                        "together): the path winds round a disc or passes one more than "
                        "once, which exact walls do not support; use walls='interpolated' "
                        "for this path")]
    speed_safe = jnp.where(speed > 0, speed, 1.0)
    knots = s / speed_safe
    # The run-time checks (one `eqx.branched_error_if`) ride on leaves that every wall value
    # depends on: the walls' signs (not their shared geometry, whose arrays must stay the
    # same for both walls: `RayClearanceWall.pair_value_and_velocity`), or the interpolated
    # clearances; so with `EQX_ON_ERROR=nan` a failed check makes the walls, and the cost,
    # NaN.
    if walls == "interpolated":
        d_lower, d_upper = require_all((d_lower, d_upper), checks)
        lower = ClearanceWall(knots, d_lower, sign=-1.0)
        upper = ClearanceWall(knots, d_upper, sign=1.0)
    elif checks:
        assert isinstance(lower, RayClearanceWall) and isinstance(upper, RayClearanceWall)
        low_sign, up_sign = require_all((lower.sign, upper.sign), checks)
        lower = eqx.tree_at(lambda w: w.sign, lower, low_sign)
        upper = eqx.tree_at(lambda w: w.sign, upper, up_sign)
    assert lower is not None and upper is not None
    if walls == "exact" and eager:
        # The compiled construction returns the geometry twice, as distinct arrays; share
        # one (the walls then evaluate the path's frame once for both:
        # `RayClearanceWall.pair_value_and_velocity`).
        assert isinstance(lower, RayClearanceWall)
        upper = eqx.tree_at(lambda w: w.geometry, upper, lower.geometry)
    t_off = knots[-1] if remove_at_end else None
    return Corridor(lower, upper, t_on=t_on, t_off=t_off)
