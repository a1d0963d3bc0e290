"""The result of a first-excursion solve."""

from __future__ import annotations

from typing import Any

import diffrax
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class RESULTS(diffrax.RESULTS):  # pyright: ignore[reportGeneralTypeIssues]
    """The result codes of every engine: diffrax's (`RESULTS.successful`,
    `RESULTS.max_steps_reached`, ...) and the quadrature engine's own."""

    quadrature_tolerance_not_met = (
        "the quadrature engine's error estimate of P_hit exceeds `atol + rtol * P_hit`: raise "
        "`num_panels` or `max_steps`, loosen `rtol`/`atol`, or use `engine='joint'`")
    invalid_input = (
        "a value check of the inputs failed inside `jit` (e.g. walls with d_L >= d_U, a wall "
        "or plant entry that is NaN, `t_on` outside [t0, t1], `cov0` not a covariance): the "
        "numbers are not an answer. Call with `throw=True` for the check's message, or with "
        "concrete inputs to have it raised before the solve")


def mark_invalid(result, valid):
    """`result`, or `RESULTS.invalid_input` where `valid` (a traced boolean, or `None`: all
    checked already) is false: how the `throw=False` solves report a failed input check."""
    result = _promote(result)
    if valid is None:
        return result
    return RESULTS.where(valid, result, RESULTS.invalid_input)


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
    - `mean_y`: `(times,)` the output mean `m_y(t) = C m(t)` (beyond the paper: a `drift` or
      `mean0`; zeros for the zero-mean plant).
    - `stats`: solver statistics: the joint engine's as diffrax reports them (`num_steps`,
      ...); the quadrature engine's `quadrature_panels`, `quadrature_nodes` and
      `error_estimate`, the estimated error of `p_hit` at each report time.
    - `result`: a `fxjax.RESULTS` code (`RESULTS.successful`, a diffrax failure, or
      `RESULTS.quadrature_tolerance_not_met`); compare with `fxjax.RESULTS`.
    """

    ts: Float[Array, " times"]
    log_reliability: Float[Array, " times"]
    cov_y: Float[Array, " times"]
    cov: Float[Array, "times q q"]
    stats: dict[str, Any]
    result: RESULTS
    mean_y: Float[Array, " times"]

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


class AbstractSampledSolution(eqx.Module):
    """What a sampling estimate of `P_hit` reports (`MonteCarloSolution`,
    `ImportanceSamplingSolution`): the estimate at the report times `ts`, `(times,)` each, its
    standard error, and the simulation's size (samples, grid steps, the largest step `dt`)."""

    ts: eqx.AbstractVar[Float[Array, " times"]]
    p_hit: eqx.AbstractVar[Float[Array, " times"]]
    stderr: eqx.AbstractVar[Float[Array, " times"]]
    num_paths: eqx.AbstractVar[int]
    num_steps: eqx.AbstractVar[int]
    dt: eqx.AbstractVar[float]

    @property
    def reliability(self) -> Float[Array, " times"]:
        """`1 - p_hit`: the estimated probability of no excursion so far (for `monte_carlo`,
        the fraction of paths still inside)."""
        return 1.0 - self.p_hit


def log_reliability_from_parts(ts, t0, log_n0, jump_times, log_jump_factors, cum_hazard):
    """`log P_a(ts) = log n(t0) + Σ_{t0 < t_j ≤ t} log(jump factor_j) − Λ(t)`, clamped at 0
    (paper, Eq. 1 and Remark 1; switch-on, removal and wall jumps are all jumps).

    `jump_times (J,)`, `log_jump_factors (J,)` (see `fxjax._corridor.log_jump_factor`),
    `cum_hazard (times,)`; jumps at or before `t0` are part of `log n(t0)`. A time listed more
    than once (both walls jumping together, a removal at a break) is one jump: its factor
    already compares all the walls before and after, so it counts once."""
    jump_times = jnp.asarray(jump_times)
    if jump_times.shape[0]:
        order = jnp.argsort(jump_times)
        jump_times, log_jump_factors = jump_times[order], log_jump_factors[order]
        repeat = jnp.concatenate([jnp.zeros((1,), bool), jump_times[1:] == jump_times[:-1]])
        log_jump_factors = jnp.where(repeat, 0.0, log_jump_factors)
        after = (jump_times[None, :] > t0) & (jump_times[None, :] <= ts[:, None])
        jumps = jnp.sum(jnp.where(after, log_jump_factors[None, :], 0.0), axis=-1)
    else:
        jumps = 0.0
    return jnp.minimum(log_n0 + jumps - cum_hazard, 0.0)


def make_solution(C, ts, log_reliability, cov, stats, result, mean_y=None
                  ) -> FirstExcursionSolution:
    """The one assembly of a `FirstExcursionSolution` from `log P_a` (`(..., times)`) and
    `Σ` at the report times (`(times, q, q)`, symmetrised here); `ts`, `cov_y` and `mean_y`
    (`(times,)`, zeros when `None`) are broadcast to the shape of `log_reliability` (the
    batched engine shares `cov`)."""
    cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
    cov_y = jnp.einsum("i,tij,j->t", C, cov, C)
    shape = log_reliability.shape
    if mean_y is None:
        mean_y = jnp.zeros(shape[-1:], log_reliability.dtype)
    return FirstExcursionSolution(ts=jnp.broadcast_to(ts, shape),
                                  log_reliability=log_reliability,
                                  cov_y=jnp.broadcast_to(cov_y, shape), cov=cov, stats=stats,
                                  result=_promote(result), mean_y=jnp.broadcast_to(mean_y, shape))


def _promote(result) -> RESULTS:
    return result if isinstance(result, RESULTS) else RESULTS.promote(result)
