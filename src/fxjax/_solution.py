"""The result of a first-excursion solve."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class FirstExcursionSolution(eqx.Module):
    """First-excursion probabilities at the requested times.

    `vmap` of `first_excursion` carries a leading batch axis on every field;
    `first_excursion_batch` on every field but `cov`, which all candidates share (it does not
    depend on the walls) and which is kept once, without a batch axis, to save memory.

    **Fields:**

    - `ts`: `(times,)` the requested times.
    - `log_reliability`: `(times,)` `log P_a(t)`, the log-probability of no excursion so
      far (0 before `t_on`). Integrated in log space, so tiny `P_hit` keep full precision.
    - `cov_y`: `(times,)` the unconstrained output variance `Σ_y(t) = C Σ(t) Cᵀ` (Eq. 6).
    - `cov`: `(times, q, q)` the state covariance `Σ(t)`.
    - `stats`: solver statistics (`num_steps`, ...), as diffrax reports them.
    - `result`: the diffrax `RESULTS` code.
    """

    ts: Float[Array, " times"]
    log_reliability: Float[Array, " times"]
    cov_y: Float[Array, " times"]
    cov: Float[Array, "times q q"]
    stats: dict
    result: object

    @property
    def p_hit(self) -> Float[Array, " times"]:
        """`P_hit(t) = 1 - P_a(t)`, as `-expm1(log P_a)` (exact for tiny values)."""
        return -jnp.expm1(self.log_reliability) + 0.0  # + 0.0: no -0.0

    @property
    def reliability(self) -> Float[Array, " times"]:
        """`P_a(t)`, the probability of no excursion so far."""
        return jnp.exp(self.log_reliability)

    @property
    def std_y(self) -> Float[Array, " times"]:
        """The unconstrained output standard deviation `sqrt(Σ_y)`."""
        return jnp.sqrt(jnp.maximum(self.cov_y, 0.0))
