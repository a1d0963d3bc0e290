"""Small dense linear algebra from matmuls and elementwise operations only.

On XLA's CPU runtime a LAPACK custom call (`getrf`, `trsm`, `syevd`, `potrf`, ... behind
`jax.scipy.linalg.expm`, `jnp.linalg.solve`, `inv`, `eigh`, `cholesky`) that is batched, by
`vmap` or inside a loop, fans its batch out into the intra-op thread pool it runs on and waits;
two such calls running at once on a two-thread pool wait for each other for ever (see
`docs/xla_cpu_lapack_deadlock.md`). fxjax's matrices are small (the state dimension `q`, or
`2q` for Van Loan's block), so the few factorisations it needs are written here without LAPACK.
`tests/test_no_lapack.py` asserts that no compiled fxjax program contains a LAPACK call.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.core import Tracer
from jaxtyping import Array, Float


def is_concrete(*xs) -> bool:
    """No tracer and no abstract value (`jax.ShapeDtypeStruct`, from a traced probe): the one
    test of whether a value can be read on the host (checks, grids, static choices)."""
    return not any(isinstance(x, (Tracer, jax.ShapeDtypeStruct)) for x in xs)


def cross_2d(a, b):
    """`a × b = a_x b_y - a_y b_x` of 2-vectors on the last axis (NumPy or JAX arrays,
    broadcast)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def array_namespace(*xs) -> Any:
    """`numpy` when every `x` is a NumPy array or scalar, else `jax.numpy`. The closed-form
    covariance of a constant plant is written once against this namespace: evaluated with
    NumPy when all its inputs are concrete (no compilation, a constant of the caller's
    program), with `jax.numpy` when they are traced (differentiable)."""
    return np if all(isinstance(x, (np.ndarray, np.generic, float, int)) for x in xs) else jnp


# Taylor coefficients 1/k! of the degree-19 polynomial used after scaling to ‖X‖₁ ≤ 1: the
# truncation error is below ‖X‖²⁰/20! ≈ 4e-19 (relative to ‖e^X‖ ≥ e^{-1}), under float64's
# rounding. Evaluated by Paterson-Stockmeyer in blocks of 5: 7 matmuls.
_TAYLOR = np.array([1.0 / np.prod(np.arange(1, k + 1, dtype=np.float64)) for k in range(20)])

# Squarings are unrolled and masked (a traced trip count would make reverse mode impossible):
# ‖X‖₁ up to 2^MAX_SQUARINGS ≈ 1.7e7 is exact to rounding; `expm` reports larger arguments.
MAX_SQUARINGS = 24


def _squarings(norm, max_squarings: int):
    """`(s, too_large)` for a traced scaled norm: `s = ⌈log₂ norm⌉` (0 for `norm ≤ 1`,
    capped at `max_squarings`, no gradient) and whether the cap was exceeded."""
    log2 = jnp.log2(jnp.where(norm > 1.0, norm, 1.0))  # double-where: log2(0) never formed
    s = jnp.ceil(jax.lax.stop_gradient(log2)).astype(jnp.int32)
    s = jnp.where(norm > 1.0, s, 0)
    return jnp.minimum(s, max_squarings), s > max_squarings


def expm(X: Float[Array, "n n"], *, max_squarings: int = MAX_SQUARINGS) -> Float[Array, "n n"]:
    """`e^X` by scaling and squaring a degree-19 Taylor polynomial: matmuls only, so it is
    safe under `vmap` and in loops on every backend, and differentiable in both modes.

    `X` is scaled by `2^-s` with `s = ⌈log₂ ‖X‖₁⌉` (per matrix, so a batch of small and large
    arguments is accurate for each), then squared `s` times. Arguments with
    `‖X‖₁ > 2^max_squarings` give NaN (which the callers' `eqx.error_if` checks report)."""
    n = X.shape[-1]
    dtype = X.dtype
    s, too_large = _squarings(jnp.max(jnp.sum(jnp.abs(X), axis=-2)), max_squarings)
    Y = X * jnp.exp2(-s.astype(dtype))
    eye = jnp.eye(n, dtype=dtype)
    powers = [eye, Y]
    for _ in range(3):
        powers.append(powers[-1] @ Y)  # Y², Y³, Y⁴
    Y5 = powers[-1] @ Y
    c = _TAYLOR.astype(dtype)

    def block(i):
        return sum(c[5 * i + j] * powers[j] for j in range(5))

    E = block(3)
    for i in (2, 1, 0):
        E = block(i) + Y5 @ E
    for k in range(max_squarings):
        E = jnp.where(k < s, E @ E, E)
    return jnp.where(too_large, jnp.nan, E)


def psd_factor(Q: Float[Array, "n n"], *, rtol: float | None = None) -> Float[Array, "n n"]:
    """A lower-triangular `L` with `L Lᵀ = Q` for a symmetric positive semi-definite `Q`:
    Cholesky without pivoting in which a pivot below `rtol · max diag(Q)` ends its column at
    zero (for a PSD matrix the rest of that column is then negligible too: `|q_ik|² ≤ q_ii
    q_kk`). Singular `Q` (integrated noise over short steps, a start from rest) are fine.
    Unrolled over `n` (fxjax's matrices are small). Default `rtol`: `n · 10 eps`."""
    n = Q.shape[-1]
    dtype = Q.dtype
    Q = 0.5 * (Q + Q.T)
    if rtol is None:
        rtol = n * 10 * float(jnp.finfo(dtype).eps)
    scale = jnp.maximum(jnp.max(jnp.abs(jnp.diagonal(Q))), jnp.finfo(dtype).tiny)
    rows = jnp.arange(n)
    S = Q
    columns = []
    for k in range(n):
        pivot = S[k, k]
        ok = pivot > rtol * scale
        root = jnp.sqrt(jnp.where(ok, pivot, 1.0))
        col = jnp.where(ok & (rows >= k), S[:, k] / root, 0.0)
        columns.append(col)
        S = S - jnp.outer(col, col)
    return jnp.stack(columns, axis=-1)


def is_positive_semidefinite(Q: Float[Array, "n n"], *, rtol: float = 1e-6) -> Array:
    """Whether the symmetric `Q` is PSD up to `rtol · max|Q|`: the residual of its
    semi-definite Cholesky factor (`psd_factor`) is small exactly when no negative pivot was
    dropped. A bool scalar; no LAPACK."""
    dtype = Q.dtype
    Q = 0.5 * (Q + Q.T)
    scale = jnp.maximum(jnp.max(jnp.abs(Q)), jnp.finfo(dtype).tiny)
    L = psd_factor(Q)
    return jnp.max(jnp.abs(L @ L.T - Q)) <= rtol * scale


# `scaled_expm_fractions`: Taylor degree 24 after scaling to ‖X‖₁ ≤ 2 (truncation below
# 2²⁵/25! ≈ 2e-18 relative to ‖e^X‖ ≥ e^{-2}; the terms' sum grows at most to e², a loss of
# three bits): a panel of the quadrature engine whose block norm is between 1 and 2 then
# needs no squaring.
_SCALED_DEGREE = 24
_SCALED_NORM = 2.0
_TAYLOR_SCALED = np.array([1.0 / np.prod(np.arange(1, k + 1, dtype=np.float64))
                           for k in range(_SCALED_DEGREE + 1)])


def scaled_expm_fractions(X: Float[Array, "n n"], fractions, *,
                          max_squarings: int = MAX_SQUARINGS):
    """`(E, s, too_large)`: `E_i = e^{f_i X 2^-s}` for the static `fractions f_i ∈ [0, 1]`
    (`(m, n, n)`), the scaling `s = ⌈log₂ (‖X‖₁ / 2)⌉` (at least 0, at most
    `max_squarings`; a Python int for a NumPy `X`, see `array_namespace`) and whether `‖X‖₁`
    exceeded `2^(max_squarings + 1)`. `e^{f_i X}` is
    then `E_i` squared `s` times (`expm_fractions`), or the same doubling in a form that
    suits the caller (Van Loan's `(Φ, Q)`: `fxjax._system.van_loan_fractions`).

    One scaling serves every `f_i ≤ 1` (`‖f_i X 2^-s‖₁ ≤ 2`), so the powers of
    `Y = X 2^-s` are formed once: `Y⁰ … Y²⁴` as a stack grown by doubling (`[Y¹…Y^k] Y^k`
    is one matmul of a `(k n, n)` stack: five in all), and every `E_i` is the degree-24
    Taylor sum `Σ_j f_i^j Y^j / j!`, all of them one `(m, 25) × (25, n²)` matmul. A handful
    of 2-D matmuls whatever `m`: no batched matmul (on XLA's CPU runtime a batch of tiny
    matmuls costs one call per matrix)."""
    fractions = np.asarray(fractions, dtype=np.float64)
    if fractions.ndim != 1 or np.any(fractions < 0) or np.any(fractions > 1):
        raise ValueError("`fractions` must be a 1-D array of numbers in [0, 1]")
    xp = array_namespace(X)
    n = X.shape[-1]
    dtype = X.dtype
    degree = _SCALED_DEGREE
    norm = float(np.abs(X).sum(axis=-2).max()) if xp is np else None
    if norm is not None:  # concrete: the scaling is a number
        s = int(np.ceil(np.log2(norm / _SCALED_NORM))) if norm > _SCALED_NORM else 0
        too_large = s > max_squarings
        s = min(s, max_squarings)
        Y = X * 2.0**-s
    else:
        s, too_large = _squarings(jnp.max(jnp.sum(jnp.abs(X), axis=-2)) / _SCALED_NORM,
                                  max_squarings)
        Y = X * jnp.exp2(-s.astype(dtype))
    stack, top = Y, Y  # [Y¹; …; Y^k] as a (k n, n) stack, and Y^k
    while stack.shape[0] // n < degree:
        k = stack.shape[0] // n
        more = stack[:min(k, degree - k) * n] @ top  # Y^{k+1} … Y^{min(2k, degree)}
        stack = xp.concatenate([stack, more])
        top = more[-n:]
    powers = xp.concatenate([xp.eye(n, dtype=dtype).reshape(1, n * n),
                             stack.reshape(degree, n * n)])  # Y⁰ … Y^degree
    coef = fractions[:, None] ** np.arange(degree + 1)[None, :] * _TAYLOR_SCALED[None, :]
    E = (xp.asarray(coef, dtype) @ powers).reshape(fractions.shape[0], n, n)
    return E, s, too_large


def expm_fractions(X: Float[Array, "n n"], fractions, *,
                   max_squarings: int = MAX_SQUARINGS) -> Float[Array, "m n n"]:
    """`e^{f_i X}` for the static `fractions f_i ∈ [0, 1]` (`(m,)`), all from one set of
    powers of `X`: `(m, n, n)`. Matmul-only, like `expm`: `scaled_expm_fractions`, then the
    `s` squarings, batched. The cost of `m` exponentials is then about that of two."""
    E, s, too_large = scaled_expm_fractions(X, fractions, max_squarings=max_squarings)
    return jnp.where(too_large, jnp.nan, _square(E, s, max_squarings))


# Squarings of `expm_fractions`: the first few unrolled and masked (the common case, cheap in
# both modes), the rest in a `lax.scan` of `lax.cond`s run only when needed (a traced trip
# count would rule out reverse mode; masked squarings all the way would cost 24 matmuls).
_UNROLLED_SQUARINGS = 4


def _square(E, s, max_squarings):
    unrolled = min(_UNROLLED_SQUARINGS, max_squarings)
    for i in range(unrolled):
        E = jnp.where(i < s, E @ E, E)
    if max_squarings <= unrolled:
        return E

    def tail(E):
        def body(E, i):
            return jax.lax.cond(i < s, lambda E: E @ E, lambda E: E, E), None

        return jax.lax.scan(body, E, jnp.arange(unrolled, max_squarings))[0]

    return jax.lax.cond(s > unrolled, tail, lambda E: E, E)
