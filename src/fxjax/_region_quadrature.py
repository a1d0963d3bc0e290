"""The quadrature engine for a region: the scalar engine's grid (`fxjax._quadrature`: `Σ` in
closed form at the nodes of Gauss-Kronrod panels, or from one ODE solve for a time-varying
plant), the region's flux hazard at every node in one vectorised call, `Λ` by the rule's
weights, and the same error control: the embedded Gauss rule's estimate of the error of
`P_hit` must meet `atol + rtol · P_hit` at every report time, refined on concrete inputs,
`eqx.error_if` / `RESULTS.quadrature_tolerance_not_met` under `jit`.

`region_candidate` is one region on a shared grid; `first_excursion_batch` maps it over
many regions (`fxjax._region_batch`).
"""

from __future__ import annotations

from typing import cast

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._batch import _abstract_probe
from ._quadrature._candidate import cumulative_error
from ._quadrature._covariance import closed_form_applies
from ._quadrature._engine import (
    check_max_panels,
    check_quadrature_options,
    initial_num_panels,
    p_hit_error,
    panel_limit,
    panels_for_tolerance,
    quadrature_stats,
    refine,
    vouch,
)
from ._quadrature._grid import (
    SharedGrid,
    constant_base_grid,
    interpolate,
    make_grid,
    report_weights,
    split_at_jumps,
)
from ._region import AbstractRegion
from ._region_engine import (
    check_region,
    make_region_problem,
    region_log_reliability,
    region_solution,
)
from ._region_hazard import RegionHazard, hazard_at, resolve_region_hazard
from ._validation import Problem, check_problem, default_tolerances, is_concrete

# Candidates per chunk of `first_excursion_batch` (`lax.map` over the chunks). On a CPU a
# chunk's node-size arrays (candidates × time nodes × edges × edge nodes) are kept within
# about 256 KiB, a core's cache: the work is memory-bound beyond it (1000 hexagons on a
# 2-core CPU at load 4.5: one candidate per chunk 0.71 s, 4 per chunk 0.80 s, 32 per chunk
# 0.86 s). Other backends take `REGION_CHUNK_SIZE`.
REGION_CHUNK_SIZE = 32
_REGION_CHUNK_ELEMENTS = 2**15


def region_chunk_size(batch: int, *, num_panels: int, nodes_per_panel: int,
                      hazard: RegionHazard, num_vertices: int) -> int:
    """The default `chunk_size` of a batch of regions."""
    if jax.default_backend() != "cpu":
        return min(batch, REGION_CHUNK_SIZE)
    per_candidate = (num_panels * (2 * nodes_per_panel + 1) * num_vertices
                     * hazard.num_panels * hazard.nodes_per_panel)
    return max(1, min(batch, _REGION_CHUNK_ELEMENTS // per_candidate))


# The starting panels for a region: half the scalar engine's (16, the dyadic start from rest
# adds 8; more for a long horizon against the plant's period or a tight tolerance). A region's
# hazard costs ~100 scalar ones (edges × edge nodes), and on the cases of
# tests/region_cases.py 8 panels meet the default tolerance with an estimate below 2e-11 (the
# error against a tight joint solve below 3e-13); concrete inputs refine where they do not.
def region_num_panels(problem: Problem, rtol, atol, nodes_per_panel, max_panels) -> int:
    """Half of the scalar engine's starting panels for this plant, horizon and tolerance."""
    scalar = initial_num_panels(problem, None, max_panels=max_panels)
    scalar = panels_for_tolerance(scalar, rtol, atol, problem.dtype, nodes_per_panel,
                                  max_panels=max_panels)
    return max(1, min(scalar // 2, max_panels))


def region_candidate(region: AbstractRegion, *, own_jumps, problem: Problem,
                     hazard: RegionHazard, grid: SharedGrid):
    """`(log P_a (times,), error estimate of Λ (times,))` of one region on the shared grid.
    `own_jumps (J,)` (or `None`): this region's jump times that are not panel ends of the
    grid; they split its panels (`Σ` at the moved nodes from the covariance interpolants)."""
    system, t0, t1, ts, dtype = problem.system, problem.t0, problem.t1, problem.ts, problem.dtype
    rule = grid.rule
    if own_jumps is not None and own_jumps.shape[0]:
        breaks, nodes, cov = split_at_jumps(grid, own_jumps.astype(dtype), t0, t1)
        weights = report_weights(breaks, ts, rule.weights, rule.integral_coefficients)
        weights = weights.reshape(ts.shape[0], -1)
    else:
        breaks, nodes, cov, weights = grid.breaks, grid.nodes, grid.cov, grid.report_weights
    flat_cov = cov.reshape((-1,) + cov.shape[-2:])
    rate = jax.vmap(lambda t, S: hazard_at(hazard, system, region, t, S))(
        nodes.reshape(-1), flat_cov).astype(dtype)
    cum_hazard = weights @ rate
    lambda_error = cumulative_error(breaks, ts, rate.reshape(nodes.shape), rule)
    jumps = jnp.sort(region.jump_times().astype(dtype))
    cov_jumps = interpolate(grid, jnp.clip(jumps, t0, t1)) if jumps.shape[0] else None
    log_rel = region_log_reliability(problem, region, hazard, cum_hazard, jumps, cov_jumps)
    return log_rel, lambda_error


@eqx.filter_jit
def solve_region_single(problem: Problem, region: AbstractRegion, hazard: RegionHazard, *,
                        num_panels, nodes_per_panel, grading, covariance, rtol, atol,
                        max_steps, enforce, throw, base_grid=None):
    """The quadrature engine for one region: every jump time of the region a panel end.
    Returns the solution and the excess of the error estimate over the tolerance."""
    problem = check_problem(problem)
    dtype = problem.dtype
    jumps = region.jump_times().astype(dtype)
    cov_rtol, cov_atol = default_tolerances(dtype, kind="covariance")
    grid, result, stats = make_grid(problem, jumps if jumps.shape[0] else None,
                                    base=base_grid, num_panels=num_panels,
                                    nodes_per_panel=nodes_per_panel, grading=grading,
                                    covariance=covariance, solver=diffrax.Tsit5(),
                                    rtol=cov_rtol, atol=cov_atol, max_steps=4096,
                                    throw=throw, shared_mean=False)
    log_rel, lambda_error = region_candidate(region, own_jumps=None, problem=problem,
                                             hazard=hazard, grid=grid)
    log_rel = check_region(problem, region, log_rel)
    estimate, excess = p_hit_error(log_rel, lambda_error, rtol, atol)
    log_rel, result = vouch(log_rel, result, excess, num_panels=num_panels,
                            max_steps=max_steps, enforce=enforce, throw=throw)
    stats = dict(stats, **quadrature_stats(grid), error_estimate=estimate)
    stats.setdefault("num_steps", stats["quadrature_panels"])
    solution = region_solution(problem, log_rel, interpolate(grid, problem.ts), stats, result)
    return solution, excess


def solve_region_quadrature(problem: Problem, region: AbstractRegion, hazard: RegionHazard,
                            *, num_panels, nodes_per_panel, rtol, atol, max_steps, throw,
                            from_rest):
    """`first_excursion(system, region, engine="quadrature")`: the options of the scalar
    engine, the starting grid from the problem, refined on concrete inputs, the contract
    enforced under `jit`."""
    closed_form = closed_form_applies(problem.system)
    num_panels, nodes_per_panel, grading = check_quadrature_options(
        num_panels, nodes_per_panel, None, time_invariant=closed_form, from_rest=from_rest)
    max_steps = check_max_panels(max_steps)
    max_panels = panel_limit(max_steps, grading)
    covariance = "closed_form" if closed_form else "ode"
    rtol, atol = default_tolerances(problem.dtype, rtol, atol, kind="p_hit")
    if num_panels is None:
        num_panels = region_num_panels(problem, rtol, atol, nodes_per_panel, max_panels)
    num_panels = min(num_panels, max_panels)
    concrete = is_concrete(*jax.tree.leaves((problem, region)))

    def solve(panels, enforce):
        base = constant_base_grid(problem, covariance=covariance, num_panels=panels,
                                  nodes_per_panel=nodes_per_panel, grading=grading,
                                  shared_mean=False)
        return solve_region_single(problem, region, hazard, num_panels=panels,
                                   nodes_per_panel=nodes_per_panel, grading=grading,
                                   covariance=covariance, rtol=rtol, atol=atol,
                                   max_steps=max_steps, enforce=enforce, throw=throw,
                                   base_grid=base)

    if not concrete:
        return solve(num_panels, True)[0]
    return refine(solve, num_panels, max_panels=max_panels, nodes_per_panel=nodes_per_panel,
                  throw=throw)


# --------------------------------------------------------------------------------------
# Many regions sharing one Σ: first_excursion_batch(system, region_fn, params, ...)
# --------------------------------------------------------------------------------------


def _check_is_region(region):
    if not isinstance(region, AbstractRegion):
        raise TypeError("for a two-channel output (`C` of shape (2, q)) `corridor_fn` must "
                        "return a region (fxjax.ConvexPolygon, fxjax.PiecewiseRegion), got "
                        f"{type(region).__name__}")


def region_first_excursion_batch(system, region_fn, params, t0, t1, *, ts, cov0, mean0,
                                 method, num_panels, nodes_per_panel, rtol, atol, max_steps,
                                 chunk_size, throw):
    """`first_excursion_batch` for regions: `region_fn(p)` one candidate region; `Σ` shared
    on one grid (closed form for a time-invariant plant), each candidate's hazard at the
    nodes, its own jump times splitting its panels where they depend on `p` (constant ones
    are panel ends of the shared grid). The error control of `first_excursion`."""
    problem = make_region_problem(system, None, t0, t1, ts, cov0, mean0)
    if not callable(region_fn):
        raise TypeError(f"`corridor_fn` must be a callable `params -> region`, got "
                        f"{region_fn!r}")
    leaves = [jnp.asarray(x) for x in jax.tree.leaves(params)]
    if not leaves or any(x.ndim == 0 for x in leaves):
        raise ValueError("every leaf of `params` needs a leading batch axis")
    sizes = {x.shape[0] for x in leaves}
    if len(sizes) != 1 or 0 in sizes:
        raise ValueError(f"the leaves of `params` must share a non-empty leading batch axis, "
                         f"got sizes {sorted(sizes)}")
    batch = sizes.pop()
    hazard = resolve_region_hazard("rice" if method == "paper" else method)
    closed_form = closed_form_applies(system)
    num_panels, nodes_per_panel, grading = check_quadrature_options(
        num_panels, nodes_per_panel, None, time_invariant=closed_form,
        from_rest=cov0 is None)
    max_steps = check_max_panels(max_steps)
    max_panels = panel_limit(max_steps, grading)
    covariance = "closed_form" if closed_form else "ode"
    rtol, atol = default_tolerances(problem.dtype, rtol, atol, kind="p_hit")
    first = jax.tree.map(lambda x: jnp.asarray(x)[0], params)
    probe = eqx.filter_eval_shape(region_fn, first)
    _check_is_region(probe)
    if num_panels is None:
        num_panels = region_num_panels(problem, rtol, atol, nodes_per_panel, max_panels)
    num_panels = min(num_panels, max_panels)
    if chunk_size is None:
        num_vertices = jax.eval_shape(
            lambda p: cast(AbstractRegion, region_fn(p)).vertices_at(problem.t0)[0],
            first).shape[0]
        chunk_size = region_chunk_size(batch, num_panels=num_panels,
                                       nodes_per_panel=nodes_per_panel, hazard=hazard,
                                       num_vertices=num_vertices)
    if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"`chunk_size` must be a positive integer, got {chunk_size!r}")

    def solve(panels, enforce):
        base = constant_base_grid(problem, covariance=covariance, num_panels=panels,
                                  nodes_per_panel=nodes_per_panel, grading=grading,
                                  shared_mean=False)
        return _solve_region_batch(problem, region_fn, params, hazard, num_panels=panels,
                                   nodes_per_panel=nodes_per_panel, grading=grading,
                                   covariance=covariance, rtol=rtol, atol=atol,
                                   max_steps=max_steps, enforce=enforce,
                                   chunk_size=int(chunk_size), throw=throw, batch=batch,
                                   base_grid=base)

    if not is_concrete(*leaves, *jax.tree.leaves(problem)):
        return solve(num_panels, True)[0]
    return refine(solve, num_panels, max_panels=max_panels, nodes_per_panel=nodes_per_panel,
                  throw=throw)


@eqx.filter_jit
def _solve_region_batch(problem: Problem, region_fn, params, hazard, *, num_panels,
                        nodes_per_panel, grading, covariance, rtol, atol, max_steps, enforce,
                        chunk_size, throw, batch, base_grid=None):
    problem = check_problem(problem)
    dtype = problem.dtype
    params = jax.tree.map(jnp.asarray, params)
    # Jump times that do not depend on the parameters are panel ends of the shared grid;
    # the others split each candidate's own panels.
    jumps_probe = _abstract_probe(lambda p: region_fn(p).jump_times(),
                                  jax.tree.map(lambda x: x[0], params))
    shared = is_concrete(jumps_probe)
    shared_jumps = jnp.asarray(jumps_probe, dtype) if shared and jumps_probe.shape[0] else None
    cov_rtol, cov_atol = default_tolerances(dtype, kind="covariance")
    grid, result, stats = make_grid(problem, shared_jumps, base=base_grid,
                                    num_panels=num_panels, nodes_per_panel=nodes_per_panel,
                                    grading=grading, covariance=covariance,
                                    solver=diffrax.Tsit5(), rtol=cov_rtol, atol=cov_atol,
                                    max_steps=4096, throw=throw, shared_mean=False)

    def one(p):
        region = region_fn(p)
        own = None if shared else region.jump_times()
        log_rel, lambda_error = region_candidate(region, own_jumps=own, problem=problem,
                                                 hazard=hazard, grid=grid)
        return check_region(problem, region, log_rel), lambda_error

    num_chunks = -(-batch // chunk_size)
    padded = num_chunks * chunk_size

    def pad(leaf):
        extra = jnp.broadcast_to(leaf[-1:], (padded - batch,) + leaf.shape[1:])
        leaf = jnp.concatenate([leaf, extra]) if padded > batch else leaf
        return leaf.reshape((num_chunks, chunk_size) + leaf.shape[1:])

    chunks = jax.tree.map(pad, params)
    if num_chunks == 1:
        outs = jax.tree.map(lambda x: x[None], jax.vmap(one)(jax.tree.map(lambda c: c[0],
                                                                         chunks)))
    else:
        outs = jax.lax.map(jax.vmap(one), chunks)
    log_rel, lambda_error = jax.tree.map(lambda x: x.reshape((padded,) + x.shape[2:])[:batch],
                                         outs)
    estimate, excess = p_hit_error(log_rel, lambda_error, rtol, atol)
    log_rel, result = vouch(log_rel, result, excess, num_panels=num_panels,
                            max_steps=max_steps, enforce=enforce, throw=throw)
    stats = dict(stats, **quadrature_stats(grid), error_estimate=estimate)
    solution = region_solution(problem, log_rel, interpolate(grid, problem.ts), stats, result)
    return solution, excess
