"""Helpers shared by the clumping-aware hazards: safe division, Gauss-Legendre nodes, the
past of a time-varying plant by RK4 backwards, a past covariance from its reconstruction, and
the probability of a 2-D Gaussian inside a disk."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr, ndtri

from .._system import covariance_rhs


def safe_div(a, b, floor):
    """`a / b` where `|b| > floor`, else 0 (double-where: finite gradients)."""
    ok = jnp.abs(b) > floor
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


def gauss_legendre(num: int):
    """Gauss-Legendre nodes and weights on `[-1, 1]` (numpy)."""
    x, w = np.polynomial.legendre.leggauss(num)
    return x, w


class TimeVaryingPlant(eqx.Module):
    """A time-varying plant's `A(t)`, `G(t)`: the look-back is integrated at each `t`."""

    A: Callable
    G: Callable


def backward_transition(A_fn, G_fn, t, tau, cov, num_steps):
    """`Σ(t - τ)` and `Φ(t, t - τ)` of a time-varying plant from `Σ(t)`: classical RK4 in
    `s` from `t` down to `t - τ` on `dΣ/ds = AΣ + ΣAᵀ + GGᵀ` and `∂Φ(t, s)/∂s = -Φ(t, s) A(s)`
    (the exact inverse of the forward propagation, so exact up to the RK4 error
    `O((ω h)⁴)`, `h = τ/num_steps`). Matmul only."""
    q = cov.shape[0]
    h = -tau / num_steps

    def f(s, S, P):
        A = A_fn(s)
        G = G_fn(s)
        return covariance_rhs(A, G, S), -P @ A

    S = cov
    P = jnp.eye(q, dtype=cov.dtype)
    s = t
    for _ in range(num_steps):
        k1 = f(s, S, P)
        k2 = f(s + 0.5 * h, S + 0.5 * h * k1[0], P + 0.5 * h * k1[1])
        k3 = f(s + 0.5 * h, S + 0.5 * h * k2[0], P + 0.5 * h * k2[1])
        k4 = f(s + h, S + h * k3[0], P + h * k3[1])
        S = S + h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        P = P + h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        s = s + h
    return S, P


def disk_regulariser(dtype) -> float:
    """`reg` of `disk_probability` (and of its radial form): a variance floor relative
    to `radius²`, `1e-2 · √eps` of the dtype (the envelope and look-back hazards share it)."""
    return float(np.sqrt(np.finfo(dtype).eps)) * 1e-2


def disk_probability(mean, cov, radius, nodes, weights, reg):
    """`P(|z| < radius)` for `z ~ N(mean, cov)` in 2-D: `P = ∫ P(|z₂| < √(ρ² - z₁²) | z₁)
    dΦ(z₁)`, Gauss-Legendre in the probability coordinate `u = Φ((z₁ - mean₁)/sd₁)` over the
    disk's range (so the Gaussian weight needs no resolving: exact for a point mass), exact
    normal cdf in `z₂ | z₁`. `reg` (a variance, relative to `radius²`) regularises a
    (near-)deterministic `z`."""
    dtype = mean.dtype
    r2 = radius * radius
    # Clamped so that an indefinite reconstruction (other starts) gives no NaN.
    v11 = jnp.maximum(cov[0, 0], 0.0) + reg * r2
    v22 = jnp.maximum(cov[1, 1], 0.0) + reg * r2
    v12 = jnp.clip(cov[0, 1], -jnp.sqrt(v11 * v22), jnp.sqrt(v11 * v22))
    s1 = jnp.sqrt(v11)
    cond_var = jnp.maximum(v22 - v12 * v12 / v11, reg * r2)
    s2 = jnp.sqrt(cond_var)
    u_lo = ndtr((-radius - mean[0]) / s1)
    u_hi = ndtr((radius - mean[0]) / s1)
    eps = jnp.finfo(dtype).eps
    u = jnp.clip(0.5 * (u_hi + u_lo) + 0.5 * (u_hi - u_lo) * nodes, eps, 1.0 - eps)
    z1 = mean[0] + s1 * ndtri(u)
    m2 = mean[1] + v12 / v11 * (z1 - mean[0])
    width = jnp.sqrt(jnp.maximum(r2 - z1 * z1, 0.0))
    inner = ndtr((width - m2) / s2) - ndtr((-width - m2) / s2)
    return jnp.clip(0.5 * (u_hi - u_lo) * jnp.sum(weights * inner), 0.0, 1.0)


def ramp_past_covariance(M, dtype):
    """A past covariance from its reconstruction `M` (PSD when the look-back stays after
    the start, NSD from rest before it, where `Σ(t-τ) = 0`): `M (ρ + 1)/2` clipped to
    `[0, 1]`, `ρ = tr M / |M|_F` (keeps the hazard continuous for an indefinite `M`, from
    starts other than rest or stationarity)."""
    M = 0.5 * (M + M.T)
    norm2 = jnp.sum(M * M)
    nonzero = norm2 > jnp.finfo(dtype).tiny
    rho = jnp.trace(M) / jnp.sqrt(jnp.where(nonzero, norm2, 1.0))
    return M * jnp.where(nonzero, jnp.clip(0.5 * (rho + 1.0), 0.0, 1.0), 0.0)
