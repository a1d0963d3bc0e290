"""`first_excursion_batch`: many corridors for one plant, sharing one covariance solve.

`Σ(t)` does not depend on the walls (paper, end of Section 2.2), so it is computed once, at the
nodes of the quadrature engine's Gauss-Kronrod panels (`fxjax._quadrature`), and the hazard of
every candidate is evaluated there with `fxjax._hazards.hazard_rate` (the same function the joint
solve integrates, so every registered `method` works unchanged). This module is the batch's
front end: the candidates' parameters, the probe of one candidate (its type, and which jump
times are shared), chunks and devices. Jump times that do not depend on the candidate's
parameters go into the shared grid; jump times that do (e.g. a per-candidate arrival time)
split that candidate's panels (`fxjax._quadrature._grid.split_at_jumps`).
"""

from __future__ import annotations

import abc
import functools
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Literal

import diffrax
import equinox as eqx
import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import ArrayLike, Float, PyTree

from ._corridor import Corridor
from ._hazards import AbstractHazard, resolve_hazard
from ._quadrature._candidate import MeanOptions, candidate
from ._quadrature._covariance import closed_form_applies
from ._quadrature._engine import (
    check_max_panels,
    check_quadrature_options,
    corridor_time_scale,
    initial_num_panels,
    p_hit_error,
    panel_limit,
    panels_for_tolerance,
    quadrature_stats,
    refine as refine_grid,
    shared_panel_ends,
    vouch,
)
from ._quadrature._grid import constant_base_grid, interpolate, make_grid
from ._solution import FirstExcursionSolution, make_solution, mark_invalid
from ._system import LinearSystem, as_time_function
from ._validation import (
    Problem,
    both_hold,
    check_problem,
    check_samples,
    default_tolerances,
    is_concrete,
    make_problem,
)

# The covariance ODE's step budget (a time-varying plant); `max_steps` bounds the panels.
_ODE_MAX_STEPS = 16384


class CorridorFunction(eqx.Module):
    """Base class for a `corridor_fn` of `first_excursion_batch` that declares how its jump
    times depend on its parameters: `p -> Corridor` (`__call__`), a pytree, so its arrays are
    leaves of the compiled program rather than constants baked into it.

    `jumps_follow_params`: `True` declares that every jump time of `corridor_fn(p)` (wall
    breaks, `t_on`, `t_off`) moves with `p`, as a planar path's do. The batch then skips the
    probe that sorts jump times into shared and per-candidate ones and splits each
    candidate's panels at all of its own. `False` (the default, and what a plain function
    gets) probes one candidate.
    """

    jumps_follow_params: ClassVar[bool] = False

    @abc.abstractmethod
    def __call__(self, p: PyTree) -> Corridor:
        """The corridor of candidate parameters `p` (one candidate, no batch axis)."""


def _corridor_and_jump_groups(corridor_fn):
    """`p -> (corridor_fn(p), its jump-time groups)`, for `_abstract_probe`: the groups that
    come back concrete are constants (shared by every candidate: panel ends of the shared
    grid), the others depend on the parameters or on an enclosing trace."""
    def probe(p):
        corridor = corridor_fn(p)
        groups = corridor.jump_time_groups() if isinstance(corridor, Corridor) else ()
        return corridor, groups
    return probe


def first_excursion_batch(
    system: LinearSystem,
    corridor_fn: Callable[[PyTree], Corridor],
    params: PyTree[Float[ArrayLike, "batch ..."]],
    t0: Float[ArrayLike, ""],
    t1: Float[ArrayLike, ""],
    *,
    ts: Float[ArrayLike, " times"],
    cov0: Float[ArrayLike, "q q"] | None = None,
    mean0: Float[ArrayLike, " q"] | None = None,
    drift_fn: Callable[[PyTree], Any] | None = None,
    method: str | AbstractHazard = "paper",
    num_panels: int | None = None,
    nodes_per_panel: int | None = None,
    grading: float | Literal["dyadic"] | None = None,
    covariance: Literal["auto", "closed_form", "ode"] = "auto",
    solver: diffrax.AbstractSolver | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 4096,
    chunk_size: int | None = None,
    devices: Sequence[Any] | None = None,  # jax.Device objects
    throw: bool = True,
) -> FirstExcursionSolution:
    """First-excursion probabilities of many corridors for one plant, with `Σ(t)` computed
    once and shared (paper, end of Section 2.2).

    Agrees with `first_excursion` (the joint solve) candidate by candidate; use the joint solve
    when the plant itself depends on the candidate (e.g. `A` on the speed `U`).

    **Arguments:**

    - `system`: the shared `LinearSystem`.
    - `corridor_fn`: `p -> Corridor`, one candidate from its parameters. Define it once and
      reuse it: it is a static argument of the compiled function. A `CorridorFunction`
      subclass can declare that all its jump times follow the parameters (no probe).
    - `params`: a pytree of arrays with a leading batch axis `(batch, ...)`; candidate `i` is
      `corridor_fn(tree_map(lambda x: x[i], params))`. Differentiable.
    - `t0`, `t1`, `ts`, `cov0`, `method`: as in `first_excursion`.
    - `mean0`: `(q,)` the initial state mean `m(t0)` (default zero), shared by every
      candidate. With it or a `drift` on `system`, the mean `m' = A m + b` is computed once
      with `Σ` (in closed form for a time-invariant plant with a constant drift: the same
      Van Loan exponentials, augmented by the drift; otherwise in the same ODE solve) and
      every hazard, `n(t0)` and jump factor sees the walls of the fluctuation, `d - m_y`,
      moving at `ḋ - ṁ_y`, `ṁ_y = C (A m + b)` (as `first_excursion`; `docs/drift.md`).
    - `drift_fn`: `p -> b_p`, a drift of each candidate's own (a `(q,)` array or a callable
      `t -> (q,)`, e.g. a current projected on a candidate path's normal), added to the
      system's. `Σ` stays shared; each candidate's mean comes from one small ODE solve of
      `m' = A m + b + b_p` (`q` states, vmapped; `solver` and the tolerances of the
      covariance ODE) saved at its nodes. Like `corridor_fn`, a static argument: define it
      once.
    - `num_panels`: the starting number of panels on `[t0, t1]` (`P`; jump times add panel
      ends). Default: 16, or more where a wall has a short `time_scale`. On concrete inputs
      the engine refines it until its error estimate meets the tolerance (below).
    - `nodes_per_panel`: the Gauss order `K` (1 to 16; default 7): each panel evaluates the
      hazard at the `2K+1` nodes of the Gauss-Kronrod rule, and the difference of the two
      rules is the error estimate.
    - `grading`: the panel layout. `"dyadic"` (the default from rest, `cov0=None`, for a
      time-invariant plant): `P` equal panels with the first quarter halved and the first
      eighth quartered (`P + ⌈P/4⌉ + 2⌈P/8⌉` panels in three runs of equal widths that share
      their node offsets). From rest the hazard rises like `exp(-c / t³)`, hard for
      polynomials: with 16 equal panels Example 1's `P_hit` is 4e-3 off (relative) where it
      is ~1e-9, with the dyadic start 2e-7 (and 8e-12 absolute everywhere). A number `g ≥ 1`:
      ends `t0 + (t1 - t0)(i/P)^g` (default 1, equal panels, from a given `cov0`; 1.5 for a
      time-varying plant, whose nodes are save times of one ODE solve).
    - `covariance`: `"auto"` (closed form for a time-invariant plant, else ODE), `"closed_form"`
      or `"ode"`.
    - `solver`: of the covariance ODE (`covariance="ode"`; default `diffrax.Tsit5()` at
      `rtol, atol` 1e-10, 1e-14 in float64 and 1e-6, 1e-9 in float32); refused with the
      closed form, which has no ODE.
    - `rtol`, `atol`: the accuracy of `P_hit`, as in `first_excursion`: every candidate's
      error estimate must meet `atol + rtol · P_hit` at every report time (default 1e-7,
      1e-10 in float64; 1e-5, 1e-8 in float32).
    - `max_steps`: the most panels the engine may refine to (default 4096).
    - `throw`: where the estimate misses on the final grid (traced inputs cannot be
      refined): `True` raises an error that says what to change, `False` returns
      `RESULTS.quadrature_tolerance_not_met` in `solution.result`. With `False` a failed
      value check of traced inputs (crossed walls, NaN, `t_on` outside the horizon) is
      `RESULTS.invalid_input` there too, not a runtime error: the compiled program then
      has no host callback, so JAX's persistent compilation cache can keep it.
    - `chunk_size`: candidates evaluated together (memory is `O(chunk_size · nodes)`); chunks
      run one after another with `lax.map`. Default: all at once up to 2048, else even
      chunks of at most 2048.
    - `devices`: the devices to shard the batch over (default `jax.devices()`); the batch axis
      is split over a one-axis `Mesh` with `NamedSharding`.

    **Returns:** a `FirstExcursionSolution` whose `log_reliability`, `p_hit`, `reliability`,
    `ts`, `cov_y` and `mean_y` have shape `(batch, times)`; `cov` is the shared
    `(times, q, q)` (it does not depend on the walls, and a batch copy would cost
    `batch · times · q²`). `stats`: those of the covariance solve, `quadrature_panels`,
    `quadrature_nodes`, and `error_estimate` `(batch, times)`, the estimated error of each
    `P_hit`.

    **Raises:** `TypeError` / `ValueError` as `first_excursion` for the plant, times and
    `cov0` (and, on the first candidate, its corridor); `TypeError` for a `corridor_fn` that is
    not callable or does not return a `Corridor`; `ValueError` for `params` without a common
    leading batch axis, out-of-range `num_panels`, `nodes_per_panel`, `grading`,
    `chunk_size`, an unknown `covariance`, `"closed_form"` for a time-varying plant (or a
    time-varying drift), a `drift_fn` that is not callable, or no `devices`. Traced values
    are checked with `eqx.error_if`, for every candidate.

    **Regions:** for a two-channel output (`C` of shape `(2, q)`), `corridor_fn` returns a
    region (`fxjax.ConvexPolygon`, `fxjax.PiecewiseRegion`) and every candidate gets the
    flux hazard of `first_excursion(system, region, ...)` on the shared grid, with the same
    error control (from half the scalar engine's panels; `chunk_size` by default as many
    candidates as keep a chunk's edge-node arrays within a core's cache on a CPU, 32
    elsewhere); `cov_y` is then `(batch, times, 2, 2)`. `mean0`, `drift_fn`, `grading`,
    `covariance`, `solver` and `devices` are not options there.
    """
    return solve_batch(system, corridor_fn, params, t0, t1, ts=ts, cov0=cov0, mean0=mean0,
                       drift_fn=drift_fn, method=method, num_panels=num_panels,
                       nodes_per_panel=nodes_per_panel, grading=grading,
                       covariance=covariance, solver=solver, rtol=rtol, atol=atol,
                       max_steps=max_steps, chunk_size=chunk_size, devices=devices,
                       throw=throw, check_inputs="raise" if throw else "result")


def solve_batch(system, corridor_fn, params, t0, t1, *, ts, cov0, mean0, drift_fn, method,
                num_panels, nodes_per_panel, grading, covariance, solver, rtol, atol,
                max_steps, chunk_size, devices, throw: bool,
                check_inputs: Literal["raise", "result"],
                refine: bool = True) -> FirstExcursionSolution:
    """`first_excursion_batch`, with the failed value checks of traced inputs raising
    (`check_inputs="raise"`) or reported as `RESULTS.invalid_input` (`"result"`) apart
    from `throw` (the estimate's miss and the covariance ODE's failures): the planar costs
    enforce the checks but not the estimate. `refine=False`: the grid of `num_panels` on
    concrete inputs too (as under `jit`), not refined to the tolerance."""
    if isinstance(system, LinearSystem) and system.C.ndim == 2:
        unsupported = {"drift_fn": drift_fn, "grading": grading, "solver": solver,
                       "devices": devices}
        given = sorted(k for k, v in unsupported.items() if v is not None)
        if given or covariance != "auto":
            raise ValueError(f"{given or ['covariance']} are not options of a batch of regions")
        from ._region_quadrature import region_first_excursion_batch

        return region_first_excursion_batch(
            system, corridor_fn, params, t0, t1, ts=ts, cov0=cov0, mean0=mean0, method=method,
            num_panels=num_panels, nodes_per_panel=nodes_per_panel, rtol=rtol, atol=atol,
            max_steps=max_steps, chunk_size=chunk_size, throw=throw)
    problem = make_problem(system, None, t0, t1, ts, cov0, mean0).replace(
        throw=check_inputs == "raise")
    if drift_fn is not None and not callable(drift_fn):
        raise TypeError(f"`drift_fn` must be a callable `params -> drift`, got {drift_fn!r}")
    if not callable(corridor_fn):
        raise TypeError(f"`corridor_fn` must be a callable `params -> Corridor`, got "
                        f"{corridor_fn!r}")
    leaves = jax.tree.leaves(params)
    if not leaves:
        raise ValueError("`params` has no array leaves; it needs a leading batch axis")
    leaves = [jnp.asarray(x) for x in leaves]
    if any(x.ndim == 0 for x in leaves):
        raise ValueError("every leaf of `params` needs a leading batch axis (got a scalar)")
    sizes = {x.shape[0] for x in leaves}
    if len(sizes) != 1:
        raise ValueError(f"the leaves of `params` disagree on the batch size: {sorted(sizes)}")
    batch = sizes.pop()
    if batch == 0:
        raise ValueError("`params` has an empty batch")
    probe = None
    if is_concrete(*leaves):
        # Trace-time checks on the first candidate (type, a constant `t_on` in [t0, t1]),
        # traced abstractly: run eagerly, a planar corridor costs a compile per operation.
        first = jax.tree.map(lambda x: jnp.asarray(x)[0], params)
        probe = _abstract_probe(corridor_fn, first)
        _check_is_corridor(probe)
        make_problem(system, probe, t0, t1, ts, cov0, mean0)
        if drift_fn is not None:
            def check_drift(p):
                _candidate_drift(drift_fn, p, system)  # raises on a wrong shape

            jax.eval_shape(check_drift, first)
    closed_form_ok = closed_form_applies(system)
    num_panels, nodes_per_panel, grading = check_quadrature_options(
        num_panels, nodes_per_panel, grading,
        time_invariant=closed_form_ok and covariance != "ode", from_rest=cov0 is None)
    max_steps = check_max_panels(max_steps)
    max_panels = panel_limit(max_steps, grading)
    if covariance not in ("auto", "closed_form", "ode"):
        raise ValueError(f"`covariance` must be 'auto', 'closed_form' or 'ode', got "
                         f"{covariance!r}")
    if covariance == "auto":
        covariance = "closed_form" if closed_form_ok else "ode"
    if covariance == "closed_form" and not closed_form_ok:
        raise ValueError("`covariance='closed_form'` needs a time-invariant plant (constant "
                         "`A`, `G` and drift); use 'ode'")
    if covariance == "closed_form" and solver is not None and drift_fn is None:
        raise ValueError("`solver` is an option of the covariance ODE (`covariance='ode'`); "
                         "the closed form solves no ODE")
    devices = tuple(jax.devices()) if devices is None else tuple(devices)
    if not devices:
        raise ValueError("`devices` is empty")
    num_devices = len(devices)
    if chunk_size is None:
        # At most 2048 per chunk, spread evenly (2049 candidates: two chunks of 1025, not 2048
        # and 1 padded to 2048).
        chunk_size = -(-batch // -(-batch // 2048))
    if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"`chunk_size` must be a positive integer, got {chunk_size!r}")
    chunk_size = -(-int(chunk_size) // num_devices) * num_devices
    mesh = Mesh(np.asarray(devices), ("batch",)) if num_devices > 1 else None
    hazard = resolve_hazard(method)
    solver = diffrax.Tsit5() if solver is None else solver
    cov_rtol, cov_atol = default_tolerances(problem.dtype, kind="covariance")
    rtol, atol = default_tolerances(problem.dtype, rtol, atol, kind="p_hit")
    if num_panels is None:
        scale = None if probe is None else _batch_time_scale(corridor_fn, params, first)
        num_panels = initial_num_panels(problem, scale, max_panels=max_panels)
        num_panels = panels_for_tolerance(num_panels, rtol, atol, problem.dtype,
                                          nodes_per_panel, max_panels=max_panels)
    num_panels = min(num_panels, max_panels)
    shared_mean = problem.has_mean and drift_fn is None

    def solve(panels, enforce):
        base = constant_base_grid(problem, covariance=covariance, num_panels=panels,
                                  nodes_per_panel=nodes_per_panel, grading=grading,
                                  shared_mean=shared_mean)
        return _solve_batch(problem, corridor_fn, params, hazard, num_panels=panels,
                            nodes_per_panel=nodes_per_panel, grading=grading,
                            covariance=covariance, solver=solver, cov_rtol=cov_rtol,
                            cov_atol=cov_atol, rtol=rtol, atol=atol, max_steps=max_steps,
                            enforce=enforce, chunk_size=int(chunk_size), mesh=mesh,
                            throw=throw, batch=batch, drift_fn=drift_fn, base_grid=base)

    if not refine or not is_concrete(*leaves, *jax.tree.leaves(problem)):
        return solve(num_panels, True)[0]
    return refine_grid(solve, num_panels, max_panels=max_panels,
                       nodes_per_panel=nodes_per_panel, throw=throw)


def map_candidates(fn, *args):
    """`jax.vmap(fn)(*args)` over the leading (candidate) axis; a single candidate (a
    planar cost of one path) is traced without `vmap`, whose batching of every operation is
    most of the trace time of a large per-candidate program."""
    if jax.tree.leaves(args)[0].shape[0] == 1:
        return jax.tree.map(lambda x: x[None], fn(*jax.tree.map(lambda x: x[0], args)))
    return jax.vmap(fn)(*args)


def _batch_time_scale(corridor_fn, params, first):
    """The shortest wall `time_scale` over the (concrete) candidates, or `None` when the
    walls have none: traced once abstractly (a constant of `corridor_fn`, e.g. a fixed
    period, comes back as its value), else one small compiled pass over the candidates."""
    scale = _abstract_probe(lambda p: corridor_time_scale(corridor_fn(p)), first)
    if scale is None or is_concrete(scale):
        return scale
    return jnp.min(_time_scales(corridor_fn)(params))


@functools.lru_cache(maxsize=32)
def _time_scales(corridor_fn):
    return jax.jit(jax.vmap(lambda p: corridor_time_scale(corridor_fn(p))))


def _check_is_corridor(corridor):
    if not isinstance(corridor, Corridor):
        raise TypeError(f"`corridor_fn` must return a fxjax.Corridor, got "
                        f"{type(corridor).__name__}")


def _abstract_probe(fn, *args):
    """`fn(*args)` traced, not run: the output's array leaves that are constants of the trace
    (not depending on `args`) with their values, the others as `jax.ShapeDtypeStruct`s (which
    the concrete checks skip, as tracers). Leaves that are not arrays (a wall's callable, a
    `functools.partial`) pass through as they are; a callable closing over the parameters is
    then only for inspecting, not for calling."""
    static = []

    def arrays_only(*a):
        dynamic, rest = eqx.partition(fn(*a), eqx.is_array)
        static.append(rest)
        return dynamic

    closed, shape = jax.make_jaxpr(arrays_only, return_shape=True)(*args)
    consts = dict(zip(closed.jaxpr.constvars, closed.consts))
    leaves, treedef = jax.tree.flatten(shape)
    values = [v.val if isinstance(v, jex.core.Literal) else consts.get(v, abstract)
              for v, abstract in zip(closed.jaxpr.outvars, leaves)]
    return eqx.combine(jax.tree.unflatten(treedef, values), static[0])


def _candidate_drift(drift_fn, p, system: LinearSystem):
    """`drift_fn(p)` as a time function `t -> (q,)`, its shape checked."""
    drift = as_time_function(drift_fn(p), name="drift_fn(p)")
    shape = jax.eval_shape(drift, jnp.zeros((), system.C.dtype)).shape
    q = system.num_states
    if shape != (q,):
        raise ValueError(f"`drift_fn(p)` must give a drift of shape ({q},) to match `C`, got "
                         f"{shape}")
    return drift


@eqx.filter_jit
def _solve_batch(problem: Problem, corridor_fn, params, hazard, *, num_panels,
                 nodes_per_panel, grading, covariance, solver, cov_rtol, cov_atol, rtol, atol,
                 max_steps, enforce, chunk_size, mesh, throw, batch, drift_fn=None,
                 base_grid=None):
    problem = check_problem(problem)
    system, ts, dtype = problem.system, problem.ts, problem.dtype
    state = hazard.init(system)
    params = jax.tree.map(jnp.asarray, params)

    # ---- probe one candidate: its type, and which jump times depend on the parameters ----
    # Traced apart (`_abstract_probe`), not into this program: under `grad` its operations
    # would be linearised too, and only their structure and the constant groups are used.
    # A `corridor_fn` whose every jump time moves with its parameters says so
    # (`CorridorFunction.jumps_follow_params`, e.g. a planar path's): no probe, no shared
    # jump times.
    all_traced = isinstance(corridor_fn, CorridorFunction) and corridor_fn.jumps_follow_params
    if all_traced:
        traced_groups, shared_jumps = (), None
    else:
        probe, groups = _abstract_probe(_corridor_and_jump_groups(corridor_fn),
                                       jax.tree.map(lambda x: x[0], params))
        _check_is_corridor(probe)
        traced_groups = tuple(i for i, g in enumerate(groups) if not is_concrete(g))
        shared = [groups[i] for i in range(len(groups)) if i not in traced_groups]
        shared_jumps = jnp.concatenate(shared).astype(dtype) if shared else None

    shared_ends = shared_panel_ends(hazard, state, problem.t0, shared_jumps, dtype)
    grid, result, stats = make_grid(problem, shared_ends, base=base_grid,
                                    num_panels=num_panels, nodes_per_panel=nodes_per_panel,
                                    grading=grading, covariance=covariance, solver=solver,
                                    rtol=cov_rtol, atol=cov_atol, max_steps=_ODE_MAX_STEPS,
                                    throw=throw,
                                    shared_mean=problem.has_mean and drift_fn is None)
    samples = check_samples(problem)
    mean_options = MeanOptions(solver, cov_rtol, cov_atol, _ODE_MAX_STEPS, throw)

    def one(p):
        corridor = corridor_fn(p)
        own = None
        if all_traced:
            _check_is_corridor(corridor)
            own = corridor.jump_times()
        elif traced_groups:
            own_groups = corridor.jump_time_groups()
            own = jnp.concatenate([own_groups[i] for i in traced_groups])
        drift = None if drift_fn is None else _candidate_drift(drift_fn, p, system)
        return candidate(corridor, own_jumps=own, problem=problem, hazard=hazard,
                         state=state, grid=grid, samples=samples, drift=drift,
                         mean_options=mean_options)

    # ---- chunks of candidates, each sharded over the devices ----
    num_chunks = -(-batch // chunk_size)
    padded = num_chunks * chunk_size

    def pad(leaf):
        extra = jnp.broadcast_to(leaf[-1:], (padded - batch,) + leaf.shape[1:])
        leaf = jnp.concatenate([leaf, extra]) if padded > batch else leaf
        return leaf.reshape((num_chunks, chunk_size) + leaf.shape[1:])

    chunks = jax.tree.map(pad, params)
    if mesh is not None:
        spec = NamedSharding(mesh, PartitionSpec(None, "batch"))
        chunks = jax.tree.map(lambda c: jax.lax.with_sharding_constraint(c, spec), chunks)
    if num_chunks == 1:
        outs = map_candidates(one, jax.tree.map(lambda c: c[0], chunks))
        outs = jax.tree.map(lambda x: x[None], outs)
    else:
        outs = jax.lax.map(jax.vmap(one), chunks)
    if mesh is not None:
        outs = jax.lax.with_sharding_constraint(outs, spec)
    log_rel, mean_y, lambda_error, valid = jax.tree.map(
        lambda x: x.reshape((padded,) + x.shape[2:])[:batch], outs)
    estimate, excess = p_hit_error(log_rel, lambda_error, rtol, atol)
    log_rel, result = vouch(log_rel, result, excess, num_panels=grid.nodes.shape[0],
                            max_steps=max_steps, enforce=enforce, throw=throw)
    result = mark_invalid(result, both_hold(problem.valid,
                                            None if valid is None else jnp.all(valid)))
    stats = dict(stats, **quadrature_stats(grid), error_estimate=estimate)
    solution = make_solution(system.C, ts, log_rel, interpolate(grid, ts), stats, result,
                             mean_y=mean_y)
    return solution, excess
