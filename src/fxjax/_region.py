"""Regions: the feasible set `F(t) ⊂ R²` of a two-channel output `y = C x` (`C` of shape
`(2, q)`), a convex polygon that may move, switch on and jump.

A region is to a corridor what a polygon is to an interval. `vertices_at(t)` is the only
place that says where the polygon is (`None`-free: before `t_on` the region is "off" and
every engine ignores its vertices); vertex velocities come from a jvp in `t`, so users only
write the vertices. Polygons are counter-clockwise; internally (an intersection, pieces with
fewer vertices) a vertex may be repeated, and every formula treats a zero-length edge as
absent.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.core import Tracer
from jaxtyping import Array, ArrayLike, Float

from ._linalg import cross_2d
from ._system import AbstractTimeFunction, Constant, as_time_function
from ._walls import _float_array, value_and_time_derivative


def _is_concrete(x) -> bool:
    return not isinstance(x, (Tracer, jax.ShapeDtypeStruct))


def _optional_time(x, name):
    if x is None:
        return None
    x = _float_array(x)
    if x.ndim != 0:
        raise ValueError(f"`{name}` must be a scalar time, got shape {x.shape}")
    if _is_concrete(x) and not np.isfinite(np.asarray(x)):
        raise ValueError(f"`{name}` must be finite (use None for the start of the solve)")
    return x


def polygon_checks(vertices, *, origin: bool = False) -> list:
    """`(ok, message)` pairs for `(k, 2)` vertices (NumPy or JAX, concrete or traced): finite,
    distinct consecutive vertices, convex and counter-clockwise (every turn to the left and
    one full turn in all), and, with `origin=True`, the origin strictly inside."""
    xp = np if isinstance(vertices, np.ndarray) else jnp
    v = vertices
    e = xp.roll(v, -1, axis=0) - v  # edge i: v_i -> v_{i+1}
    length = xp.sqrt(xp.sum(e * e, axis=-1))
    scale = xp.max(xp.abs(v)) + xp.max(length)
    eps = float(np.finfo(v.dtype).eps)
    finite = xp.all(xp.isfinite(v))
    distinct = xp.all(length > 1e3 * eps * scale)
    e_next = xp.roll(e, -1, axis=0)
    turn = cross_2d(e, e_next)
    left_turns = xp.all(turn >= -1e3 * eps * scale * scale)
    # The turning angles add up to 2π exactly once for a simple convex polygon (a pentagram
    # turns left everywhere and twice around).
    total = xp.sum(xp.arctan2(turn, xp.sum(e * e_next, axis=-1)))
    once = xp.abs(total - 2 * np.pi) < 1e-3
    checks = [(finite, "the region's vertices contain NaN or inf"),
              (distinct, "the region's consecutive vertices must be distinct"),
              (left_turns & once, "the region's vertices must form a convex polygon listed "
                                  "counter-clockwise (got a clockwise or non-convex one)")]
    if origin:
        inside = xp.all(cross_2d(v, xp.roll(v, -1, axis=0)) > 0)
        checks.append((inside, "the region must contain the origin (the output's mean) "
                               "strictly inside when it switches on, at `t_on`"))
    return checks


def _raise_failed(checks):
    for ok, message in checks:
        if not bool(np.all(np.asarray(ok))):
            raise ValueError(message)


class AbstractRegion(eqx.Module):
    """A feasible set `F(t) ⊂ R²` of a two-channel output: a convex polygon with a fixed
    maximum number of vertices, on from `t_on`.

    Subclasses implement `vertices_at(t, side)` and `jump_times()`; `num_vertices` is the
    (static) number of rows `vertices_at` returns.
    """

    t_on: eqx.AbstractVar[Float[Array, ""] | None]

    @property
    @abc.abstractmethod
    def num_vertices(self) -> int:
        """The number of vertices `k` (static)."""

    @abc.abstractmethod
    def vertices_at(self, t: Float[ArrayLike, ""], side: str = "right"
                    ) -> tuple[Float[Array, "k 2"], Float[Array, "k 2"]]:
        """`(vertices, velocities)` at `t` (`side="right"`: from `t` on; `"left"`: just
        before `t`), counter-clockwise, whether or not the region is on."""

    @abc.abstractmethod
    def shape_jump_times(self) -> Float[Array, " jumps"]:
        """The times where the polygon itself may jump (maybe empty)."""

    def is_on(self, t: Float[ArrayLike, ""], side: str = "right") -> Array:
        """Whether the region exists at `t` (`t ≥ t_on`; from the left `t > t_on`)."""
        if self.t_on is None:
            return jnp.ones(jnp.shape(t), bool)
        return jnp.asarray(t >= self.t_on if side == "right" else t > self.t_on)

    def jump_times(self) -> Float[Array, " jumps"]:
        """`t_on` (if given) and the polygon's own jump times, `(jumps,)`."""
        own = self.shape_jump_times()
        if self.t_on is None:
            return own
        return jnp.concatenate([jnp.reshape(self.t_on, (1,)).astype(own.dtype), own])


class ConvexPolygon(AbstractRegion):
    """A convex polygon `F(t)`, fixed or moving.

    **Arguments:**

    - `vertices`: a `(k, 2)` array (`k ≥ 3`) or a callable `t -> (k, 2)`, listed
      counter-clockwise. A callable `eqx.Module` keeps its array fields as differentiable
      leaves (as for `LinearSystem`'s `A`); arrays are leaves too. Vertex velocities come
      from autodiff: each edge moves with its two vertices, so its normal speed is linear
      along it.
    - `t_on`: when the region switches on (`P_a(t_on) = P(y ∈ F(t_on))`); `None`: the start
      of the solve.

    The polygon must contain the origin (the output mean) strictly inside when it switches
    on; later it may move anywhere.

    **Raises:** `ValueError` for `k < 3`, a shape other than `(k, 2)`, and, for concrete
    constant vertices, NaN, repeated consecutive vertices, a clockwise or non-convex
    polygon or one without the origin inside. Traced or time-varying vertices are checked
    inside the solves (`eqx.error_if`), at sampled times and at `t_on`.
    """

    vertices: AbstractTimeFunction | Callable
    t_on: Float[Array, ""] | None

    def __init__(self, vertices: Float[ArrayLike, "k 2"] | Callable, *,
                 t_on: Float[ArrayLike, ""] | None = None):
        self.vertices = as_time_function(vertices, name="vertices")
        self.t_on = _optional_time(t_on, "t_on")

    def __check_init__(self):
        shape = jax.eval_shape(self.vertices, jnp.zeros(())).shape
        if len(shape) != 2 or shape[1] != 2:
            raise ValueError(f"`vertices` must be a (k, 2) array (or return one), got shape "
                             f"{shape}")
        if shape[0] < 3:
            raise ValueError(f"a polygon needs at least 3 vertices, got {shape[0]}")
        if isinstance(self.vertices, Constant) and _is_concrete(self.vertices.value):
            _raise_failed(polygon_checks(np.asarray(self.vertices.value), origin=True))

    @property
    def num_vertices(self) -> int:
        return jax.eval_shape(self.vertices, jnp.zeros(())).shape[0]

    def vertices_at(self, t, side="right"):
        # Continuous in t: both sides are the same.
        return value_and_time_derivative(self.vertices, _float_array(t))

    def shape_jump_times(self):
        return jnp.zeros((0,))


def _pad_vertices(v, k):
    """`(k, 2)` from `(j, 2)`, `j ≤ k`, by repeating the last vertex (zero-length edges)."""
    extra = k - v.shape[0]
    if extra == 0:
        return v
    return jnp.concatenate([v, jnp.broadcast_to(v[-1:], (extra, 2))])


class PiecewiseRegion(AbstractRegion):
    """A region that jumps: `pieces[i]` holds on `[breaks[i-1], breaks[i])` (piece 0 before
    `breaks[0]`, the last from `breaks[-1]` on), as `PiecewiseWall` for a wall.

    At a break the survivors must lie in both polygons: `P_a` is multiplied by
    `P(y ∈ F⁻ ∩ F⁺) / P(y ∈ F⁻)` under the truncated Gaussian of the survivors (the
    intersection of two convex polygons is convex); a growing region loses nothing.

    **Arguments:**

    - `breaks`: `(b,)` strictly increasing jump times (differentiable leaves).
    - `pieces`: `b + 1` polygons, each a `ConvexPolygon` without its own `t_on`, a `(k, 2)`
      array or a callable `t -> (k, 2)`. They may have different numbers of vertices.
    - `t_on`: as for `ConvexPolygon`.
    """

    breaks: Float[Array, " b"]
    pieces: tuple[ConvexPolygon, ...]
    t_on: Float[Array, ""] | None

    def __init__(self, breaks: Float[ArrayLike, " b"],
                 pieces: Sequence[ConvexPolygon | Float[ArrayLike, "k 2"] | Callable], *,
                 t_on: Float[ArrayLike, ""] | None = None):
        self.breaks = jnp.atleast_1d(_float_array(breaks))
        self.pieces = tuple(p if isinstance(p, ConvexPolygon) else _piece(p, i)
                            for i, p in enumerate(pieces))
        self.t_on = _optional_time(t_on, "t_on")

    def __check_init__(self):
        if self.breaks.ndim != 1:
            raise ValueError(f"`breaks` must be a 1-D array, got shape {self.breaks.shape}")
        if len(self.pieces) != self.breaks.shape[0] + 1:
            raise ValueError(f"a PiecewiseRegion with {self.breaks.shape[0]} breaks needs "
                             f"{self.breaks.shape[0] + 1} pieces, got {len(self.pieces)}")
        if any(p.t_on is not None for p in self.pieces):
            raise ValueError("the pieces of a PiecewiseRegion have no `t_on` of their own; "
                             "give it to the PiecewiseRegion")
        if _is_concrete(self.breaks):
            b = np.asarray(self.breaks)
            if not np.all(np.isfinite(b)):
                raise ValueError("`breaks` must be finite")
            if np.any(np.diff(b) <= 0):
                raise ValueError("`breaks` must be strictly increasing")

    @property
    def num_vertices(self) -> int:
        return max(p.num_vertices for p in self.pieces)

    def vertices_at(self, t, side="right"):
        t = _float_array(t)
        k = self.num_vertices
        index = jnp.searchsorted(self.breaks, t, side=side)
        values = [p.vertices_at(t) for p in self.pieces]
        v = jnp.stack([_pad_vertices(x, k) for x, _ in values])
        dv = jnp.stack([_pad_vertices(x, k) for _, x in values])
        return jnp.take(v, index, axis=0), jnp.take(dv, index, axis=0)

    def shape_jump_times(self):
        return self.breaks


def _piece(p, i) -> ConvexPolygon:
    # A piece gets the checks of a polygon, except the origin: only the piece on at `t_on`
    # must contain it, which the solves check.
    poly = ConvexPolygon.__new__(ConvexPolygon)
    object.__setattr__(poly, "vertices", as_time_function(p, name=f"pieces[{i}]"))
    object.__setattr__(poly, "t_on", None)
    shape = jax.eval_shape(poly.vertices, jnp.zeros(())).shape
    if len(shape) != 2 or shape[1] != 2 or shape[0] < 3:
        raise ValueError(f"`pieces[{i}]` must be a (k, 2) array of k >= 3 vertices (or return "
                         f"one), got shape {shape}")
    if isinstance(poly.vertices, Constant) and _is_concrete(poly.vertices.value):
        _raise_failed(polygon_checks(np.asarray(poly.vertices.value)))
    return poly


def region_checks(region: AbstractRegion, samples, t0) -> list:
    """The traced value checks of a region, as `(ok, message)` pairs: a convex,
    counter-clockwise polygon at the sample times and at `t_on`, the origin inside at `t_on`
    (at `t0` without one), `t_on` within the horizon."""
    t_on = t0 if region.t_on is None else region.t_on.astype(samples.dtype)
    v_on, _ = region.vertices_at(t_on)
    checks = []
    if isinstance(region, ConvexPolygon):
        v_samples = jax.vmap(lambda t: region.vertices_at(t)[0])(samples)
        shape_ok = [jax.vmap(lambda v: jnp.stack([ok for ok, _ in polygon_checks(v)]))(
            v_samples)]
        messages = [m for _, m in polygon_checks(v_on)]
        checks += [(jnp.all(shape_ok[0][:, j]), messages[j]) for j in range(len(messages))]
        checks += polygon_checks(v_on, origin=True)[-1:]
    else:
        assert isinstance(region, PiecewiseRegion)
        for piece in region.pieces:
            if isinstance(piece.vertices, Constant) and _is_concrete(piece.vertices.value):
                continue
            v_samples = jax.vmap(lambda t, p=piece: p.vertices_at(t)[0])(samples)
            oks = jax.vmap(lambda v: jnp.stack([ok for ok, _ in polygon_checks(v)]))(v_samples)
            messages = [m for _, m in polygon_checks(v_samples[0])]
            checks += [(jnp.all(oks[:, j]), messages[j]) for j in range(len(messages))]
        # The piece on at t_on (padding repeats vertices, so only the origin test applies).
        checks.append((jnp.all(cross_2d(v_on, jnp.roll(v_on, -1, axis=0)) >= 0)
                       & (_polygon_area(v_on) > 0),
                       polygon_checks(v_on, origin=True)[-1][1]))
        checks.append((jnp.all(jnp.diff(region.breaks) > 0),
                       "`breaks` must be strictly increasing"))
    return checks


def _polygon_area(v):
    return 0.5 * jnp.sum(cross_2d(v, jnp.roll(v, -1, axis=0)))


# --------------------------------------------------------------------------------------
# Intersection of two convex polygons (a jump's law), with static shapes
# --------------------------------------------------------------------------------------


def clip_half_plane(v: Float[Array, "m 2"], normal: Float[Array, " 2"], offset
                    ) -> Float[Array, "m+2 2"]:
    """The part of the convex polygon `v` (repeated vertices allowed) where
    `normal · y ≤ offset` (Sutherland-Hodgman for one half-plane), as `m + 2` vertices: the
    kept ones in order, padded by repeating the last (a convex polygon gains at most one
    vertex from one cut; the second spare absorbs ties at a vertex). Empty: every vertex at
    the origin, a polygon of zero probability."""
    m = v.shape[0]
    s = v @ normal - offset  # ≤ 0 inside
    v_next, s_next = jnp.roll(v, -1, axis=0), jnp.roll(s, -1)
    keep = s <= 0
    cross = (s <= 0) != (s_next <= 0)
    denom = jnp.where(cross, s - s_next, 1.0)  # double-where: no 0/0 where not crossing
    frac = jnp.where(cross, s / denom, 0.0)
    point = v + frac[:, None] * (v_next - v)
    candidates = jnp.stack([v, point], axis=1).reshape(2 * m, 2)
    valid = jnp.stack([keep, cross], axis=1).reshape(2 * m)
    position = jnp.cumsum(valid) - 1
    count = position[-1] + 1
    size = m + 2
    target = jnp.where(valid & (position < size), position, size)
    out = jnp.zeros((size, 2), v.dtype).at[target].set(candidates, mode="drop")
    index = jnp.clip(jnp.minimum(jnp.arange(size), count - 1), 0, size - 1)
    return jnp.where(count > 0, out[index], 0.0)


def intersect_polygons(a: Float[Array, "m 2"], b: Float[Array, "k 2"]) -> Float[Array, "n 2"]:
    """`a ∩ b` for convex counter-clockwise polygons (repeated vertices allowed), clipping `a`
    by each edge's half-plane of `b`: `m + 2k` vertices (a static shape), repeated where
    fewer. A zero-length edge of `b` cuts nothing."""
    e = jnp.roll(b, -1, axis=0) - b
    length = jnp.sqrt(jnp.sum(e * e, axis=-1))
    ok = length > 0
    normal = jnp.stack([e[:, 1], -e[:, 0]], axis=-1) / jnp.where(ok, length, 1.0)[:, None]
    offset = jnp.sum(normal * b, axis=-1)
    out = a
    for i in range(b.shape[0]):
        # A zero-length edge: the half-plane `0 · y ≤ 1` keeps everything.
        n_i = jnp.where(ok[i], normal[i], 0.0)
        c_i = jnp.where(ok[i], offset[i], 1.0)
        out = clip_half_plane(out, n_i, c_i)
    return out
