"""Exact planar clearance walls with located jumps.

The wall `d_U(t)` is the distance along the left normal ray of the path point at time `t` to
the first obstacle boundary it meets (`d_L(t)`: minus that along the right normal). It is the
minimum over *primitives* (boundary segments of polylines and polygons, and discs) of their
ray distances, so it jumps where the first primitive hit changes: a ray slides off a disc or
round a polygon's corner, or starts to meet a new obstacle. Between such switches the wall is
the exact ray distance of one primitive, a smooth function of `t`; `locate_switches` finds and
locates the switches.
"""

from __future__ import annotations

import functools
from typing import ClassVar

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._walls import AbstractWall, value_and_time_derivative
from ._path import BSplinePath
from ._path_geometry import PathGeometry, path_geometry
from ._rays import Primitives
from ._switches import locate_switches, tangent_ladder, tangent_slots, walls_supported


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
        around = isinstance(side, str) and side == "around"
        sides = ("left", "right") if around else (side,)
        geometry = lower.geometry
        # The two walls' breaks, pieces and signs stacked: one vmap over the pair.
        pair = [jnp.stack([getattr(lower, f), getattr(upper, f)])
                for f in ("breaks", "pieces", "sign")]

        def walls(t):
            p, normal = geometry.frame(t)
            return jax.vmap(lambda breaks, pieces, sign: _piece_distances(
                geometry.prims, breaks, pieces, sign, p, normal, t, sides))(*pair)

        d, v = value_and_time_derivative(walls, t)  # (2, sides)
        if around:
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
    """A wall's `d` at `t` from each of `sides` (`"left"`: just before a break; a traced
    boolean: the left where true), given the path's frame `(p, normal)` there: the ray
    distance of the primitive of each side's piece (`pieces[j]` holds on
    `[breaks[j-1], breaks[j])`), that primitive only."""
    def piece(side):
        if not isinstance(side, str):
            return jnp.where(side, piece("left"), piece("right"))
        return pieces[jnp.searchsorted(breaks, t, side=side, method="compare_all")]

    ks = jnp.stack([piece(side) for side in sides])
    direction = sign * normal
    return sign * jax.vmap(lambda k: prims.smooth_distance(p, direction, k))(ks)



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
        lambda sign: locate_switches(geometry, sign, max_jumps))(signs)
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
        ladders = jax.vmap(functools.partial(tangent_ladder, geometry, knots))(
            side[which], jnp.where(on, tau.reshape(-1)[which], T), prim.reshape(-1)[which],
            kind.reshape(-1)[which], on)
        soft = ladders.reshape(2, -1)
    lower = RayClearanceWall(geometry, breaks[0], soft[0], pieces[0], signs[0])
    upper = RayClearanceWall(geometry, breaks[1], soft[1], pieces[1], signs[1])
    return lower, upper, jnp.max(count), tangencies


def exact_walls_supported(path: BSplinePath, obstacles, num_samples: int, max_jumps: int):
    """Whether `ray_clearance_walls(path, obstacles, num_samples, max_jumps)` represent the
    path (`walls_supported`): a boolean scalar, from the rays at the samples only, without
    locating the switches."""
    return walls_supported(path_geometry(path, obstacles, num_samples), max_jumps)
