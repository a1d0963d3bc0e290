"""Ray distances to obstacle primitives, the boundary segments of polylines and polygons and
discs, for the exact clearance walls: for one ray, the distance to each primitive, whether the
ray meets it, and the distance continued smoothly past where it stops meeting it."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._linalg import cross_2d
from ._obstacles import AbstractObstacle, Disc, Polygon, Polyline

# Near a tangency the distance to a disc is `-b - r sqrt(q)`, `q = (b² - c0) / r²` -> 0, whose
# time derivative is infinite there (like `1/sqrt(t* - t)`): integrable, but no adaptive step
# control meets a tolerance against it, and fixed panels converge slowly. For `q < TANGENT_Q`
# (a window of about `TANGENT_Q · r / U` in time, where the distance is within
# `0.2 r sqrt(TANGENT_Q)` of the exact one) `sqrt(q)` is replaced by the cubic that matches its
# value and first two derivatives at `TANGENT_Q` and is 0 at 0: the wall is `C²` with a
# bounded velocity, and the fast sweep over the last `r sqrt(TANGENT_Q)` is resolved by the
# solvers instead of being singular.
TANGENT_Q = 1e-3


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
    denom = cross_2d(direction[None], e)
    length = jnp.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1])
    parallel = jnp.abs(denom) <= 1e3 * jnp.finfo(dtype).eps * length
    denom_safe = jnp.where(parallel, 1.0, denom)
    lam = cross_2d(ap, e) / denom_safe
    mu = cross_2d(ap, direction[None]) / denom_safe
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

