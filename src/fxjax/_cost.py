"""The planning cost `J = T / (1 - P_hit(T))` (Greytak & Hover 2009; paper, Section 1)."""

from __future__ import annotations

import jax.numpy as jnp

from ._solution import FirstExcursionSolution


def risk_cost(T, log_reliability=None, *, p_hit=None, log: bool = False):
    """The risk cost `J = T / (1 - P_hit(T)) = T / P_a(T)`, computed as
    `log J = log T - log P_a(T)`, so it is exact and finite for tiny and for large `P_hit`.

    **Arguments:**

    - `T`: the manoeuvre time, or a `FirstExcursionSolution` (then `T = ts[-1]` and its
      last `log_reliability` is used; with a leading batch axis, one cost per candidate).
    - `log_reliability`: `log P_a(T)`; alternatively give `p_hit=`.
    - `log`: return `log J` instead of `J` (better conditioned for optimisers).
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
        log_reliability = jnp.log1p(-jnp.asarray(p_hit))
    elif p_hit is not None:
        raise TypeError("give only one of `log_reliability` and `p_hit`")
    T = jnp.asarray(T)
    log_j = jnp.log(T) - jnp.asarray(log_reliability)
    return log_j if log else jnp.exp(log_j)
