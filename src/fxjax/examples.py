"""The paper's examples as ready-made cases (Greytak & Hover 2011, Section 2.3-2.4).

Written once here and imported by the tests, notebooks, CLI and benchmarks.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, DTypeLike, Float

from ._corridor import Corridor
from ._system import AbstractTimeFunction, LinearSystem
from ._walls import SinusoidWall

__all__ = ["Example", "MassVaryingOscillator", "example1", "example2"]


class Example(eqx.Module):
    """A plant, a corridor and a horizon `[t0, t1]`.

    **Fields:**

    - `name`: `"example1"` or `"example2"`.
    - `system`: the `LinearSystem`; `corridor`: the `Corridor`.
    - `t0`, `t1`: the horizon (floats).
    """

    name: str = eqx.field(static=True)
    system: LinearSystem
    corridor: Corridor
    t0: float = eqx.field(static=True)
    t1: float = eqx.field(static=True)

    def ts(self, num: int = 201) -> Float[Array, " num"]:
        """`num` evenly spaced report times on `[t0, t1]`."""
        return jnp.linspace(self.t0, self.t1, num)


def example1(dtype: DTypeLike | None = None) -> Example:
    """Example 1 (Eq. 10-11): a holonomic marine vehicle's closed-loop sway/yaw dynamics,
    state `[v, r, y, ψ]`, between two sinusoidal walls, `t ∈ [0, 40]`, from rest.

    **Arguments:**

    - `dtype`: the floating dtype of every array (default: JAX's default float, float64
      when x64 is on).

    **Returns:** the `Example` (`P_hit(40) = 0.0522127` in float64 at the defaults).
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    A = np.array([
        [-0.175, 0.125, 0.05, 0.1],
        [-0.390, -0.690, -0.156, -0.312],
        [1.0, 0.0, 0.0, 0.25],
        [0.0, 1.0, 0.0, 0.0],
    ])  # Eq. (10)
    G = np.zeros((4, 2))
    G[0, 0] = G[1, 1] = np.sqrt(0.001)
    C = np.array([0.0, 0.0, 1.0, 0.0])
    system = LinearSystem(jnp.asarray(A, dtype), jnp.asarray(G, dtype), jnp.asarray(C, dtype))
    corridor = Corridor(
        SinusoidWall(jnp.asarray(-0.55, dtype), jnp.asarray(0.03, dtype),
                     jnp.asarray(25.0, dtype)),  # Eq. (11)
        SinusoidWall(jnp.asarray(0.60, dtype), jnp.asarray(-0.05, dtype),
                     jnp.asarray(40.0, dtype)),
    )
    return Example("example1", system, corridor, 0.0, 40.0)


class MassVaryingOscillator(AbstractTimeFunction):
    """`A(t)` of `ÿ + b/m(t) ẏ + k/m(t) y = f w` with `m(t) = m0 - m_rate t` (Eq. 12),
    state `[y, ẏ]`.

    **Arguments:**

    - `m0`, `m_rate`, `b`, `k`: scalars (differentiable leaves).
    """

    m0: Float[Array, ""]
    m_rate: Float[Array, ""]
    b: Float[Array, ""]
    k: Float[Array, ""]

    def __call__(self, t: Float[ArrayLike, ""]) -> Float[Array, "2 2"]:
        m = self.m0 - self.m_rate * t
        zero = jnp.zeros_like(m)
        one = jnp.ones_like(m)
        return jnp.stack([jnp.stack([zero, one]), jnp.stack([-self.k / m, -self.b / m])])


def example2(dtype: DTypeLike | None = None) -> Example:
    """Example 2 (Eq. 12): lateral dynamics of a rocket burning fuel, `m(t) = 120 - 0.9 t`,
    `b = 10`, `k = 1`, `f = 0.0125`; fixed walls `±0.5` removed at `t = 80`; `t ∈ [0, 100]`.

    **Arguments:**

    - `dtype`: the floating dtype of every array (default: JAX's default float).

    **Returns:** the `Example` (`P_hit(100) = 0.238330` in float64 at the defaults).
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    c = lambda x: jnp.asarray(x, dtype)
    A = MassVaryingOscillator(c(120.0), c(0.9), c(10.0), c(1.0))
    G = jnp.asarray([[0.0], [0.0125]], dtype)
    system = LinearSystem(A, G, jnp.asarray([1.0, 0.0], dtype))
    corridor = Corridor(c(-0.5), c(0.5), t_off=c(80.0))
    return Example("example2", system, corridor, 0.0, 100.0)
