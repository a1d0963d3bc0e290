"""`first_excursion_batch`: many corridors for one plant, sharing one covariance solve.

`Σ(t)` does not depend on the walls (paper, end of Section 2.2), so it is computed once, at the
nodes of composite Gauss-Legendre panels on `[t0, t1]`: in closed form for a time-invariant
plant (Van Loan's block exponential, chained panel by panel), otherwise by one diffrax solve of
the Riccati equation alone. The hazard of every candidate is then evaluated at those nodes with
`fxjax._hazards.hazard_rate` (the same function the joint solve integrates, so every registered
`method` works unchanged) and `Λ = ∫ C dt` is accumulated by quadrature:

- panel integrals are Gauss-Legendre sums, `Λ` at panel ends their cumulative sum;
- `Λ` at a report time inside a panel integrates the panel's Lagrange interpolant of the hazard
  (spectral integration), so report times never need to be panel ends;
- jump times (switch-on `t_on`, removals `t_off`, `PiecewiseWall` breaks) are panel ends, so
  no panel straddles a jump of the hazard, and at each the survival probability takes the
  truncated-Gaussian jump factor (`fxjax._corridor.log_jump_factor`, as in the joint solve).
  Jump times that do not depend on the candidate's parameters go into the shared grid; jump
  times that do (e.g. a per-candidate arrival time) split that candidate's panels, and `Σ`
  at the moved nodes comes from the shared panel's degree-`K-1` interpolant of `Σ` (exact to
  ~1e-12 for panels short against the plant's time scales). Moving panel ends carry the
  Leibniz terms of the gradient in the jump times.
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Callable, Sequence
from typing import Any, Literal

import diffrax
import equinox as eqx
import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
from jax.core import Tracer
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, ArrayLike, Float, PyTree

from ._corridor import Corridor, fluctuation_walls, log_jump_factor, log_prob_inside_walls
from ._hazards import AbstractHazard, hazard_rate, resolve_hazard
from ._linalg import array_namespace
from ._solution import FirstExcursionSolution, log_reliability_from_parts, make_solution
from ._system import (
    LinearSystem,
    as_time_function,
    covariance_rhs,
    double_van_loan,
    is_time_invariant,
    mean_rhs,
    van_loan_fractions,
)
from ._validation import (
    Problem,
    check_corridor,
    check_problem,
    check_samples,
    default_tolerances,
    is_concrete,
    make_problem,
)

# The quadrature engine's defaults: 16 equal panels of 8 Gauss-Legendre nodes (P_hit to ~3e-9
# on Example 1 from rest).
DEFAULT_NUM_PANELS = 16
DEFAULT_NODES_PER_PANEL = 8


# ---------------------------------------------------------------------------------------------
# Quadrature rule on [-1, 1]: Gauss-Legendre nodes, weights, Lagrange basis and its integrals.
# ---------------------------------------------------------------------------------------------


@functools.cache
def _rule(num_nodes: int):
    """`(x, w, basis_denominators, integral_coefficients)` of the `num_nodes`-point rule:
    `∫_{-1}^{x} ℓ_k(u) du = Σ_j coef[j, k] x^j` for the Lagrange basis `ℓ_k` on the nodes."""
    x, w = np.polynomial.legendre.leggauss(num_nodes)
    denom = np.array([np.prod([x[k] - x[j] for j in range(num_nodes) if j != k])
                      for k in range(num_nodes)])
    coef = np.zeros((num_nodes + 1, num_nodes))
    for k in range(num_nodes):
        basis = np.polynomial.Polynomial.fromroots(np.delete(x, k)) / denom[k]
        coef[:, k] = basis.integ(lbnd=-1.0).coef
    return x, w, denom, coef


def _lagrange_basis(x, nodes, denom):
    """`ℓ_k(x)` for `x (...,)`: `(..., K)`, in product form (exact at the nodes, no 0/0):
    `∏_{j≠k} (x - x_j)` as the product of the prefix and suffix products (`2K` products,
    not a `(K, K)` masked product, whose reverse pass is `K` times larger)."""
    diffs = x[..., None] - nodes  # (..., K)
    k = nodes.shape[0]
    ones = jnp.ones_like(x)
    prefix, suffix = [ones], [ones]
    for j in range(1, k):
        prefix.append(prefix[-1] * diffs[..., j - 1])
        suffix.append(suffix[-1] * diffs[..., k - j])
    numer = jnp.stack([prefix[j] * suffix[k - 1 - j] for j in range(k)], axis=-1)
    return numer / denom


def _basis_integral(x, coef):
    """`∫_{-1}^{x} ℓ_k`, `(..., K)`."""
    xp = array_namespace(x)
    out = xp.zeros(x.shape + (coef.shape[1],), x.dtype)
    for j in range(coef.shape[0] - 1, -1, -1):  # Horner (x**0 would have a NaN gradient at 0)
        out = out * x[..., None] + coef[j]
    return out


def _local_coordinate(t, start, width):
    """`t` in the panel's coordinate on `[-1, 1]`. Clamped with `where`, not `clip`: at a
    panel end (`u = ±1` exactly: a jump time on a panel end) `clip`'s gradient would be
    halved (the tie rule of `max`); here it passes whole."""
    xp = array_namespace(t, start, width)
    width_safe = xp.where(width > 0, width, 1.0)
    u = 2.0 * (t - start) / width_safe - 1.0
    return xp.where(u < -1.0, -1.0, xp.where(u > 1.0, 1.0, u))


def _panel_index(breaks, t):
    """The panel of `breaks` that contains `t` (any shape); a time at a panel end belongs to
    the panel on its right (the switch-on convention), `t1` to the last panel. By comparison
    with every interior end: `breaks` is short, and this is one fused op where a binary
    search would be a loop."""
    return array_namespace(breaks, t).sum(t[..., None] >= breaks[1:-1], axis=-1)


# ---------------------------------------------------------------------------------------------
# The shared covariance Σ(t) at the nodes of the covariance panels.
# ---------------------------------------------------------------------------------------------


def _vec_propagator(phi, gain, q):
    """Van Loan's `(Φ(τ), Q(τ))` (any leading batch axes) as one matrix `F(τ)` acting on
    `z = (vec Σ, m, 1)`: `F = [[Φ⊗Φ, 0, vec Q], [0, Φ_z]]`, so that `F(τ) z(s) = z(s + τ)`
    (`vec(Φ Σ Φᵀ) = (Φ⊗Φ) vec Σ`, row-major). With a mean, `(Φ, Q)` are those of the
    augmented plant (see `_covariance_closed_form`) and `Φ_z` acts on `(m, 1)`; without,
    `z = (vec Σ, 1)` and `Φ_z = [1]`. Covariance and mean then propagate together as one
    matrix-vector product, and many of them as one 2-D matmul."""
    xp = array_namespace(phi, gain)
    batch = phi.shape[:-2]
    Phi, Q = phi[..., :q, :q], gain[..., :q, :q]
    kron = (Phi[..., :, None, :, None] * Phi[..., None, :, None, :]).reshape(
        batch + (q * q, q * q))
    tail = phi if phi.shape[-1] > q else xp.ones(batch + (1, 1), phi.dtype)
    m = tail.shape[-1]
    top = xp.concatenate([kron, xp.zeros(batch + (q * q, m - 1), phi.dtype),
                          Q.reshape(batch + (q * q, 1))], axis=-1)
    bottom = xp.concatenate([xp.zeros(batch + (m, q * q), phi.dtype), tail], axis=-1)
    return xp.concatenate([top, bottom], axis=-2)


def _lattice_states(step, z0, count):
    """`z_j = F^j z0` for `j < count` as the columns of a `(d, count)` matrix, by doubling:
    `[Z, F^m Z]` and `F^{2m} = F^m F^m`, `2⌈log₂ count⌉` matmuls, no loop."""
    xp = array_namespace(step, z0)
    Z, power, m = z0[:, None], step, 1
    while m < count:
        Z = xp.concatenate([Z, power @ Z], axis=1)
        m *= 2
        if m < count:
            power = power @ power
    return Z[:, :count]


def _runs_of(values):
    """`[(value, start, stop), ...]`: the runs of equal consecutive entries of `values`."""
    runs, a = [], 0
    for i in range(1, len(values) + 1):
        if i == len(values) or values[i] != values[a]:
            runs.append((int(values[a]), a, i))
            a = i
    return runs


def _take_columns(Z, index):
    """`Z[:, index]` for static increasing `index`, as strided slices of its arithmetic runs
    (their transposes are pads, where a gather's would be a scatter)."""
    pieces, a = [], 0
    while a < len(index):
        b, stride = a, 1  # the run index[a], index[a] + stride, …, index[b]
        if a + 1 < len(index):
            stride = int(index[a + 1] - index[a])
            b = a + 1
            while b + 1 < len(index) and index[b + 1] - index[b] == stride:
                b += 1
        pieces.append(Z[:, int(index[a]):int(index[b]) + 1:stride])
        a = b + 1
    return pieces[0] if len(pieces) == 1 else array_namespace(Z).concatenate(pieces, axis=1)


def _lattice_layout(fractions):
    """For panel ends `fractions` on `[0, 1]` whose widths are the finest width `w` times a
    power of two and whose starts are multiples of `w` (equal panels, the dyadic start):
    `(w, start_index, level)`, the starts as multiples of `w` and each panel's width as
    `w 2^level`; `None` for any other layout."""
    widths = np.diff(fractions)
    w = float(widths.min())
    level = np.round(np.log2(widths / w)).astype(int)
    start = np.round(fractions[:-1] / w).astype(int)
    if (np.allclose(widths, w * 2.0**level, rtol=1e-9, atol=0.0)
            and np.allclose(fractions[:-1], w * start, rtol=0.0, atol=1e-12)):
        return w, start, level
    return None


def _covariance_closed_form(system, t0, span, fractions, x, cov0, mean0=None):
    """`Σ` at the nodes `t0 + span (u_p + ω_p (x_k + 1) / 2)` of a time-invariant plant, for
    static panel ends `u = fractions` (`ω = diff(u)`): `(P, K, q, q)`; with `mean0` (a
    constant drift `b`, or none) also the mean `m` there, `(P, K, q)` (else `None`).

    Every node is `Σ(s + τ) = Φ(τ) Σ(s) Φ(τ)ᵀ + Q(τ)` from its panel's start `s`, written as
    `z(s + τ) = F(τ) z(s)` on `z = (vec Σ, m, 1)` (`_vec_propagator`). For the default
    layouts (equal panels; the dyadic start from rest) every width is the finest width `w`
    times a power of two and every start a multiple of `w`, so:

    - Van Loan's exponentials are needed only at `w` and at the `K` node offsets of a panel
      of width `w` (one `van_loan_fractions`, its norm small enough that no scaling is
      needed); the offsets in a panel of width `2^ℓ w` are those doubled `ℓ` times
      (`double_van_loan`);
    - the panel starts are the states `F(w)^j z(t0)` on the lattice of multiples of `w`, by
      doubling (`_lattice_states`: a dozen small matmuls);
    - all the nodes are one 2-D matmul of the stacked `F(τ_k)` with the starts.

    Each exponential is over one panel at most (no growth of `e^{-Aᵀs}` over long horizons).
    Any other layout (a numeric `grading`) takes Van Loan's exponentials at every width and
    offset and chains the starts panel by panel in a `lax.scan`.

    The mean rides along in the same exponentials: the augmented plant `z = (x, 1)`,
    `A_z = [[A, b], [0, 0]]`, `G_z = [G; 0]` has `Φ_z(τ) = [[Φ(τ), Γ(τ) b], [0, 1]]`
    (`Γ(τ) = ∫₀^τ e^{Aσ} dσ`) and `Q_z = [[Q(τ), 0], [0, 0]]` exactly, so
    `m(s + τ) = Φ(τ) m(s) + Γ(τ) b` is `Φ_z (m(s), 1)`."""
    A = system.A(t0)
    G = system.G(t0)
    b = system.drift_at(t0) if mean0 is not None else None
    if array_namespace(t0, span, cov0, *([] if mean0 is None else [mean0])) is np:
        A, G = np.asarray(A), np.asarray(G)  # concrete (`_constant_base_grid`): all NumPy
        b = None if b is None else np.asarray(b)
    xp = array_namespace(A, G, span, cov0)
    q = A.shape[0]
    dtype = A.dtype
    with_mean = mean0 is not None
    if with_mean:
        assert b is not None
        b = b.astype(dtype)
        A = xp.block([[A, b[:, None]], [xp.zeros((1, q + 1), dtype)]])
        G = xp.concatenate([G, xp.zeros((1, G.shape[1]), G.dtype)])
        z0 = xp.concatenate([cov0.reshape(-1), mean0, xp.ones((1,), dtype)])
    else:
        z0 = xp.concatenate([cov0.reshape(-1), xp.ones((1,), dtype)])
    d = z0.shape[0]
    widths = np.diff(fractions)
    num_panels, num_nodes = widths.shape[0], x.shape[0]
    unit = (x + 1.0) / 2.0
    layout = _lattice_layout(fractions)
    if layout is not None:
        w, start, level = layout
        phi, gain = van_loan_fractions(A, G, span * w, np.concatenate([unit, [1.0]]))
        step = _vec_propagator(phi[-1], gain[-1], q)
        node_phi, node_gain = phi[:-1], gain[:-1]
        props = []
        for ell in range(int(level.max()) + 1):
            props.append(_vec_propagator(node_phi, node_gain, q))
            if ell < level.max():
                node_phi, node_gain = double_van_loan(node_phi, node_gain)
        lattice = _lattice_states(step, z0, int(start.max()) + 1)
        starts = _take_columns(lattice, start)  # (d, P)
        # Each run of panels of one level: its offsets' propagators (K d, d) times its starts,
        # one 2-D matmul per run (not every level against every start and then slices: in
        # reverse mode the unused products cost their transposes and pads).
        z = xp.concatenate([(props[ell].reshape(-1, d) @ starts[:, a:b]).reshape(
            num_nodes, d, b - a) for ell, a, b in _runs_of(level)], axis=-1)
        z = xp.moveaxis(z, -1, 0)  # (P, K, d)
    else:
        base = float(widths.max())
        offsets = (widths[:, None] * unit).reshape(-1) / base
        phi, gain = van_loan_fractions(A, G, span * base,
                                       np.concatenate([widths / base, offsets]))
        props = _vec_propagator(phi, gain, q)
        steps = props[:num_panels]
        nodes = props[num_panels:].reshape((num_panels, num_nodes, d, d))

        def chain(z, step):
            return step @ z, z

        if xp is np:
            starts = [z0]
            for step in steps[:-1]:
                starts.append(step @ starts[-1])
            starts = np.stack(starts)
        else:
            _, starts = jax.lax.scan(chain, z0, steps)  # (P, d)
        z = xp.einsum("pkij,pj->pki", nodes, starts)
    cov = z[..., :q * q].reshape((num_panels, num_nodes, q, q))
    cov = 0.5 * (cov + cov.swapaxes(-1, -2))
    mean = z[..., q * q:q * q + q] if with_mean else None
    return cov, mean, diffrax.RESULTS.successful, {}


def _covariance_rhs_field(t, y, system):
    cov, mean = y
    dcov = covariance_rhs(system.A(t), system.G(t), cov).astype(cov.dtype)
    if mean is None:
        return dcov, None
    return dcov, mean_rhs(system.A(t), system.drift_at(t), mean).astype(mean.dtype)


def _covariance_ode(system, t0, t1, times, cov0, solver, rtol, atol, max_steps, throw,
                    mean0=None):
    """`Σ` at `times (N,)` (non-decreasing) from one diffrax solve of the Riccati equation;
    with `mean0`, the mean `m' = A m + b` joins the same solve (`(N, q)`, else `None`)."""
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_covariance_rhs_field), solver, t0, t1, None, (cov0, mean0),
        args=system, saveat=diffrax.SaveAt(ts=times),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps, throw=throw,
    )
    assert sol.ys is not None  # saved at `times`
    covs, means = sol.ys
    cov = 0.5 * (covs + jnp.swapaxes(covs, -1, -2))
    return cov, means, sol.result, sol.stats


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


# ---------------------------------------------------------------------------------------------
# The shared grid, and one candidate.
# ---------------------------------------------------------------------------------------------


class _Rule(eqx.Module):
    """The `K`-point Gauss-Legendre rule on `[-1, 1]` (see `_rule`)."""

    nodes: Float[Array, " K"]
    weights: Float[Array, " K"]
    denominators: Float[Array, " K"]
    integral_coefficients: Float[Array, "K+1 K"]


class _SharedGrid(eqx.Module):
    """What every candidate shares: the covariance panels (`Σ` at their nodes, interpolated
    from wherever else it is needed), the quadrature panels (the covariance panels split at
    the jump times common to all candidates), `Σ` at their nodes, and the report weights.
    With a shared mean (a drift of the system or `mean0`, and no per-candidate drift), `m`
    likewise (`None` otherwise)."""

    rule: _Rule
    cov_breaks: Float[Array, " Pc+1"]
    cov_panels: Float[Array, "Pc K q q"]
    breaks: Float[Array, " P+1"]
    nodes: Float[Array, "P K"]
    cov: Float[Array, "P K q q"]
    report_weights: Float[Array, "times PK"]
    mean_panels: Float[Array, "Pc K q"] | None = None
    mean: Float[Array, "P K q"] | None = None


def _interpolate(grid: _SharedGrid, t, values=None):
    """`Σ(t)` (`t` of any shape) from the covariance panels' degree-`K-1` interpolants (or
    those of `values`, `(Pc, K, ...)`, e.g. the shared mean)."""
    values = grid.cov_panels if values is None else values
    x, denom = grid.rule.nodes, grid.rule.denominators
    breaks = grid.cov_breaks
    p = _panel_index(breaks, t)
    u = _local_coordinate(t, breaks[p], breaks[p + 1] - breaks[p])
    basis = _lagrange_basis(u, x, denom)
    panels = values[p]  # (..., K, ...)
    extra = panels.ndim - basis.ndim
    return jnp.sum(basis.reshape(basis.shape + (1,) * extra) * panels, axis=basis.ndim - 1)


def _interpolate_panels(grid: _SharedGrid, nodes, values=None):
    """`_interpolate` at the nodes `(P, K')` of panels that each lie inside one covariance
    panel (the quadrature panels: the covariance panels split at jump times). Each row's
    interpolant is gathered once, not once per node: an eighth of the data gathered, and in
    reverse mode of the scatter-add that is its transpose (a serial loop on CPU). A row's
    panel is that of its middle node (all its nodes share it, up to rounding at a panel end,
    where the two interpolants agree)."""
    values = grid.cov_panels if values is None else values
    x, denom = grid.rule.nodes, grid.rule.denominators
    breaks = grid.cov_breaks
    p = _panel_index(breaks, nodes[:, nodes.shape[1] // 2])
    start, end = breaks[p][:, None], breaks[p + 1][:, None]
    basis = _lagrange_basis(_local_coordinate(nodes, start, end - start), x, denom)
    panels = values[p]  # (P, K, ...)
    flat = panels.reshape(panels.shape[:2] + (-1,))
    out = jnp.einsum("pnk,pkc->pnc", basis, flat)
    return out.reshape(nodes.shape + panels.shape[2:])


def _panel_nodes(breaks, x):
    widths = array_namespace(breaks, x).diff(breaks)
    return breaks[:-1, None] + 0.5 * widths[:, None] * (x + 1.0)


def _split(grid: _SharedGrid, jumps, t0, t1):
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
    nodes = _panel_nodes(breaks, grid.rule.nodes)
    before_jump = (jnp.diff(breaks) == 0) & is_jump[1:]
    frozen = jax.lax.stop_gradient(nodes)
    shift = frozen - jnp.nextafter(frozen, jnp.asarray(-jnp.inf, nodes.dtype))
    nodes = jnp.where(before_jump[:, None], nodes - shift, nodes)
    return breaks, nodes, _interpolate_panels(grid, nodes)


def _panel_fractions(num_panels: int, grading: float | str) -> np.ndarray:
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


def _base_grid(problem: Problem, *, num_panels, nodes_per_panel, grading, covariance, solver,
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
    x_np, w_np, denom_np, coef_np = _rule(nodes_per_panel)
    rule = _Rule(*(xp.asarray(a, dtype) for a in (x_np, w_np, denom_np, coef_np)))
    fractions = _panel_fractions(num_panels, grading)
    span = t1 - t0
    cov_breaks = xp.concatenate([t0 + span * xp.asarray(fractions[:-1], dtype), t1[None]])
    cov_nodes = _panel_nodes(cov_breaks, rule.nodes)
    if covariance == "closed_form":
        cov_panels, mean_panels, result, stats = _covariance_closed_form(
            system, t0, span, fractions, x_np, cov0, mean0)
        cov_panels = cov_panels.astype(dtype)
    else:
        cov_panels, mean_panels, result, stats = _covariance_ode(
            system, t0, t1, cov_nodes.reshape(-1), cov0, solver, rtol, atol, max_steps, throw,
            mean0)
        cov_panels = cov_panels.reshape(cov_nodes.shape + cov_panels.shape[-2:])
        if mean_panels is not None:
            mean_panels = mean_panels.reshape(cov_nodes.shape + mean_panels.shape[-1:])
    if mean_panels is not None:
        mean_panels = mean_panels.astype(dtype)
    weights = _report_weights(cov_breaks, ts, rule.weights, rule.integral_coefficients)
    grid = _SharedGrid(rule, cov_breaks, cov_panels, cov_breaks, cov_nodes, cov_panels,
                       weights.reshape(ts.shape[0], -1), mean_panels, mean_panels)
    return grid, result, stats


def _make_grid(problem: Problem, shared_jumps, *, base=None, **options):
    """The shared grid; `shared_jumps (J,)` (or `None`) become quadrature panel ends. `base`:
    the grid without jump times (`_base_grid`), if precomputed (`_constant_base_grid`);
    `options` are `_base_grid`'s."""
    if base is None:
        grid, result, stats = _base_grid(problem, **options)
    else:
        grid, result, stats = base, diffrax.RESULTS.successful, {}
    if shared_jumps is None or not shared_jumps.shape[0]:
        return grid, result, stats
    t0, t1, ts, dtype = problem.t0, problem.t1, problem.ts, problem.dtype
    rule = grid.rule
    breaks, nodes, cov = _split(grid, shared_jumps.astype(dtype), t0, t1)
    mean = None if grid.mean_panels is None else _interpolate_panels(grid, nodes,
                                                                          grid.mean_panels)
    weights = _report_weights(breaks, ts, rule.weights, rule.integral_coefficients)
    grid = _SharedGrid(rule, grid.cov_breaks, grid.cov_panels, breaks, nodes, cov,
                       weights.reshape(ts.shape[0], -1), grid.mean_panels, mean)
    return grid, result, stats


def _constant_base_grid(problem: Problem, *, covariance, num_panels, nodes_per_panel, grading,
                        shared_mean) -> _SharedGrid | None:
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
    if any(isinstance(x, Tracer) for x in jax.tree.leaves(rest)):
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
    grid = _base_grid(rest, num_panels=num_panels, nodes_per_panel=nodes_per_panel,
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


def _corridor_and_jump_groups(corridor_fn):
    """`p -> (corridor_fn(p), its jump-time groups)`, for `_abstract_probe`: the groups that
    come back concrete are constants (shared by every candidate: panel ends of the shared
    grid), the others depend on the parameters or on an enclosing trace."""
    def probe(p):
        corridor = corridor_fn(p)
        groups = corridor.jump_time_groups() if isinstance(corridor, Corridor) else ()
        return corridor, groups
    return probe


class _MeanOptions(eqx.Module):
    """How a candidate gets its mean: `shared` (from the grid, interpolated where its nodes
    moved) or, with a per-candidate drift, its own ODE (`solver`, `rtol`, `atol`,
    `max_steps`, `throw`)."""

    solver: diffrax.AbstractSolver
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    throw: bool = eqx.field(static=True)


def _candidate(corridor: Corridor, *, own_jumps, problem: Problem, hazard, state,
               grid: _SharedGrid, samples, drift=None, mean_options=None):
    """`(log P_a (times,), m_y (times,) or None)` of one corridor on the shared grid.
    `own_jumps (J,)` (or `None`): this candidate's jump times that are not in the shared grid;
    they split its panels, and `Σ` (and a shared mean) at the moved nodes comes from the
    covariance panels' interpolants. `samples`: the check times of `check_corridor` (`None`:
    checked already). `drift`: this candidate's own drift `b_p(t)` (added to the system's), or
    `None`; its mean then comes from one small ODE solve at its nodes (`mean_options`)."""
    system, t0, t1, ts, dtype = problem.system, problem.t0, problem.t1, problem.ts, problem.dtype
    rule = grid.rule
    if own_jumps is not None and own_jumps.shape[0]:
        breaks, nodes, cov = _split(grid, own_jumps.astype(dtype), t0, t1)
        weights = _report_weights(breaks, ts, rule.weights, rule.integral_coefficients)
        weights = weights.reshape(ts.shape[0], -1)
        moved = True
    else:
        nodes, cov, weights = grid.nodes, grid.cov, grid.report_weights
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
            mean_nodes = _interpolate_panels(grid, nodes, grid.mean_panels).reshape(
                -1, grid.mean_panels.shape[-1])
        else:
            mean_nodes = grid.mean.reshape(-1, grid.mean.shape[-1])
        mean_jumps = _interpolate(grid, at, grid.mean_panels)
        mean_ts = _interpolate(grid, ts, grid.mean_panels)

    # ---- the hazard at every node: the one shared implementation, one vectorised call.
    # With a mean, against the walls of the fluctuation, `d - m_y` moving at `ḋ - ṁ_y`,
    # `ṁ_y = C (A m + b)` (C G = 0) ----
    flat_cov = cov.reshape((-1,) + cov.shape[-2:])
    if mean_nodes is None:
        rate = jax.vmap(lambda t, S: hazard_rate(hazard, state, system, corridor, t, S,
                                                 dtype=dtype, t0=t0))(flat_nodes, flat_cov)
    else:
        def node_rate(t, S, m):
            b = system.drift_at(t) if drift is None else system.drift_at(t) + drift(t)
            dm = mean_rhs(system.A(t), b, m)
            return hazard_rate(hazard, state, system, corridor, t, S, dtype=dtype,
                               mean_y=C @ m, mean_y_rate=C @ dm, t0=t0)
        rate = jax.vmap(node_rate)(flat_nodes, flat_cov, mean_nodes)
    rate = rate.astype(dtype)

    # ---- Λ at the report times: Gauss-Legendre on whole panels, the integrated interpolant
    # on the panel containing the report time (one (times, nodes) matrix) ----
    cum_hazard = weights @ rate

    # ---- start and jumps (switch-on, removal, wall jumps): the truncated-Gaussian law, for
    # the fluctuation's walls with a mean (as the joint engine) ----
    mean_y0 = None if not with_mean else C @ problem.mean_at_start()
    walls0 = fluctuation_walls(corridor, t0, "right", mean_y0)
    log_n0 = log_prob_inside_walls(walls0, C @ problem.cov0 @ C)
    if jumps.shape[0]:
        cov_y = jnp.einsum("i,jik,k->j", C, _interpolate(grid, at), C)
        mean_y_jumps = None if mean_jumps is None else mean_jumps @ C
        log_factors = jax.vmap(lambda t, v, m: log_jump_factor(corridor, t, v, m))(
            at, cov_y, mean_y_jumps).astype(dtype)
    else:
        log_factors = jnp.zeros((0,), dtype)
    log_rel = log_reliability_from_parts(ts, t0, log_n0, jumps, log_factors, cum_hazard)
    if samples is not None:
        log_rel = check_corridor(corridor, samples, t0, t1, log_rel)
    if drift is not None:
        assert mean_nodes is not None
        b_nodes = jax.vmap(drift)(flat_nodes)
        log_rel = eqx.error_if(log_rel, ~jnp.all(jnp.isfinite(b_nodes)),
                               "a candidate's drift (`drift_fn(p)(t)`) contains NaN or inf")
    mean_y = None if mean_ts is None else mean_ts @ C
    return log_rel, mean_y


def _report_weights(breaks, ts, w, coef):
    """`(times, P, K)` quadrature weights with `Λ(ts_i) = Σ_pk W[i, p, k] C(t_pk)`: full
    Gauss-Legendre weights on the panels before `ts_i`, `∫_{-1}^{u} ℓ_k` on its own panel."""
    xp = array_namespace(breaks, ts, w, coef)
    widths = xp.diff(breaks)
    num_panels = widths.shape[0]
    half = 0.5 * widths
    idx = _panel_index(breaks, ts)
    u_ts = _local_coordinate(ts, breaks[idx], widths[idx])
    panel = xp.arange(num_panels)
    full = xp.where((panel[None, :] < idx[:, None])[..., None], (half[:, None] * w)[None], 0.0)
    partial = half[idx][:, None] * _basis_integral(u_ts, coef)  # (times, K)
    own = (panel[None, :] == idx[:, None])[..., None]
    return full + xp.where(own, partial[:, None, :], 0.0)


# ---------------------------------------------------------------------------------------------
# The public function.
# ---------------------------------------------------------------------------------------------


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
    num_panels: int = DEFAULT_NUM_PANELS,
    nodes_per_panel: int = DEFAULT_NODES_PER_PANEL,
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
      reuse it: it is a static argument of the compiled function.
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
      `m' = A m + b + b_p` (`q` states, vmapped; `solver`, `rtol`, `atol` as for the
      covariance ODE) saved at its nodes. Like `corridor_fn`, a static argument: define it
      once.
    - `num_panels`: Gauss-Legendre panels on `[t0, t1]` (`P`; jump times add panel ends).
    - `nodes_per_panel`: Gauss-Legendre nodes per panel (`K`, 1 to 32).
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
    - `solver`, `rtol`, `atol`, `max_steps`, `throw`: for the covariance ODE (default
      `diffrax.Tsit5()`, `rtol, atol` 1e-10, 1e-14 in float64 and 1e-6, 1e-9 in float32);
      unused by the closed form.
    - `chunk_size`: candidates evaluated together (memory is `O(chunk_size · nodes)`); chunks
      run one after another with `lax.map`. Default: all at once up to 2048, else even
      chunks of at most 2048.
    - `devices`: the devices to shard the batch over (default `jax.devices()`); the batch axis
      is split over a one-axis `Mesh` with `NamedSharding`.

    **Returns:** a `FirstExcursionSolution` whose `log_reliability`, `p_hit`, `reliability`,
    `ts`, `cov_y` and `mean_y` have shape `(batch, times)`; `cov` is the shared
    `(times, q, q)` (it does not depend on the walls, and a batch copy would cost
    `batch · times · q²`). `stats` are those of the covariance solve.

    **Raises:** `TypeError` / `ValueError` as `first_excursion` for the plant, times and
    `cov0` (and, on the first candidate, its corridor); `TypeError` for a `corridor_fn` that is
    not callable or does not return a `Corridor`; `ValueError` for `params` without a common
    leading batch axis, out-of-range `num_panels`, `nodes_per_panel`, `grading`,
    `chunk_size`, an unknown `covariance`, `"closed_form"` for a time-varying plant (or a
    time-varying drift), a `drift_fn` that is not callable, or no `devices`. Traced values
    are checked with `eqx.error_if`, for every candidate.
    """
    problem = make_problem(system, None, t0, t1, ts, cov0, mean0)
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
    if not any(isinstance(x, Tracer) for x in leaves):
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
    if covariance not in ("auto", "closed_form", "ode"):
        raise ValueError(f"`covariance` must be 'auto', 'closed_form' or 'ode', got "
                         f"{covariance!r}")
    if covariance == "auto":
        covariance = "closed_form" if closed_form_ok else "ode"
    if covariance == "closed_form" and not closed_form_ok:
        raise ValueError("`covariance='closed_form'` needs a time-invariant plant (constant "
                         "`A`, `G` and drift); use 'ode'")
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
    rtol, atol = default_tolerances(problem.dtype, rtol, atol, kind="covariance")
    base_grid = _constant_base_grid(problem, covariance=covariance, num_panels=int(num_panels),
                                    nodes_per_panel=int(nodes_per_panel), grading=grading,
                                    shared_mean=problem.has_mean and drift_fn is None)
    return _solve_batch(problem, corridor_fn, params, hazard, num_panels=int(num_panels),
                        nodes_per_panel=int(nodes_per_panel), grading=grading,
                        covariance=covariance, solver=solver, rtol=rtol, atol=atol,
                        max_steps=max_steps, chunk_size=int(chunk_size), mesh=mesh,
                        throw=throw, batch=batch, drift_fn=drift_fn, base_grid=base_grid)


def _check_is_corridor(corridor):
    if not isinstance(corridor, Corridor):
        raise TypeError(f"`corridor_fn` must return a fxjax.Corridor, got "
                        f"{type(corridor).__name__}")


def _abstract_probe(fn, *args):
    """`fn(*args)` traced, not run: the output's leaves that are constants of the trace (not
    depending on `args`) with their values, the others as `jax.ShapeDtypeStruct`s (which the
    concrete checks skip, as tracers)."""
    closed, shape = jax.make_jaxpr(fn, return_shape=True)(*args)
    consts = dict(zip(closed.jaxpr.constvars, closed.consts))
    leaves, treedef = jax.tree.flatten(shape)
    values = [v.val if isinstance(v, jex.core.Literal) else consts.get(v, abstract)
              for v, abstract in zip(closed.jaxpr.outvars, leaves)]
    return jax.tree.unflatten(treedef, values)


def closed_form_applies(system: LinearSystem) -> bool:
    """Whether `Σ` (and the mean) have the closed form: constant `A`, `G` and drift."""
    return system.time_invariant and (system.drift is None or is_time_invariant(system.drift))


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
                 nodes_per_panel, grading, covariance, solver, rtol, atol, max_steps,
                 chunk_size, mesh, throw, batch, drift_fn=None, base_grid=None):
    problem = check_problem(problem)
    system, ts, dtype = problem.system, problem.ts, problem.dtype
    state = hazard.init(system)
    params = jax.tree.map(jnp.asarray, params)

    # ---- probe one candidate: its type, and which jump times depend on the parameters ----
    # Traced apart (`_abstract_probe`), not into this program: under `grad` its operations
    # would be linearised too, and only their structure and the constant groups are used.
    # A `corridor_fn` whose every jump time moves with its parameters says so
    # (`_jumps_follow_params`, e.g. a planar path's): no probe, no shared jump times.
    all_traced = bool(getattr(corridor_fn, "_jumps_follow_params", False))
    if all_traced:
        traced_groups, shared_jumps = (), None
    else:
        probe, groups = _abstract_probe(_corridor_and_jump_groups(corridor_fn),
                                       jax.tree.map(lambda x: x[0], params))
        _check_is_corridor(probe)
        traced_groups = tuple(i for i, g in enumerate(groups) if not is_concrete(g))
        shared = [groups[i] for i in range(len(groups)) if i not in traced_groups]
        shared_jumps = jnp.concatenate(shared).astype(dtype) if shared else None

    grid, result, stats = _make_grid(problem, shared_jumps, base=base_grid,
                                     num_panels=num_panels, nodes_per_panel=nodes_per_panel,
                                     grading=grading, covariance=covariance, solver=solver,
                                     rtol=rtol, atol=atol, max_steps=max_steps, throw=throw,
                                     shared_mean=problem.has_mean and drift_fn is None)
    samples = check_samples(problem)
    mean_options = _MeanOptions(solver, rtol, atol, max_steps, throw)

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
        return _candidate(corridor, own_jumps=own, problem=problem, hazard=hazard,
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
        log_rel, mean_y = jax.vmap(one)(jax.tree.map(lambda c: c[0], chunks))
        log_rel, mean_y = jax.tree.map(lambda x: x[None], (log_rel, mean_y))
    else:
        log_rel, mean_y = jax.lax.map(jax.vmap(one), chunks)
    if mesh is not None:
        log_rel = jax.lax.with_sharding_constraint(log_rel, spec)
    log_rel = log_rel.reshape((padded,) + log_rel.shape[2:])[:batch]
    if mean_y is not None:
        mean_y = mean_y.reshape((padded,) + mean_y.shape[2:])[:batch]
    stats = dict(stats, **_quadrature_stats(grid))
    return make_solution(system.C, ts, log_rel, _interpolate(grid, ts), stats, result,
                         mean_y=mean_y)


def _quadrature_stats(grid: _SharedGrid) -> dict:
    num_panels, num_nodes = grid.nodes.shape
    return {"quadrature_panels": jnp.asarray(num_panels),
            "quadrature_nodes": jnp.asarray(num_panels * num_nodes)}


def check_quadrature_options(num_panels, nodes_per_panel, grading, *, time_invariant,
                             from_rest):
    """Validates the quadrature options; returns `(num_panels, nodes_per_panel, grading)`
    with the defaults filled in. Default grading: `"dyadic"` from rest (`cov0=None`) for a
    time-invariant plant (three runs of equal panels that share their node offsets, see
    `_panel_fractions`), `1` from a given `cov0` (equal panels), and `1.5` for a
    time-varying plant (its nodes are save times of one ODE solve, nothing to share)."""
    num_panels = DEFAULT_NUM_PANELS if num_panels is None else num_panels
    nodes_per_panel = DEFAULT_NODES_PER_PANEL if nodes_per_panel is None else nodes_per_panel
    for name, val, lo, hi in (("num_panels", num_panels, 1, 100_000),
                              ("nodes_per_panel", nodes_per_panel, 1, 32)):
        if not isinstance(val, (int, np.integer)) or not lo <= val <= hi:
            raise ValueError(f"`{name}` must be an integer in [{lo}, {hi}], got {val!r}")
    if grading is None:
        grading = ("dyadic" if from_rest else 1.0) if time_invariant else 1.5
    if grading == "dyadic":
        return int(num_panels), int(nodes_per_panel), "dyadic"
    if (isinstance(grading, bool) or not isinstance(grading, (int, float))
            or not 1.0 <= grading <= 4.0):
        raise ValueError(f"`grading` must be 'dyadic' or a number in [1, 4], got {grading!r}")
    return int(num_panels), int(nodes_per_panel), float(grading)


@eqx.filter_jit
def _solve_single(problem: Problem, hazard, *, num_panels, nodes_per_panel, grading,
                  covariance, solver, rtol, atol, max_steps, throw, base_grid=None):
    """The quadrature engine for one corridor (`first_excursion(engine="quadrature")`): the
    batched engine's grid and `_candidate`, with every jump time of the corridor a panel end
    of the grid."""
    # The corridor's checks (its walls are usually traced: the parameters being optimised)
    # go on the result, as for each candidate of the batch, not on `t1`, `ts`, `cov0`: what
    # depends only on the plant and the times (`Σ` at the nodes, the report weights) then
    # stays a constant of the compiled program when those are, and XLA folds it.
    corridor = problem.corridor
    assert corridor is not None  # one corridor (make_problem)
    problem = check_problem(problem.replace(corridor=None)).replace(corridor=corridor)
    system, ts, dtype = problem.system, problem.ts, problem.dtype
    state = hazard.init(system)
    jumps = corridor.jump_times().astype(dtype)
    grid, result, stats = _make_grid(problem, jumps if jumps.shape[0] else None,
                                     base=base_grid, num_panels=num_panels,
                                     nodes_per_panel=nodes_per_panel,
                                     grading=grading, covariance=covariance, solver=solver,
                                     rtol=rtol, atol=atol, max_steps=max_steps, throw=throw,
                                     shared_mean=problem.has_mean)
    log_rel, mean_y = _candidate(corridor, own_jumps=None, problem=problem, hazard=hazard,
                                 state=state, grid=grid, samples=check_samples(problem))
    stats = dict(stats, **_quadrature_stats(grid))
    stats.setdefault("num_steps", stats["quadrature_panels"])
    return make_solution(system.C, ts, log_rel, _interpolate(grid, ts), stats, result,
                         mean_y=mean_y)
