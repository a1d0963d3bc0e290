"""Exact planar clearance walls with located jumps.

The wall `d_U(t)` is the distance along the left normal ray of the path point at time `t` to
the first obstacle boundary it meets (`d_L(t)`: minus that along the right normal). It is the
minimum over *primitives* (boundary segments of polylines and polygons, and discs) of their
ray distances, so it jumps where the first primitive hit changes: a ray slides off a disc or
round a polygon's corner, or starts to meet a new obstacle. Between such switches the wall is
the exact ray distance of one primitive, a smooth function of `t`.

The switches are found at the path samples (the index of the first primitive hit changes
between samples `i` and `i + 1`) and located in that interval by bisection on the index, then
one Newton step on a continuous condition (the two distances equal, or the ray tangent to a
disc / through a segment's end) with the bisection point held fixed: the Newton step carries
the implicit-function-theorem gradient `dτ/dθ = -∂_θ g / ∂_t g` of the switch time `τ` with
respect to the control points and `U`.
"""

from __future__ import annotations

import functools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._walls import AbstractWall, value_and_time_derivative
from ._obstacles import AbstractObstacle, Disc, Polygon, Polyline, _cross
from ._path import DEGREE, BSplinePath, _basis_np

BISECTION_STEPS = 44  # interval / 2^44: below float64 resolution of t for any sane path


# ---------------------------------------------------------------------------------------------
# The clamped cubic B-spline at a traced parameter (Cox-de Boor with static knots).
# ---------------------------------------------------------------------------------------------


@functools.cache
def _span_polynomials(num_control: int) -> np.ndarray:
    """`M (n - 3, 4, 4)`: on span `j` of the uniform clamped cubic B-spline (`u` in
    `[j h, (j + 1) h]`, `h = 1 / (n - 3)`) the four non-zero basis functions, those of control
    points `j … j + 3`, are `[1, x, x², x³] @ M[j]` with `x = u / h - j`. Exact: each basis
    function is one cubic on a span, so four samples inside it determine it (numpy, once)."""
    spans = num_control - DEGREE
    x = np.array([0.125, 0.375, 0.625, 0.875])
    vander = np.vander(x, DEGREE + 1, increasing=True)
    M = np.empty((spans, DEGREE + 1, DEGREE + 1))
    for j in range(spans):
        B, _ = _basis_np(num_control, (j + x) / spans)
        M[j] = np.linalg.solve(vander, B[:, j:j + DEGREE + 1])
    return M


def _span_coefficients(control_points):
    """`(n - 3, 4, 2)`: the monomial coefficients `c_0 … c_3` (in `x = u / h - j`) of the
    spline's cubic on each span (`_span_polynomials` times the span's four control points),
    computed once per path so that an evaluation is one gather and a Horner sum."""
    n = control_points.shape[0]
    M = jnp.asarray(_span_polynomials(n), control_points.dtype)
    idx = np.arange(n - DEGREE)[:, None] + np.arange(DEGREE + 1)[None, :]
    return jnp.einsum("jab,jbc->jac", M, control_points[idx])


def _point_and_derivatives(spans, u):
    """`(p, p', p'')` of the clamped cubic B-spline with span coefficients `spans`
    (`_span_coefficients`) at a scalar `u ∈ [0, 1]` (clipped), each `(2,)`: one span's cubic,
    a few operations where Cox-de Boor with traced `u` takes hundreds (compile time and run
    time of every ray evaluation)."""
    num_spans = spans.shape[0]
    v = jnp.clip(u, 0.0, 1.0) * num_spans
    j = jnp.clip(jnp.floor(v), 0, num_spans - 1).astype(jnp.int32)
    x = v - j
    c0, c1, c2, c3 = spans[j]
    p = c0 + x * (c1 + x * (c2 + x * c3))
    dp = (c1 + x * (2.0 * c2 + x * 3.0 * c3)) * num_spans
    ddp = (2.0 * c2 + 6.0 * x * c3) * num_spans**2
    return p, dp, ddp


# ---------------------------------------------------------------------------------------------
# Primitives: boundary segments and discs.
# ---------------------------------------------------------------------------------------------


# Near a tangency the distance to a disc is `-b - r sqrt(q)`, `q = (b² - c0) / r²` -> 0, whose
# time derivative is infinite there (like `1/sqrt(t* - t)`): integrable, but no adaptive step
# control meets a tolerance against it, and fixed panels converge slowly. For `q < TANGENT_Q`
# (a window of about `TANGENT_Q · r / U` in time, where the distance is within
# `0.2 r sqrt(TANGENT_Q)` of the exact one) `sqrt(q)` is replaced by the cubic that matches its
# value and first two derivatives at `TANGENT_Q` and is 0 at 0: the wall is `C²` with a
# bounded velocity, and the fast sweep over the last `r sqrt(TANGENT_Q)` is resolved by the
# solvers instead of being singular.
TANGENT_Q = 1e-3
# Fixed panels meet the near-singular `sqrt(t - τ)` beside a disc tangency `τ` with a geometric
# ladder of extra panel ends (soft breaks: no jump there): the window edge, then
# `TANGENT_LAYERS` ends growing geometrically to `TANGENT_REACH` sample intervals from `τ`.
TANGENT_LAYERS = 4
TANGENT_REACH = 4.0


def _tangent_root(q):
    eps = TANGENT_Q
    x = q / eps
    cubic = jnp.sqrt(eps) * x * (15.0 / 8.0 + x * (-5.0 / 4.0 + x * 3.0 / 8.0))
    big = q >= eps
    return jnp.where(big, jnp.sqrt(jnp.where(big, q, 1.0)), cubic)


class Primitives(eqx.Module):
    """All obstacle boundaries as `S` segments `starts → ends` and `D` discs; primitive index
    `k < S` is a segment, `S ≤ k < S + D` a disc, and `S + D` stands for 'nothing hit'."""

    starts: Float[Array, "S 2"]
    ends: Float[Array, "S 2"]
    centres: Float[Array, "D 2"]
    radii: Float[Array, " D"]

    @property
    def size(self) -> int:
        return self.starts.shape[0] + self.centres.shape[0]

    def ray(self, origin, direction):
        """`(strict, exist, smooth)`, each `(S + D + 1,)`, for one ray (unit `direction`):
        `strict` the distance to each primitive (`inf` if missed; last entry `inf`),
        `exist` a continuous function positive where the ray meets the primitive and 0 on the
        boundary of that set (`min(μ, 1 - μ)` along a segment, the discriminant for a disc),
        `smooth` the distance continued smoothly past where the ray stops meeting it (the
        segment's line; the disc's tangent distance)."""
        dtype = origin.dtype
        seg_strict, seg_exist, seg_smooth = _segment_terms(self.starts, self.ends, origin,
                                                           direction)
        disc_strict, q, disc_smooth = _disc_terms(self.centres, self.radii, origin, direction)
        one = jnp.ones((1,), dtype)
        strict = jnp.concatenate([seg_strict, disc_strict, jnp.full((1,), jnp.inf, dtype)])
        exist = jnp.concatenate([seg_exist, q, one])
        smooth = jnp.concatenate([seg_smooth, disc_smooth, jnp.full((1,), jnp.inf, dtype)])
        return strict, exist, smooth

    def smooth_distance(self, origin, direction, k):
        """`ray(origin, direction)[2][k]` for a primitive index `k` (a scalar), computing
        only that primitive (its parameters gathered): a wall evaluated on a piece needs one
        distance, not every primitive's."""
        dtype = origin.dtype
        num_segments, num_discs = self.starts.shape[0], self.centres.shape[0]
        out = jnp.asarray(jnp.inf, dtype)
        if num_discs:
            j = jnp.clip(k - num_segments, 0, num_discs - 1)
            _, _, disc = _disc_terms(self.centres[j][None], self.radii[j][None], origin,
                                     direction)
            out = jnp.where((k >= num_segments) & (k < num_segments + num_discs), disc[0], out)
        if num_segments:
            j = jnp.clip(k, 0, num_segments - 1)
            _, _, seg = _segment_terms(self.starts[j][None], self.ends[j][None], origin,
                                       direction)
            out = jnp.where(k < num_segments, seg[0], out)
        return out


def _segment_terms(starts, ends, origin, direction):
    """`Primitives.ray`'s `(strict, exist, smooth)` for the segments `starts → ends`
    (`(S, 2)` each): origin + λ n = a + μ (b - a)."""
    dtype = origin.dtype
    e = ends - starts
    ap = starts - origin
    denom = _cross(direction[None], e)
    length = jnp.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1])
    parallel = jnp.abs(denom) <= 1e3 * jnp.finfo(dtype).eps * length
    denom_safe = jnp.where(parallel, 1.0, denom)
    lam = _cross(ap, e) / denom_safe
    mu = _cross(ap, direction[None]) / denom_safe
    hit = ~parallel & (lam > 0) & (mu >= 0) & (mu <= 1)
    strict = jnp.where(hit, lam, jnp.inf)
    exist = jnp.where(parallel, -1.0, jnp.minimum(mu, 1.0 - mu))
    smooth = jnp.where(parallel, jnp.inf, lam)
    return strict, exist, smooth


def _disc_terms(centres, radii, origin, direction):
    """`Primitives.ray`'s `(strict, q, smooth)` for the discs (`(D, 2)`, `(D,)`):
    |o + λ n - c|² = r²: λ = -b ± sqrt(b² - c0), b = n·(o - c)."""
    dtype = origin.dtype
    oc = origin - centres
    b = oc[:, 0] * direction[0] + oc[:, 1] * direction[1]  # not a dot: fuses
    c0 = oc[:, 0] * oc[:, 0] + oc[:, 1] * oc[:, 1] - radii**2
    disc = b * b - c0
    pos = disc > 0
    root = jnp.where(pos, jnp.sqrt(jnp.where(pos, disc, 1.0)), 0.0)
    near = -b - root
    strict = jnp.where(pos & (near > 0), near, jnp.inf)
    r_safe = jnp.maximum(radii, jnp.finfo(dtype).tiny)
    q = disc / r_safe**2
    smooth = -b - r_safe * _tangent_root(q)
    return strict, q, smooth


def primitives(obstacles, dtype) -> Primitives:
    starts, ends, centres, radii = [], [], [], []
    for o in obstacles:
        if isinstance(o, (Polyline, Polygon)):
            a, b = o.segments()
            starts.append(jnp.asarray(a, dtype))
            ends.append(jnp.asarray(b, dtype))
        elif isinstance(o, Disc):
            centres.append(jnp.asarray(o.centre, dtype)[None])
            radii.append(jnp.asarray(o.radius, dtype)[None])
        elif isinstance(o, AbstractObstacle):
            raise TypeError(f"exact clearance walls support Polyline, Polygon and Disc, got "
                            f"{type(o).__name__}")
    cat = lambda xs, shape: jnp.concatenate(xs) if xs else jnp.zeros(shape, dtype)
    return Primitives(cat(starts, (0, 2)), cat(ends, (0, 2)), cat(centres, (0, 2)),
                      cat(radii, (0,)))


# ---------------------------------------------------------------------------------------------
# The path in time: u(t) by a quintic Hermite interpolant, so the walls are C² between jumps.
# ---------------------------------------------------------------------------------------------


class PathGeometry(eqx.Module):
    """A path travelled at speed `U` among obstacle primitives: `frame(t)` gives the point and
    the unit left normal at time `t`.

    The spline parameter `u(t)` is the quintic Hermite interpolant of `u` and its first two
    time derivatives (`U / |p'|` and `-U² p'·p'' / |p'|⁴`, exact) at the sample times
    `t_i = s_i / U`, so the motion is `C²` and at speed `U` up to the interpolation error."""

    spans: Float[Array, "n-3 4 2"]  # `_span_coefficients` of the control points
    knots: Float[Array, " N"]
    coefficients: Float[Array, "N-1 6"]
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
        h = k[i + 1] - k[i]
        h = jnp.where(h > 0, h, 1.0)
        s = jnp.clip((t - k[i]) / h, 0.0, 1.0)
        c = self.coefficients[i]
        return c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5]))))

    def frame(self, t, interval=None):
        u = self.spline_parameter(t, interval)
        p, dp, _ = _point_and_derivatives(self.spans, u)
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

    spans = _span_coefficients(cp)
    _, dp, ddp = jax.vmap(lambda v: _point_and_derivatives(spans, v))(u)
    speed = path.speed
    norm2 = jnp.sum(dp * dp, axis=-1)
    ok = norm2 > jnp.finfo(dtype).tiny
    norm2_safe = jnp.where(ok, norm2, 1.0)
    du = jnp.where(ok, speed / jnp.sqrt(norm2_safe), 0.0)
    ddu = jnp.where(ok, -speed**2 * jnp.sum(dp * ddp, axis=-1) / norm2_safe**2, 0.0)
    speed_safe = jnp.where(speed > 0, speed, 1.0)
    knots = s / speed_safe
    return PathGeometry(spans, knots, _quintic_hermite(knots, u, du, ddu),
                        primitives(obstacles, dtype))


# ---------------------------------------------------------------------------------------------
# The wall.
# ---------------------------------------------------------------------------------------------


class RayClearanceWall(AbstractWall):
    """The exact clearance wall of a planar path on one side, with its jumps located.

    `pieces[j]` is the primitive hit on `[breaks[j-1], breaks[j])` (`pieces[0]` before
    `breaks[0]`); on a piece the wall is that primitive's exact ray distance (continued
    smoothly to the piece's ends), so it is smooth between jumps, and `jump_times()` are the
    `breaks`. Unused break slots sit at arrival `T` with the same piece on both sides (no
    jump there). `sign = +1`: upper wall (left ray, `d_U = λ`); `-1`: lower (`d_L = -λ`).
    """

    geometry: PathGeometry
    breaks: Float[Array, " J"]
    soft_breaks: Float[Array, " L"]
    pieces: Int[Array, " J+1"]
    sign: Float[Array, ""]  # a leaf, so the two walls of a path stack (`evaluate_as_pair`)

    evaluate_as_pair: ClassVar[bool] = True

    def _distances(self, p, normal, t, sides):
        """`d` at `t` from each of `sides` given the path's frame `(p, normal)` there."""
        return _piece_distances(self.geometry.prims, self.breaks, self.pieces, self.sign, p,
                                normal, t, sides)

    def _value(self, t, side):
        t = jnp.asarray(t, self.breaks.dtype)
        p, normal = self.geometry.frame(t)
        return self._distances(p, normal, t, (side,))[0]

    def value_and_velocity_around(self, t):
        # One frame for both sides: only the primitive taken differs.
        t = jnp.asarray(t, self.breaks.dtype)

        def both(t):
            p, normal = self.geometry.frame(t)
            return self._distances(p, normal, t, ("left", "right"))

        d, v = value_and_time_derivative(both, t)
        return (d[0], v[0]), (d[1], v[1])

    @staticmethod
    def pair_value_and_velocity(lower, upper, t, side):
        """Both walls of one path at `t` from one evaluation of the path's frame (the
        expensive part: the time map, the spline and its normal), each wall then one
        primitive's distance; `None` (the generic pair evaluation) unless the two walls
        share their geometry (the same arrays, as `corridor_from_path` builds them)."""
        shared = jax.tree.leaves(lower.geometry), jax.tree.leaves(upper.geometry)
        if len(shared[0]) != len(shared[1]) or any(a is not b for a, b in zip(*shared)):
            return None
        t = jnp.asarray(t, lower.breaks.dtype)
        sides = ("left", "right") if side == "around" else (side,)
        geometry = lower.geometry
        # The two walls' breaks, pieces and signs stacked: one vmap over the pair.
        pair = [jnp.stack([getattr(lower, f), getattr(upper, f)])
                for f in ("breaks", "pieces", "sign")]

        def walls(t):
            p, normal = geometry.frame(t)
            return jax.vmap(lambda breaks, pieces, sign: _piece_distances(
                geometry.prims, breaks, pieces, sign, p, normal, t, sides))(*pair)

        d, v = value_and_time_derivative(walls, t)  # (2, sides)
        if side == "around":
            return (((d[0, 0], v[0, 0]), (d[0, 1], v[0, 1])),
                    ((d[1, 0], v[1, 0]), (d[1, 1], v[1, 1])))
        return (d[0, 0], v[0, 0]), (d[1, 0], v[1, 0])

    def __call__(self, t):
        if jnp.ndim(t):
            return jax.vmap(self.__call__)(t)
        return self._value(t, "right")

    def left_limit(self, t):
        if jnp.ndim(t):
            return jax.vmap(self.left_limit)(t)
        return self._value(t, "left")

    def jump_times(self):
        # The soft breaks are panel ends for fixed quadrature; the wall is continuous there
        # (same piece on both sides), so their jump factor is exactly 1.
        return jnp.concatenate([self.breaks, self.soft_breaks])


def _piece_distances(prims: Primitives, breaks, pieces, sign, p, normal, t, sides):
    """A wall's `d` at `t` from each of `sides` (`"left"`: just before a break), given the
    path's frame `(p, normal)` there: the ray distance of the primitive of each side's
    piece (`pieces[j]` holds on `[breaks[j-1], breaks[j])`), that primitive only."""
    ks = jnp.stack([pieces[jnp.searchsorted(breaks, t, side=side, method="compare_all")]
                    for side in sides])
    direction = sign * normal
    return sign * jax.vmap(lambda k: prims.smooth_distance(p, direction, k))(ks)


def _locate_switches(geometry: PathGeometry, sign: float, max_jumps: int):
    """`(breaks (J,), pieces (J+1,), count, tau (J,), prim (J,), tangent (J,), kind (J,))`
    of one side: `count` switches at `breaks` (located at `tau`); `tangent` marks the slots
    where disc `prim` appears (`kind` 2) or vanishes (`kind` 1); `kind` 0 is a crossing."""
    knots = geometry.knots
    N = knots.shape[0]
    none = geometry.prims.size
    frozen = jax.lax.stop_gradient(geometry)

    def first_of(strict):
        # Ties: the first index; nothing hit: the last ('none'), not argmin's 0.
        return jnp.where(jnp.isfinite(jnp.min(strict)), jnp.argmin(strict), none)

    def first_hit(g, t, interval):
        return first_of(g.ray(t, sign, interval)[0])

    strict_at_knots = jax.vmap(lambda t: frozen.ray(t, sign)[0])(jax.lax.stop_gradient(knots))
    hits = jax.vmap(first_of)(strict_at_knots)
    switch = hits[:-1] != hits[1:]
    count = jnp.sum(switch)
    (idx,) = jnp.nonzero(switch, size=max_jumps, fill_value=N - 2)
    used = jnp.arange(max_jumps) < count
    a = hits[idx]
    b = jnp.where(used, hits[idx + 1], hits[-1])
    lo0 = jax.lax.stop_gradient(knots)[idx]
    hi0 = jax.lax.stop_gradient(knots)[idx + 1]

    def bisect(lo, hi, a, interval):
        # Inside sample interval `interval` throughout: no search for it in the loop.
        def body(_, bracket):
            lo, hi = bracket
            mid = 0.5 * (lo + hi)
            still = first_hit(frozen, mid, interval) == a
            return jnp.where(still, mid, lo), jnp.where(still, hi, mid)
        return jax.lax.fori_loop(0, BISECTION_STEPS, body, (lo, hi))

    lo, hi = jax.vmap(bisect)(lo0, hi0, a, idx)

    def refine(lo, hi, a, b, strict_lo, strict_hi):
        # Classify the switch at the samples on either side (the evaluations that found it,
        # so consistent with `hits`: at the bisection's bracket a ray tangent to a disc meets
        # it or not by rounding, and a vanishing disc could pass for a crossing), then one
        # Newton step on its condition g(t) = 0 from the (constant) bisection point: exact
        # gradient by the implicit function theorem.
        a_at_hi = jnp.isfinite(strict_hi[a])
        b_at_lo = jnp.isfinite(strict_lo[b])
        crossing = a_at_hi & b_at_lo
        vanish = ~crossing & (a != none) & ~a_at_hi

        def g(t):
            _, exist, smooth = geometry.ray(t, sign)
            diff = smooth[a] - smooth[b]
            diff = jnp.where(jnp.isfinite(diff), diff, 0.0)
            return jnp.where(crossing, diff, jnp.where(vanish, exist[a], exist[b]))

        t_star = 0.5 * (lo + hi)
        value, slope = jax.jvp(g, (t_star,), (jnp.ones_like(t_star),))
        ok = jnp.isfinite(slope) & (jnp.abs(slope) > 0) & jnp.isfinite(value)
        step = jnp.where(ok, value / jnp.where(ok, slope, 1.0), 0.0)
        # The bracket is already at solver precision: keep the step inside it.
        width = hi - lo
        step = jnp.clip(step, -width, width)
        kind = jnp.where(crossing, 0, jnp.where(vanish, 1, 2))
        return t_star - step, kind

    tau, kind = jax.vmap(refine)(lo, hi, a, b, strict_at_knots[idx], strict_at_knots[idx + 1])
    T = knots[-1]
    breaks = jnp.where(used, tau, T)
    pieces = jnp.concatenate([hits[:1], b])
    # Tangent ladders only where a disc appears or vanishes: the switches of that kind are
    # gathered into `tangent_slots(...)` slots (two per disc), so the unused ladders that
    # would otherwise become empty quadrature panels (five per switch slot) are not built.
    prim = jnp.where(kind == 1, a, b)
    num_segments = geometry.prims.starts.shape[0]
    tangent = used & (kind > 0) & (prim >= num_segments) & (prim < none)
    return breaks, pieces, count, tau, prim, tangent, kind


def tangent_slots(prims: Primitives, max_jumps: int) -> int:
    """Tangent-ladder slots of a path, both walls together (static): two per disc (passing
    a disc, a ray meets its edge where it appears and where it vanishes, on the side the
    disc is on), at most `max_jumps` per wall. Even: the ladders are shared out equally
    between the two walls' `soft_breaks` (panel ends; which wall holds one is immaterial)."""
    return min(2 * max_jumps, 2 * prims.centres.shape[0])


def _tangent_ladder(geometry: PathGeometry, knots, sign, tau, prim, kind, used):
    """Soft breaks beside a switch at `tau` (`(1 + TANGENT_LAYERS,)`): where a disc `prim`
    appears (`kind == 2`, after `tau`) or vanishes (`kind == 1`, before), the window edge
    `q = TANGENT_Q` and a geometric ladder beyond it; all at `T` (harmless) otherwise.
    Only that disc's `q` is evaluated (`PathGeometry.disc_q`), not every primitive's ray."""
    prims = geometry.prims
    num_segments = prims.starts.shape[0]
    is_disc = used & (kind > 0) & (prim >= num_segments) & (prim < prims.size)
    side = jnp.where(kind == 1, -1.0, 1.0)
    T = knots[-1]
    disc = jnp.clip(prim - num_segments, 0, max(prims.centres.shape[0] - 1, 0))

    def newton(g, t):
        value, d = jax.jvp(lambda s: g.disc_q(s, sign, disc) - TANGENT_Q, (t,),
                           (jnp.ones_like(t),))
        good = jnp.isfinite(d) & (jnp.abs(d) > 0) & jnp.isfinite(value)
        return t - jnp.where(good, value / jnp.where(good, d, 1.0), 0.0), jnp.abs(d)

    # At the tangency q(τ) = 0, so Newton's first step from τ is the linear guess
    # τ ± TANGENT_Q / |q'(τ)|, kept within one sample interval on the right side; one more
    # step on the frozen geometry, then one on the live geometry from that (constant) point,
    # which carries the implicit-function gradient of the edge (the quadrature's panel ends
    # move with the path, so its gradient is that of the computed value).
    frozen = jax.lax.stop_gradient(geometry)
    t_frozen = jax.lax.stop_gradient(tau)
    h = knots[1] - knots[0]
    _, slope = newton(frozen, t_frozen)
    guess = jnp.clip(TANGENT_Q / jnp.where(slope > 0, slope, 1.0), 0.0, h)
    edge, _ = newton(frozen, t_frozen + side * guess)
    edge, _ = newton(geometry, jax.lax.stop_gradient(edge))
    width = jnp.clip(side * (edge - tau), 1e-3 * guess, h)
    width = jnp.where(is_disc & (width > 0), width, h)
    ratio = (TANGENT_REACH * h / width) ** (1.0 / TANGENT_LAYERS)
    ladder = tau + side * width * ratio ** jnp.arange(TANGENT_LAYERS + 1, dtype=tau.dtype)
    return jnp.where(is_disc, ladder, T)


def ray_clearance_walls(path: BSplinePath, obstacles, num_samples: int, max_jumps: int):
    """`(lower, upper, count, tangencies)`: the two `RayClearanceWall`s, the number of
    switches found (the larger of the two walls) and how many switches of both walls are
    disc tangencies (for the checks that `max_jumps` and `tangent_slots` suffice)."""
    geometry = path_geometry(path, obstacles, num_samples)
    knots = geometry.knots
    # Both sides in one vmap over the ray's sign: one copy of every ray evaluation in the
    # program instead of two (compile time); the frame does not depend on the sign.
    signs = jnp.array([-1.0, 1.0], knots.dtype)
    breaks, pieces, count, tau, prim, tangent, kind = jax.vmap(
        lambda sign: _locate_switches(geometry, sign, max_jumps))(signs)
    # Tangent ladders for the disc edges of both walls together: a path passes a disc on
    # one side, so two per disc suffice for the path (not per wall: half the soft panels,
    # which would mostly be empty, each a panel of the batched engine's quadrature).
    tangencies = jnp.sum(tangent)
    slots = tangent_slots(geometry.prims, max_jumps)
    if slots == 0:
        soft = jnp.zeros((2, 0), knots.dtype)
    else:
        side = jnp.broadcast_to(signs[:, None], tau.shape).reshape(-1)
        (which,) = jnp.nonzero(tangent.reshape(-1), size=slots, fill_value=0)
        on = jnp.arange(slots) < tangencies
        T = knots[-1]
        ladders = jax.vmap(functools.partial(_tangent_ladder, geometry, knots))(
            side[which], jnp.where(on, tau.reshape(-1)[which], T), prim.reshape(-1)[which],
            kind.reshape(-1)[which], on)
        soft = ladders.reshape(2, -1)
    lower = RayClearanceWall(geometry, breaks[0], soft[0], pieces[0], signs[0])
    upper = RayClearanceWall(geometry, breaks[1], soft[1], pieces[1], signs[1])
    return lower, upper, jnp.max(count), tangencies
