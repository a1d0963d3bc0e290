"""The grid every candidate shares: the covariance panels (`Σ` at their nodes), the
quadrature panels (those split at the jump times common to all candidates) and the weights
that turn the hazard at the nodes into `Λ` at the report times."""

from __future__ import annotations

import collections

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._linalg import array_namespace, is_concrete
from .._validation import Problem
from ._covariance import covariance_closed_form, covariance_ode
from ._rule import (
    Rule,
    basis_integral,
    gauss_kronrod,
    lagrange_basis,
    local_coordinate,
    make_rule,
    panel_index,
)


class SharedGrid(eqx.Module):
    """What every candidate shares: the covariance panels (`Σ` at their nodes, interpolated
    from wherever else it is needed), the quadrature panels (the covariance panels split at
    the jump times common to all candidates), `Σ` at their nodes, and the report weights.
    With a shared mean (a drift of the system or `mean0`, and no per-candidate drift), `m`
    likewise (`None` otherwise)."""

    rule: Rule
    cov_breaks: Float[Array, " Pc+1"]
    cov_panels: Float[Array, "Pc K q q"]
    breaks: Float[Array, " P+1"]
    nodes: Float[Array, "P K"]
    cov: Float[Array, "P K q q"]
    report_weights: Float[Array, "times PK"]
    mean_panels: Float[Array, "Pc K q"] | None = None
    mean: Float[Array, "P K q"] | None = None


def interpolate(grid: SharedGrid, t, values=None):
    """`Σ(t)` (`t` of any shape) from the covariance panels' degree-`K-1` interpolants (or
    those of `values`, `(Pc, K, ...)`, e.g. the shared mean)."""
    values = grid.cov_panels if values is None else values
    breaks = grid.cov_breaks
    p = panel_index(breaks, t)
    u = local_coordinate(t, breaks[p], breaks[p + 1] - breaks[p])
    basis = lagrange_basis(u, grid.rule)
    panels = values[p]  # (..., K, ...)
    extra = panels.ndim - basis.ndim
    return jnp.sum(basis.reshape(basis.shape + (1,) * extra) * panels, axis=basis.ndim - 1)


def interpolate_panels(grid: SharedGrid, nodes, values=None):
    """`interpolate` at the nodes `(P, K')` of panels that each lie inside one covariance
    panel (the quadrature panels: the covariance panels split at jump times). Each row's
    interpolant is gathered once, not once per node: an eighth of the data gathered, and in
    reverse mode of the scatter-add that is its transpose (a serial loop on CPU). A row's
    panel is that of its middle node (all its nodes share it, up to rounding at a panel end,
    where the two interpolants agree)."""
    values = grid.cov_panels if values is None else values
    breaks = grid.cov_breaks
    p = panel_index(breaks, nodes[:, nodes.shape[1] // 2])
    start, end = breaks[p][:, None], breaks[p + 1][:, None]
    basis = lagrange_basis(local_coordinate(nodes, start, end - start), grid.rule)
    panels = values[p]  # (P, K, ...)
    flat = panels.reshape(panels.shape[:2] + (-1,))
    out = jnp.einsum("pnk,pkc->pnc", basis, flat)
    return out.reshape(nodes.shape + panels.shape[2:])


def panel_nodes(breaks, x):
    widths = array_namespace(breaks, x).diff(breaks)
    return breaks[:-1, None] + 0.5 * widths[:, None] * (x + 1.0)


def split_at_jumps(grid: SharedGrid, jumps, t0, t1):
    """The panels `grid.breaks ∪ jumps` (jumps clipped to `[t0, t1]`; a jump outside it, or at
    an end, gives an empty panel of zero weight), the times at which to evaluate the hazard
    on them, and `Σ` there.

    An empty panel has zero weight but not zero derivative: when a jump `J` ties with a panel
    end `b` that moves (a break of `[t0, t1]` with a traced `t1`, another jump), the panel
    `[b, J]` stands for a sliver just before `J`, and its Leibniz term must see the walls of
    that side. So the nodes of an empty panel whose right end is a jump are evaluated one ulp
    before it (the walls from the left); every other node lies inside its panel."""
    jumps = jnp.clip(jumps, t0, t1)
    points = jnp.concatenate([grid.breaks, jumps])
    order = jnp.argsort(points)
    breaks = points[order]
    is_jump = jnp.concatenate([jnp.zeros(grid.breaks.shape, bool),
                               jnp.ones(jumps.shape, bool)])[order]
    nodes = panel_nodes(breaks, grid.rule.nodes)
    before_jump = (jnp.diff(breaks) == 0) & is_jump[1:]
    frozen = jax.lax.stop_gradient(nodes)
    shift = frozen - jnp.nextafter(frozen, jnp.asarray(-jnp.inf, nodes.dtype))
    nodes = jnp.where(before_jump[:, None], nodes - shift, nodes)
    return breaks, nodes, interpolate_panels(grid, nodes)


def panel_fractions(num_panels: int, grading: float | str) -> np.ndarray:
    """Static panel ends on `[0, 1]`. A number: `(i / P) ** grading`. `"dyadic"` (the default
    for a start from rest): `P` equal panels, the first `⌈P/4⌉` halved and the first `⌈P/8⌉` of
    those quartered instead, so three runs of equal widths (`1/4P`, `1/2P`, `1/P`) that share
    their node offsets. From rest the hazard rises like `exp(-c / t³)` over the first panels,
    and polynomial quadrature needs the shorter panels there to keep the relative accuracy of
    small `P_hit` (Example 1: 2e-7 relative for `P_hit > 1e-9`, against 4e-3 with 16 equal
    panels; 192 nodes instead of 128)."""
    if grading != "dyadic":
        return np.linspace(0.0, 1.0, num_panels + 1) ** float(grading)
    quarter, eighth = -(-num_panels // 4), -(-num_panels // 8)
    pieces = [4 if i < eighth else 2 if i < quarter else 1 for i in range(num_panels)]
    ends = [0.0]
    for i, m in enumerate(pieces):
        ends += [(i + k / m) / num_panels for k in range(1, m + 1)]
    return np.asarray(ends)


def base_grid(problem: Problem, *, num_panels, nodes_per_panel, grading, covariance, solver,
               rtol, atol, max_steps, throw, shared_mean=False):
    """The shared grid without jump times: the covariance panels (`Σ` at their nodes, in
    closed form or from one ODE solve) are the quadrature panels, and the report weights are
    theirs. With `shared_mean`, the mean from `problem.mean_at_start()` under the system's
    drift joins the covariance (closed form or the same ODE)."""
    system, t0, t1, ts, cov0, dtype = (problem.system, problem.t0, problem.t1, problem.ts,
                                       problem.cov0, problem.dtype)
    xp = array_namespace(t0, t1, ts, cov0)
    mean0 = problem.mean_at_start() if shared_mean else None
    if mean0 is not None and xp is np:
        mean0 = np.asarray(mean0, dtype)
    x_np = gauss_kronrod(nodes_per_panel)[0]
    rule = make_rule(nodes_per_panel, dtype, xp)
    fractions = panel_fractions(num_panels, grading)
    span = t1 - t0
    cov_breaks = xp.concatenate([t0 + span * xp.asarray(fractions[:-1], dtype), t1[None]])
    cov_nodes = panel_nodes(cov_breaks, rule.nodes)
    if covariance == "closed_form":
        cov_panels, mean_panels, result, stats = covariance_closed_form(
            system, t0, span, fractions, x_np, cov0, mean0)
        cov_panels = cov_panels.astype(dtype)
    else:
        cov_panels, mean_panels, result, stats = covariance_ode(
            system, t0, t1, cov_nodes.reshape(-1), cov0, solver, rtol, atol, max_steps, throw,
            mean0)
        cov_panels = cov_panels.reshape(cov_nodes.shape + cov_panels.shape[-2:])
        if mean_panels is not None:
            mean_panels = mean_panels.reshape(cov_nodes.shape + mean_panels.shape[-1:])
    if mean_panels is not None:
        mean_panels = mean_panels.astype(dtype)
    weights = report_weights(cov_breaks, ts, rule.weights, rule.integral_coefficients)
    grid = SharedGrid(rule, cov_breaks, cov_panels, cov_breaks, cov_nodes, cov_panels,
                       weights.reshape(ts.shape[0], -1), mean_panels, mean_panels)
    return grid, result, stats


def make_grid(problem: Problem, shared_jumps, *, base=None, **options):
    """The shared grid; `shared_jumps (J,)` (or `None`) become quadrature panel ends. `base`:
    the grid without jump times (`base_grid`), if precomputed (`constant_base_grid`);
    `options` are `base_grid`'s."""
    if base is None:
        grid, result, stats = base_grid(problem, **options)
    else:
        grid, result, stats = base, diffrax.RESULTS.successful, {}
    if shared_jumps is None or not shared_jumps.shape[0]:
        return grid, result, stats
    t0, t1, ts, dtype = problem.t0, problem.t1, problem.ts, problem.dtype
    rule = grid.rule
    breaks, nodes, cov = split_at_jumps(grid, shared_jumps.astype(dtype), t0, t1)
    mean = None if grid.mean_panels is None else interpolate_panels(grid, nodes,
                                                                          grid.mean_panels)
    weights = report_weights(breaks, ts, rule.weights, rule.integral_coefficients)
    grid = SharedGrid(rule, grid.cov_breaks, grid.cov_panels, breaks, nodes, cov,
                       weights.reshape(ts.shape[0], -1), grid.mean_panels, mean)
    return grid, result, stats


def constant_base_grid(problem: Problem, *, covariance, num_panels, nodes_per_panel, grading,
                        shared_mean) -> SharedGrid | None:
    """The base grid computed now, with NumPy, when it is a constant of the engine's program:
    the closed form, with the plant, `t0`, `t1`, `ts`, `cov0` and `mean0` all concrete (the
    usual case when the walls are what is optimised). The compiled program then takes `Σ` at
    the nodes and the report weights as given arrays instead of computing them on every call
    (XLA's own constant folding stops at the first broadcast), and nothing of the closed form
    is compiled. `None` otherwise (a traced plant or horizon: computed inside, with
    `jax.numpy`, and differentiated). The same code either way (`array_namespace`)."""
    if covariance != "closed_form":
        return None
    rest = problem.replace(corridor=None)
    if not is_concrete(*jax.tree.leaves(rest)):
        return None
    dtype = problem.dtype
    options = (num_panels, nodes_per_panel, grading, shared_mean)
    key = _grid_key(rest, options)
    if key is not None and key in _BASE_GRIDS:
        _BASE_GRIDS.move_to_end(key)
        return _BASE_GRIDS[key]
    as_np = lambda x: None if x is None else np.asarray(x, dtype)  # noqa: E731
    rest = rest.replace(t0=as_np(rest.t0), t1=as_np(rest.t1), ts=as_np(rest.ts),
                        cov0=as_np(rest.cov0), mean0=as_np(rest.mean0))
    grid = base_grid(rest, num_panels=num_panels, nodes_per_panel=nodes_per_panel,
                      grading=grading, covariance="closed_form", solver=None, rtol=None,
                      atol=None, max_steps=None, throw=None, shared_mean=shared_mean)[0]
    if key is not None:
        _BASE_GRIDS[key] = grid
        while len(_BASE_GRIDS) > _MAX_BASE_GRIDS:
            _BASE_GRIDS.popitem(last=False)
    return grid


# Un-jitted calls with the same concrete plant and times (a notebook re-solving one plant
# against new walls) reuse the NumPy base grid instead of recomputing it on every call: the
# most recent few, keyed by the values themselves.
_MAX_BASE_GRIDS = 16
_BASE_GRIDS: collections.OrderedDict = collections.OrderedDict()


def _grid_key(rest: Problem, options):
    """A hashable key of a concrete problem's values and structure (`None` if some static
    part is unhashable, then the grid is not cached)."""
    leaves, treedef = jax.tree.flatten(rest)
    try:
        arrays = tuple((a.dtype.str, a.shape, a.tobytes())
                       for a in (np.asarray(x) for x in leaves))
        key = (treedef, arrays, options)
        hash(key)
    except TypeError:
        return None
    return key



def report_weights(breaks, ts, w, coef):
    """`(times, P, K)` quadrature weights with `Λ(ts_i) = Σ_pk W[i, p, k] C(t_pk)`: full
    Kronrod weights on the panels before `ts_i`, `∫_{-1}^{u} ℓ_k` on its own panel (exactly
    zero at the panel's start, so `Λ(t0) = 0` to the bit)."""
    xp = array_namespace(breaks, ts, w, coef)
    widths = xp.diff(breaks)
    num_panels = widths.shape[0]
    half = 0.5 * widths
    idx = panel_index(breaks, ts)
    u_ts = local_coordinate(ts, breaks[idx], widths[idx])
    panel = xp.arange(num_panels)
    full = xp.where((panel[None, :] < idx[:, None])[..., None], (half[:, None] * w)[None], 0.0)
    partial = half[idx][:, None] * basis_integral(u_ts, coef)  # (times, K)
    partial = xp.where((u_ts <= -1.0)[:, None], 0.0, partial)
    own = (panel[None, :] == idx[:, None])[..., None]
    return full + xp.where(own, partial[:, None, :], 0.0)
