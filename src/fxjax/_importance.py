"""`importance_sampling`: a rare-event validator for `P_hit` on the exact discretisation of
`monte_carlo` (Au & Beck 2001, "First excursion probabilities for linear systems by very
efficient importance sampling", Prob. Eng. Mech. 16, 193-207). See `docs/rare_events.md`.

On the grid `t_0 < … < t_K` of `monte_carlo` the state is `x_k = Φ_{k-1} x_{k-1} + L_{k-1} z_k`,
`x_0 = m_0 + L_init z_0` with `z = (z_0, …, z_K)` standard normal, so every output
`y_k = m_y(t_k) + c_kᵀ z` is linear in `z` (the row `c_kᵀ = C M_k` of the map `z -> x_k`).
Each *elementary event* `e = {y_k >= d_U(t_k)}` or `{y_k <= d_L(t_k)}` is a half-space of
`z`-space with probability `P_e = Φ(-β_e)` and design point `β_e c_k / |c_k|`; the event
"left the corridor at some grid point" is their union `F`.

The sampling density is the mixture `q(z) = Σ_e (P_e / P_sum) φ(z | e)` of the standard normal
conditioned on each half-space, `P_sum = Σ_e P_e`. Its likelihood ratio is
`φ(z) / q(z) = P_sum / N(z)`, with `N(z) >= 1` the number of elementary events that `z`
triggers, so

    P(F) = P_sum · E_q[1 / N(z)]

(and `P(F_t) = P_sum · E_q[1{z ∈ F_t} / N(z)]` for the events up to `t`). The weights lie in
`[P_sum / N_max, P_sum]`, so the variance is finite and the sample standard error is reliable.

A sample from `φ(z | e)`: an unconditioned `z'` (simulated as a path of the SDE, like
`monte_carlo`), whose component along `u = c_k / |c_k|` is replaced by a standard normal `τ`
truncated to the half-space. Only outputs are needed: `y_j = y'_j + (τ - y'_k / σ_k) S_jk / σ_k`,
with `S_jk = c_jᵀ c_k = Cov(y_j, y_k)` and `σ_k² = S_kk`, computed once on the host in float64.

Crossings between grid points are not half-spaces: this estimates `monte_carlo(...,
crossing="grid")`'s event, which converges to the continuous-time `P_hit` from below as
`dt -> 0`.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtri
from jaxtyping import Array, ArrayLike, Float, Int, PRNGKeyArray

from ._corridor import Corridor
from ._montecarlo import simulation_grid
from ._solution import AbstractSampledSolution
from ._system import LinearSystem
from ._validation import check_int, check_key, make_problem

__all__ = ["ImportanceSamplingSolution", "importance_sampling"]


class ImportanceSamplingSolution(AbstractSampledSolution):
    """The result of `importance_sampling`.

    **Fields:**

    - `ts`: `(times,)` the report times.
    - `p_hit`: `(times,)` the estimate of `P_hit` on the grid (the event of
      `monte_carlo(..., crossing="grid")`).
    - `stderr`: `(times,)` its standard error, from the sample variance of the weights.
    - `p_sum`: `(times,)` the sum of the elementary probabilities `P(y(t_k) outside)` over grid
      points `t_k <= t` (the union bound, `>= p_hit`).
    - `num_used`: `(times,)` the samples whose drawn elementary event is at or before each
      time, which are the ones that estimate `P_hit` there (all of them at `t1`). Below two
      there is no variance estimate and `stderr` is the union bound `p_sum`.
    - `mean_count`: the mean number of elementary events a sample triggers.
    - `num_paths`, `num_steps`, `dt`: the number of samples, of grid steps, the largest step.
    """

    ts: Float[Array, " times"]
    p_hit: Float[Array, " times"]
    stderr: Float[Array, " times"]
    p_sum: Float[Array, " times"]
    num_used: Int[Array, " times"]
    mean_count: Float[Array, ""]
    num_paths: int = eqx.field(static=True)
    num_steps: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    @property
    def coefficient_of_variation(self) -> Float[Array, " times"]:
        """`stderr / p_hit` (0 where `p_hit = 0`)."""
        ok = self.p_hit > 0
        return jnp.where(ok, self.stderr / jnp.where(ok, self.p_hit, 1.0), 0.0)


# --------------------------------------------------------------------------------------
# Host side: output moments on the grid (float64 numpy; concrete times, like monte_carlo)
# --------------------------------------------------------------------------------------


def _output_covariance(phi, noise, init_factor, C):
    """`S_jk = Cov(y_j, y_k)` on the grid, from `x_{k+1} = Φ_k x_k + L_k z_{k+1}`,
    `x_0 = L_init z_0`.

    `W[:, k] = Cov(x_j, y_k)` for `k <= j` is carried forward (`W <- Φ_j W`), and the new column
    `P_{j+1} C` appended, so the cost is `O(K² q²)` and the memory `O(K²)`."""
    K = phi.shape[0]
    q = C.shape[0]
    P = init_factor @ init_factor.T
    W = np.zeros((q, K + 1))
    S = np.zeros((K + 1, K + 1))
    W[:, 0] = P @ C
    S[0, 0] = C @ W[:, 0]
    for j in range(K):
        W[:, : j + 1] = phi[j] @ W[:, : j + 1]
        P = phi[j] @ P @ phi[j].T + noise[j] @ noise[j].T
        P = 0.5 * (P + P.T)
        W[:, j + 1] = P @ C
        S[j + 1, : j + 2] = C @ W[:, : j + 2]
    return np.tril(S) + np.tril(S, -1).T


# --------------------------------------------------------------------------------------
# Device side: one chunk of samples
# --------------------------------------------------------------------------------------


class _Events(eqx.Module):
    """What a sample needs, precomputed once per call (in the working dtype)."""

    phi: Float[Array, "steps q q"]
    noise: Float[Array, "steps q q"]
    init_factor: Float[Array, "q q"]
    C: Float[Array, " q"]
    S: Float[Array, "grid grid"]
    sigma: Float[Array, " grid"]
    lower: Float[Array, " grid"]  # d - m_y, ∓inf where no wall
    upper: Float[Array, " grid"]
    log_p: Float[Array, " events"]  # log P_e: upper events 0..K, then lower events
    ts_index: Int[Array, " times"]


def _simulate_fluctuations(ev: _Events, key, path_ids):
    """`y' - m_y`: `(grid, paths)` zero-mean outputs of unconditioned paths; the noise of path
    `i` depends only on `key` and `i` (as in `monte_carlo`)."""
    dtype = ev.C.dtype
    q = ev.C.shape[0]
    key_init, key_steps = jax.random.split(key)
    normal = jax.vmap(lambda k, i: jax.random.normal(jax.random.fold_in(k, i), (q,), dtype),
                      in_axes=(None, 0))
    x = normal(key_init, path_ids) @ ev.init_factor.T

    def step(x, k):
        z = normal(jax.random.fold_in(key_steps, k), path_ids)
        x = x @ ev.phi[k].T + z @ ev.noise[k].T
        return x, x @ ev.C

    _, ys = jax.lax.scan(step, x, jnp.arange(ev.phi.shape[0]))
    return jnp.concatenate([(x @ ev.C)[None], ys])


@eqx.filter_jit
def _run_chunk(ev: _Events, key, chunk, chunk_size, num_paths):
    """Per report time `t`: the number of samples whose drawn event is at or before `t`, and
    over those `(Σ w, Σ w²)` with `w = 1 / N_t(z)`; and `Σ N(z)` over the horizon. Padding
    ids `>= num_paths` contribute nothing."""
    dtype = ev.C.dtype
    n_grid = ev.sigma.shape[0]
    ids = chunk * chunk_size + jnp.arange(chunk_size)
    valid = ids < num_paths
    key_event, key_tau, key_paths = jax.random.split(key, 3)
    per_path = jax.vmap(jax.random.fold_in, in_axes=(None, 0))

    # The elementary event of each sample, drawn with probability P_e / P_sum.
    event = jax.vmap(lambda k: jax.random.categorical(k, ev.log_p))(per_path(key_event, ids))
    upper_side = event < n_grid
    k = jnp.where(upper_side, event, event - n_grid)
    # τ: a standard normal truncated to the half-space, by inversion in log space so that
    # tiny P_e keep their precision: Φ(-τ) = u P_e (upper), Φ(τ) = u P_e (lower).
    u = jax.vmap(lambda kk: jax.random.uniform(kk, (), dtype, minval=jnp.finfo(dtype).tiny))(
        per_path(key_tau, ids))
    p = jnp.exp(jnp.log(u) + ev.log_p[event])
    tau = jnp.where(upper_side, -ndtri(p), ndtri(p))

    y0 = _simulate_fluctuations(ev, key_paths, ids)  # (grid, paths)
    sigma_k = ev.sigma[k]
    ok = sigma_k > 0
    sigma_safe = jnp.where(ok, sigma_k, 1.0)
    y0_k = jnp.take_along_axis(y0, k[None], axis=0)[0]
    coef = jnp.where(ok, (tau - y0_k / sigma_safe) / sigma_safe, 0.0)
    y = y0 + ev.S[:, k] * coef[None]  # the zero-mean fluctuation; walls are d - m_y

    trig_up = y >= ev.upper[:, None]
    trig_lo = y <= ev.lower[:, None]
    # The drawn event is triggered by construction (this only guards against rounding).
    grid_ids = jnp.arange(n_grid)[:, None]
    chosen = grid_ids == k[None]
    trig_up = trig_up | (chosen & upper_side[None])
    trig_lo = trig_lo | (chosen & ~upper_side[None])
    # N_t(z): the events triggered at grid points up to each report time.
    counts = jnp.cumsum(trig_up.astype(jnp.int32) + trig_lo.astype(jnp.int32), axis=0)
    count_t = counts[ev.ts_index]  # (times, paths)
    # Samples whose drawn event lies at or before t are a sample of the mixture over those
    # events alone (a mixture conditioned on its component), so the standard estimator for
    # the horizon t uses them with the count N_t.
    use = valid[None] & (k[None] <= ev.ts_index[:, None])
    w = jnp.where(use, 1.0 / jnp.maximum(count_t, 1).astype(dtype), 0.0)
    # Count, mean and centred sum of squares (two-pass: no cancellation when all weights are
    # equal), combined across chunks by `_combine`.
    n = jnp.sum(use, axis=1)
    mean = jnp.sum(w, axis=1) / jnp.maximum(n, 1).astype(dtype)
    m2 = jnp.sum(jnp.where(use, (w - mean[:, None]) ** 2, 0.0), axis=1)
    return n, mean, m2, jnp.sum(jnp.where(valid, counts[-1], 0)).astype(dtype)


def _combine(a, b):
    """Merges `(count, mean, M2, total count)` of two groups of samples (Chan et al. 1979)."""
    na, ma, m2a, ca = a
    nb, mb, m2b, cb = b
    n = na + nb
    safe = np.maximum(n, 1)
    delta = mb - ma
    return n, ma + delta * nb / safe, m2a + m2b + delta**2 * na * nb / safe, ca + cb


# --------------------------------------------------------------------------------------
# Front
# --------------------------------------------------------------------------------------


def importance_sampling(
    system: LinearSystem,
    corridor: Corridor,
    t0: float | Float[ArrayLike, ""],
    t1: float | Float[ArrayLike, ""],
    *,
    num_paths: int,
    key: PRNGKeyArray,
    ts: Float[ArrayLike, " times"] | None = None,
    dt: float | None = None,
    cov0: Float[ArrayLike, "q q"] | None = None,
    mean0: Float[ArrayLike, " q"] | None = None,
    chunk_size: int = 1024,
    rtol: float | None = None,
    atol: float | None = None,
) -> ImportanceSamplingSolution:
    """Importance-sampling estimate of `P_hit` on the exact time grid of `monte_carlo`, for
    rare events (Au & Beck 2001): each sample is drawn from the union of the elementary
    half-spaces `{y(t_k) outside a wall}` and weighted by `P_sum / N(z)`.

    **Arguments:**

    - `system`, `corridor`, `t0`, `t1`, `cov0`, `dt`, `rtol`, `atol`: as in `monte_carlo`
      (same grid, same exact transitions, same checks).
    - `num_paths`: the number of samples (about 10³ give a coefficient of variation of a few
      percent, whatever the probability).
    - `key`: a JAX PRNG key; sample `i` uses `fold_in(key, i)`-derived randomness only, so the
      result does not depend on `chunk_size`.
    - `ts`: report times in `[t0, t1]` (default `[t1]`). The samples are drawn for the whole
      horizon; those whose drawn event lies at or before `t` (`num_used`) estimate `P_hit(t)`,
      so a time whose `p_sum` is a small fraction `f` of that at `t1` uses about
      `f · num_paths` samples: for tiny `f` call again with `t1 = t`.
    - `mean0`: `(q,)` initial mean `m(t0)` (default zero).
    - `chunk_size`: samples simulated together; memory `O(chunk_size · steps + steps²)`.

    **Returns:** an `ImportanceSamplingSolution`.

    **Raises:** as `monte_carlo` for the problem, traced times and `dt`; `TypeError` for a
    non-integer `num_paths` or `chunk_size`, or a `key` that is not a PRNG key; `ValueError`
    for a size below 1.

    Excursions are detected at grid points only (the estimated event is that of
    `monte_carlo(..., crossing="grid")`): halve `dt` to see the discretisation bias. A
    validator, like `monte_carlo`: not differentiable, times must be concrete.
    """
    if ts is None:
        ts = t1
    if corridor is None:
        raise TypeError("`corridor` must be a fxjax.Corridor, got None")
    problem = make_problem(system, corridor, t0, t1, ts, cov0, mean0)
    dtype, t0, t1, ts = problem.dtype, problem.t0, problem.t1, problem.ts
    num_paths = check_int("num_paths", num_paths)
    chunk_size = check_int("chunk_size", chunk_size)
    key = check_key(key)
    # monte_carlo's grid and exact transitions (padded identity steps: no noise, no walls).
    grid_np, ts_index, num_steps, g, init_factor = simulation_grid(problem, dt, rtol, atol)

    # Output covariance on the grid, and the elementary events against the walls of the
    # zero-mean fluctuation (`g.lower`, `g.upper` are `d - m_y`).
    f64 = lambda x: np.asarray(x, np.float64)  # noqa: E731
    S = _output_covariance(f64(g.phi), f64(g.noise), f64(init_factor), f64(system.C))
    sigma = np.sqrt(np.maximum(np.diag(S), 0.0))
    lower, upper = f64(g.lower), f64(g.upper)
    log_p = np.concatenate([_log_prob_beyond(upper, sigma), _log_prob_beyond(-lower, sigma)])
    n_grid = g.lower.shape[0]  # padded grid points
    log_p_sum = np.logaddexp.accumulate(
        np.logaddexp(log_p[:n_grid], log_p[n_grid:]))[ts_index]
    p_sum = np.exp(log_p_sum)
    num_times = ts.shape[0]
    if not np.isfinite(log_p_sum[-1]):
        # No elementary event is possible (e.g. no noise, mean inside): P_hit = 0 exactly.
        zeros = jnp.zeros(num_times, dtype)
        return ImportanceSamplingSolution(
            ts=ts, p_hit=zeros, stderr=zeros, p_sum=zeros,
            num_used=jnp.zeros(num_times, jnp.int32), mean_count=jnp.zeros((), dtype),
            num_paths=num_paths, num_steps=int(num_steps), dt=float(np.max(np.diff(grid_np))))

    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    ev = _Events(g.phi, g.noise, init_factor, system.C.astype(dtype), cast(S),
                 cast(sigma), cast(lower), cast(upper), cast(log_p),
                 jnp.asarray(ts_index))
    chunk_size = min(chunk_size, num_paths)
    totals = None
    for c in range(-(-num_paths // chunk_size)):
        part = _run_chunk(ev, key, jnp.asarray(c), chunk_size, jnp.asarray(num_paths))
        part = tuple(f64(x) for x in part)
        totals = part if totals is None else _combine(totals, part)
    assert totals is not None  # num_paths >= 1
    used, mean_w, m2, count = totals
    # Per report time t: P_sum(t) times the mean of 1 / N_t over the `used` samples whose
    # drawn event is at or before t (all of them at t1). With fewer than two such samples
    # there is no variance estimate: the error bar is then the union bound P_sum(t).
    enough = used >= 2
    n_t = np.maximum(used, 1)
    var_w = m2 / np.maximum(n_t - 1, 1)
    p_hit = np.where(used > 0, p_sum * mean_w, 0.0)
    stderr = np.where(enough, p_sum * np.sqrt(var_w / n_t), p_sum)
    return ImportanceSamplingSolution(
        ts=ts, p_hit=cast(p_hit), stderr=cast(stderr), p_sum=cast(p_sum),
        num_used=jnp.asarray(used.astype(np.int32)), mean_count=cast(count / num_paths),
        num_paths=num_paths, num_steps=int(num_steps),
        dt=float(np.max(np.diff(grid_np))))


def _log_normal_tail(beta):
    """`log Φ(-β) = log P(ξ >= β)` in float64 numpy (`math.erfc`; its asymptotic series far in
    the tail, where `erfc` underflows: relative error < 1e-8 for `β >= 30`)."""
    beta = np.asarray(beta, np.float64)
    near = np.minimum(beta, 30.0)
    with np.errstate(divide="ignore"):
        out = np.log(0.5 * np.vectorize(math.erfc)(near / math.sqrt(2.0)))
    far = np.maximum(beta, 30.0)
    asym = (-0.5 * far**2 - np.log(far) - 0.5 * math.log(2 * math.pi)
            + np.log1p(-1 / far**2 + 3 / far**4))
    return np.where(beta < 30.0, out, asym)


def _log_prob_beyond(gap, sigma):
    """`log P(σ ξ >= gap)` for `ξ ~ N(0, 1)`, elementwise; `gap = ±inf` (absent walls) and
    `σ = 0` (a deterministic output) give `log 0` or `log 1`."""
    ok = (sigma > 0) & np.isfinite(gap)
    beta = np.where(ok, gap / np.where(ok, sigma, 1.0), 0.0)
    return np.where(ok, _log_normal_tail(beta), np.where(gap <= 0, 0.0, -np.inf))
