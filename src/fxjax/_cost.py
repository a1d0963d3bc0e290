"""The planning cost `J = T / (1 - P_hit(T))` (Greytak & Hover 2009; paper, Section 1)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._solution import FirstExcursionSolution
from ._validation import require, require_all


def risk_cost(
    T: Float[ArrayLike, "*batch"] | FirstExcursionSolution,
    log_reliability: Float[ArrayLike, "*batch"] | None = None,
    *,
    p_hit: Float[ArrayLike, "*batch"] | None = None,
    log: bool = False,
) -> Float[Array, "*batch"]:
    """The risk cost `J = T / (1 - P_hit(T)) = T / P_a(T)`, computed as
    `log J = log T - log P_a(T)`, so it is exact and finite for tiny and for large `P_hit`.

    **Arguments:**

    - `T`: the manoeuvre time, or a `FirstExcursionSolution` (then `T = ts[-1]` and its
      last `log_reliability` is used; with a leading batch axis, one cost per candidate).
    - `log_reliability`: `log P_a(T)`; alternatively give `p_hit=`.
    - `p_hit`: `P_hit(T)`, instead of `log_reliability`.
    - `log`: return `log J` instead of `J` (better conditioned for optimisers).

    **Returns:** `J` (or `log J`): a scalar, or `(batch,)` for a batched solution.

    **Raises:** `ValueError` for `T ≤ 0`, `p_hit` outside `[0, 1]` or `log_reliability > 0`
    (concrete inputs), or the same message from `eqx.error_if` inside `jit`; `TypeError` for
    a solution together with `log_reliability` or `p_hit`, for `T` without either of them,
    or with both.
    """
    if isinstance(T, FirstExcursionSolution):
        if log_reliability is not None or p_hit is not None:
            raise TypeError("pass either a solution or (T, log_reliability), not both")
        sol = T
        T = sol.ts[..., -1]
        log_reliability = sol.log_reliability[..., -1]
    elif log_reliability is None:
        if p_hit is None:
            raise TypeError("give `log_reliability` or `p_hit` with `T`")
        p_hit = jnp.asarray(p_hit)
        p_hit = require(p_hit, (p_hit >= 0) & (p_hit <= 1),
                        "`p_hit` must lie in [0, 1] (a probability)")
        log_reliability = jnp.log1p(-p_hit)
    elif p_hit is not None:
        raise TypeError("give only one of `log_reliability` and `p_hit`")
    T = jnp.asarray(T)
    log_reliability = jnp.asarray(log_reliability)
    T, log_reliability = require_all((T, log_reliability), [  # one runtime check for both
        (T > 0, "the manoeuvre time `T` must be positive"),
        (~(log_reliability > 0), "`log_reliability` = log P_a must be <= 0")])
    log_j = jnp.log(T) - log_reliability
    return log_j if log else jnp.exp(log_j)
