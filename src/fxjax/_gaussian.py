"""Gaussian helpers in a stable, gradient-safe form (paper, Eq. 2-5).

Every division, `log` and `sqrt` of a quantity that can vanish (the start from zero
covariance: `Σ_y = 0`, `Σ_c = 0`) uses the double-where pattern: the unsafe input is
replaced *before* the operation, so values and gradients stay finite.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax.scipy.special import erfc

_SQRT_HALF = 0.7071067811865476
_INV_SQRT_2PI = 0.3989422804014327


def variance_floor(dtype) -> float:
    """Below this a variance is treated as zero (≈1e-154 in float64, 1e-19 in float32)."""
    return float(np.finfo(dtype).tiny) ** 0.5


def max_exponent(dtype) -> float:
    """`x²/var` beyond which `exp(-x²/2var)` underflows (≈1400 in float64, 170 in float32)."""
    return -2.0 * float(np.log(np.finfo(dtype).tiny)) * 0.98


def log_prob_inside(lower, upper, var):
    """`log n`, `n = P(d_L < y < d_U)` for `y ~ N(0, var)` (Eq. 5), accurate when `n` is
    close to 1 (far walls: `log n = log1p(-tails)`) and when the corridor lies to one side
    of 0 (a difference of two upper tails, each from `erfc`).

    `lower` may be `-inf` and `upper` `+inf`. For `var = 0`, `n` is 1 when `0` is inside
    the corridor and 0 otherwise; for `lower ≥ upper` it is 0. The result is clamped below at
    `log(tiny)`. Two `erfc` values from one call (vectorised over both walls): this sits in
    the innermost loop of every solve.
    """
    dtype = jnp.result_type(lower, upper, var)
    floor = variance_floor(dtype)
    tiny = float(np.finfo(dtype).tiny)
    tiny_log = float(np.log(tiny))
    degenerate = var <= floor
    s = jnp.sqrt(jnp.where(degenerate, 1.0, var))
    # A missing wall (±inf) sits at ∓10⁴σ: its tail is far below anything representable, and
    # finite, so no inf - inf or 0 · inf reaches a gradient.
    lower_finite = jnp.isfinite(lower)
    upper_finite = jnp.isfinite(upper)
    a = jnp.where(lower_finite, jnp.where(lower_finite, lower, 0.0) / s, -1e4)
    b = jnp.where(upper_finite, jnp.where(upper_finite, upper, 0.0) / s, 1e4)
    # Upper-tail masses beyond |a| and |b|: P(z > |a|), P(z > |b|) (one `erfc` of both).
    tail_a, tail_b = 0.5 * erfc(jnp.abs(jnp.stack(jnp.broadcast_arrays(a, b))) * _SQRT_HALF)
    straddle = (a <= 0) & (b >= 0)
    # Straddling 0: n = 1 - tail_a - tail_b. To one side: n = |tail_a - tail_b|.
    tails = jnp.minimum(tail_a + tail_b, 1.0 - float(np.finfo(dtype).eps))
    log_straddle = jnp.log1p(-jnp.where(straddle, tails, 0.0))
    side = jnp.abs(tail_a - tail_b)
    side_ok = ~straddle & (side > tiny)
    log_side = jnp.log(jnp.where(side_ok, side, 1.0))
    log_n = jnp.where(straddle, log_straddle, jnp.where(side_ok, log_side, tiny_log))
    log_n_degenerate = jnp.where((lower < 0) & (upper > 0), 0.0, tiny_log)
    log_n = jnp.where(degenerate, log_n_degenerate, log_n)
    log_n = jnp.where(lower < upper, log_n, tiny_log)  # an empty corridor holds nothing
    return jnp.maximum(log_n, tiny_log)


def _std_normal_cdf(z):
    """`Φ(z)` from one `erfc` call (accurate in both tails)."""
    return 0.5 * erfc(-z * _SQRT_HALF)


def expected_positive_part(mean, var):
    """`E[u⁺]` for `u ~ N(mean, var)`: `var N(mean : 0, var) + mean E_1(mean : 0, var)`,
    which is `max(mean, 0)` at `var = 0`."""
    return expected_positive_part_and_cdf(mean, var)[0]


def expected_positive_part_and_cdf(mean, var):
    """`(E[u⁺], P(u > 0))` for `u ~ N(mean, var)`, sharing one `erfc` call."""
    return _positive_part(mean, var, 1.0, 0.0)


def weighted_expected_positive_part(mean, var, weight, log_weight):
    """`E[u⁺] · weight` for `u ~ N(mean, var)` and `weight = e^{log_weight} ≥ 0` (given both
    ways): the density term `s φ(mean/s) · weight` is the one exponential
    `exp(log_weight − mean²/2var)`, so a Gaussian weight (a region's edge density) costs no
    second `exp`."""
    return _positive_part(mean, var, weight, log_weight)[0]


def _positive_part(mean, var, weight, log_weight):
    dtype = jnp.result_type(mean, var)
    degenerate = var <= variance_floor(dtype)
    var_safe = jnp.where(degenerate, 1.0, var)
    s = jnp.sqrt(var_safe)
    z = mean / s
    cdf = _std_normal_cdf(z)
    smooth = s * jnp.exp(log_weight - 0.5 * z * z) * _INV_SQRT_2PI + mean * cdf * weight
    positive = jnp.where(degenerate, jnp.maximum(mean, 0.0) * weight, smooth)
    prob = jnp.where(degenerate, (mean > 0).astype(dtype), cdf)
    return positive, prob
