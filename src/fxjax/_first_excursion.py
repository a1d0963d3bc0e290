"""`first_excursion`: the covariance Riccati equation and the log-survival of Eq. (1),
integrated together as one jit-compiled diffrax vector field."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._corridor import Corridor
from ._hazard import AbstractHazard, hazard_rate, log_n_at, resolve_hazard
from ._solution import FirstExcursionSolution
from ._system import LinearSystem, check_system_values, covariance_rhs


def _concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _system_dtype(system: LinearSystem, cov0):
    """The working dtype: that of the system's array leaves (and `cov0`), not a guess."""
    leaves = [x for x in jax.tree_util.tree_leaves(system) if eqx.is_array(x)]
    dtypes = [x.dtype for x in leaves if jnp.issubdtype(x.dtype, jnp.inexact)]
    if cov0 is not None and hasattr(cov0, "dtype"):
        dtypes.append(cov0.dtype)
    dtype = jnp.result_type(*dtypes) if dtypes else jnp.result_type(float)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return dtype


def _as_array(x, dtype):
    """Python and numpy inputs stay numpy (cheap; the jitted solve takes them as arrays),
    JAX arrays and tracers stay JAX."""
    if isinstance(x, (jax.Array, jax.core.Tracer)):
        return jnp.asarray(x, dtype)
    return np.asarray(x, dtype)


def prepare_inputs(system, corridor, t0, t1, ts, cov0):
    """Trace-time validation and conversion shared by every solver entry point.

    Returns `(dtype, t0, t1, ts, cov0)` as arrays of the system's dtype."""
    if not isinstance(system, LinearSystem):
        raise TypeError(f"`system` must be a fxjax.LinearSystem, got {type(system).__name__}")
    if corridor is not None and not isinstance(corridor, Corridor):
        raise TypeError(f"`corridor` must be a fxjax.Corridor, got {type(corridor).__name__}")
    dtype = _system_dtype(system, cov0)
    q = system.num_states
    t0 = _as_array(t0, dtype)
    t1 = _as_array(t1, dtype)
    if t0.ndim != 0 or t1.ndim != 0:
        raise ValueError("`t0` and `t1` must be scalars")
    if ts is None:
        raise TypeError("`ts` (the times at which to report P_hit) is required")
    ts = _as_array(ts, dtype)
    if ts.ndim == 0:
        ts = ts[None]
    if ts.ndim != 1 or ts.shape[0] == 0:
        raise ValueError(f"`ts` must be a non-empty 1-D array of times, got shape {ts.shape}")
    if _concrete(t0, t1, ts):
        # One host transfer for all the concrete checks.
        t0_, t1_ = float(np.asarray(t0)), float(np.asarray(t1))
        ts_np = np.asarray(ts)
        if not (np.isfinite(t0_) and np.isfinite(t1_)):
            raise ValueError("`t0` and `t1` must be finite")
        if t1_ <= t0_:
            raise ValueError(f"need t1 > t0, got t0 = {t0_}, t1 = {t1_}")
        if np.any(np.diff(ts_np) < 0):
            raise ValueError("`ts` must be non-decreasing")
        if ts_np[0] < t0_ or ts_np[-1] > t1_:
            raise ValueError(f"`ts` must lie in [t0, t1] = [{t0_}, {t1_}]")
        if corridor is not None and corridor.t_on is not None and _concrete(corridor.t_on):
            t_on = float(np.asarray(corridor.t_on))
            if not t0_ <= t_on <= t1_:
                raise ValueError(f"`t_on` = {t_on} must lie in [t0, t1]")
    if cov0 is None:
        cov0 = np.zeros((q, q), dtype)
    else:
        cov0 = _as_array(cov0, dtype)
        if cov0.shape != (q, q):
            raise ValueError(f"`cov0` must have shape ({q}, {q}), got {cov0.shape}")
        if _concrete(cov0):
            c = np.asarray(cov0, dtype=np.float64)
            if not np.all(np.isfinite(c)):
                raise ValueError("`cov0` contains NaN or inf")
            scale = max(np.abs(c).max(), 1e-300)
            if np.abs(c - c.T).max() > 1e-6 * scale:
                raise ValueError("`cov0` must be symmetric")
            if np.linalg.eigvalsh(0.5 * (c + c.T)).min() < -1e-8 * scale:
                raise ValueError("`cov0` must be positive semi-definite")
    return dtype, t0, t1, ts, cov0


def check_values(system, corridor, t0, t1, ts, cov0, *, return_times=False):
    """Checks of traced values (`eqx.error_if`), returning `cov0` with them attached (and,
    with `return_times=True`, `(t1, ts, cov0)`: pass those on to the solver, so that these
    messages come before any the solver itself would raise on the same bad values)."""
    dtype = cov0.dtype
    t1, ts, cov0 = eqx.error_if((t1, ts, cov0), t1 <= t0, "need t1 > t0")
    t1, ts, cov0 = eqx.error_if((t1, ts, cov0),
                                jnp.any(jnp.diff(ts) < 0) | (ts[0] < t0) | (ts[-1] > t1),
                                "`ts` must be non-decreasing and lie in [t0, t1]")
    scale = jnp.maximum(jnp.max(jnp.abs(cov0)), jnp.finfo(dtype).tiny)
    sym = 0.5 * (cov0 + cov0.T)
    cov0 = eqx.error_if(cov0, ~jnp.all(jnp.isfinite(cov0)), "`cov0` contains NaN or inf")
    cov0 = eqx.error_if(cov0, jnp.max(jnp.abs(cov0 - cov0.T)) > 1e-6 * scale,
                        "`cov0` must be symmetric")
    cov0 = eqx.error_if(cov0, jnp.min(jnp.linalg.eigvalsh(sym)) < -1e-6 * scale,
                        "`cov0` must be positive semi-definite")
    samples = jnp.concatenate([jnp.linspace(t0, t1, 17, dtype=dtype), ts])
    cov0 = check_system_values(system, samples, cov0)
    if corridor is not None:
        walls = jax.vmap(corridor.walls_at)(samples)
        active = jnp.ones_like(samples, dtype=bool)
        if corridor.t_on is not None:
            active = samples >= corridor.t_on
        bad = active & (walls.lower >= walls.upper)
        cov0 = eqx.error_if(cov0, jnp.any(bad), "the corridor needs d_L(t) < d_U(t) while it "
                            "is on; it fails at some sampled time")
        cov0 = eqx.error_if(
            cov0, jnp.any(jnp.isnan(walls.lower) | jnp.isnan(walls.upper)),
            "a wall is NaN at some sampled time")
        if corridor.t_on is not None:
            cov0 = eqx.error_if(cov0, (corridor.t_on < t0) | (corridor.t_on > t1),
                                "`t_on` must lie in [t0, t1]")
    if return_times:
        return t1, ts, cov0
    return cov0


# The cumulative hazard is carried as `Λ / HAZARD_SCALE`: its absolute tolerance is then
# `atol · HAZARD_SCALE`, so that P_hit of 1e-9 and below keeps its relative accuracy while
# `rtol` governs large values.
HAZARD_SCALE = 1e-4


def _vector_field(t, state, args):
    system, corridor, hazard = args
    cov, _ = state
    A = system.A(t)
    G = system.G(t)
    dcov = covariance_rhs(A, G, cov).astype(cov.dtype)
    rate = hazard_rate(hazard, system, corridor, t, cov, dtype=cov.dtype)
    return dcov, (rate / HAZARD_SCALE).astype(cov.dtype)


def default_tolerances(dtype, rtol=None, atol=None):
    """`(rtol, atol)`: 1e-7, 1e-10 in float64 (P_hit to ~1e-8 on the paper's examples),
    1e-5, 1e-8 in float32."""
    single = jnp.finfo(dtype).bits <= 32
    if rtol is None:
        rtol = 1e-5 if single else 1e-7
    if atol is None:
        atol = 1e-8 if single else 1e-10
    return rtol, atol


def default_controller(rtol, atol, jump_ts):
    pid = diffrax.PIDController(rtol=rtol, atol=atol)
    if not jump_ts:
        return pid
    return diffrax.ClipStepSizeController(pid, jump_ts=jnp.stack(jump_ts))


def first_excursion(
    system: LinearSystem,
    corridor: Corridor,
    t0,
    t1,
    *,
    ts,
    cov0=None,
    method: str | AbstractHazard = "paper",
    solver: diffrax.AbstractSolver | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    max_steps: int = 4096,
    dt0=None,
    throw: bool = True,
) -> FirstExcursionSolution:
    """Probability that `y = C x` has left `d_L(t) < y < d_U(t)` by each time in `ts`.

    Integrates `Σ' = AΣ + ΣAᵀ + GGᵀ` and the cumulative hazard `Λ' = C(t)` together in one
    diffrax vector field; `log P_a(t) = log n(t_on) - Λ(t)` (paper, Eq. 1 and Remark 1),
    `P_hit = -expm1(log P_a)`.

    **Arguments:**

    - `system`: the `LinearSystem`.
    - `corridor`: the `Corridor` (walls, switch-on `t_on`, removal times).
    - `t0`, `t1`: the solve interval; the plant starts at `t0` with `Σ(t0) = cov0`.
    - `ts`: `(times,)` non-decreasing times in `[t0, t1]` at which to report.
    - `cov0`: `(q, q)` initial state covariance (default zero, the paper's examples).
    - `method`: `"paper"` (Eq. 1 as published), `"rice"` (exact moving-wall flux), any name
      registered with `fxjax.register_hazard`, or an `AbstractHazard` instance.
    - `solver`: a diffrax solver (default `diffrax.Dopri8()`: the hazard is smooth between
      jumps, so a high order takes few steps; about 30 on Example 1 at the defaults).
    - `rtol`, `atol`: tolerances of the default `diffrax.PIDController`; by default
      `1e-7`, `1e-10` in float64 and `1e-5`, `1e-8` in float32 (tighter than float32's
      resolution only costs steps).
    - `stepsize_controller`: replaces the default controller. Switch-on and removal times
      are always given to it as `jump_ts` (wrapped in a `diffrax.ClipStepSizeController`).
    - `adjoint`: a diffrax adjoint (default `RecursiveCheckpointAdjoint`, reverse mode).
    - `max_steps`, `dt0`, `throw`: as in `diffrax.diffeqsolve`.

    **Returns:** a `FirstExcursionSolution`.

    Works in the dtype of the system's arrays; float64 is recommended on CPU.
    """
    dtype, t0, t1, ts, cov0 = prepare_inputs(system, corridor, t0, t1, ts, cov0)
    if isinstance(system, LinearSystem) and system.has_drift:  # issue 14: not yet wired in
        raise NotImplementedError("`first_excursion` does not support a `drift` yet; use "
                                  "`monte_carlo` or `importance_sampling`")
    hazard = resolve_hazard(method)
    rtol, atol = default_tolerances(dtype, rtol, atol)
    solver = diffrax.Dopri8() if solver is None else solver
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    return _solve(system, corridor, hazard, t0, t1, ts, cov0, solver, rtol, atol,
                  stepsize_controller, adjoint, max_steps, dt0, throw)


@eqx.filter_jit
def _solve(system, corridor, hazard, t0, t1, ts, cov0, solver, rtol, atol,
           stepsize_controller, adjoint, max_steps, dt0, throw):
    dtype = cov0.dtype
    t1, ts, cov0 = check_values(system, corridor, t0, t1, ts, cov0, return_times=True)
    hazard = hazard.prepare(system)
    jumps = [jnp.clip(jnp.asarray(x, dtype), t0, t1) for x in corridor.jump_times()]
    if stepsize_controller is None:
        controller = default_controller(rtol, atol, jumps)
    elif jumps and not isinstance(stepsize_controller, diffrax.ClipStepSizeController):
        controller = diffrax.ClipStepSizeController(stepsize_controller,
                                                    jump_ts=jnp.stack(jumps))
    else:
        controller = stepsize_controller

    t_on = corridor.t_on
    if t_on is None:
        saveat = diffrax.SaveAt(ts=ts)
    else:
        t_on = jnp.asarray(t_on, dtype)
        saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts),
                                      diffrax.SubSaveAt(ts=t_on[None])])
    y0 = (cov0, jnp.zeros((), dtype))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_vector_field), solver, t0, t1, dt0, y0,
        args=(system, corridor, hazard), saveat=saveat, stepsize_controller=controller,
        adjoint=adjoint, max_steps=max_steps, throw=throw,
    )
    if t_on is None:
        covs, cum_hazard = sol.ys
        cum_hazard = cum_hazard * HAZARD_SCALE
        log_n_on = log_n_at(system, corridor, t0, cov0)
        log_rel = log_n_on - cum_hazard
    else:
        (covs, cum_hazard), (cov_on, _) = sol.ys
        cum_hazard = cum_hazard * HAZARD_SCALE
        log_n_on = log_n_at(system, corridor, t_on, cov_on[0])
        log_rel = jnp.where(ts >= t_on, log_n_on - cum_hazard, 0.0)
    covs = 0.5 * (covs + jnp.swapaxes(covs, -1, -2))
    cov_y = jnp.einsum("i,tij,j->t", system.C, covs, system.C)
    return FirstExcursionSolution(ts=ts, log_reliability=jnp.minimum(log_rel, 0.0),
                                  cov_y=cov_y, cov=covs, stats=sol.stats, result=sol.result)
