"""The quadrature engine's error control, shared by `first_excursion(engine="quadrature")`
and `first_excursion_batch`, and the single-corridor solve.

Each solve estimates the error of `P_hit` at every report time: the panels' Gauss-Kronrod
differences of `Λ` (`_candidate.cumulative_error`), times `P_a` (`dP_hit = P_a dΛ`; the
switch-on and jump factors are exact). The answer is vouched for when

    estimate(t) ≤ atol + rtol · P_hit(t)   at every report time (and every candidate).

- On concrete inputs the front ends refine: they solve again with more panels (a power-of-two
  multiple, chosen from how far the estimate is off) until the estimate meets the tolerance,
  up to `max_steps` panels.
- Under `jit`, with traced walls or plant, the grid cannot change: like diffrax's
  `max_steps`, `throw=True` raises (an `eqx.error_if`) with what to change, and
  `throw=False` returns `RESULTS.quadrature_tolerance_not_met` in `solution.result`.
"""

from __future__ import annotations

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._hazards import AbstractKinkedHazard
from .._solution import RESULTS, make_solution, mark_invalid
from .._validation import (
    Problem,
    both_hold,
    check_problem,
    check_samples,
    default_tolerances,
    is_concrete,
)
from ._candidate import candidate
from ._covariance import closed_form_applies
from ._grid import SharedGrid, constant_base_grid, interpolate, make_grid
from ._rule import MAX_GAUSS_NODES

# The defaults: 16 panels (the dyadic start from rest adds 8) of the 7-point Gauss rule and its
# 15-point Kronrod extension; more panels when the error estimate asks for them.
DEFAULT_NUM_PANELS = 16
DEFAULT_NODES_PER_PANEL = 7
# Panels per time scale of a wall that has one (`AbstractWall.time_scale`, e.g. a sinusoid's
# `period / 2π`): the starting grid has a panel at most every two time scales; and at most
# every eight natural periods `2π / |λ|` of the plant's fastest mode (`λ` the eigenvalues of
# `A`), where `Σ`'s transients from `cov0` or from rest live.
_TIME_SCALES_PER_PANEL = 2.0
_PLANT_PERIODS_PER_PANEL = 8.0


def quadrature_stats(grid: SharedGrid) -> dict:
    num_panels, num_nodes = grid.nodes.shape
    return {"quadrature_panels": jnp.asarray(num_panels),
            "quadrature_nodes": jnp.asarray(num_panels * num_nodes)}


def check_quadrature_options(num_panels, nodes_per_panel, grading, *, time_invariant,
                             from_rest):
    """Validates the quadrature options; returns `(num_panels, nodes_per_panel, grading)`
    with the defaults filled in (`num_panels=None` stays `None`: chosen from the problem,
    `initial_num_panels`). Default grading: `"dyadic"` from rest (`cov0=None`) for a
    time-invariant plant (three runs of equal panels that share their node offsets, see
    `panel_fractions`), `1` from a given `cov0` (equal panels), and `1.5` for a
    time-varying plant (its nodes are save times of one ODE solve, nothing to share)."""
    nodes_per_panel = DEFAULT_NODES_PER_PANEL if nodes_per_panel is None else nodes_per_panel
    for name, val, lo, hi in (("num_panels", num_panels, 1, 100_000),
                              ("nodes_per_panel", nodes_per_panel, 1, MAX_GAUSS_NODES)):
        if val is None:
            continue
        if (isinstance(val, bool) or not isinstance(val, (int, np.integer))
                or not lo <= val <= hi):
            raise ValueError(f"`{name}` must be an integer in [{lo}, {hi}], got {val!r}")
    if grading is None:
        grading = ("dyadic" if from_rest else 1.0) if time_invariant else 1.5
    num_panels = None if num_panels is None else int(num_panels)
    if grading == "dyadic":
        return num_panels, int(nodes_per_panel), "dyadic"
    if (isinstance(grading, bool) or not isinstance(grading, (int, float))
            or not 1.0 <= grading <= 4.0):
        raise ValueError(f"`grading` must be 'dyadic' or a number in [1, 4], got {grading!r}")
    return num_panels, int(nodes_per_panel), float(grading)


def check_max_panels(max_steps) -> int:
    if (isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer))
            or max_steps < 1):
        raise ValueError(f"`max_steps` must be a positive integer (the most panels the "
                         f"quadrature engine may refine to), got {max_steps!r}")
    return int(max_steps)


def panel_limit(max_steps: int, grading) -> int:
    """The most panels `P` to ask of `panel_fractions` so that the grid (the dyadic start
    splits the first quarter: `P + ⌈P/4⌉ + 2⌈P/8⌉` panels) has at most `max_steps`."""
    if grading != "dyadic":
        return max_steps
    total = lambda p: p + -(-p // 4) + 2 * -(-p // 8)  # noqa: E731
    p = max(1, (2 * max_steps) // 3)
    while p > 1 and total(p) > max_steps:
        p -= 1
    while total(p + 1) <= max_steps:
        p += 1
    return p


def corridor_time_scale(corridor):
    """The shortest `time_scale` of a corridor's walls (an array, possibly traced), or `None`
    when no wall has one."""
    scales = [s for s in (corridor.lower.time_scale(), corridor.upper.time_scale())
              if s is not None]
    return None if not scales else jnp.min(jnp.stack([jnp.asarray(s) for s in scales]))


def initial_num_panels(problem: Problem, wall_time_scale=None, *, max_panels: int) -> int:
    """The starting grid from the problem: `DEFAULT_NUM_PANELS`, or more where the horizon
    is long against the walls' time scale (`wall_time_scale`, concrete, or `None`: a panel
    at most every two) or the plant's fastest natural period (a panel at most every eight),
    as a power-of-two multiple of the default (so compiled programs are shared between
    problems that need similar grids), at most `max_panels`."""
    if not is_concrete(problem.t0, problem.t1):
        return min(DEFAULT_NUM_PANELS, max_panels)
    span = float(np.asarray(problem.t1 - problem.t0))
    panels = DEFAULT_NUM_PANELS
    if wall_time_scale is not None and is_concrete(wall_time_scale):
        scale = float(np.asarray(wall_time_scale))
        if np.isfinite(scale) and scale > 0:
            panels = max(panels, math.ceil(span / (_TIME_SCALES_PER_PANEL * scale)))
    A = problem.system.A(problem.t0)
    if closed_form_applies(problem.system) and is_concrete(A):
        rate = float(np.max(np.abs(np.linalg.eigvals(np.asarray(A, np.float64)))))
        if np.isfinite(rate) and rate > 0:
            period = 2 * np.pi / rate
            panels = max(panels, math.ceil(span / (_PLANT_PERIODS_PER_PANEL * period)))
    return max(1, min(_power_of_two_multiple(panels), max_panels))


def panels_for_tolerance(num_panels: int, rtol, atol, dtype, nodes_per_panel: int, *,
                         max_panels: int) -> int:
    """More starting panels for tolerances tighter than the defaults: the Gauss rule's error
    falls like `h^{2K}`, so `(default / asked)^{1/2K}` times the panels."""
    rtol0, atol0 = default_tolerances(dtype, kind="p_hit")
    ratio = min(rtol0 / rtol if rtol > 0 else np.inf, atol0 / atol if atol > 0 else np.inf)
    if ratio <= 1.0 or not np.isfinite(ratio):
        return num_panels
    wanted = math.ceil(num_panels * ratio ** (1.0 / (2 * nodes_per_panel)))
    return max(1, min(_power_of_two_multiple(wanted), max_panels))


def _power_of_two_multiple(n: int) -> int:
    """The smallest `DEFAULT_NUM_PANELS · 2^j ≥ n` (or `n` itself when below the default)."""
    if n <= DEFAULT_NUM_PANELS:
        return int(n)
    return DEFAULT_NUM_PANELS * 2 ** math.ceil(math.log2(n / DEFAULT_NUM_PANELS))


def shared_panel_ends(hazard, state, t0, jumps, dtype):
    """The times every candidate's panels end at, `(J,)` or `None`: the corridor's shared jump
    times and the hazard's kinks (`AbstractKinkedHazard.kinks`, e.g. the edges of a memory
    window sliding in from `t0`), so no panel straddles a jump of the hazard or of its
    derivative and the Gauss-Kronrod pair keeps its order."""
    kinks = hazard.kinks(state, t0) if isinstance(hazard, AbstractKinkedHazard) else None
    parts = [x.astype(dtype) for x in (jumps, kinks) if x is not None and x.shape[0]]
    return jnp.concatenate(parts) if parts else None


def p_hit_error(log_rel, lambda_error, rtol, atol):
    """`(estimate, excess)`: the error estimate of `P_hit`, `P_a · err(Λ)` (same shape as
    `log_rel`), and its largest ratio to `atol + rtol · P_hit` (`≤ 1`: within tolerance).
    Not differentiated (it steers the grid, it is not part of the answer)."""
    log_rel, lambda_error = jax.lax.stop_gradient((log_rel, lambda_error))
    estimate = jnp.exp(log_rel) * lambda_error
    tolerance = atol + rtol * -jnp.expm1(log_rel)
    ratio = jnp.where(estimate > 0, estimate / jnp.where(tolerance > 0, tolerance, 1.0), 0.0)
    ratio = jnp.where((estimate > 0) & ~(tolerance > 0), jnp.inf, ratio)
    return estimate, jnp.max(jnp.where(jnp.isnan(ratio), jnp.inf, ratio))


def vouch(log_rel, result, excess, *, num_panels, max_steps, enforce, throw):
    """The contract for a miss inside the compiled program. `enforce` (the grid cannot be
    refined: traced inputs, or the last refinement) with `throw`: an `eqx.error_if` that says
    what to change; otherwise `result` becomes `RESULTS.quadrature_tolerance_not_met` where
    the estimate misses."""
    within = excess <= 1.0
    if enforce and throw:
        log_rel = eqx.error_if(log_rel, ~within, miss_message(num_panels, max_steps))
    result = RESULTS.where(within, RESULTS.promote(result),
                           RESULTS.quadrature_tolerance_not_met)
    return log_rel, result


def miss_message(num_panels, max_steps) -> str:
    return (f"the quadrature engine's error estimate of P_hit exceeds `atol + rtol * P_hit` "
            f"with {num_panels} panels (`max_steps={max_steps}` panels at most). Pass "
            f"concrete inputs (outside `jit`, the engine refines by itself), raise "
            f"`num_panels` or `max_steps`, loosen `rtol`/`atol`, or use `engine='joint'`; "
            f"`throw=False` returns the answer with `solution.result` set instead")


def refine(solve, num_panels: int, *, max_panels: int, nodes_per_panel: int, throw: bool):
    """Calls `solve(num_panels, enforce)` (a compiled solve returning the solution and the
    concrete excess ratio, `≤ 1` within tolerance), with more panels while the estimate
    misses, up to `max_panels`. The number of panels grows by a power of two chosen from the
    excess and the rule's order (the Gauss rule's error falls like `h^{2K}`), at least 2×
    and at most 16× per step. The last allowed grid, or the one where refining stopped
    paying (the estimate fell less than 4×: a hazard not smooth at that resolution),
    enforces the contract (`vouch`)."""
    order = 2 * nodes_per_panel
    previous = np.inf
    while True:
        last = num_panels >= max_panels
        solution, excess = solve(num_panels, last)
        excess = float(excess)
        if excess <= 1.0 or last:
            return solution
        if excess > previous / 4:
            # Refining did not pay (a smooth integrand's estimate falls like h^{2K}): the
            # hazard is not smooth at this resolution, and more panels would only cost.
            # This grid answers, with the contract enforced.
            return solve(num_panels, True)[0]
        previous = excess
        factor = min(16.0, max(2.0, 1.25 * excess ** (1.0 / order))) if np.isfinite(
            excess) else 16.0
        num_panels = min(max_panels, num_panels * 2 ** math.ceil(math.log2(factor)))


@eqx.filter_jit
def solve_single(problem: Problem, hazard, *, num_panels, nodes_per_panel, grading,
                 covariance, solver, cov_rtol, cov_atol, rtol, atol, max_steps, enforce,
                 throw, base_grid=None):
    """The quadrature engine for one corridor (`first_excursion(engine="quadrature")`): the
    shared grid and `candidate`, every jump time of the corridor a panel end. Returns the
    solution and the excess of the error estimate over the tolerance (`p_hit_error`)."""
    # The corridor's checks (its walls are usually traced: the parameters being optimised)
    # go on the result, as for each candidate of the batch, not on `t1`, `ts`, `cov0`: what
    # depends only on the plant and the times (`Σ` at the nodes, the report weights) then
    # stays a constant of the compiled program when those are, and XLA folds it.
    corridor = problem.corridor
    assert corridor is not None  # one corridor (make_problem)
    problem = check_problem(problem.replace(corridor=None)).replace(corridor=corridor)
    system, ts, dtype = problem.system, problem.ts, problem.dtype
    state = hazard.init(system)
    ends = shared_panel_ends(hazard, state, problem.t0, corridor.jump_times(), dtype)
    grid, result, stats = make_grid(problem, ends,
                                    base=base_grid, num_panels=num_panels,
                                    nodes_per_panel=nodes_per_panel,
                                    grading=grading, covariance=covariance, solver=solver,
                                    rtol=cov_rtol, atol=cov_atol, max_steps=4096, throw=throw,
                                    shared_mean=problem.has_mean)
    log_rel, mean_y, lambda_error, valid = candidate(
        corridor, own_jumps=None, problem=problem, hazard=hazard, state=state, grid=grid,
        samples=check_samples(problem))
    estimate, excess = p_hit_error(log_rel, lambda_error, rtol, atol)
    log_rel, result = vouch(log_rel, result, excess, num_panels=grid.nodes.shape[0],
                            max_steps=max_steps, enforce=enforce, throw=throw)
    result = mark_invalid(result, both_hold(problem.valid, valid))
    stats = dict(stats, **quadrature_stats(grid), error_estimate=estimate)
    stats.setdefault("num_steps", stats["quadrature_panels"])
    solution = make_solution(system.C, ts, log_rel, interpolate(grid, ts), stats, result,
                             mean_y=mean_y)
    return solution, excess


def first_excursion_quadrature(problem: Problem, hazard, *, num_panels, nodes_per_panel,
                               rtol, atol, max_steps, throw, from_rest):
    """`first_excursion(engine="quadrature")`: options checked, the starting grid chosen from
    the problem, refined on concrete inputs (`refine`), the contract enforced otherwise."""
    system = problem.system
    closed_form = closed_form_applies(system)
    num_panels, nodes_per_panel, grading = check_quadrature_options(
        num_panels, nodes_per_panel, None, time_invariant=closed_form,
        from_rest=from_rest)
    max_steps = check_max_panels(max_steps)
    max_panels = panel_limit(max_steps, grading)
    covariance = "closed_form" if closed_form else "ode"
    cov_rtol, cov_atol = default_tolerances(problem.dtype, kind="covariance")
    rtol, atol = default_tolerances(problem.dtype, rtol, atol, kind="p_hit")
    corridor = problem.corridor
    assert corridor is not None
    if num_panels is None:
        scale = corridor_time_scale(corridor)
        num_panels = initial_num_panels(problem, scale, max_panels=max_panels)
        num_panels = panels_for_tolerance(num_panels, rtol, atol, problem.dtype,
                                          nodes_per_panel, max_panels=max_panels)
    num_panels = min(num_panels, max_panels)
    concrete = is_concrete(*jax.tree.leaves(problem))

    def solve(panels, enforce):
        base = constant_base_grid(problem, covariance=covariance, num_panels=panels,
                                  nodes_per_panel=nodes_per_panel, grading=grading,
                                  shared_mean=problem.has_mean)
        return solve_single(problem, hazard, num_panels=panels,
                            nodes_per_panel=nodes_per_panel, grading=grading,
                            covariance=covariance, solver=_covariance_solver(),
                            cov_rtol=cov_rtol, cov_atol=cov_atol, rtol=rtol, atol=atol,
                            max_steps=max_steps, enforce=enforce, throw=throw,
                            base_grid=base)

    if not concrete:
        return solve(num_panels, True)[0]
    return refine(solve, num_panels, max_panels=max_panels, nodes_per_panel=nodes_per_panel,
                  throw=throw)


def _covariance_solver():
    return diffrax.Tsit5()
