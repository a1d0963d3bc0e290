"""The clamped uniform cubic B-spline of a planar path: its basis in numpy (Cox-de Boor,
constant matrices built once) and, at a traced parameter, the cubic of one span."""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

DEGREE = 3


def bspline_basis(num_control: int, u: np.ndarray):
    """`(B, dB)`: `(len(u), num_control)` values and parameter-derivatives of the clamped cubic
    B-spline basis at `u` (Cox-de Boor in numpy: constant matrices, built once)."""
    k = DEGREE
    inner = np.linspace(0.0, 1.0, num_control - k + 1)
    knots = np.concatenate([np.zeros(k), inner, np.ones(k)])

    def basis(degree, knots, u):
        # Degree-0 basis, right-closed at the last non-empty span so u = 1 is covered.
        n = len(knots) - 1
        b = np.zeros((u.shape[0], n))
        last = np.max(np.nonzero(knots[1:] > knots[:-1])[0])
        for i in range(n):
            if knots[i + 1] > knots[i]:
                b[:, i] = (u >= knots[i]) & ((u < knots[i + 1]) | ((i == last) & (u == 1.0)))
        for d in range(1, degree + 1):
            nb = np.zeros((u.shape[0], n - d))
            for i in range(n - d):
                left = knots[i + d] - knots[i]
                right = knots[i + d + 1] - knots[i + 1]
                if left > 0:
                    nb[:, i] += (u - knots[i]) / left * b[:, i]
                if right > 0:
                    nb[:, i] += (knots[i + d + 1] - u) / right * b[:, i + 1]
            b = nb
        return b

    B = basis(k, knots, u)
    # d/du of a degree-k spline: degree-(k-1) basis on the inner knots, times scaled differences.
    Bk1 = basis(k - 1, knots[1:-1], u)
    scale = k / (knots[k + 1:k + num_control] - knots[1:num_control])
    D = np.zeros((num_control - 1, num_control))
    idx = np.arange(num_control - 1)
    D[idx, idx + 1] = scale
    D[idx, idx] = -scale
    return B, Bk1 @ D


@functools.cache
def _span_polynomials(num_control: int) -> np.ndarray:
    """`M (n - 3, 4, 4)`: on span `j` of the uniform clamped cubic B-spline (`u` in
    `[j h, (j + 1) h]`, `h = 1 / (n - 3)`) the four non-zero basis functions, those of control
    points `j … j + 3`, are `[1, x, x², x³] @ M[j]` with `x = u / h - j`. Exact: each basis
    function is one cubic on a span, so four samples inside it determine it (numpy, once)."""
    spans = num_control - DEGREE
    x = np.array([0.125, 0.375, 0.625, 0.875])
    vander = np.vander(x, DEGREE + 1, increasing=True)
    M = np.empty((spans, DEGREE + 1, DEGREE + 1))
    for j in range(spans):
        B, _ = bspline_basis(num_control, (j + x) / spans)
        M[j] = np.linalg.solve(vander, B[:, j:j + DEGREE + 1])
    return M


def span_coefficients(control_points):
    """`(n - 3, 4, 2)`: the monomial coefficients `c_0 … c_3` (in `x = u / h - j`) of the
    spline's cubic on each span (`_span_polynomials` times the span's four control points),
    computed once per path so that an evaluation is one gather and a Horner sum."""
    n = control_points.shape[0]
    M = jnp.asarray(_span_polynomials(n), control_points.dtype)
    idx = np.arange(n - DEGREE)[:, None] + np.arange(DEGREE + 1)[None, :]
    return jnp.einsum("jab,jbc->jac", M, control_points[idx])


def point_and_derivatives(spans, u):
    """`(p, p', p'')` of the clamped cubic B-spline with span coefficients `spans`
    (`span_coefficients`) at a scalar `u ∈ [0, 1]` (clipped), each `(2,)`: one span's cubic,
    a few operations where Cox-de Boor with traced `u` takes hundreds (compile time and run
    time of every ray evaluation)."""
    num_spans = spans.shape[0]
    v = jnp.clip(u, 0.0, 1.0) * num_spans
    j = jnp.clip(jnp.floor(v), 0, num_spans - 1).astype(jnp.int32)
    x = v - j
    c0, c1, c2, c3 = spans[j]
    p = c0 + x * (c1 + x * (c2 + x * c3))
    dp = (c1 + x * (2.0 * c2 + x * 3.0 * c3)) * num_spans
    ddp = (2.0 * c2 + 6.0 * x * c3) * num_spans**2
    return p, dp, ddp
