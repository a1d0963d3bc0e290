"""One candidate corridor on the shared grid: the hazard at every node, `Λ` by the rule's
weights with its error estimate, and the switch-on and jump factors."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from .._corridor import (
    Corridor,
    fluctuation_of,
    log_jump_factor_of_walls,
    log_prob_inside_walls,
)
from .._hazards import hazard_rate
from .._solution import log_reliability_from_parts
from .._system import mean_rhs
from .._validation import Problem, both_hold, check_corridor
from ._grid import SharedGrid, interpolate, interpolate_panels, report_weights, split_at_jumps
from ._rule import panel_index


def _candidate_mean_field(t, mean, args):
    system, drift = args
    b = system.drift_at(t) + drift(t)
    return mean_rhs(system.A(t), b, mean).astype(mean.dtype)


def _candidate_mean_ode(system, drift, mean0, t0, t1, times, solver, rtol, atol, max_steps,
                        throw):
    """The mean `m' = A m + b + b_p` of one candidate (`b_p = drift`, its own drift) at
    `times` (any order: sorted for the solve, and back), from `m(t0) = mean0`: a linear ODE
    in `q` states, solved per candidate (vmapped)."""
    order = jnp.argsort(times)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_candidate_mean_field), solver, t0, t1, None, mean0,
        args=(system, drift), saveat=diffrax.SaveAt(ts=times[order]),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps, throw=throw,
    )
    assert sol.ys is not None
    return sol.ys[jnp.argsort(order)]



class MeanOptions(eqx.Module):
    """How a candidate gets its mean: `shared` (from the grid, interpolated where its nodes
    moved) or, with a per-candidate drift, its own ODE (`solver`, `rtol`, `atol`,
    `max_steps`, `throw`)."""

    solver: diffrax.AbstractSolver
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    throw: bool = eqx.field(static=True)


# Hazard evaluations vectorised at once; a finer grid is evaluated in chunks of this many
# nodes (`lax.map`), so that memory stays bounded for hazards with large intermediates (the
# low-damping hazards' windows and chains) while the default grids stay one vectorised call.
NODE_CHUNK = 2048


def map_nodes(fn, *xs):
    """`jax.vmap(fn)(*xs)` over the leading (node) axis, in chunks of `NODE_CHUNK` nodes
    beyond that many."""
    if xs[0].shape[0] <= NODE_CHUNK:
        return jax.vmap(fn)(*xs)
    return jax.lax.map(lambda args: fn(*args), xs, batch_size=NODE_CHUNK)


def cumulative_error(breaks, ts, rate, rule):
    """The error estimate of `Λ` at the report times, `(times,)`: per panel
    `|∫_Kronrod − ∫_Gauss| = (h/2) |Σ_k (w_k − g_k) C(t_k)|` (`rate (P, N)`, the hazard at the
    nodes), summed over every panel up to and including the one that holds the report time
    (a report time inside a panel carries that whole panel's estimate)."""
    half = 0.5 * jnp.diff(breaks)
    panel_error = half * jnp.abs(rate @ (rule.weights - rule.gauss_weights))
    return jnp.cumsum(panel_error)[panel_index(breaks, ts)]


def candidate(corridor: Corridor, *, own_jumps, problem: Problem, hazard, state,
               grid: SharedGrid, samples, drift=None, mean_options=None):
    """`(log P_a (times,), m_y (times,) or None, error estimate of Λ (times,), valid)` of one
    corridor on the shared grid; `valid`: with `problem.throw` false, whether its traced
    checks hold (a boolean scalar; `None` when there is nothing to check or they raise).
    `own_jumps (J,)` (or `None`): this candidate's jump times that are not in the shared grid;
    they split its panels, and `Σ` (and a shared mean) at the moved nodes comes from the
    covariance panels' interpolants. `samples`: the check times of `check_corridor` (`None`:
    checked already). `drift`: this candidate's own drift `b_p(t)` (added to the system's), or
    `None`; its mean then comes from one small ODE solve at its nodes (`mean_options`)."""
    system, t0, t1, ts, dtype = problem.system, problem.t0, problem.t1, problem.ts, problem.dtype
    rule = grid.rule
    if own_jumps is not None and own_jumps.shape[0]:
        breaks, nodes, cov = split_at_jumps(grid, own_jumps.astype(dtype), t0, t1)
        weights = report_weights(breaks, ts, rule.weights, rule.integral_coefficients)
        weights = weights.reshape(ts.shape[0], -1)
        moved = True
    else:
        breaks, nodes, cov, weights = grid.breaks, grid.nodes, grid.cov, grid.report_weights
        moved = False
    C = system.C
    jumps = corridor.jump_times().astype(dtype)
    at = jnp.clip(jumps, t0, t1)
    flat_nodes = nodes.reshape(-1)

    # ---- the mean (a drift or mean0): at the nodes, the jumps and the report times ----
    with_mean = problem.has_mean or drift is not None
    if not with_mean:
        mean_nodes = mean_jumps = mean_ts = None
    elif drift is not None:
        assert mean_options is not None
        o = mean_options
        times = jnp.concatenate([flat_nodes, at, ts])
        means = _candidate_mean_ode(system, drift, problem.mean_at_start(), t0, t1, times,
                                    o.solver, o.rtol, o.atol, o.max_steps, o.throw)
        n, j = flat_nodes.shape[0], at.shape[0]
        mean_nodes, mean_jumps, mean_ts = means[:n], means[n:n + j], means[n + j:]
    else:
        assert grid.mean_panels is not None and grid.mean is not None
        if moved:
            mean_nodes = interpolate_panels(grid, nodes, grid.mean_panels).reshape(
                -1, grid.mean_panels.shape[-1])
        else:
            mean_nodes = grid.mean.reshape(-1, grid.mean.shape[-1])
        mean_jumps = interpolate(grid, at, grid.mean_panels)
        mean_ts = interpolate(grid, ts, grid.mean_panels)

    # ---- the hazard at every node: the one shared implementation, one vectorised call.
    # With a mean, against the walls of the fluctuation, `d - m_y` moving at `ḋ - ṁ_y`,
    # `ṁ_y = C (A m + b)` (C G = 0) ----
    flat_cov = cov.reshape((-1,) + cov.shape[-2:])
    # The walls at the nodes, at the jumps (both sides), at `t0` and at the check samples.
    # Walls that share work between them (`AbstractWall.evaluate_as_pair`: the clearance
    # walls of a planar path) are evaluated at all of them from one site, one side per
    # time, so the program holds one copy of the walls, not two; for other walls (cheap)
    # the hazard evaluates them at the nodes, and one site the rest.
    num_nodes, num_jumps = flat_nodes.shape[0], jumps.shape[0]
    rest = [t0[None]] + ([] if samples is None else [samples])
    node_walls = None
    if getattr(corridor.lower, "evaluate_as_pair", False):
        times = jnp.concatenate([flat_nodes, at, at] + rest).astype(dtype)
        is_left = jnp.zeros(times.shape, bool).at[num_nodes:num_nodes + num_jumps].set(True)
        walls = jax.vmap(corridor.walls_at_either_side)(times, is_left)
        node_walls = jax.tree.map(lambda x: x[:num_nodes], walls)
        left = jax.tree.map(lambda x: x[num_nodes:num_nodes + num_jumps], walls)
        right = jax.tree.map(lambda x: x[num_nodes + num_jumps:], walls)
    else:
        times = jnp.concatenate([at] + rest).astype(dtype)
        left, right = jax.vmap(corridor.walls_around)(times)
    if mean_nodes is None:
        def zero_mean_rate(t, S, walls):
            return hazard_rate(hazard, state, system, corridor, t, S, dtype=dtype, t0=t0,
                               walls=walls)
        rate = map_nodes(zero_mean_rate, flat_nodes, flat_cov, node_walls)
    else:
        def node_rate(t, S, walls, m):
            b = system.drift_at(t) if drift is None else system.drift_at(t) + drift(t)
            dm = mean_rhs(system.A(t), b, m)
            return hazard_rate(hazard, state, system, corridor, t, S, dtype=dtype,
                               mean_y=C @ m, mean_y_rate=C @ dm, t0=t0, walls=walls)
        rate = map_nodes(node_rate, flat_nodes, flat_cov, node_walls, mean_nodes)
    rate = rate.astype(dtype)

    # ---- Λ at the report times: Gauss-Legendre on whole panels, the integrated interpolant
    # on the panel containing the report time (one (times, nodes) matrix) ----
    cum_hazard = weights @ rate
    lambda_error = cumulative_error(breaks, ts, rate.reshape(nodes.shape), grid.rule)

    # ---- start and jumps (switch-on, removal, wall jumps): the truncated-Gaussian law, for
    # the fluctuation's walls with a mean (as the joint engine) ----
    mean_y0 = None if not with_mean else C @ problem.mean_at_start()
    walls0 = fluctuation_of(jax.tree.map(lambda x: x[num_jumps], right), mean_y0)
    log_n0 = log_prob_inside_walls(walls0, C @ problem.cov0 @ C)
    if num_jumps:
        cov_y = jnp.einsum("i,jik,k->j", C, interpolate(grid, at), C)
        mean_y_jumps = None if mean_jumps is None else mean_jumps @ C
        left_j, right_j = (jax.tree.map(lambda x: x[:num_jumps], w) for w in (left, right))
        log_factors = jax.vmap(log_jump_factor_of_walls)(
            left_j, right_j, cov_y, mean_y_jumps).astype(dtype)
    else:
        log_factors = jnp.zeros((0,), dtype)
    log_rel = log_reliability_from_parts(ts, t0, log_n0, jumps, log_factors, cum_hazard)
    valid = None
    if samples is not None:
        at_samples = jax.tree.map(lambda x: x[num_jumps + 1:], right)
        log_rel, valid = check_corridor(corridor, samples, t0, t1, log_rel,
                                        throw=problem.throw, walls=at_samples)
    if drift is not None:
        assert mean_nodes is not None
        finite = jnp.all(jnp.isfinite(jax.vmap(drift)(flat_nodes)))
        if problem.throw:
            log_rel = eqx.error_if(log_rel, ~finite, "a candidate's drift "
                                   "(`drift_fn(p)(t)`) contains NaN or inf")
        else:
            valid = both_hold(valid, finite)
    mean_y = None if mean_ts is None else mean_ts @ C
    return log_rel, mean_y, lambda_error, valid
