"""First excursion of a two-channel output from a region: the joint engine (one diffrax
vector field for `Σ` and `Λ / HAZARD_SCALE`, as the scalar joint engine) and the quadrature
engine (`Σ` at the nodes of Gauss-Kronrod panels, the hazard vmapped over them), for one
region (`first_excursion`) or many sharing `Σ` (`first_excursion_batch`).

`log P_a(t) = log P(y ∈ F(t0)) + Σ_jumps log(jump factor) − Λ(t)`, the same assembly as for a
corridor (`fxjax._solution.log_reliability_from_parts`).
"""

from __future__ import annotations

from typing import cast

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from ._compile import LOOP_OPTIONS, filter_jit_on_cpu
from ._hazards import AbstractHazard
from ._region import AbstractRegion, region_checks
from ._region_hazard import (
    RegionHazard,
    hazard_at,
    log_jump_factor,
    log_prob_in_region,
    resolve_region_hazard,
)
from ._solution import (
    FirstExcursionSolution,
    _promote as promote_result,
    log_reliability_from_parts,
)
from ._system import LinearSystem, covariance_rhs
from ._validation import (
    Problem,
    check_choice,
    check_problem,
    check_samples,
    default_tolerances,
    is_concrete,
    make_problem,
    require_all,
)

# As the scalar joint engine: `Λ` is carried as `Λ / HAZARD_SCALE` (atol on P_hit of ~1e-9
# and below keeps its relative accuracy).
HAZARD_SCALE = 1e-4


def make_region_problem(system, region, t0, t1, ts, cov0, mean0=None, drift_ok=False
                        ) -> Problem:
    """The front door for a region: a two-channel `system`, an `AbstractRegion`, and the
    checks of `make_problem` on times and `cov0`; `t_on` within `[t0, t1]` when concrete."""
    if not isinstance(system, LinearSystem):
        raise TypeError(f"`system` must be a fxjax.LinearSystem, got {type(system).__name__}")
    if region is not None and not isinstance(region, AbstractRegion):
        raise TypeError("a two-channel output (`C` of shape (2, q)) is tracked against a "
                        "region (fxjax.ConvexPolygon, fxjax.PiecewiseRegion), got "
                        f"{type(region).__name__}")
    if system.C.ndim != 2:
        raise ValueError("a region bounds a two-channel output: the system's `C` must have "
                         f"shape (2, q), got {system.C.shape} (a scalar output takes a "
                         "fxjax.Corridor)")
    if mean0 is not None or (system.has_drift and not drift_ok):
        raise ValueError("a drift or `mean0` is not supported with a region (the zero-mean "
                         "plant only)")
    problem = make_problem(system, None, t0, t1, ts, cov0, None)
    if region is not None and region.t_on is not None and is_concrete(
            region.t_on, problem.t0, problem.t1):
        t_on = float(np.asarray(region.t_on))
        if not float(np.asarray(problem.t0)) <= t_on <= float(np.asarray(problem.t1)):
            raise ValueError(f"`t_on` = {t_on} must lie in [t0, t1]")
    return problem


def check_region(problem: Problem, region: AbstractRegion, token):
    """The traced checks of a region (convex, counter-clockwise, the origin inside at
    `t_on`, `t_on` in the horizon), attached to `token`."""
    samples = check_samples(problem)
    checks = region_checks(region, samples, problem.t0)
    if region.t_on is not None:
        checks.append(((region.t_on >= problem.t0) & (region.t_on <= problem.t1),
                       "`t_on` must lie in [t0, t1]"))
    return require_all(token, checks)


def _output_cov(C, covs):
    covs = 0.5 * (covs + jnp.swapaxes(covs, -1, -2))
    return jnp.einsum("ri,...ij,sj->...rs", C, covs, C)


def region_log_reliability(problem, region, hazard, cum_hazard, jumps, cov_jumps):
    """`log P_a` at `ts` from `Λ` at `ts` and `Σ` at the (clipped) jump times: the start
    `P(y ∈ F(t0))` (where on), the jump factors, the hazard."""
    dtype = problem.dtype
    C = problem.system.C.astype(dtype)
    ts, t0 = problem.ts, problem.t0
    if jumps.shape[0]:
        S_jumps = _output_cov(C, cov_jumps)
        log_factors = jax.vmap(lambda t, S: log_jump_factor(hazard, region, t, S))(
            jumps, S_jumps).astype(dtype)
    else:
        log_factors = jnp.zeros((0,), dtype)
    S0 = _output_cov(C, problem.cov0)
    v0, _ = region.vertices_at(t0)
    log_n0 = jnp.where(region.is_on(t0), log_prob_in_region(v0, S0, hazard), 0.0)
    return log_reliability_from_parts(ts, t0, log_n0, jumps, log_factors, cum_hazard)


def region_solution(problem, log_rel, covs, stats, result) -> FirstExcursionSolution:
    """The solution from `log P_a` and `Σ` at `ts` (`cov_y` `(..., times, 2, 2)`)."""
    C = problem.system.C.astype(problem.dtype)
    covs = 0.5 * (covs + jnp.swapaxes(covs, -1, -2))
    cov_y = _output_cov(C, covs)
    shape = log_rel.shape
    return FirstExcursionSolution(
        ts=jnp.broadcast_to(problem.ts, shape), log_reliability=log_rel,
        cov_y=jnp.broadcast_to(cov_y, shape + (2, 2)), cov=covs, stats=stats,
        result=promote_result(result), mean_y=jnp.zeros(shape + (2,), problem.dtype))


# --------------------------------------------------------------------------------------
# The joint engine
# --------------------------------------------------------------------------------------


def _vector_field(t, y, args):
    system, region, hazard = args
    cov, _ = y
    dcov = covariance_rhs(system.A(t), system.G(t), cov).astype(cov.dtype)
    rate = hazard_at(hazard, system, region, t, cov)
    return dcov, (rate / HAZARD_SCALE).astype(cov.dtype)


@filter_jit_on_cpu(LOOP_OPTIONS)
def _solve_joint(problem: Problem, region: AbstractRegion, hazard: RegionHazard, *,
                 solver, rtol, atol, stepsize_controller, adjoint, max_steps, dt0, throw
                 ) -> FirstExcursionSolution:
    problem = check_problem(problem)
    t1 = check_region(problem, region, problem.t1)
    problem = problem.replace(t1=t1)
    t0, ts, cov0, dtype = problem.t0, problem.ts, problem.cov0, problem.dtype
    jumps = jnp.sort(region.jump_times().astype(dtype))
    jumps_in = jnp.clip(jumps, t0, t1)
    has_jumps = jumps.shape[0] > 0
    controller = (diffrax.PIDController(rtol=rtol, atol=atol) if stepsize_controller is None
                  else stepsize_controller)
    if has_jumps and not isinstance(controller, diffrax.ClipStepSizeController):
        controller = diffrax.ClipStepSizeController(
            cast(diffrax.AbstractAdaptiveStepSizeController, controller), jump_ts=jumps_in)
    if has_jumps:
        saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(ts=jumps_in)])
    else:
        saveat = diffrax.SaveAt(ts=ts)
    y0 = (cov0, jnp.zeros((), dtype))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_vector_field), solver, t0, t1, dt0, y0,
        args=(problem.system, region, hazard), saveat=saveat, stepsize_controller=controller,
        adjoint=adjoint, max_steps=max_steps, throw=throw)
    assert sol.ys is not None
    if has_jumps:
        (covs, lam), (cov_jumps, _) = sol.ys
    else:
        (covs, lam), cov_jumps = sol.ys, None
    log_rel = region_log_reliability(problem, region, hazard, lam * HAZARD_SCALE, jumps,
                                     cov_jumps)
    return region_solution(problem, log_rel, covs, sol.stats, sol.result)


def region_first_excursion(
    system: LinearSystem,
    region: AbstractRegion,
    t0,
    t1,
    *,
    ts,
    cov0=None,
    mean0=None,
    method: str | RegionHazard | AbstractHazard = "rice",
    solver=None,
    rtol=None,
    atol=None,
    stepsize_controller=None,
    adjoint=None,
    max_steps: int = 4096,
    dt0=None,
    throw: bool = True,
    engine: str = "auto",
    num_panels: int | None = None,
    nodes_per_panel: int | None = None,
) -> FirstExcursionSolution:
    """`first_excursion` for a region (see its docstring): `method` is `"rice"` (or a
    `RegionHazard`; `"paper"`, the 1-D default, is taken to mean the same flux), `engine`
    `"joint"`, `"quadrature"` (Gauss-Kronrod panels with an error estimate, the scalar
    engine's contract) or `"auto"` (`"quadrature"` for a time-invariant plant when no option
    of the joint solve alone is given, else `"joint"`)."""
    problem = make_region_problem(system, region, t0, t1, ts, cov0, mean0)
    hazard = resolve_region_hazard("rice" if method == "paper" else method)
    check_choice("engine", engine, ("auto", "quadrature", "joint"))
    joint_options = {"solver": solver, "stepsize_controller": stepsize_controller,
                     "adjoint": adjoint, "dt0": dt0}
    given = sorted(k for k, v in joint_options.items() if v is not None)
    if engine == "auto":
        engine = "quadrature" if system.time_invariant and not given else "joint"
    if engine == "quadrature":
        if given:
            raise ValueError(f"{given} are options of the joint solve, not of "
                             "`engine='quadrature'` (use `num_panels`, `nodes_per_panel`, "
                             "`rtol`, `atol`, `max_steps`)")
        from ._region_quadrature import solve_region_quadrature

        return solve_region_quadrature(problem, region, hazard, num_panels=num_panels,
                                       nodes_per_panel=nodes_per_panel, rtol=rtol, atol=atol,
                                       max_steps=max_steps, throw=throw,
                                       from_rest=cov0 is None)
    if num_panels is not None or nodes_per_panel is not None:
        raise ValueError("`num_panels` and `nodes_per_panel` are options of "
                         "`engine='quadrature'`, not of the joint solve")
    if stepsize_controller is not None and (rtol is not None or atol is not None):
        raise ValueError("`rtol`/`atol` would be ignored: the given `stepsize_controller` "
                         "carries its own tolerances")
    rtol, atol = default_tolerances(problem.dtype, rtol, atol)
    solver = diffrax.Dopri8() if solver is None else solver
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    return _solve_joint(problem, region, hazard, solver=solver, rtol=rtol, atol=atol,
                        stepsize_controller=stepsize_controller, adjoint=adjoint,
                        max_steps=max_steps, dt0=dt0, throw=throw)

