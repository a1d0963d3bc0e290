"""Obstacles in the plane: channel banks (open polylines), polygons and discs.

Each obstacle answers two vectorised questions: the distance along a ray to its boundary
(`ray_distance`, `+inf` when the ray misses), and whether points are inside it (`contains`).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .._linalg import cross_2d, is_concrete
from .._walls import _float_array


def ray_segment_distance(
    origins: Float[Array, "N 2"],
    directions: Float[Array, "N 2"],
    starts: Float[Array, "M 2"],
    ends: Float[Array, "M 2"],
) -> Float[Array, "N M"]:
    """Distance `λ > 0` along rays `origins + λ directions` to the segments `starts → ends`.
    Gradient-safe (double-where on the parallel case).

    **Arguments:**

    - `origins`, `directions`: `(N, 2)` ray origins and unit directions.
    - `starts`, `ends`: `(M, 2)` segment end points.

    **Returns:** `(N, M)` distances, `+inf` where a ray misses a segment.
    """
    p = origins[:, None, :]
    n = directions[:, None, :]
    e = (ends - starts)[None, :, :]
    ap = starts[None, :, :] - p
    denom = cross_2d(n, e)
    parallel = jnp.abs(denom) <= 1e3 * jnp.finfo(denom.dtype).eps * jnp.linalg.norm(e, axis=-1)
    denom_safe = jnp.where(parallel, 1.0, denom)
    lam = cross_2d(ap, e) / denom_safe  # along the ray
    mu = cross_2d(ap, n) / denom_safe  # along the segment
    hit = ~parallel & (lam > 0) & (mu >= 0) & (mu <= 1)
    return jnp.where(hit, lam, jnp.inf)


def _segments_intersect(a0, a1, b0, b1) -> np.ndarray:
    """Proper or touching intersection of segment pairs (numpy, broadcast)."""
    def orient(p, q, r):
        return np.sign(cross_2d(q - p, r - p))

    o1, o2 = orient(a0, a1, b0), orient(a0, a1, b1)
    o3, o4 = orient(b0, b1, a0), orient(b0, b1, a1)
    return (o1 * o2 <= 0) & (o3 * o4 <= 0) & ~((o1 == 0) & (o2 == 0))


def _check_vertices(vertices, closed: bool, what: str):
    """Shape `(m, 2)` with `m ≥ 2` (open) or `m ≥ 3` (closed); when concrete, finite, no
    repeated consecutive vertices and no self-intersection."""
    minimum = 3 if closed else 2
    if vertices.ndim != 2 or vertices.shape[1] != 2 or vertices.shape[0] < minimum:
        raise ValueError(f"a {what} needs vertices of shape (m, 2), m >= {minimum}, got "
                         f"{vertices.shape}")
    if not is_concrete(vertices):
        return
    v = np.asarray(vertices, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"the {what}'s vertices contain NaN or inf")
    seg = np.stack([v, np.roll(v, -1, axis=0)], axis=1) if closed else np.stack([v[:-1], v[1:]],
                                                                               axis=1)
    m = seg.shape[0]
    if np.any(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=-1) == 0):
        raise ValueError(f"the {what} has repeated consecutive vertices")
    for i in range(m):
        for j in range(i + 2, m):
            if closed and i == 0 and j == m - 1:
                continue  # first and last edges of a closed ring share a vertex
            if _segments_intersect(seg[i, 0], seg[i, 1], seg[j, 0], seg[j, 1]):
                raise ValueError(f"the {what} intersects itself (edges {i} and {j})")


class AbstractObstacle(eqx.Module):
    """An obstacle: `ray_distance(origins, directions) -> (N,)` and `contains(points)`."""

    @abc.abstractmethod
    def ray_distance(self, origins: Float[Array, "N 2"],
                     directions: Float[Array, "N 2"]) -> Float[Array, " N"]:
        """Distance to the first boundary crossing along each unit ray, `+inf` if none."""

    @abc.abstractmethod
    def contains(self, points: Float[Array, "N 2"]) -> Bool[Array, " N"]:
        """Whether each point is inside (never for an open polyline)."""

    @abc.abstractmethod
    def segments(self) -> tuple[Float[Array, "M 2"], Float[Array, "M 2"]] | None:
        """`(starts, ends)` `(M, 2)` of the boundary, or `None` (a disc)."""


class Polyline(AbstractObstacle):
    """An open polyline, e.g. a channel bank.

    **Arguments:**

    - `vertices`: `(m, 2)`, `m ≥ 2`, not self-intersecting (differentiable leaves).

    **Raises:** `ValueError` for a wrong shape, non-finite or repeated consecutive vertices, or
    a self-intersection (checked when the vertices are concrete).
    """

    vertices: Float[Array, "m 2"]

    def __init__(self, vertices: Float[ArrayLike, "m 2"]):
        self.vertices = _float_array(vertices)

    def __check_init__(self):
        _check_vertices(self.vertices, closed=False, what="polyline")

    def segments(self) -> tuple[Float[Array, "M 2"], Float[Array, "M 2"]]:
        return self.vertices[:-1], self.vertices[1:]

    def ray_distance(self, origins: Float[Array, "N 2"],
                     directions: Float[Array, "N 2"]) -> Float[Array, " N"]:
        return jnp.min(ray_segment_distance(origins, directions, *self.segments()), axis=-1)

    def contains(self, points: Float[Array, "N 2"]) -> Bool[Array, " N"]:
        return jnp.zeros(points.shape[:1], dtype=bool)


class Polygon(AbstractObstacle):
    """A simple polygon, closed implicitly, of either orientation.

    **Arguments:**

    - `vertices`: `(m, 2)`, `m ≥ 3`, not self-intersecting (differentiable leaves).

    **Raises:** `ValueError` as `Polyline` does.
    """

    vertices: Float[Array, "m 2"]

    def __init__(self, vertices: Float[ArrayLike, "m 2"]):
        self.vertices = _float_array(vertices)

    def __check_init__(self):
        _check_vertices(self.vertices, closed=True, what="polygon")

    def segments(self) -> tuple[Float[Array, "M 2"], Float[Array, "M 2"]]:
        return self.vertices, jnp.roll(self.vertices, -1, axis=0)

    def ray_distance(self, origins: Float[Array, "N 2"],
                     directions: Float[Array, "N 2"]) -> Float[Array, " N"]:
        return jnp.min(ray_segment_distance(origins, directions, *self.segments()), axis=-1)

    def contains(self, points: Float[Array, "N 2"]) -> Bool[Array, " N"]:
        # Even-odd rule: count crossings of a ray in +x.
        a, b = self.segments()
        px, py = points[:, None, 0], points[:, None, 1]
        ax, ay, bx, by = a[None, :, 0], a[None, :, 1], b[None, :, 0], b[None, :, 1]
        straddles = (ay > py) != (by > py)
        dy = jnp.where(straddles, by - ay, 1.0)
        x_cross = ax + (py - ay) * (bx - ax) / dy
        crossings = jnp.sum(straddles & (px < x_cross), axis=-1)
        return crossings % 2 == 1


class Disc(AbstractObstacle):
    """A disc.

    **Arguments:**

    - `centre`: `(2,)`; `radius`: `> 0` (differentiable leaves).

    **Raises:** `ValueError` for a wrong shape or a radius `≤ 0` (when concrete).
    """

    centre: Float[Array, " 2"]
    radius: Float[Array, ""]

    def __init__(self, centre: Float[ArrayLike, " 2"], radius: Float[ArrayLike, ""]):
        self.centre = _float_array(centre)
        self.radius = _float_array(radius)

    def __check_init__(self):
        if self.centre.shape != (2,) or self.radius.ndim != 0:
            raise ValueError("a disc needs a centre of shape (2,) and a scalar radius")
        if is_concrete(self.radius) and not float(self.radius) > 0:
            raise ValueError(f"a disc needs a positive radius, got {float(self.radius)}")

    def ray_distance(self, origins: Float[Array, "N 2"],
                     directions: Float[Array, "N 2"]) -> Float[Array, " N"]:
        # |o + λ n - c|² = r²  ⇔  λ² + 2 b λ + c0 = 0, b = n·(o - c), c0 = |o - c|² - r².
        oc = origins - self.centre
        b = jnp.sum(directions * oc, axis=-1)
        c0 = jnp.sum(oc * oc, axis=-1) - self.radius**2
        disc = b * b - c0
        hit = disc > 0
        root = jnp.sqrt(jnp.where(hit, disc, 1.0))
        near = -b - root  # first crossing from outside
        far = -b + root  # from inside, the exit
        lam = jnp.where(near > 0, near, far)
        return jnp.where(hit & (lam > 0), lam, jnp.inf)

    def contains(self, points: Float[Array, "N 2"]) -> Bool[Array, " N"]:
        d = points - self.centre
        return jnp.sum(d * d, axis=-1) < self.radius**2

    def segments(self) -> None:
        return None
