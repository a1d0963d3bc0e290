"""`first_excursion`: the covariance Riccati equation and the log-survival of Eq. (1),
integrated together as one jit-compiled diffrax vector field.

Beyond the paper, a known drift `dx = (A x + b) dt + G dw` or an initial mean `m(t0)` adds
the mean `m' = A m + b` to the same vector field: the output is Gaussian with mean
`m_y = C m`, and the first-excursion problem is the zero-mean one against the walls
`d - m_y` moving at `ḋ - ṁ_y`, `ṁ_y = C (A m + b)` (`fxjax._corridor.fluctuation_walls`).
`Σ` does not change. Without a drift or `mean0` the state carries no mean at all."""

from __future__ import annotations

from typing import Literal, cast

import diffrax
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._compile import LOOP_OPTIONS, filter_jit_on_cpu
from ._corridor import Corridor, fluctuation_walls, log_jump_factor, log_prob_inside_walls
from ._hazards import AbstractHazard, AbstractKinkedHazard, hazard_rate, resolve_hazard
from ._quadrature._engine import first_excursion_quadrature
from ._region import AbstractRegion
from ._region_engine import region_first_excursion
from ._solution import (
    FirstExcursionSolution,
    log_reliability_from_parts,
    make_solution,
    mark_invalid,
)
from ._system import LinearSystem, covariance_rhs, mean_rhs
from ._validation import Problem, check_problem, default_tolerances, make_problem

# The cumulative hazard is carried as `Λ / HAZARD_SCALE`: its absolute tolerance is then
# `atol · HAZARD_SCALE`, so that P_hit of 1e-9 and below keeps its relative accuracy while
# `rtol` governs large values.
HAZARD_SCALE = 1e-4


def _vector_field(t, y, args):
    """`(Σ', Λ' / HAZARD_SCALE)`: the Riccati equation and the hazard of Eq. (1); with a
    mean, `(Σ', m', Λ' / HAZARD_SCALE)` and the hazard against the shifted walls."""
    system, corridor, hazard, state, t0 = args
    A = system.A(t)
    G = system.G(t)
    if len(y) == 3:
        cov, mean, _ = y
        dmean = mean_rhs(A, system.drift_at(t), mean).astype(mean.dtype)
        mean_y, mean_y_rate = system.C @ mean, system.C @ dmean  # ẏ = C (A x + b): C G = 0
    else:
        cov, _ = y
        mean_y = mean_y_rate = None
    dcov = covariance_rhs(A, G, cov).astype(cov.dtype)
    rate = hazard_rate(hazard, state, system, corridor, t, cov, dtype=cov.dtype,
                       mean_y=mean_y, mean_y_rate=mean_y_rate, t0=t0)
    drate = (rate / HAZARD_SCALE).astype(cov.dtype)
    return (dcov, drate) if mean_y is None else (dcov, dmean, drate)


def first_excursion(
    system: LinearSystem,
    corridor: Corridor,
    t0: Float[ArrayLike, ""],
    t1: Float[ArrayLike, ""],
    *,
    ts: Float[ArrayLike, " times"],
    cov0: Float[ArrayLike, "q q"] | None = None,
    mean0: Float[ArrayLike, " q"] | None = None,
    method: str | AbstractHazard = "paper",
    solver: diffrax.AbstractSolver | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    max_steps: int = 4096,
    dt0: float | Float[Array, ""] | None = None,
    throw: bool = True,
    engine: Literal["auto", "quadrature", "joint"] = "auto",
    num_panels: int | None = None,
    nodes_per_panel: int | None = None,
) -> FirstExcursionSolution:
    """Probability that `y = C x` has left `d_L(t) < y < d_U(t)` by each time in `ts`.

    `log P_a(t) = log n(t_on) - Λ(t)` with `Λ = ∫ C dt` the cumulative hazard of Eq. (1)
    (paper, Eq. 1 and Remark 1), `P_hit = -expm1(log P_a)`, by one of two engines:

    - `"joint"`: integrates `Σ' = AΣ + ΣAᵀ + GGᵀ` and `Λ' = C(t)` together in one adaptive
      diffrax vector field (the reference; any plant).
    - `"quadrature"`: the engine of `first_excursion_batch` for this one corridor: `Σ` in
      closed form at the nodes of Gauss-Kronrod panels (a few runs of equal widths, so a
      handful of Van Loan exponentials serve every node), the hazard evaluated at every node
      in one vectorised call, `Λ` by the Kronrod weights; every jump time of the corridor is
      a panel end, and from rest (`cov0=None`) the first quarter of the horizon has halved
      and quartered panels. The embedded Gauss rule gives an error estimate of `P_hit`
      (`stats["error_estimate"]`) that must meet `atol + rtol · P_hit` at every report
      time: on concrete inputs the engine refines the grid until it does (up to `max_steps`
      panels); under `jit`, where the grid cannot change, `throw=True` raises and
      `throw=False` sets `result` to `RESULTS.quadrature_tolerance_not_met`.
    - `"auto"` (default): `"quadrature"` for a time-invariant plant without drift or
      `mean0` when no option of the joint solve alone (`solver`, `stepsize_controller`,
      `adjoint`, `dt0`) is given, else `"joint"`. `stats` say which ran: the quadrature
      reports `quadrature_panels`, `quadrature_nodes`, `error_estimate` (and `num_steps`,
      the panels).

    **Arguments:**

    - `system`: the `LinearSystem`.
    - `corridor`: the `Corridor` (walls, switch-on `t_on`, removal times); for a
      two-channel output (`C` of shape `(2, q)`), a region instead: a `fxjax.ConvexPolygon`
      or `fxjax.PiecewiseRegion`, with the flux hazard `"rice"` through its moving edges,
      `P(y ∈ F(t_on))` at switch-on and `P(y ∈ F⁻ ∩ F⁺) / P(y ∈ F⁻)` at a jump; both engines
      and the options above apply (not `mean0` or a drift; the quadrature engine starts
      from half the scalar engine's panels; `cov_y` is `(times, 2, 2)`; see `docs/regions.md`).
    - `t0`, `t1`: the solve interval; the plant starts at `t0` with `Σ(t0) = cov0`.
    - `ts`: `(times,)` non-decreasing times in `[t0, t1]` at which to report.
    - `cov0`: `(q, q)` initial state covariance (default zero, the paper's examples).
    - `mean0`: `(q,)` initial state mean `m(t0)` (default zero). With it or a `drift` on the
      system, the mean `m' = A m + b` joins the vector field and the walls are those of the
      zero-mean fluctuation, `d - m_y` (beyond the paper; `solution.mean_y` reports `m_y`).
      The shifted walls move at `ḋ - ṁ_y`: where the mean moves fast against the velocity
      spread (e.g. a strong push carrying the mean across a wall), use `method="rice"`;
      `"paper"` is first order in the wall speed (see `docs/drift.md`).
    - `method`: `"paper"` (Eq. 1 as published), `"rice"` (exact moving-wall flux), any name
      registered with `fxjax.register_hazard`, or an `AbstractHazard` instance.
    - `solver`: a diffrax solver (default `diffrax.Dopri8()`: the hazard is smooth between
      jumps, so a high order takes few steps; about 30 on Example 1 at the defaults).
    - `rtol`, `atol`: the accuracy asked of `P_hit`, `atol + rtol · P_hit`, in both engines;
      by default `1e-7`, `1e-10` in float64 and `1e-5`, `1e-8` in float32. The joint engine
      gives them to its `diffrax.PIDController` (a local error per step on `Σ` and on the
      cumulative hazard `Λ ≈ P_hit`, whose absolute tolerance is `atol · 1e-4`); the
      quadrature engine holds its error estimate of `P_hit` to them at every report time.
      Refused with a `stepsize_controller`, which carries its own.
    - `stepsize_controller`: replaces the default controller. Switch-on, removal and wall
      jump times are always given to it as `jump_ts` (wrapped in a
      `diffrax.ClipStepSizeController`).
    - `adjoint`: a diffrax adjoint (default `RecursiveCheckpointAdjoint`, reverse mode).
    - `max_steps`: the most steps of the joint solve, or panels of the quadrature engine
      (default 4096).
    - `dt0`: as in `diffrax.diffeqsolve` (joint engine).
    - `throw`: on a failure (the joint solve's, a quadrature estimate that misses on the
      final grid, or a value check of traced inputs), `True` raises and `False` reports it in
      `solution.result` (`RESULTS.invalid_input` for a failed check).
    - `engine`: `"auto"`, `"quadrature"` or `"joint"` (above).
    - `num_panels`, `nodes_per_panel`: of the quadrature engine: the starting panels
      (default 16, 24 after the dyadic start from rest, or more where a wall has a short
      `time_scale`) and the Gauss order `K` of its `K`/`2K+1` Gauss-Kronrod pair (default
      7, 1 to 16).

    **Returns:** a `FirstExcursionSolution` at `ts`.

    **Raises:** `TypeError` / `ValueError` naming the argument for wrong types, shapes or
    (concrete) values: `C G ≠ 0`, NaN/inf in `A` or `G`, `d_L ≥ d_U`, `t1 ≤ t0`, `ts` outside
    `[t0, t1]` or decreasing, `t_on` outside the horizon, a non-symmetric, indefinite or NaN
    `cov0`, an unknown `method`; the same conditions on traced values as an `eqx.error_if`
    runtime error, or with `throw=False` as `RESULTS.invalid_input` in `solution.result`
    (no runtime error: the compiled program then has no host callback, which JAX's
    persistent compilation cache needs).

    At every jump of the walls (switch-on at `t_on`, a `PiecewiseWall` break, removal) the
    survival probability is multiplied by the truncated-Gaussian jump factor
    (`fxjax.PiecewiseWall`). Jump times are `jump_ts` of the step-size controller, so steps
    end on them and gradients include their motion (checked against central differences).
    Works in the dtype of the system's arrays; float64 is recommended on CPU.
    """
    if isinstance(corridor, AbstractRegion):  # a two-channel output and a polygon
        return region_first_excursion(
            system, corridor, t0, t1, ts=ts, cov0=cov0, mean0=mean0, method=method,
            solver=solver, rtol=rtol, atol=atol, stepsize_controller=stepsize_controller,
            adjoint=adjoint, max_steps=max_steps, dt0=dt0, throw=throw, engine=engine,
            num_panels=num_panels, nodes_per_panel=nodes_per_panel)
    problem = make_problem(system, corridor, t0, t1, ts, cov0, mean0).replace(throw=throw)
    hazard = resolve_hazard(method)
    if engine not in ("auto", "quadrature", "joint"):
        raise ValueError(f"`engine` must be 'auto', 'quadrature' or 'joint', got {engine!r}")
    joint_options = {"solver": solver, "stepsize_controller": stepsize_controller,
                     "adjoint": adjoint, "dt0": dt0}
    given = sorted(k for k, v in joint_options.items() if v is not None)
    if engine == "auto":
        quadrature_fits = system.time_invariant and not problem.has_mean and not given
        engine = "quadrature" if quadrature_fits else "joint"
    if engine == "quadrature":
        if given:
            raise ValueError(f"{given} are options of the joint solve, not of "
                             "`engine='quadrature'` (use `num_panels`, `nodes_per_panel`, "
                             "`rtol`, `atol`, `max_steps`)")
        return first_excursion_quadrature(problem, hazard, num_panels=num_panels,
                                          nodes_per_panel=nodes_per_panel, rtol=rtol,
                                          atol=atol, max_steps=max_steps, throw=throw,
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
    return _solve(problem, hazard, solver=solver, rtol=rtol, atol=atol,
                  stepsize_controller=stepsize_controller, adjoint=adjoint,
                  max_steps=max_steps, dt0=dt0, throw=throw)


@filter_jit_on_cpu(LOOP_OPTIONS)
def _solve(problem: Problem, hazard: AbstractHazard, *, solver: diffrax.AbstractSolver,
           rtol: float, atol: float,
           stepsize_controller: diffrax.AbstractStepSizeController | None,
           adjoint: diffrax.AbstractAdjoint, max_steps: int,
           dt0: float | Float[Array, ""] | None, throw: bool) -> FirstExcursionSolution:
    problem = check_problem(problem)
    system, corridor = problem.system, problem.corridor
    assert corridor is not None  # the joint engine always has one (make_problem)
    t0, t1, ts, cov0, dtype = problem.t0, problem.t1, problem.ts, problem.cov0, problem.dtype
    state = hazard.init(system)
    jumps = jnp.sort(corridor.jump_times().astype(dtype))  # raw: a jump past t1 never counts
    jumps_in = jnp.clip(jumps, t0, t1)
    has_jumps = jumps.shape[0] > 0
    if stepsize_controller is None:
        controller = diffrax.PIDController(rtol=rtol, atol=atol)
    else:
        controller = stepsize_controller
    # A hazard's kinks (known from its state and t0): step to them, do not search for them.
    kinks = hazard.kinks(state, t0) if isinstance(hazard, AbstractKinkedHazard) else None
    if kinks is not None and not (
            isinstance(controller, diffrax.AbstractAdaptiveStepSizeController)
            and not isinstance(controller, diffrax.ClipStepSizeController)):
        kinks = None  # a fixed step, or the caller's own clipping: theirs to choose
    if kinks is not None:
        kinks = jnp.sort(jnp.clip(kinks.astype(dtype), t0, t1))
    if (has_jumps or kinks is not None) and not isinstance(
            controller, diffrax.ClipStepSizeController):
        # (Jump times need an adaptive controller to clip; diffrax checks that.)
        controller = diffrax.ClipStepSizeController(
            cast(diffrax.AbstractAdaptiveStepSizeController, controller), step_ts=kinks,
            jump_ts=jumps_in if has_jumps else None)
    if has_jumps:
        saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts),
                                      diffrax.SubSaveAt(ts=jumps_in)])
    else:
        saveat = diffrax.SaveAt(ts=ts)
    zero = jnp.zeros((), dtype)
    y0 = (cov0, problem.mean_at_start(), zero) if problem.has_mean else (cov0, zero)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_vector_field), solver, t0, t1, dt0, y0,
        args=(system, corridor, hazard, state, t0), saveat=saveat, stepsize_controller=controller,
        adjoint=adjoint, max_steps=max_steps, throw=throw,
    )
    assert sol.ys is not None  # saved at `ts` (and the jump times)
    ys, ys_jumps = sol.ys if has_jumps else (sol.ys, None)
    if problem.has_mean:
        covs, means, cum_hazard = ys
        mean_y = means @ system.C
    else:
        (covs, cum_hazard), mean_y = ys, None
    cum_hazard = cum_hazard * HAZARD_SCALE
    if has_jumps:
        assert ys_jumps is not None
        cov_jumps = 0.5 * (ys_jumps[0] + jnp.swapaxes(ys_jumps[0], -1, -2))
        cov_y = jnp.einsum("i,jik,k->j", system.C, cov_jumps, system.C)
        mean_y_jumps = ys_jumps[1] @ system.C if problem.has_mean else None
        log_factors = jax.vmap(lambda t, v, m: log_jump_factor(corridor, t, v, m))(
            jumps_in, cov_y, mean_y_jumps).astype(dtype)
    else:
        log_factors = jnp.zeros((0,), dtype)
    mean_y0 = system.C @ problem.mean0 if problem.mean0 is not None else None
    walls0 = fluctuation_walls(corridor, t0, "right", mean_y0)
    log_n0 = log_prob_inside_walls(walls0, system.C @ cov0 @ system.C)
    log_rel = log_reliability_from_parts(ts, t0, log_n0, jumps, log_factors, cum_hazard)
    return make_solution(system.C, ts, log_rel, covs, sol.stats,
                         mark_invalid(sol.result, problem.valid), mean_y=mean_y)
