"""The shared covariance `Σ(t)` (and a shared mean) at the nodes of the covariance panels:
Van Loan's closed form for a time-invariant plant, else one diffrax solve of the Riccati
equation alone (`Σ' = AΣ + ΣAᵀ + GGᵀ`; it does not depend on the walls, paper Section 2.2)."""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from .._linalg import array_namespace
from .._system import (
    LinearSystem,
    covariance_rhs,
    double_van_loan,
    is_time_invariant,
    mean_rhs,
    van_loan_fractions,
)


def _vec_propagator(phi, gain, q):
    """Van Loan's `(Φ(τ), Q(τ))` (any leading batch axes) as one matrix `F(τ)` acting on
    `z = (vec Σ, m, 1)`: `F = [[Φ⊗Φ, 0, vec Q], [0, Φ_z]]`, so that `F(τ) z(s) = z(s + τ)`
    (`vec(Φ Σ Φᵀ) = (Φ⊗Φ) vec Σ`, row-major). With a mean, `(Φ, Q)` are those of the
    augmented plant (see `covariance_closed_form`) and `Φ_z` acts on `(m, 1)`; without,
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


def covariance_closed_form(system, t0, span, fractions, x, cov0, mean0=None):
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


def covariance_ode(system, t0, t1, times, cov0, solver, rtol, atol, max_steps, throw,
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



def closed_form_applies(system: LinearSystem) -> bool:
    """Whether `Σ` (and the mean) have the closed form: constant `A`, `G` and drift."""
    return system.time_invariant and (system.drift is None or is_time_invariant(system.drift))
