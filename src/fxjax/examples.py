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

__all__ = ["Example", "MassVaryingOscillator", "example1", "example2", "speed_dependent_plant"]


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


def _example1_matrices() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    A = np.array([
        [-0.175, 0.125, 0.05, 0.1],
        [-0.390, -0.690, -0.156, -0.312],
        [1.0, 0.0, 0.0, 0.25],
        [0.0, 1.0, 0.0, 0.0],
    ])  # Eq. (10)
    G = np.zeros((4, 2))
    G[0, 0] = G[1, 1] = np.sqrt(0.001)
    C = np.array([0.0, 0.0, 1.0, 0.0])
    return A, G, C


def example1(dtype: DTypeLike | None = None) -> Example:
    """Example 1 (Eq. 10-11): a holonomic marine vehicle's closed-loop sway/yaw dynamics,
    state `[v, r, y, ψ]`, between two sinusoidal walls, `t ∈ [0, 40]`, from rest.

    **Arguments:**

    - `dtype`: the floating dtype of every array (default: JAX's default float, float64
      when x64 is on).

    **Returns:** the `Example` (`P_hit(40) = 0.0522127` in float64 at the defaults).
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    A, G, C = _example1_matrices()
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


def speed_dependent_plant(speed: Float[ArrayLike, ""], *,
                          reference_speed: float = 1.0) -> LinearSystem:
    """Example 1's closed loop at forward speed `U`, with a disturbance that grows with `U`:
    the plant for trading time against risk (`planar.optimise_path(..., optimise_speed=True)`).

    Model: the disturbance is a fluctuating flow incidence `α(t)` of fixed intensity (the hull
    yawing in waves, say), white at the plant's bandwidth; its sway force and yaw moment are
    quasi-steady lift, dynamic pressure times incidence, `½ρU²·S·C_Yβ·α ∝ U² α` (the linear
    side-force derivative of manoeuvring theory, e.g. Fossen, *Handbook of Marine Craft
    Hydrodynamics and Motion Control*, 2011, §6.3 and ch. 7). So `G(U) = (U / U_ref)² G_ref`,
    with Example 1's `G_ref` at `U_ref = reference_speed`; `A` and `C` are Example 1's (Eq. 10):
    its autopilot is taken to hold the same closed loop at every speed. So the stationary
    cross-track variance of a vehicle under way grows as `U⁴` while the transit time
    `T = L / U` falls, and `J = T / (1 - P_hit)` has an interior optimum in `U` (measured on
    a 20 m channel started from the stationary state, `cov0="stationary"`: `J` 20.1, 14.1,
    12.6, 19.3, 32.8 at `U` = 1, 1.5, 2, 3, 4). From rest over a short transit the variance
    only builds up like `G² T³ ∝ U L³`, and there `J` can keep falling with `U`. (A gust of
    fixed velocity `w` instead gives `½ρU²·(w/U) ∝ U w`, `G ∝ U`, and on that channel no
    optimum below `U = 6`.)

    **Arguments:**

    - `speed`: `U > 0`, a scalar (differentiable: `G` is quadratic in it).
    - `reference_speed`: the speed at which the plant is Example 1's.

    **Returns:** the `LinearSystem` at `U`, in `speed`'s dtype (JAX's default float for a
    Python number).
    """
    speed = jnp.asarray(speed)
    dtype = speed.dtype if jnp.issubdtype(speed.dtype, jnp.floating) else jnp.result_type(float)
    speed = speed.astype(dtype)
    if speed.ndim != 0:
        raise ValueError(f"`speed` must be a scalar, got shape {speed.shape}")
    A, G, C = _example1_matrices()
    scale = (speed / reference_speed) ** 2
    return LinearSystem(jnp.asarray(A, dtype), jnp.asarray(G, dtype) * scale,
                        jnp.asarray(C, dtype))
