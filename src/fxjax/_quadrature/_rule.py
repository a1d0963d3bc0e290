"""The panel rule: the `(2K+1)`-point Gauss-Kronrod rule on `[-1, 1]` with its embedded
`K`-point Gauss-Legendre rule, and the Lagrange basis on its nodes (to interpolate inside a
panel and to integrate up to any point of it).

The Kronrod rule adds `K+1` nodes to the `K` Gauss nodes (the zeros of the Stieltjes
polynomial `E_{K+1}`, orthogonal to every polynomial of degree `≤ K` under the weight
`P_K(x)`), and is exact to degree `3K+1`; the Gauss rule on the shared nodes is exact to
degree `2K-1`. The difference of the two on a panel estimates the Gauss rule's error there,
as in QUADPACK's `QK` rules; the engine reports the Kronrod value, whose error is much
smaller, so the estimate is conservative."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._linalg import array_namespace

# The largest `nodes_per_panel` (K, the Gauss order): 2K+1 nodes per panel.
MAX_GAUSS_NODES = 16


@functools.cache
def gauss_kronrod(num_gauss: int):
    """`(x, w_kronrod, w_gauss, basis_denominators, integral_coefficients,
    basis_derivatives)` of the
    `(2K+1)`-point Gauss-Kronrod rule, `K = num_gauss`, nodes increasing. `w_gauss` is the
    embedded Gauss rule on the same nodes (zero at the Kronrod nodes); `∫_{-1}^{x} ℓ_k(u) du
    = Σ_j coef[j, k] P_j(x)` (Legendre polynomials) for the Lagrange basis `ℓ_k` on the
    nodes; `basis_derivatives[i, k] = ℓ_k'(x_i)`. NumPy, float64."""
    leg = np.polynomial.legendre
    k = num_gauss
    x_gauss, w_gauss = leg.leggauss(k)
    # E_{K+1} = P_{K+1} + Σ_{j ≤ K} a_j P_j with ∫ P_K E_{K+1} P_i = 0 for i ≤ K (the
    # integrands have degree ≤ 3K+1: a (3K+4)-point Gauss rule is exact for them).
    xq, wq = leg.leggauss(3 * k + 4)
    basis = np.stack([leg.legval(xq, np.eye(k + 2)[j]) for j in range(k + 2)])
    moments = np.einsum("q,jq,iq->ij", wq * basis[k], basis, basis[:k + 1])
    a = np.linalg.solve(moments[:, :k + 1], -moments[:, k + 1])
    stieltjes = np.concatenate([a, [1.0]])
    x_new = np.sort(leg.legroots(stieltjes).real)
    for _ in range(3):  # Newton polish of the roots
        x_new = x_new - leg.legval(x_new, stieltjes) / leg.legval(x_new, leg.legder(stieltjes))
    x = np.concatenate([x_gauss, x_new])
    order = np.argsort(x)
    x = x[order]
    # Interpolatory weights on the 2K+1 nodes: exact for P_0 ... P_{2K}.
    vander = np.stack([leg.legval(x, np.eye(2 * k + 1)[m]) for m in range(2 * k + 1)])
    rhs = np.zeros(2 * k + 1)
    rhs[0] = 2.0
    w_kronrod = np.linalg.solve(vander, rhs)
    w_embedded = np.concatenate([w_gauss, np.zeros(k + 1)])[order]
    n = x.shape[0]
    denom = np.array([np.prod([x[i] - x[j] for j in range(n) if j != i]) for i in range(n)])
    # ℓ_i in the Legendre basis (`vander.T @ beta = I`), integrated from -1 (stable for every
    # K, where monomial coefficients lose digits past 15 nodes).
    beta = np.linalg.solve(vander.T, np.eye(n))
    coef = np.stack([leg.legint(beta[:, i], lbnd=-1.0) for i in range(n)], axis=1)
    # D[i, k] = ℓ_k'(x_i): `denom_i / ((x_i - x_k) denom_k)` off the diagonal,
    # `Σ_{j≠k} 1 / (x_k - x_j)` on it.
    gaps = x[:, None] - x[None, :]
    np.fill_diagonal(gaps, 1.0)
    derivatives = denom[:, None] / (gaps * denom[None, :])
    np.fill_diagonal(derivatives, (1.0 / gaps - np.eye(n)).sum(axis=1))
    return x, w_kronrod, w_embedded, denom, coef, derivatives


class Rule(eqx.Module):
    """The panel rule on `[-1, 1]` (`gauss_kronrod`) in the working dtype: `N = 2K+1`
    nodes, the Kronrod weights, the embedded Gauss weights, and the Lagrange basis data."""

    nodes: Float[Array, " N"]
    weights: Float[Array, " N"]
    gauss_weights: Float[Array, " N"]
    denominators: Float[Array, " N"]
    integral_coefficients: Float[Array, "N+1 N"]
    derivatives: Float[Array, "N N"]  # `ℓ_k'(x_i)`


def make_rule(num_gauss: int, dtype, xp=jnp) -> Rule:
    return Rule(*(xp.asarray(a, dtype) for a in gauss_kronrod(num_gauss)))


@jax.custom_jvp
def lagrange_basis(x, rule: Rule):
    """`ℓ_k(x)` on the rule's nodes for `x (...,)`: `(..., N)`, in product form (exact at the
    nodes, no 0/0): `∏_{j≠k} (x - x_j)` as the product of the prefix and suffix products
    (`2N` products, not a `(N, N)` masked product). Its derivative is `ℓ(x) D`
    (`Rule.derivatives`), exact since `ℓ_k'` has degree `N - 2`: one matrix product in the
    gradient instead of the reverse pass of the products. The rule is a constant (no
    tangent)."""
    nodes = rule.nodes
    diffs = jnp.asarray(x)[..., None] - nodes  # (..., N)
    k = nodes.shape[0]
    ones = jnp.ones_like(x)
    prefix, suffix = [ones], [ones]
    for j in range(1, k):
        prefix.append(prefix[-1] * diffs[..., j - 1])
        suffix.append(suffix[-1] * diffs[..., k - j])
    numer = jnp.stack([prefix[j] * suffix[k - 1 - j] for j in range(k)], axis=-1)
    return numer / rule.denominators


@lagrange_basis.defjvp
def _lagrange_basis_jvp(primals, tangents):
    x, rule = primals
    dx, _ = tangents
    basis = lagrange_basis(x, rule)
    return basis, (basis @ rule.derivatives) * jnp.asarray(dx)[..., None]


def basis_integral(x, coef):
    """`∫_{-1}^{x} ℓ_k`, `(..., N)`: the Legendre polynomials `P_j(x)` by their three-term
    recurrence, against `coef`."""
    xp = array_namespace(x)
    legendre = [xp.ones_like(x), x]
    for j in range(1, coef.shape[0] - 1):
        legendre.append(((2 * j + 1) * x * legendre[j] - j * legendre[j - 1]) / (j + 1))
    return xp.stack(legendre[:coef.shape[0]], axis=-1) @ coef


def local_coordinate(t, start, width):
    """`t` in the panel's coordinate on `[-1, 1]`. Clamped with `where`, not `clip`: at a
    panel end (`u = ±1` exactly: a jump time on a panel end) `clip`'s gradient would be
    halved (the tie rule of `max`); here it passes whole."""
    xp = array_namespace(t, start, width)
    width_safe = xp.where(width > 0, width, 1.0)
    u = 2.0 * (t - start) / width_safe - 1.0
    return xp.where(u < -1.0, -1.0, xp.where(u > 1.0, 1.0, u))


def panel_index(breaks, t):
    """The panel of `breaks` that contains `t` (any shape); a time at a panel end belongs to
    the panel on its right (the switch-on convention), `t1` to the last panel. By comparison
    with every interior end: `breaks` is short, and this is one fused op where a binary
    search would be a loop."""
    return array_namespace(breaks, t).sum(t[..., None] >= breaks[1:-1], axis=-1)
