"""`monte_carlo`: an independent simulation of the SDE `dx = A x dt + G dw`, `y = C x`, and
the fraction of paths that have left the corridor by each time.

The state is advanced on a time grid by its exact Gaussian transition
`x_{k+1} = Φ_k x_k + w_k`, `w_k ~ N(0, Q_k)`:

- time-invariant plants: `Φ_k = expm(A h_k)` and `Q_k` by Van Loan's method (one `expm` of
  the `2q × 2q` block matrix `[[-A, G Gᵀ], [0, Aᵀ]] h_k`);
- time-varying plants: `Φ_k` and `Q_k` from the ODEs `Φ' = A(t) Φ`, `Q' = A Q + Q Aᵀ + G Gᵀ`
  over each step (diffrax, tight tolerances), the same covariance equation as
  `first_excursion`.

So the states on the grid have exactly the law of the continuous-time SDE (no zero-order
hold of the noise, unlike the paper's Monte Carlo). Excursions are detected on the grid and,
by default, inside each step on the cubic Hermite interpolant of `y` built from `y` and
`ẏ = C A x` at both ends (`y` is C¹ because `C G = 0`), which also finds excursions that
end between grid points (the interpolant's error is then the only time-step bias; halving
`dt` changes `P_hit` within noise on the paper's examples, see docs/accuracy.md).

The grid contains `t0`, `t1`, every report time in `ts` and every jump time of the corridor
(switch-on, removals, `PiecewiseWall` breaks) exactly, so switch-on and inward jumps (a path
outside the new walls at the jump time has hit, right-continuous) and removal (a wall exists
on `[t_on, t_off)`) follow `Corridor.walls_at` with no rounding of times; inside a step the
walls are their values from the step's start to the left limit at its end.

A drift `b(t)` and an initial mean `mean0` enter through the output mean `m_y = C m`,
`m' = A m + b` (one tight-tolerance solve on the grid): by linearity a path is `m_y` plus a
zero-mean path, so the zero-mean simulation runs against the walls `d - m_y` (moving at
`ḋ - ṁ_y`) and the law on the grid stays exact.
"""

from __future__ import annotations

import math
from typing import Literal

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from ._corridor import Corridor, fluctuation_walls
from ._linalg import is_concrete, psd_factor
from ._region import AbstractRegion
from ._solution import AbstractSampledSolution
from ._system import LinearSystem, covariance_rhs, mean_rhs, van_loan
from ._validation import (
    Problem,
    check_choice,
    check_int,
    check_key,
    check_problem,
    make_problem,
)

__all__ = ["MonteCarloSolution", "monte_carlo"]


class MonteCarloSolution(AbstractSampledSolution):
    """The result of `monte_carlo`.

    **Fields:**

    - `ts`: `(times,)` the requested report times.
    - `p_hit`: `(times,)` the fraction of paths that have left the corridor by each time.
    - `stderr`: `(times,)` its binomial standard error `sqrt(p (1 - p) / num_paths)`.
    - `num_hits`: `(times,)` the number of paths that have left by each time.
    - `mean_y`, `std_y`: `(times,)` the sample mean and standard deviation of the output
      `y = C x` over all paths (unconstrained: hit paths are not removed); the mean is the
      exact `m_y(t)` plus the sample mean of the zero-mean fluctuation.
    - `num_paths`, `num_steps`, `dt`: the number of paths, of grid steps, the largest step.
    - `crossing`: how excursions were detected (`"hermite"` or `"grid"`).
    - `sample_ts`: `(grid,)` the simulation grid, or `None` without sample trajectories.
    - `sample_y`: `(trajectories, grid)` the outputs of the first `num_trajectories` paths.
    - `sample_hit`: `(trajectories,)` whether each sample path left the corridor by `t1`.
    """

    ts: Float[Array, " times"]
    p_hit: Float[Array, " times"]
    stderr: Float[Array, " times"]
    num_hits: Int[Array, " times"]
    mean_y: Float[Array, " times"]
    std_y: Float[Array, " times"]
    num_paths: int = eqx.field(static=True)
    num_steps: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    crossing: str = eqx.field(static=True)
    sample_ts: Float[Array, " grid"] | None = None
    sample_y: Float[Array, "trajectories grid"] | None = None
    sample_hit: Bool[Array, " trajectories"] | None = None


# --------------------------------------------------------------------------------------
# The time grid (built from concrete times, outside jit: its length is static)
# --------------------------------------------------------------------------------------


def _concrete_float(x, name):
    if not is_concrete(x):
        raise TypeError(f"`monte_carlo` builds its time grid from `{name}`, which must be "
                        "concrete: call it outside `jit`/`vmap` over times")
    return np.asarray(x, dtype=np.float64)


def default_dt(system: LinearSystem, t0: float, t1: float) -> float:
    """The default grid step: `0.05 / max|λ(A(t))|` (at 9 sampled times), i.e. about 125
    steps per period of the fastest mode, capped at `(t1 - t0) / 200`."""
    ts = jnp.linspace(t0, t1, 9)
    A = jax.vmap(system.A)(ts)
    A = np.broadcast_to(np.asarray(A, dtype=np.float64), (9,) + A.shape[-2:])
    rate = max(float(np.max(np.abs(np.linalg.eigvals(a)))) for a in A)
    dt = (t1 - t0) / 200.0
    if np.isfinite(rate) and rate > 0:
        dt = min(dt, 0.05 / rate)
    return dt


def _build_grid(t0, t1, ts, corridor, dt, dtype):
    """`(grid, ts_index)`: a grid on `[t0, t1]` with steps `<= dt` through every breakpoint
    (`ts`, `t_on`, removal times), and the grid index of each report time."""
    t0f, t1f = float(t0), float(t1)
    points = [np.asarray(t0, np.float64), np.asarray(t1, np.float64)]
    points += list(_concrete_float(ts, "ts"))
    for x in np.atleast_1d(_concrete_float(corridor.jump_times(), "the corridor's jump times")):
        if t0f < x < t1f:
            points.append(np.asarray(jnp.asarray(x, dtype), np.float64))
    # The breakpoints as they are in `dtype`, so that `t >= t_off` holds at the grid point.
    breaks = np.unique(np.asarray(jnp.asarray(np.asarray(points), dtype), np.float64))
    grid = [breaks[:1]]
    for a, b in zip(breaks[:-1], breaks[1:]):
        n = max(1, math.ceil((b - a) / dt - 1e-9))
        seg = a + (b - a) * np.arange(1, n + 1) / n
        seg[-1] = b
        grid.append(seg)
    grid = np.concatenate(grid)
    ts_np = np.asarray(jnp.asarray(ts, dtype), np.float64)
    ts_index = np.searchsorted(grid, ts_np)
    return grid, ts_index


# --------------------------------------------------------------------------------------
# Exact transitions over the grid steps
# --------------------------------------------------------------------------------------


def _ode_transition(system, ta, tb, rtol, atol):
    """`(Φ, Q)` over `[ta, tb]` of a time-varying plant from `Φ' = A Φ`, `Q' = A Q + Q Aᵀ +
    G Gᵀ` (the covariance equation of `first_excursion`), `Φ(ta) = I`, `Q(ta) = 0`."""
    q = system.num_states
    dtype = ta.dtype

    def field(t, state, args):
        phi, Q = state
        A = system.A(t)
        return (A @ phi).astype(dtype), covariance_rhs(A, system.G(t), Q).astype(dtype)

    y0 = (jnp.eye(q, dtype=dtype), jnp.zeros((q, q), dtype))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field), diffrax.Tsit5(), ta, tb, tb - ta, y0,
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        saveat=diffrax.SaveAt(t1=True), max_steps=4096,
    )
    assert sol.ys is not None  # saved at `tb`
    phi, Q = sol.ys
    return phi[0], Q[0]


def _noise_factor(Q):
    """A factor `L` with `L Lᵀ = Q` for a symmetric PSD `Q` (often singular, e.g. integrated
    noise over short steps): the semi-definite Cholesky factor, no LAPACK."""
    return psd_factor(Q)


def _transitions(system, grid, rtol, atol):
    """`(Φ, L)`: `(steps, q, q)` transitions and noise factors of every grid step."""
    h = grid[1:] - grid[:-1]
    if system.time_invariant:
        A, G = system.A(grid[0]), system.G(grid[0])
        phi, Q = jax.vmap(van_loan, in_axes=(None, None, 0))(A, G, h)
    else:
        # Zero-length (padding) steps are solved over a unit step and discarded later.
        tb = jnp.where(h > 0, grid[1:], grid[:-1] + 1)
        phi, Q = jax.vmap(_ode_transition, in_axes=(None, 0, 0, None, None))(
            system, grid[:-1], tb, rtol, atol)
    return phi, jax.vmap(_noise_factor)(Q)


# --------------------------------------------------------------------------------------
# Excursion tests
# --------------------------------------------------------------------------------------


def _cubic_max(g0, g1, m0, m1):
    """The maximum over `s ∈ [0, 1]` of the cubic Hermite interpolant with values `g0, g1`
    and (step-scaled) slopes `m0, m1` at `s = 0, 1`."""
    a3 = 2 * g0 + m0 - 2 * g1 + m1
    a2 = -3 * g0 - 2 * m0 + 3 * g1 - m1
    a1 = m0

    def p(s):
        return ((a3 * s + a2) * s + a1) * s + g0

    # Critical points: roots of 3 a3 s² + 2 a2 s + a1 (double-where: no NaN from sqrt or
    # division when the cubic degenerates to a quadratic).
    disc = a2 * a2 - 3 * a3 * a1
    ok = disc >= 0
    sq = jnp.sqrt(jnp.where(ok, disc, 0.0))
    cubic = jnp.abs(a3) > 1e-12 * (jnp.abs(a2) + jnp.abs(a1) + 1e-300)
    a3_safe = jnp.where(cubic, a3, 1.0)
    a2_safe = jnp.where(a2 != 0, a2, 1.0)
    s1 = jnp.where(cubic, (-a2 + sq) / (3 * a3_safe), -a1 / (2 * a2_safe))
    s2 = jnp.where(cubic, (-a2 - sq) / (3 * a3_safe), s1)
    best = jnp.maximum(g0, g1)
    for s in (s1, s2):
        inside = ok & (s > 0) & (s < 1)
        best = jnp.where(inside, jnp.maximum(best, p(jnp.clip(s, 0.0, 1.0))), best)
    return best


class _Grid(eqx.Module):
    """Everything a path needs at each grid step, precomputed once per call."""

    phi: Float[Array, "steps q q"]
    noise: Float[Array, "steps q q"]
    CA: Float[Array, "grid q"]  # ẏ = C A(t) x, since C G = 0
    h: Float[Array, " steps"]
    lower: Float[Array, " grid"]  # walls at the grid points (from the right), ∓inf if absent
    upper: Float[Array, " grid"]
    # The walls over each step [t_k, t_{k+1}): values and velocities at its start (from the
    # right) and at its end (from the left), and whether each wall is there for the step.
    lower_start: Float[Array, "steps 2"]  # (value, velocity)
    upper_start: Float[Array, "steps 2"]
    lower_end: Float[Array, "steps 2"]
    upper_end: Float[Array, "steps 2"]
    lower_on: Bool[Array, " steps"]
    upper_on: Bool[Array, " steps"]
    mean_y: Float[Array, " grid"]  # the output mean m_y = C m (walls above are d - m_y)


def _mean_on_grid(system, grid, mean0, rtol, atol):
    """`(m_y, ṁ_y)` on the grid: the output mean `C m` of `m' = A m + b`, `m(t0) = mean0`
    (one diffrax solve at the tolerances of the transitions), and its rate `C (A m + b)`
    (`ẏ = C (A x + b)` since `C G = 0`). Zeros without drift or initial mean."""
    dtype = grid.dtype
    if mean0 is None and not system.has_drift:
        zeros = jnp.zeros(grid.shape, dtype)
        return zeros, zeros

    def field(t, m, args):
        return mean_rhs(system.A(t), system.drift_at(t), m).astype(dtype)

    m0 = jnp.zeros(system.num_states, dtype) if mean0 is None else jnp.asarray(mean0, dtype)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field), diffrax.Tsit5(), grid[0], grid[-1], None, m0,
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        saveat=diffrax.SaveAt(ts=grid), max_steps=100_000,
    )
    m = sol.ys
    rate = jax.vmap(lambda t, m: system.C @ field(t, m, None))(grid, m)
    return (m @ system.C).astype(dtype), rate.astype(dtype)


def _make_grid(system, corridor, grid, num_steps, rtol, atol, mean0=None) -> _Grid:
    """The grid's precomputed data; steps from `num_steps` on are padding (identity
    transition, no noise, no walls) so that grids of similar length share a compilation.
    The walls are those of the zero-mean fluctuation, `d - m_y` moving at `ḋ - ṁ_y`."""
    dtype = grid.dtype
    q = system.num_states
    phi, noise = _transitions(system, grid, rtol, atol)
    pad = jnp.arange(grid.shape[0] - 1) >= num_steps
    phi = jnp.where(pad[:, None, None], jnp.eye(q, dtype=phi.dtype), phi)
    noise = jnp.where(pad[:, None, None], 0.0, noise)
    A = jax.vmap(system.A)(grid)
    A = jnp.broadcast_to(A, grid.shape + A.shape[-2:])
    CA = jnp.einsum("i,tij->tj", system.C, A).astype(dtype)
    # The walls of the zero-mean fluctuation `y - m_y`: `d - m_y` moving at `ḋ - ṁ_y`
    # (`fluctuation_walls`; the mean is continuous, so the same shift applies on both sides
    # of a jump). Absent walls stay ∓inf.
    m_y, v_y = _mean_on_grid(system, grid, mean0, rtol, atol)
    walls = jax.vmap(lambda t, m, v: fluctuation_walls(corridor, t, "right", m, v))(
        grid, m_y, v_y)
    end = jax.vmap(lambda t, m, v: fluctuation_walls(corridor, t, "left", m, v))(
        grid[1:], m_y[1:], v_y[1:])
    point_pad = jnp.concatenate([jnp.zeros(1, bool), pad])
    lower = jnp.where(point_pad, -jnp.inf, walls.lower).astype(dtype)
    upper = jnp.where(point_pad, jnp.inf, walls.upper).astype(dtype)
    lower_on = jnp.isfinite(walls.lower[:-1]) & jnp.isfinite(end.lower) & ~pad
    upper_on = jnp.isfinite(walls.upper[:-1]) & jnp.isfinite(end.upper) & ~pad

    def finite(d, v):
        # Absent walls are masked by `*_on`; zero them so no inf - inf is ever formed.
        ok = jnp.isfinite(d)
        return jnp.stack([jnp.where(ok, d, 0.0), jnp.where(ok, v, 0.0)], -1).astype(dtype)

    return _Grid(phi.astype(dtype), noise.astype(dtype), CA, (grid[1:] - grid[:-1]),
                 lower, upper, finite(walls.lower[:-1], walls.lower_velocity[:-1]),
                 finite(walls.upper[:-1], walls.upper_velocity[:-1]),
                 finite(end.lower, end.lower_velocity), finite(end.upper, end.upper_velocity),
                 lower_on, upper_on, m_y)


# --------------------------------------------------------------------------------------
# Simulation of one chunk of paths
# --------------------------------------------------------------------------------------


def _simulate_chunk(g: _Grid, C, init_factor, key, path_ids, num_paths, hermite, num_record):
    """Simulates paths `path_ids` (padding ids `>= num_paths` are masked out).

    Returns per grid point `(new_hits, sum_y, sum_y²)`, and `y` on the grid of the first
    `num_record` paths of the chunk with whether each hit by `t1`. Each path's noise depends
    only on `key` and its id, so the result does not depend on how paths are grouped into
    chunks."""
    dtype = C.dtype
    q = C.shape[0]
    key_init, key_steps = jax.random.split(key)
    valid = path_ids < num_paths
    normal = jax.vmap(lambda k, i: jax.random.normal(jax.random.fold_in(k, i), (q,), dtype),
                      in_axes=(None, 0))
    x = normal(key_init, path_ids) @ init_factor.T
    y = x @ C
    hit = valid & ((y <= g.lower[0]) | (y >= g.upper[0]))

    def outputs(y, new):
        yv = jnp.where(valid, y, 0.0)
        return (jnp.sum(new, dtype=jnp.int32), jnp.sum(yv), jnp.sum(yv * yv)), y[:num_record]

    out0 = outputs(y, hit)

    def step(carry, k):
        x, y, hit = carry
        z = normal(jax.random.fold_in(key_steps, k), path_ids)
        x_new = x @ g.phi[k].T + z @ g.noise[k].T
        y_new = x_new @ C
        outside = (y_new <= g.lower[k + 1]) | (y_new >= g.upper[k + 1])
        # Between grid points: the maximum of the cubic Hermite interpolant of the gap to
        # each wall (`hermite` is traced, so "grid" shares the compiled code).
        v = x @ g.CA[k]
        v_new = x_new @ g.CA[k + 1]
        h = g.h[k]
        (du0, vu0), (du1, vu1) = g.upper_start[k], g.upper_end[k]
        (dl0, vl0), (dl1, vl1) = g.lower_start[k], g.lower_end[k]
        up = _cubic_max(y - du0, y_new - du1, h * (v - vu0), h * (v_new - vu1))
        lo = _cubic_max(dl0 - y, dl1 - y_new, h * (vl0 - v), h * (vl1 - v_new))
        between = (g.upper_on[k] & (up >= 0)) | (g.lower_on[k] & (lo >= 0))
        outside = outside | (hermite & between)
        new = valid & ~hit & outside
        return (x_new, y_new, hit | new), outputs(y_new, new)

    steps = jnp.arange(g.h.shape[0])
    (_, _, hit), (stats, ys) = jax.lax.scan(step, (x, y, hit), steps)
    stats = tuple(jnp.concatenate([a[None], b]) for a, b in zip(out0[0], stats))
    return stats, jnp.concatenate([out0[1][None], ys]).T, hit[:num_record]


@eqx.filter_jit
def _prepare(problem: Problem, grid: Float[Array, " grid"], *, num_steps: Int[Array, ""],
             rtol: float, atol: float) -> tuple[_Grid, Float[Array, "q q"]]:
    problem = check_problem(problem)
    grid_data = _make_grid(problem.system, problem.corridor, grid, num_steps, rtol, atol,
                           problem.mean0)
    return grid_data, _noise_factor(problem.cov0)


@eqx.filter_jit
def _run_chunk(g: _Grid, C: Float[Array, " q"], init_factor: Float[Array, "q q"],
               key: PRNGKeyArray, chunk: Int[Array, ""], *, chunk_size: int,
               num_paths: Int[Array, ""], hermite: Bool[Array, ""], num_record: int):
    """Chunk number `chunk` (paths `chunk · chunk_size` onwards), see `_simulate_chunk`.
    Compiled once per `(q, steps, chunk_size, num_record)`, whatever `num_paths` is, and
    for both crossing tests."""
    ids = chunk * chunk_size + jnp.arange(chunk_size)
    return _simulate_chunk(g, C, init_factor, key, ids, num_paths, hermite, num_record)


_STEP_BLOCK = 32  # grids are padded to a multiple of this many steps


def _times_in_dtype(corridor: Corridor, dtype) -> Corridor:
    """The corridor with its floating-point leaves (jump times among them) cast to `dtype`,
    so that the grid points made from them compare equal (`t >= t_off`) even when they are
    not representable."""
    def cast(x):
        if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype)
        return x

    return jax.tree.map(cast, corridor)


def simulation_grid(problem: Problem, dt, rtol, atol):
    """The exact-transition grid shared by `monte_carlo` and `importance_sampling`:
    `(grid, ts_index, num_steps, grid data, initial noise factor)`. The corridor's times are
    cast to the dtype, the grid (steps `<= dt`, default `default_dt`) is padded to a multiple
    of `_STEP_BLOCK` steps so that grids of similar length share a compilation, and the
    transitions use `rtol, atol` (default `max(1e-10, 100 eps)`, `1e-3 rtol`)."""
    dtype = problem.dtype
    assert problem.corridor is not None  # both validators take a corridor
    corridor = _times_in_dtype(problem.corridor, dtype)
    problem = problem.replace(corridor=corridor)
    if rtol is None:
        rtol = max(1e-10, 100 * float(jnp.finfo(dtype).eps))
    if atol is None:
        atol = 1e-3 * rtol
    t0f = float(_concrete_float(problem.t0, "t0"))
    t1f = float(_concrete_float(problem.t1, "t1"))
    if dt is None:
        dt = default_dt(problem.system, t0f, t1f)
    else:
        dt = float(_concrete_float(dt, "dt"))
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"`dt` must be a positive finite step, got {dt}")
    grid_np, ts_index = _build_grid(problem.t0, problem.t1, problem.ts, corridor, dt, dtype)
    num_steps = grid_np.shape[0] - 1
    padded = np.pad(grid_np, (0, -num_steps % _STEP_BLOCK), mode="edge")
    g, init_factor = _prepare(problem, jnp.asarray(padded, dtype),
                              num_steps=jnp.asarray(num_steps), rtol=rtol, atol=atol)
    return grid_np, ts_index, num_steps, g, init_factor


def monte_carlo(
    system: LinearSystem,
    corridor: Corridor | AbstractRegion,
    t0: float | Float[ArrayLike, ""],
    t1: float | Float[ArrayLike, ""],
    *,
    ts: Float[ArrayLike, " times"],
    num_paths: int,
    key: PRNGKeyArray,
    dt: float | None = None,
    cov0: Float[ArrayLike, "q q"] | None = None,
    mean0: Float[ArrayLike, " q"] | None = None,
    chunk_size: int = 8192,
    num_trajectories: int = 0,
    crossing: Literal["hermite", "grid"] = "hermite",
    progress: bool = False,
    rtol: float | None = None,
    atol: float | None = None,
) -> MonteCarloSolution:
    """Monte Carlo estimate of `P_hit(t)`, the probability that `y = C x` has left
    `d_L(t) < y < d_U(t)` by each time in `ts` (the quantity `first_excursion` approximates).

    Same inputs and semantics as `first_excursion`: the plant starts at `t0` from
    `x(t0) ~ N(mean0, cov0)`; the corridor is on from `t_on` (a path outside at `t_on` has
    hit at `t_on`), a wall exists on `[t_on, t_off)`, `∓inf` walls are absent; at a jump of a
    `PiecewiseWall` a path outside the new walls has hit.

    **Arguments:**

    - `system`, `corridor`, `t0`, `t1`, `ts`, `cov0`: as in `first_excursion`. Times must be
      concrete (the grid is built from them).
    - `num_paths`: the number of simulated paths.
    - `key`: a JAX PRNG key. Path `i` uses `fold_in(key, i)`-derived noise only, so results
      are reproducible from `key` and do not depend on `chunk_size`.
    - `dt`: the largest grid step; default `0.05 / max|λ(A(t))|` (`default_dt`), at most
      `(t1 - t0) / 200`. The transitions are exact for any step; `dt` only sets how finely
      excursions are looked for.
    - `cov0`: `(q, q)` initial covariance (default zero).
    - `mean0`: `(q,)` initial mean (default zero). With it or a `drift` on the system, the
      output mean `m_y(t_k)` comes from one tight-tolerance solve of `m' = A m + b` on the
      grid, and each path is `m_y` plus the zero-mean simulation (exact by linearity).
    - `chunk_size`: paths simulated together; memory is `O(chunk_size · q + steps · q²)`.
    - `num_trajectories`: also return the outputs of this many paths on the grid.
    - `crossing`: `"hermite"` (default) also looks for excursions inside each step on the
      cubic Hermite interpolant of `y` (from `y`, `ẏ` at both ends); `"grid"` only at grid
      points (biased low: it misses excursions that end between two grid points).
    - `progress`: show a tqdm progress bar over chunks.
    - `rtol`, `atol`: tolerances of the per-step transition ODEs (time-varying plants);
      default `rtol = max(1e-10, 100 eps)`, `atol = 1e-3 rtol` for the dtype's `eps`.

    **Returns:** a `MonteCarloSolution` at `ts`.

    **Raises:** `TypeError` / `ValueError` as `first_excursion` for the problem; `TypeError`
    for traced times, a non-integer `num_paths`, `chunk_size` or `num_trajectories`, or a
    `key` that is not a PRNG key; `ValueError` for non-positive sizes or `dt`, more
    `num_trajectories` than paths, or an unknown `crossing`.

    A validator, not a differentiable solver: the grid is built in Python from the times,
    and each chunk of paths runs as one jit-compiled `lax.scan` over the grid.

    **A region** (`corridor` a `fxjax.ConvexPolygon` or `fxjax.PiecewiseRegion`, `C` of shape
    `(2, q)`): the same exact transitions; a path has hit when `y` is outside the polygon.
    At every grid point each edge's signed distance `g_i = n_i·y − c_i` is tested (outside:
    some `g_i > 0`), and inside each step `g_i` is replaced by its cubic Hermite interpolant
    from its values and slopes at both ends (`ġ_i = ṅ_i·y + n_i·ẏ − ċ_i`, `ẏ = C A x` since
    `C G = 0`, the edges' motion from the vertex velocities), whose maximum over the step is
    found in closed form: an excursion that starts and ends between two grid points is
    found whenever the interpolant sees it, and the interpolant's error (`O(dt⁴)` in `g`)
    is the only time-step bias (halving `dt` changes `P_hit` by less than the standard
    error, `docs/regions.md`). At a jump of a `PiecewiseRegion` a path outside the new
    polygon has hit. `mean_y`, `std_y` are then `(times, 2)`, `sample_y`
    `(trajectories, grid, 2)`; `mean0` and a drift are not supported.
    """
    if isinstance(corridor, AbstractRegion):
        from ._region_montecarlo import region_monte_carlo  # a two-channel output
        return region_monte_carlo(system, corridor, t0, t1, ts=ts, num_paths=num_paths, key=key,
                                  dt=dt, cov0=cov0, mean0=mean0, chunk_size=chunk_size,
                                  num_trajectories=num_trajectories, crossing=crossing,
                                  progress=progress, rtol=rtol, atol=atol)
    if corridor is None:
        raise TypeError("`corridor` must be a fxjax.Corridor, got None")
    problem = make_problem(system, corridor, t0, t1, ts, cov0, mean0)
    dtype, t0, t1, ts = problem.dtype, problem.t0, problem.t1, problem.ts
    num_paths = check_int("num_paths", num_paths)
    chunk_size = check_int("chunk_size", chunk_size)
    num_trajectories = check_int("num_trajectories", num_trajectories, minimum=0)
    if num_trajectories > num_paths:
        raise ValueError(f"`num_trajectories` = {num_trajectories} exceeds `num_paths` = "
                         f"{num_paths}")
    check_choice("crossing", crossing, ("hermite", "grid"))
    key = check_key(key)
    grid_np, ts_index, num_steps, g, init_factor = simulation_grid(problem, dt, rtol, atol)
    hermite = jnp.asarray(crossing == "hermite")
    C = system.C.astype(dtype)

    # One chunk of paths in memory at a time; a Python loop over chunks (rather than
    # `lax.map`) so that the compiled chunk does not depend on `num_paths` and progress can
    # be shown. Sums of integer counts are exact, so chunking never changes `num_hits`.
    chunk_size = max(min(chunk_size, num_paths), num_trajectories)
    num_chunks = -(-num_paths // chunk_size)
    chunks = range(num_chunks)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc="monte_carlo", unit="chunk")
    totals = None
    for c in chunks:
        part, ys, hit = _run_chunk(g, C, init_factor, key, jnp.asarray(c),
                                   chunk_size=chunk_size, num_paths=jnp.asarray(num_paths),
                                   hermite=hermite, num_record=num_trajectories)
        if c == 0:
            sample_y, sample_hit = ys, hit  # the first `num_trajectories` paths
        if progress:
            part = jax.block_until_ready(part)
        totals = part if totals is None else tuple(a + b for a, b in zip(totals, part))
    assert totals is not None  # at least one chunk (num_paths >= 1)
    new_hits, s1, s2 = totals
    idx = jnp.asarray(ts_index)
    num_hits = jnp.cumsum(new_hits)[idx]
    p_hit = num_hits.astype(dtype) / num_paths
    stderr = jnp.sqrt(p_hit * (1 - p_hit) / num_paths)
    # The sums are over the zero-mean fluctuation `y - m_y`: its sample variance is that of
    # `y`, and `m_y` is added to its sample mean.
    fluct_mean = s1[idx] / num_paths
    var_y = jnp.maximum(s2[idx] / num_paths - fluct_mean**2, 0.0) * (num_paths
                                                                     / max(num_paths - 1, 1))
    mean_y = fluct_mean + g.mean_y[idx]
    std_y = jnp.sqrt(var_y)

    sample_ts = None
    if num_trajectories > 0:
        sample_y = sample_y[:, : num_steps + 1] + g.mean_y[: num_steps + 1]
        sample_ts = jnp.asarray(grid_np, dtype)
    else:
        sample_y = sample_hit = None
    return MonteCarloSolution(
        ts=ts, p_hit=p_hit, stderr=stderr, num_hits=num_hits, mean_y=mean_y, std_y=std_y,
        num_paths=num_paths, num_steps=int(num_steps),
        dt=float(np.max(np.diff(grid_np))), crossing=crossing, sample_ts=sample_ts,
        sample_y=sample_y, sample_hit=sample_hit)
