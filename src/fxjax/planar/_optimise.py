"""Risk-cost optimisation of planar paths: `J = T / (1 - P_hit(T))` (Greytak & Hover 2009) by
gradient descent through geometry, walls and the solve, with optax; one start or many at once.

The default engine is the shared-covariance `first_excursion_batch`: the exact clearance walls
(`corridor_from_path(walls="exact")`) have their jump times located, so fixed Gauss-Legendre
panels split at them converge as fast as on smooth walls, and all starts share one `Σ` solve.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Literal, cast

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .._batch import CorridorFunction, map_candidates, solve_batch
from .._first_excursion import first_excursion
from .._hazards import AbstractHazard
from .._solution import RESULTS
from .._spectral import stationary_covariance
from .._system import LinearSystem
from .._validation import check_choice, make_problem
from ._compile import compiler_options
from ._corridor_from_path import corridor_from_path, path_corridor, path_is_clear
from ._current import CurrentDrift, check_current, current_direction, with_current
from ._obstacles import AbstractObstacle
from ._path import BSplinePath
from ._path_geometry import path_geometry
from ._ray_wall import exact_walls_supported

# A plant, or a function `U -> LinearSystem` of the speed; the start's covariance: `None`
# (from rest), a `(q, q)` array or `"stationary"`; a uniform current `(c_x, c_y)`.
Plant = LinearSystem | Callable[[Array], LinearSystem]
InitialCovariance = Float[ArrayLike, "q q"] | Literal["stationary"] | None
Current = Float[ArrayLike, " 2"] | None


class _CostOptions(eqx.Module):
    """How the planar cost is computed: `path_risk_cost`'s options, which `optimise_path` and
    `optimise_paths` take too and pass on (`solve_kwargs` as sorted `(name, value)` pairs)."""

    num_samples: int
    cov0: InitialCovariance
    method: str | AbstractHazard
    engine: Literal["batch", "joint"]
    num_panels: int
    nodes_per_panel: int
    max_jumps: int
    current: Current
    current_input: Float[ArrayLike, " q"] | None
    solve_kwargs: tuple[tuple[str, Any], ...]

    @classmethod
    def of(cls, arguments: dict[str, Any]) -> _CostOptions:
        """The options among a public function's arguments (its `locals()` on entry)."""
        names = [f.name for f in dataclasses.fields(cls) if f.name != "solve_kwargs"]
        return cls(**{name: arguments[name] for name in names},
                   solve_kwargs=tuple(sorted(arguments["solve_kwargs"].items())))


class _DescentOptions(eqx.Module):
    """The options of `optimise_path` and `optimise_paths`: the descent's and the cost's."""

    steps: int
    learning_rate: float
    optimiser: optax.GradientTransformation | None
    fix_ends: bool
    optimise_speed: bool
    speed_bounds: tuple[float, float] | None
    cost: _CostOptions

    @classmethod
    def of(cls, arguments: dict[str, Any]) -> _DescentOptions:
        """The options among a public function's arguments (its `locals()` on entry)."""
        names = [f.name for f in dataclasses.fields(cls) if f.name != "cost"]
        return cls(**{name: arguments[name] for name in names},
                   cost=_CostOptions.of(arguments))


class _PathCorridor(CorridorFunction):
    """`p -> Corridor` for `first_excursion_batch`: `p = (control_points, speed)`. A Module,
    so the obstacles are pytree leaves and the compiled solve is reused across calls."""

    obstacles: tuple
    num_samples: int = eqx.field(static=True)
    max_jumps: int = eqx.field(static=True)
    check: bool = eqx.field(static=True, default=True)
    # Every jump time (the walls' breaks, the arrival T) moves with the path: the batched
    # engine needs no probe trace to find constant ones.
    jumps_follow_params: ClassVar[bool] = True

    def __call__(self, p):
        return path_corridor(BSplinePath(*p), self.obstacles, num_samples=self.num_samples,
                             t_on=None, remove_at_end=True, walls="exact",
                             max_jumps=self.max_jumps, check=self.check)


def _plant(system, speed):
    """The plant at speed `U`: `system` itself, or `system(U)` for a speed-dependent plant."""
    return system if isinstance(system, LinearSystem) else system(speed)


class _PathCurrent(eqx.Module):
    """`p -> CurrentDrift` for `first_excursion_batch(drift_fn=...)`: `p = (control_points,
    speed)`; the current and its input direction are leaves."""

    current: jax.Array
    direction: jax.Array
    num_samples: int = eqx.field(static=True)

    def __call__(self, p):
        geometry = path_geometry(BSplinePath(*p), (), self.num_samples)
        return CurrentDrift(geometry, self.current, self.direction)


def _initial_covariance(plant: LinearSystem, cov0):
    """`cov0` itself, or for `cov0="stationary"` the plant's stationary `Σ∞` (the vehicle
    already under way at its speed when the corridor starts)."""
    if not isinstance(cov0, str):
        return cov0
    if cov0 != "stationary":
        raise ValueError(f"`cov0` must be None, a (q, q) array or 'stationary', got {cov0!r}")
    if not plant.time_invariant:
        raise ValueError("cov0='stationary' needs a time-invariant plant (constant A and G)")
    A, G = plant.A(0.0), plant.G(0.0)
    # Σ∞ exists (and is a covariance) only for a Hurwitz A: with no decaying mode the
    # Lyapunov solution is not positive semi-definite, which the engines reject.
    return stationary_covariance(A, G)


def _batch_log_reliability(cps, speeds, obstacles, system, options: _CostOptions, *, check):
    """`(log P_a(T_i), T_i, result)` for the paths `cps (B, n, 2)` at speeds `(B,)`; with a
    `current` `(2,)`, its normal component drives each path's mean
    (`fxjax.planar.current_drift`). `result`: the engine's `RESULTS` (one, or `(B,)`)."""
    num_samples, cov0, method, engine = (options.num_samples, options.cov0, options.method,
                                         options.engine)
    current, current_input = options.current, options.current_input
    solve_kwargs = dict(options.solve_kwargs)
    corridor_fn = _PathCorridor(tuple(obstacles), num_samples, options.max_jumps, check)
    T = jax.vmap(lambda cp, u: BSplinePath(cp, u).duration(num_samples))(cps, speeds)

    def drift_fn(plant):
        if current is None:
            return None
        return _PathCurrent(check_current(current, cps.dtype),
                            current_direction(plant, current_input), num_samples)

    check_choice("engine", engine, ("batch", "joint"))
    if engine == "joint":
        def one(cp, u, t):
            plant = _plant(system, u)
            start = _initial_covariance(plant, cov0)
            fn = drift_fn(plant)
            if fn is not None:
                plant = with_current(plant, fn((cp, u)))
            sol = first_excursion(plant, corridor_fn((cp, u)), 0.0, t, ts=t[None],
                                  cov0=start, method=method,
                                  **{"engine": "joint", "throw": check, **solve_kwargs})
            return sol.log_reliability[-1], sol.result
        log_rel, result = map_candidates(one, cps, speeds, T)
        return log_rel, T, result
    # The batch on its fixed grid (`num_panels`), its error estimate not enforced: the walls
    # are cubic Hermite curves through the path's samples, so panels straddle their knots and
    # the Gauss-Kronrod estimate stays pessimistic (on the notebook's channel: 1.5e-7 at 16,
    # 32 and 64 panels where the error against 256 panels is 5e-10 to 1.3e-10). The planar
    # cost's accuracy is tested against the joint solve instead.
    # The grid stays fixed when called eagerly too (`refine=False`): the same value as under
    # `jit` and one compiled program, where refining on concrete inputs would compile one for
    # each grid it tries (three on the notebook's channel) for digits the estimate misjudges.
    # With `check=False` (the optimiser, which checks its iterates and its plant itself) the
    # engine's value checks become `RESULTS.invalid_input`: no host callback in the program.
    settings: dict[str, Any] = dict(
        num_panels=options.num_panels, nodes_per_panel=options.nodes_per_panel, grading=None,
        covariance="auto", solver=None, rtol=None, atol=None, max_steps=4096, chunk_size=None,
        devices=None, throw=False, refine=False)
    settings.update(solve_kwargs)
    kw: dict[str, Any] = dict(method=method, mean0=None,
                              check_inputs="raise" if check else "result", **settings)
    if isinstance(system, LinearSystem):
        # One plant: one shared Σ for every path, solved to the latest arrival (each corridor
        # is removed at its own T_i, so P_hit(t1) = P_hit(T_i)). A current gives each path its
        # own mean (one small ODE each); Σ stays shared.
        t1 = jnp.max(T)
        sol = solve_batch(system, corridor_fn, (cps, speeds), 0.0, t1, ts=t1[None],
                          cov0=_initial_covariance(system, cov0), drift_fn=drift_fn(system),
                          **kw)
        return sol.log_reliability[:, -1], T, sol.result

    # A plant that depends on U: Σ differs per path, so one single-candidate solve each.
    def one(cp, u, t):
        plant = system(u)
        sol = solve_batch(plant, corridor_fn, (cp[None], u[None]), 0.0, t, ts=t[None],
                          cov0=_initial_covariance(plant, cov0), drift_fn=drift_fn(plant),
                          **kw)
        return sol.log_reliability[0, -1], sol.result
    log_rel, result = map_candidates(one, cps, speeds, T)
    return log_rel, T, result


def path_risk_cost(path: BSplinePath, obstacles: Sequence[AbstractObstacle], system: Plant, *,
                   num_samples: int = 256, cov0: InitialCovariance = None,
                   method: str | AbstractHazard = "paper", log: bool = True,
                   engine: Literal["batch", "joint"] = "batch", num_panels: int = 16,
                   nodes_per_panel: int = 4, max_jumps: int = 8, current: Current = None,
                   current_input: Float[ArrayLike, " q"] | None = None,
                   **solve_kwargs) -> Float[Array, ""]:
    """`J` (or `log J`) of following `path` among `obstacles` with the plant `system`:
    the corridor of lateral clearances (`corridor_from_path`, exact walls with located jumps),
    switched on at the start and removed at arrival `T = L / U`, solved on `[0, T]`.
    Differentiable in the control points and `U`.

    **Arguments:**

    - `path`: a `BSplinePath`; `obstacles`: `Polyline`, `Polygon`, `Disc`.
    - `system`: a `LinearSystem`, or a callable `U -> LinearSystem` for a plant that depends
      on the speed (e.g. `fxjax.examples.speed_dependent_plant`).
    - `engine`: `"batch"` (default): `first_excursion_batch` on a fixed grid of `num_panels`
      Gauss-Kronrod panels (the `nodes_per_panel`-point Gauss rule and its Kronrod
      extension: 9 nodes a panel at the default 4), split at every wall jump, its error
      estimate not enforced (the walls' sample knots keep it pessimistic;
      `solve_kwargs=dict(throw=True)` enforces it); on the notebook's channel `J` agrees
      with a tight joint solve to 2e-10 (straight route) and 7e-10 (a curved one),
      relative.
      `"joint"`: the adaptive `first_excursion` (`solve_kwargs` such as `rtol`, `atol` go to
      the engine used).
    - `num_samples`, `max_jumps`: as in `corridor_from_path`.
    - `cov0`: the covariance at the start: `None` (from rest), a `(q, q)` array, or
      `"stationary"`: the plant's stationary covariance `Σ∞` (a vehicle already under way;
      with a speed-dependent plant, `Σ∞` at the path's own `U`). Needs a time-invariant,
      stable plant.
    - `current`: `None`, or a uniform current `(c_x, c_y)` (a velocity in the plane, e.g. a
      stream across a channel). Its component along the path's normal carries the vehicle
      sideways: the plant gains the drift `b(t) = (c · n(t)) e` (`fxjax.planar.current_drift`,
      which states the model), so each path has its own mean `m_y(t)` and the walls are
      those of the fluctuation, `d - m_y`. Differentiable in the current too.
    - `current_input`: `(q,)` `e`, the plant's input direction of a cross-track velocity
      (default `Cᵀ / (C Cᵀ)`: `dy/dt += c_n` for Example 1's plant).
    - `method`: a hazard name (`fxjax.available_methods()`) or an `AbstractHazard`.
    - `log`: return `log J` (default) or `J`.

    **Returns:** `log J` (or `J`), a scalar.

    **Raises:** as `corridor_from_path` for the path and obstacles; `ValueError` for an
    unknown `engine`, `cov0="stationary"` with a time-varying plant, a `current`
    not of shape `(2,)` or a `current_input` not of shape `(q,)`; and what the engine raises
    for its options (`first_excursion_batch`, `first_excursion`).
    """
    options = _CostOptions.of(locals())
    log_rel, T, _ = _batch_log_reliability(
        path.control_points[None], jnp.asarray(path.speed)[None], obstacles, system, options,
        check=True)
    log_j = jnp.log(T[0]) - log_rel[0]
    return log_j if log else jnp.exp(log_j)


class PathOptimisation(eqx.Module):
    """The result of `optimise_path` (one start) or `optimise_paths` (many).

    - `path`: the best iterate of each start (`optimise_paths`: control points `(B, n, 2)`,
      speeds `(B,)`).
    - `cost`, `p_hit`, `duration`: `J`, `P_hit(T)` and `T` per iteration, `(steps + 1,)`
      (`(B, steps + 1)` for many starts); entry 0 is the initial path. `inf` for a dropped start.
    - `best_step`: the iteration of `path` (`(B,)` for many starts).
    - `best`: the best path over all starts and steps; `best_start`: its start.
    - `dropped`: `(B,)` starts not optimised because they enter or cross an obstacle, or
      because their exact walls would need more than `max_jumps` switches a wall (or graze
      a disc more than twice).
    - `rejected`: `(B,)` steps refused because they would have entered an obstacle or
      needed more wall switches than that (the start then stays at its last usable
      iterate: projected back).
    """

    path: BSplinePath
    cost: jax.Array
    p_hit: jax.Array
    duration: jax.Array
    best_step: jax.Array
    best: BSplinePath
    best_start: jax.Array
    dropped: jax.Array
    rejected: jax.Array


@functools.cache
def _adam(learning_rate):
    return optax.adam(learning_rate)


def optimise_paths(paths: BSplinePath, obstacles: Sequence[AbstractObstacle], system: Plant, *,
                   steps: int = 60, learning_rate: float = 0.05,
                   optimiser: optax.GradientTransformation | None = None,
                   fix_ends: bool = True, optimise_speed: bool = False,
                   speed_bounds: tuple[float, float] | None = None, num_samples: int = 256,
                   cov0: InitialCovariance = None, method: str | AbstractHazard = "paper",
                   engine: Literal["batch", "joint"] = "batch", num_panels: int = 16,
                   nodes_per_panel: int = 4, max_jumps: int = 8, current: Current = None,
                   current_input: Float[ArrayLike, " q"] | None = None,
                   **solve_kwargs) -> PathOptimisation:
    """Descend `log J` from many starts at once: one compiled step updates every start (the
    value and gradient of all of them from one batched solve), all steps in one `lax.scan`.

    **Arguments:**

    - `paths`: a `BSplinePath` whose `control_points` are `(B, n, 2)` (one path per start,
      same `n`) and whose `speed` is a scalar or `(B,)`.
    - `obstacles`, `system`, `num_samples`, `cov0`, `method`, `engine`, `num_panels`,
      `nodes_per_panel`, `max_jumps`, `current`, `current_input`: as in `path_risk_cost`
      (with a cross-current the optimiser moves the path upstream, so that the mean offset
      the current pushes it through sits where the clearance is).
    - `steps`: optimiser steps; `learning_rate` for the default `optax.adam`, or `optimiser`.
    - `fix_ends`: keep the first and last control points (start and goal) fixed.
    - `optimise_speed`: also descend in `U` (as `log U`, clipped to `speed_bounds`, default
      `(U0 / 5, 5 U0)`). Useful only when the plant depends on `U` (`system` a callable
      `U -> LinearSystem`): otherwise `J` falls as `U` grows and `U` runs to its bound.

    The gradient of the sum of the starts' `log J` is each start's own gradient (the starts are
    independent). A start that enters or crosses an obstacle, or whose exact walls need more
    than `max_jumps` switches a wall (or two grazes per disc), is dropped (`dropped`, cost
    `inf`); a step that would lead to such a path is refused (`rejected`), so every reported
    cost is that of walls that represent its path. Returns a `PathOptimisation`.

    **Raises:** `ValueError` for control points not of shape `(B, n, 2)`, a negative `steps`,
    or when every start is dropped; otherwise as `path_risk_cost`.
    """
    options = _DescentOptions.of(locals())
    cps0 = jnp.asarray(paths.control_points)
    if cps0.ndim != 3:
        raise ValueError(f"`optimise_paths` needs control points of shape (B, n, 2), got "
                         f"{cps0.shape}; use `optimise_path` for one start")
    return _optimise(paths, obstacles, system, options)


def _optimise(paths: BSplinePath, obstacles: Sequence[AbstractObstacle], system: Plant,
              options: _DescentOptions) -> PathOptimisation:
    """`optimise_paths` for control points `(B, n, 2)`, its keywords gathered in `options`."""
    steps, speed_bounds, cost = options.steps, options.speed_bounds, options.cost
    if not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"`steps` must be a non-negative integer, got {steps!r}")
    cps0 = jnp.asarray(paths.control_points)
    batch = cps0.shape[0]
    speeds0 = jnp.broadcast_to(jnp.asarray(paths.speed, cps0.dtype), (batch,))
    obstacles = tuple(obstacles)
    clear = np.asarray(_paths_usable_compiled(cps0, speeds0, obstacles, int(cost.num_samples),
                                              int(cost.max_jumps)))
    if not clear.any():
        raise ValueError("every start enters or crosses an obstacle, or has more wall "
                         "switches than `max_jumps` (or rays that graze discs more than "
                         "twice per disc)")
    # Dropped starts ride along as copies of a clear one (their values are discarded).
    stand_in = int(np.argmax(clear))
    cps_in = jnp.where(clear[:, None, None], cps0, cps0[stand_in])
    speeds_in = jnp.where(clear, speeds0, speeds0[stand_in])
    if speed_bounds is None:
        lo_u, hi_u = speeds_in / 5.0, speeds_in * 5.0
    else:
        lo_u = jnp.full((batch,), speed_bounds[0], cps0.dtype)
        hi_u = jnp.full((batch,), speed_bounds[1], cps0.dtype)
    opt = _adam(options.learning_rate) if options.optimiser is None else options.optimiser
    # The compiled run's static options as Python ints, the current as an array (a leaf).
    cost = dataclasses.replace(
        cost, num_samples=int(cost.num_samples), num_panels=int(cost.num_panels),
        nodes_per_panel=int(cost.nodes_per_panel), max_jumps=int(cost.max_jumps),
        current=None if cost.current is None else check_current(cost.current, cps0.dtype))
    if isinstance(system, LinearSystem):
        # The plant's value checks here, on concrete values (the compiled run does none).
        make_problem(system, None, 0.0, 1.0, np.ones(1), None)
    run = _compiled_run(tuple(sorted(compiler_options().items())))
    out = run(cps_in, speeds_in, jnp.asarray(clear), jnp.log(lo_u), jnp.log(hi_u), obstacles,
              system, opt, cost, steps=int(steps), fix_ends=bool(options.fix_ends),
              optimise_speed=bool(options.optimise_speed))
    costs, hits, durations, iter_cps, iter_speeds, rejected, failed = out
    if bool(failed):
        # The program checks no values at run time (no host callback: JAX's persistent cache
        # can keep it); the engine reported a failed check instead.
        raise ValueError(f"an iterate failed a value check of the solve: "
                         f"{RESULTS[RESULTS.invalid_input]}")
    costs = jnp.where(jnp.asarray(clear)[:, None], costs, jnp.inf)
    best_step = jnp.argmin(costs, axis=1)
    rows = jnp.arange(batch)
    path = BSplinePath(iter_cps[rows, best_step], iter_speeds[rows, best_step])
    flat = int(jnp.argmin(costs.reshape(-1)))
    b, s = divmod(flat, costs.shape[1])
    best = BSplinePath(iter_cps[b, s], iter_speeds[b, s])
    return PathOptimisation(path, costs, hits, durations, best_step, best, jnp.asarray(b),
                            jnp.asarray(~clear), rejected)


def _paths_usable(cps, speeds, obstacles, num_samples: int, max_jumps: int):
    """Whether the optimiser may evaluate each path `(B,)`: clear of every obstacle
    (`path_is_clear`) and within what its exact walls represent (`exact_walls_supported`: at
    most `max_jumps` switches a wall, two disc grazes per disc). The descent's solves check
    no values (no host callback), so an iterate that fails either is refused here instead."""
    def usable(cp, u):
        path = BSplinePath(cp, u)
        return (path_is_clear(path, obstacles, num_samples=num_samples)
                & exact_walls_supported(path, obstacles, num_samples, max_jumps))
    return jax.vmap(usable)(cps, speeds)


# The starts' check, compiled once (not op by op on every call).
_paths_usable_compiled = eqx.filter_jit(_paths_usable)


@functools.cache
def _compiled_run(options: tuple):
    """`_run`, jit-compiled with the XLA `options` (`compiler_options()`)."""
    return eqx.filter_jit(_run, compiler_options=dict(options))  # pyright: ignore[reportCallIssue]


def _run(cps0, speeds0, valid, log_lo, log_hi, obstacles, system, opt, options: _CostOptions,
         *, steps, fix_ends, optimise_speed):
    n = cps0.shape[1]
    mask = jnp.ones((n, 1), cps0.dtype)
    if fix_ends:
        mask = mask.at[0].set(0.0).at[-1].set(0.0)
    num_samples = options.num_samples

    def costs(params):
        cps, log_u = params
        log_rel, T, result = _batch_log_reliability(cps, jnp.exp(log_u), obstacles, system,
                                                    options, check=False)
        log_j = jnp.log(T) - log_rel
        total = jnp.sum(jnp.where(valid, log_j, 0.0))
        invalid = jnp.any(result == RESULTS.invalid_input)
        return total, (log_j, -jnp.expm1(log_rel), T, invalid)

    def clear(cps, log_u):
        return _paths_usable(cps, jnp.exp(log_u), obstacles, num_samples, options.max_jumps)

    def body(carry, _):
        params, state, rejected, failed = carry
        (_, (log_j, p_hit, T, invalid)), grads = jax.value_and_grad(costs, has_aux=True)(
            params)
        g_cp, g_u = grads
        g_cp = g_cp * mask
        g_u = g_u if optimise_speed else jnp.zeros_like(g_u)
        updates, new_state = opt.update((g_cp, g_u), state, params)
        new_cp, new_u = cast(tuple[jax.Array, jax.Array], optax.apply_updates(params, updates))
        new_u = jnp.clip(new_u, log_lo, log_hi) if optimise_speed else params[1]
        ok = clear(new_cp, new_u) & valid
        ok = ok & jnp.all(jnp.isfinite(new_cp), axis=(1, 2)) & jnp.isfinite(new_u)
        new_cp = jnp.where(ok[:, None, None], new_cp, params[0])
        new_u = jnp.where(ok, new_u, params[1])
        out = (jnp.exp(log_j), p_hit, T, params[0], jnp.exp(params[1]))
        return ((new_cp, new_u), new_state, rejected + (valid & ~ok), failed | invalid), out

    params = (cps0, jnp.log(speeds0))
    state = opt.init(params)
    init = (params, state, jnp.zeros(cps0.shape[:1], jnp.int32), jnp.zeros((), bool))
    (_, _, rejected, failed), outs = jax.lax.scan(body, init, None, length=steps + 1)
    # The last step's update is never used: its evaluation is iterate `steps`.
    costs_, hits, durations, iter_cps, iter_speeds = (jnp.swapaxes(x, 0, 1) for x in outs)
    return costs_, hits, durations, iter_cps, iter_speeds, rejected, failed


def optimise_path(path: BSplinePath, obstacles: Sequence[AbstractObstacle], system: Plant, *,
                  steps: int = 60, learning_rate: float = 0.05,
                  optimiser: optax.GradientTransformation | None = None,
                  fix_ends: bool = True, optimise_speed: bool = False,
                  speed_bounds: tuple[float, float] | None = None, num_samples: int = 256,
                  cov0: InitialCovariance = None, method: str | AbstractHazard = "paper",
                  engine: Literal["batch", "joint"] = "batch", num_panels: int = 16,
                  nodes_per_panel: int = 4, max_jumps: int = 8, current: Current = None,
                  current_input: Float[ArrayLike, " q"] | None = None,
                  **solve_kwargs) -> PathOptimisation:
    """Descend `log J` from one start (`optimise_paths` with one start): the control points
    (ends fixed with `fix_ends`) and, with `optimise_speed=True`, the speed `U` (only useful
    for a plant that depends on `U`: pass `system` as a callable `U -> LinearSystem`).

    Arguments as in `optimise_paths`. Returns a `PathOptimisation` without the batch axis:
    `path` the best iterate, `cost`, `p_hit`, `duration` of shape `(steps + 1,)`, `best_step`
    an int.

    **Raises:** `ValueError` for control points not of shape `(n, 2)` or an initial path that
    enters or crosses an obstacle or needs more wall switches than `max_jumps` (with
    `corridor_from_path`'s message); otherwise as
    `optimise_paths`.
    """
    options = _DescentOptions.of(locals())
    cp = jnp.asarray(path.control_points)
    if cp.ndim != 2:
        raise ValueError(f"`optimise_path` takes one path (control points (n, 2)), got "
                         f"{cp.shape}; use `optimise_paths` for many starts")
    speed = jnp.asarray(path.speed, cp.dtype)
    if not bool(_paths_usable_compiled(cp[None], speed[None], tuple(obstacles),
                                       int(num_samples), int(max_jumps))[0]):
        # The same message as corridor_from_path, for concrete inputs.
        corridor_from_path(path, obstacles, num_samples=num_samples, max_jumps=max_jumps)
        raise ValueError("the initial path enters or crosses an obstacle")
    res = _optimise(BSplinePath(cp[None], jnp.asarray(path.speed)[None]), obstacles, system,
                    options)
    best = res.best
    return PathOptimisation(best, res.cost[0], res.p_hit[0], res.duration[0],
                            res.best_step[0], best, res.best_start, res.dropped[0],
                            res.rejected[0])


def diverse_starts(start: Float[ArrayLike, " 2"], goal: Float[ArrayLike, " 2"],
                   obstacles: Sequence[AbstractObstacle], *, num_starts: int,
                   num_control: int = 9, spread: float = 1.0, speed: float = 1.0,
                   key: PRNGKeyArray | None = None, num_samples: int = 256,
                   max_tries: int = 20) -> BSplinePath:
    """`num_starts` clear paths from `start` to `goal`: straight-line control points with random
    lateral offsets (normal, std `spread`, tapered to 0 at the ends), kept if
    `path_is_clear`. Returns a `BSplinePath` with control points `(num_starts, n, 2)`.

    Draws `num_starts` candidates at a time, up to `max_tries` times.

    **Raises:** `ValueError` if it cannot find `num_starts` clear ones (lower `spread` or
    raise `max_tries`)."""
    rng: Array = jax.random.PRNGKey(0) if key is None else key
    start = jnp.asarray(start, jnp.result_type(float))
    goal = jnp.asarray(goal, start.dtype)
    s = jnp.linspace(0.0, 1.0, num_control, dtype=start.dtype)
    base = start + s[:, None] * (goal - start)
    d = goal - start
    normal = jnp.stack([-d[1], d[0]]) / jnp.sqrt(jnp.sum(d * d))
    taper = jnp.sin(jnp.pi * s)
    obstacles = tuple(obstacles)
    check = jax.jit(jax.vmap(lambda cp: path_is_clear(BSplinePath(cp, speed), obstacles,
                                                      num_samples=num_samples)))
    found = []
    count = 0
    for _ in range(max_tries):
        rng, sub = jax.random.split(rng)
        z = spread * jax.random.normal(sub, (num_starts, num_control), start.dtype)
        cps = base[None] + (z * taper)[..., None] * normal
        ok = np.asarray(check(cps))
        found.append(cps[ok])
        count += int(ok.sum())
        if count >= num_starts:
            break
    if count < num_starts:
        raise ValueError(f"found only {count} clear starts of {num_starts}; lower `spread` "
                         "or raise `max_tries`")
    cps = jnp.concatenate(found)[:num_starts]
    return BSplinePath(cps, jnp.full((num_starts,), speed, start.dtype))
