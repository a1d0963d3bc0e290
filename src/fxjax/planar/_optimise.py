"""Risk-cost optimisation of a planar path: `J = T / (1 - P_hit(T))` (Greytak & Hover 2009)
by gradient descent through geometry, walls and the joint solve, with optax."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, ArrayLike, Float

from .._batch import first_excursion_batch
from .._cost import risk_cost
from .._first_excursion import first_excursion
from .._hazard import AbstractHazard
from .._system import LinearSystem
from ._corridor_from_path import corridor_from_path
from ._obstacles import AbstractObstacle
from ._path import BSplinePath


class _PathCorridor(eqx.Module):
    """`p -> Corridor` for `first_excursion_batch`: `p = (control_points, speed)`. A Module,
    so the obstacles are pytree leaves and the compiled solve is reused across calls."""

    obstacles: tuple
    num_samples: int = eqx.field(static=True)

    def __call__(self, p):
        return corridor_from_path(BSplinePath(*p), self.obstacles,
                                  num_samples=self.num_samples)


def _solve_path(path, obstacles, system, num_samples, cov0, method, engine, num_panels,
                solve_kwargs):
    if engine == "joint":
        corridor = corridor_from_path(path, obstacles, num_samples=num_samples)
        T = corridor.t_off_upper
        assert T is not None  # corridor_from_path removes the corridor at arrival
        sol = first_excursion(system, corridor, 0.0, T, ts=T[None], cov0=cov0, method=method,
                              **solve_kwargs)
        return sol.log_reliability[-1], T
    if engine != "batch":
        raise ValueError(f"`engine` must be 'batch' or 'joint', got {engine!r}")
    T = path.duration(num_samples)
    sol = first_excursion_batch(
        system, _PathCorridor(tuple(obstacles), num_samples),
        (path.control_points[None], path.speed[None]), 0.0, T, ts=T[None], cov0=cov0,
        method=method, num_panels=num_panels, **solve_kwargs)
    return sol.log_reliability[0, -1], T


def path_risk_cost(path: BSplinePath, obstacles: Sequence[AbstractObstacle],
                   system: LinearSystem, *, num_samples: int = 256,
                   cov0: Float[ArrayLike, "q q"] | None = None,
                   method: str | AbstractHazard = "paper", log: bool = True,
                   engine: str = "joint", num_panels: int = 64,
                   **solve_kwargs: Any) -> Float[Array, ""]:
    """`J` (or `log J`) of following `path` among `obstacles` with the plant `system`:
    the corridor of lateral clearances, switched on at the start and removed at arrival
    `T = L / U`, solved on `[0, T]`. Differentiable in the control points and `U`.

    `engine="joint"` (default) uses the adaptive `first_excursion`, which resolves the steep
    wall segments where a ray slides onto or off an obstacle; `engine="batch"` uses
    `first_excursion_batch` with one candidate and `num_panels` fixed panels (cheaper, but on
    such steep walls it converges slowly: measured 2.4e-2 vs 5.7e-2 for `P_hit` at 64 panels
    on the notebook's channel).

    **Arguments:**

    - `path`: the `BSplinePath`; `obstacles`: a sequence of `AbstractObstacle`s; `system`: the
      plant, whose output `y` is the cross-track error.
    - `num_samples`, `cov0`, `method`: as in `corridor_from_path` and `first_excursion`.
    - `log`: return `log J` (default, better conditioned for optimisers) or `J`.
    - `engine`: `"joint"` or `"batch"`; `num_panels`: the batched engine's panels.
    - `solve_kwargs`: passed to whichever engine is used.

    **Returns:** `log J` (default) or `J`, a scalar.

    **Raises:** `ValueError` for an unknown `engine`, and as `corridor_from_path` and the
    chosen engine do.
    """
    log_rel, T = _solve_path(path, obstacles, system, num_samples, cov0, method, engine,
                             num_panels, solve_kwargs)
    return risk_cost(T, log_rel, log=log)


class PathOptimisation(eqx.Module):
    """The result of `optimise_path`.

    **Fields:**

    - `path`: the best path found (iterate `best_step`).
    - `cost`, `p_hit`, `duration`: `J`, `P_hit(T)` and `T` per iteration (`(steps + 1,)`,
      entry 0 for the initial path).
    - `best_step`: the iteration of `path`.
    """

    path: BSplinePath
    cost: Float[Array, " steps+1"]
    p_hit: Float[Array, " steps+1"]
    duration: Float[Array, " steps+1"]
    best_step: int = eqx.field(static=True)


def optimise_path(path: BSplinePath, obstacles: Sequence[AbstractObstacle],
                  system: LinearSystem, *, steps: int = 60,
                  learning_rate: float = 0.05,
                  optimiser: optax.GradientTransformation | None = None,
                  fix_ends: bool = True, num_samples: int = 256,
                  cov0: Float[ArrayLike, "q q"] | None = None,
                  method: str | AbstractHazard = "paper",
                  engine: str = "joint", num_panels: int = 64,
                  **solve_kwargs: Any) -> PathOptimisation:
    """Descend `log J` with respect to the control points (the speed `U` is kept: with a plant
    that does not depend on `U`, `J` only falls as `U` grows; differentiate `path_risk_cost`
    with respect to `U` when the plant depends on it).

    **Arguments:**

    - `path`: the initial `BSplinePath`; `obstacles`, `system`: as in `path_risk_cost`.
    - `steps`: optimiser steps; `learning_rate`: for the default `optax.adam`;
      `optimiser`: any optax transformation instead.
    - `fix_ends`: keep the first and last control points (start and goal) fixed.
    - `engine`, `num_panels`, `num_samples`, `cov0`, `method`: as in `path_risk_cost`.

    **Returns:** a `PathOptimisation` with the best iterate and the history of `J`.

    **Raises:** `ValueError` for a negative or non-integer `steps`, and as `path_risk_cost`.

    Each step is one jit-compiled value-and-gradient of the solve.
    """
    if not isinstance(steps, int) or steps < 0:
        raise ValueError(f"`steps` must be a non-negative integer, got {steps!r}")
    opt = optax.adam(learning_rate) if optimiser is None else optimiser
    n = path.control_points.shape[0]
    mask = jnp.ones((n, 1), path.control_points.dtype)
    if fix_ends:
        mask = mask.at[0].set(0.0).at[-1].set(0.0)

    def loss(cp):
        log_rel, T = _solve_path(BSplinePath(cp, path.speed), obstacles, system, num_samples,
                                 cov0, method, engine, num_panels, solve_kwargs)
        return risk_cost(T, log_rel, log=True), (-jnp.expm1(log_rel), T)

    @eqx.filter_jit
    def step(cp, state):
        # One compiled function: the cost and P_hit, T of `cp`, and the updated iterate.
        (log_j, (p_hit, T)), grad = jax.value_and_grad(loss, has_aux=True)(cp)
        updates, state = opt.update(grad * mask, state, cp)
        return optax.apply_updates(cp, updates), state, (jnp.exp(log_j), p_hit, T)

    cp = path.control_points
    state = opt.init(cp)
    costs, hits, durations, iterates = [], [], [], []
    for _ in range(steps + 1):
        new_cp, new_state, (j, ph, T) = step(cp, state)
        costs.append(j)
        hits.append(ph)
        durations.append(T)
        iterates.append(cp)
        cp, state = new_cp, new_state
    costs = jnp.stack(costs)
    best = int(jnp.argmin(costs))
    return PathOptimisation(BSplinePath(iterates[best], path.speed), costs, jnp.stack(hits),
                            jnp.stack(durations), best)
