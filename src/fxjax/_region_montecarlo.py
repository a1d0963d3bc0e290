"""`monte_carlo` for a region: the exact Gaussian transitions of the scalar Monte Carlo
(`fxjax._montecarlo`) and a crossing test against every edge of the polygon.

A path is outside the convex polygon `F(t)` exactly when some edge's signed distance
`g_i(t) = n_i(t)·y(t) − c_i(t)` is positive (`n_i` the outward normal, `c_i = n_i·a_i`).
`y` is C¹ (`C G = 0`), and so is each `g_i` between jumps, with `ġ_i = ṅ_i·y + n_i·ẏ − ċ_i`
from `ẏ = C A x` and the vertex velocities. Inside each grid step every `g_i` is replaced
by its cubic Hermite interpolant from the values and slopes at both ends and the step is
searched for its maximum (the scalar Monte Carlo's `_cubic_max`), so short excursions
between grid points are found; the interpolant's error is the only time-step bias (shown
below the standard error by halving `dt` in the tests and `docs/regions.md`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from ._montecarlo import (
    _STEP_BLOCK,
    MonteCarloSolution,
    _build_grid,
    _concrete_float,
    _cubic_max,
    _noise_factor,
    _transitions,
    default_dt,
)
from ._region import AbstractRegion
from ._region_engine import check_region, make_region_problem
from ._validation import Problem, check_choice, check_int, check_key, check_problem


def _edge_lines(v):
    """`(n, c)`: outward unit normals `(k, 2)` and offsets `(k,)` of the edges of `v`; a
    zero-length edge gets `n = 0, c = 1` (never crossed)."""
    e = jnp.roll(v, -1, axis=0) - v
    length2 = jnp.sum(e * e, axis=-1)
    ok = length2 > 0
    length = jnp.sqrt(jnp.where(ok, length2, 1.0))
    n = jnp.stack([e[:, 1], -e[:, 0]], axis=-1) / length[:, None]
    n = jnp.where(ok[:, None], n, 0.0)
    c = jnp.where(ok, jnp.sum(n * v, axis=-1), 1.0)
    return n, c


def _lines_at(region, t, side):
    """`(n, c, ṅ, ċ, on)` at `t` (each edge's line and its rate; `on`: the region exists)."""
    v, dv = region.vertices_at(t, side)
    (n, c), (dn, dc) = jax.jvp(_edge_lines, (v,), (dv,))
    return n, c, dn, dc, region.is_on(t, side)


class _RegionGrid(eqx.Module):
    phi: Float[Array, "steps q q"]
    noise: Float[Array, "steps q q"]
    CA: Float[Array, "grid 2 q"]
    h: Float[Array, " steps"]
    point: tuple  # (n, c, on) at every grid point, from the right
    start: tuple  # (n, c, ṅ, ċ, on) at each step's start (right)
    end: tuple  # (n, c, ṅ, ċ, on) at each step's end (left limit)


@eqx.filter_jit
def _prepare(problem: Problem, region: AbstractRegion, grid, *, num_steps, rtol, atol):
    problem = check_problem(problem)
    grid = check_region(problem, region, grid)
    system, dtype = problem.system, problem.dtype
    q = system.num_states
    phi, noise = _transitions(system, grid, rtol, atol)
    pad = jnp.arange(grid.shape[0] - 1) >= num_steps
    phi = jnp.where(pad[:, None, None], jnp.eye(q, dtype=phi.dtype), phi)
    noise = jnp.where(pad[:, None, None], 0.0, noise)
    A = jax.vmap(system.A)(grid)
    A = jnp.broadcast_to(A, grid.shape + A.shape[-2:])
    CA = jnp.einsum("ri,tij->trj", system.C, A).astype(dtype)
    right = jax.vmap(lambda t: _lines_at(region, t, "right"))(grid)
    left = jax.vmap(lambda t: _lines_at(region, t, "left"))(grid[1:])
    point_pad = jnp.concatenate([jnp.zeros(1, bool), pad])
    point = (right[0].astype(dtype), right[1].astype(dtype), right[4] & ~point_pad)
    start = tuple(x[:-1] for x in right[:4]) + (right[4][:-1] & left[4] & ~pad,)
    end = left[:4] + (left[4] & ~pad,)
    start = tuple(x.astype(dtype) for x in start[:4]) + (start[4],)
    end = tuple(x.astype(dtype) for x in end[:4]) + (end[4],)
    g = _RegionGrid(phi.astype(dtype), noise.astype(dtype), CA, grid[1:] - grid[:-1], point,
                    start, end)
    return g, _noise_factor(problem.cov0)


def _outside(y, n, c):
    """Whether `y (paths, 2)` is outside the polygon with lines `n (k, 2)`, `c (k,)`."""
    return jnp.any(y @ n.T - c[None, :] > 0, axis=-1)


@eqx.filter_jit
def _run_chunk(g: _RegionGrid, C, init_factor, key: PRNGKeyArray, chunk: Int[Array, ""], *,
               chunk_size: int, num_paths: Int[Array, ""], hermite: Bool[Array, ""],
               num_record: int, paired: bool = False):
    """One chunk of paths over the grid: hits per step, sums of `y` and `y²`, the recorded
    outputs. `paired`: also the hits of the same paths tested on every other grid point only
    (steps twice as long; the grid must be a halved one), per step (zero at odd points)."""
    dtype = C.dtype
    q = C.shape[-1]
    path_ids = chunk * chunk_size + jnp.arange(chunk_size)
    key_init, key_steps = jax.random.split(key)
    valid = path_ids < num_paths
    normal = jax.vmap(lambda k, i: jax.random.normal(jax.random.fold_in(k, i), (q,), dtype),
                      in_axes=(None, 0))
    x = normal(key_init, path_ids) @ init_factor.T
    y = x @ C.T
    n0, c0, on0 = (p[0] for p in g.point)
    hit = valid & on0 & _outside(y, n0, c0)

    def outputs(y, new, new_coarse, apart):
        yv = jnp.where(valid[:, None], y, 0.0)
        return (jnp.sum(new, dtype=jnp.int32), jnp.sum(yv, 0), jnp.sum(yv * yv, 0),
                jnp.sum(new_coarse, dtype=jnp.int32),
                jnp.sum(valid & apart, dtype=jnp.int32)), y[:num_record]

    def peak_between(x, x_new, y, y_new, k_start, k_end, h):
        """The largest Hermite-interpolated signed distance of each edge over
        `[t_{k_start}, t_{k_end + 1}]`, `(paths, edges)`."""
        v = x @ g.CA[k_start].T
        v_new = x_new @ g.CA[k_end + 1].T
        na, ca, dna, dca, _ = (p[k_start] for p in g.start)
        nb, cb, dnb, dcb, _ = (p[k_end] for p in g.end)
        g0 = y @ na.T - ca
        g1 = y_new @ nb.T - cb
        m0 = h * (y @ dna.T + v @ na.T - dca)
        m1 = h * (y_new @ dnb.T + v_new @ nb.T - dcb)
        return jnp.any(_cubic_max(g0, g1, m0, m1) > 0, axis=-1)

    out0 = outputs(y, hit, hit, jnp.zeros_like(hit))

    def step(carry, k):
        x, y, hit, x_c, hit_c = carry
        z = normal(jax.random.fold_in(key_steps, k), path_ids)
        x_new = x @ g.phi[k].T + z @ g.noise[k].T
        y_new = x_new @ C.T
        n1, c1, on1 = (p[k + 1] for p in g.point)
        at_point = on1 & _outside(y_new, n1, c1)
        # Between grid points: the cubic Hermite interpolant of each edge's signed distance.
        between = g.start[4][k] & peak_between(x, x_new, y, y_new, k, k, g.h[k])
        new = valid & ~hit & (at_point | (hermite & between))
        if paired:
            # The same paths on the grid of every other point: [t_{k-1}, t_{k+1}], k odd.
            kp = jnp.maximum(k - 1, 0)
            y_c = x_c @ C.T
            on_c = g.start[4][kp] & g.start[4][k]
            between_c = on_c & peak_between(x_c, x_new, y_c, y_new, kp, k, g.h[kp] + g.h[k])
            closes = (k % 2) == 1
            new_c = closes & valid & ~hit_c & (at_point | (hermite & between_c))
            x_c = jnp.where(closes, x_new, x_c)
            hit_c = hit_c | new_c
        else:
            new_c = jnp.zeros_like(new)
        # Paths that one test has found and the other not (paired: at the even points).
        apart = (hit | new) != hit_c
        return (x_new, y_new, hit | new, x_c, hit_c), outputs(y_new, new, new_c, apart)

    steps = jnp.arange(g.h.shape[0])
    (_, _, hit, _, _), (stats, ys) = jax.lax.scan(step, (x, y, hit, x, hit), steps)
    stats = tuple(jnp.concatenate([a[None], b]) for a, b in zip(out0[0], stats))
    return stats, jnp.concatenate([out0[1][None], ys]).transpose(1, 0, 2), hit[:num_record]


def region_monte_carlo(system, region, t0, t1, *, ts, num_paths, key, dt=None, cov0=None,
                       mean0=None, chunk_size=8192, num_trajectories=0, crossing="hermite",
                       progress=False, rtol=None, atol=None) -> MonteCarloSolution:
    """`monte_carlo` for a region (see its docstring): `mean_y`, `std_y` are `(times, 2)`,
    `sample_y` `(trajectories, grid, 2)`."""
    return _simulate(system, region, t0, t1, ts=ts, num_paths=num_paths, key=key, dt=dt,
                     cov0=cov0, mean0=mean0, chunk_size=chunk_size,
                     num_trajectories=num_trajectories, crossing=crossing, progress=progress,
                     rtol=rtol, atol=atol, paired=False)[0]


def _simulate(system, region, t0, t1, *, ts, num_paths, key, dt, cov0, mean0, chunk_size,
              num_trajectories, crossing, progress, rtol, atol, paired):
    """`(solution, coarse hits, discordant paths)`. `paired` (for `grid_bias`): every step of
    the grid is halved and the same paths are also tested on the original grid, whose hits
    and the paths the two tests disagree on are returned at `ts` (else `None`)."""
    problem = make_region_problem(system, region, t0, t1, ts, cov0, mean0)
    dtype = problem.dtype
    num_paths = check_int("num_paths", num_paths)
    chunk_size = check_int("chunk_size", chunk_size)
    num_trajectories = check_int("num_trajectories", num_trajectories, minimum=0)
    if num_trajectories > num_paths:
        raise ValueError(f"`num_trajectories` = {num_trajectories} exceeds `num_paths` = "
                         f"{num_paths}")
    check_choice("crossing", crossing, ("hermite", "grid"))
    key = check_key(key)
    if rtol is None:
        rtol = max(1e-10, 100 * float(jnp.finfo(dtype).eps))
    if atol is None:
        atol = 1e-3 * rtol
    t0f = float(_concrete_float(problem.t0, "t0"))
    t1f = float(_concrete_float(problem.t1, "t1"))
    if dt is None:
        dt = default_dt(system, t0f, t1f)
    else:
        dt = float(_concrete_float(dt, "dt"))
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"`dt` must be a positive finite step, got {dt}")
    # The region's times in the dtype, so that grid points made from them compare equal.
    region = jax.tree.map(lambda x: jnp.asarray(x, dtype) if eqx.is_array(x) and jnp.issubdtype(
        x.dtype, jnp.floating) else x, region)
    grid_np, ts_index = _build_grid(problem.t0, problem.t1, problem.ts, region, dt, dtype)
    if paired:  # every step halved: the original grid is every other point
        mid = 0.5 * (grid_np[:-1] + grid_np[1:])
        grid_np = np.append(np.stack([grid_np[:-1], mid], -1).reshape(-1), grid_np[-1])
        ts_index = 2 * ts_index
    num_steps = grid_np.shape[0] - 1
    padded = np.pad(grid_np, (0, -num_steps % _STEP_BLOCK), mode="edge")
    g, init_factor = _prepare(problem, region, jnp.asarray(padded, dtype),
                              num_steps=jnp.asarray(num_steps), rtol=rtol, atol=atol)
    C = system.C.astype(dtype)
    hermite = jnp.asarray(crossing == "hermite")
    chunk_size = max(min(chunk_size, num_paths), num_trajectories)
    num_chunks = -(-num_paths // chunk_size)
    chunks = range(num_chunks)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc="monte_carlo", unit="chunk")
    totals = None
    sample_y = sample_hit = None
    for c in chunks:
        part, ys, hit = _run_chunk(g, C, init_factor, key, jnp.asarray(c),
                                   chunk_size=chunk_size, num_paths=jnp.asarray(num_paths),
                                   hermite=hermite, num_record=num_trajectories,
                                   paired=paired)
        if c == 0:
            sample_y, sample_hit = ys, hit
        totals = part if totals is None else tuple(a + b for a, b in zip(totals, part))
    assert totals is not None
    new_hits, s1, s2, new_hits_coarse, discordant = totals
    idx = jnp.asarray(ts_index)
    num_hits = jnp.cumsum(new_hits)[idx]
    p_hit = num_hits.astype(dtype) / num_paths
    stderr = jnp.sqrt(p_hit * (1 - p_hit) / num_paths)
    mean_y = s1[idx] / num_paths
    var_y = jnp.maximum(s2[idx] / num_paths - mean_y**2, 0.0) * (num_paths
                                                                 / max(num_paths - 1, 1))
    sample_ts = None
    if num_trajectories > 0:
        assert sample_y is not None
        sample_y = sample_y[:, : num_steps + 1]
        sample_ts = jnp.asarray(grid_np, dtype)
    else:
        sample_y = sample_hit = None
    solution = MonteCarloSolution(
        ts=problem.ts, p_hit=p_hit, stderr=stderr, num_hits=num_hits, mean_y=mean_y,
        std_y=jnp.sqrt(var_y), num_paths=num_paths, num_steps=int(num_steps),
        dt=float(np.max(np.diff(grid_np))), crossing=crossing, sample_ts=sample_ts,
        sample_y=sample_y, sample_hit=sample_hit)
    if paired:
        return solution, jnp.cumsum(new_hits_coarse)[idx], discordant[idx]
    return solution, None, None


def grid_bias(system, region, t0, t1, *, ts, num_paths, key, dt=None, cov0=None,
              chunk_size=8192):
    """The time-step bias of the region Monte Carlo, paired: the same paths tested on a grid
    of step `dt` and on that grid with every step halved. Returns a dict: `fine` (the
    `MonteCarloSolution` on the halved grid), `p_coarse` (`P_hit` on the `dt` grid),
    `bias` (`p_fine - p_coarse`, `(times,)`: what halving the step changes) and `bias_se`
    (its standard error from the paths the two tests disagree on by each time, `sqrt(D) / N`),
    `discordant` (`D`, `(times,)`)."""
    if dt is None:
        dt = default_dt(system, float(t0), float(t1))
    fine, hits_coarse, discordant = _simulate(
        system, region, t0, t1, ts=ts, num_paths=num_paths, key=key, dt=dt, cov0=cov0,
        mean0=None, chunk_size=chunk_size, num_trajectories=0, crossing="hermite",
        progress=False, rtol=None, atol=None, paired=True)
    assert hits_coarse is not None and discordant is not None
    diff = fine.num_hits - hits_coarse
    n = fine.num_paths
    return {"fine": fine, "p_coarse": hits_coarse / n, "bias": diff / n,
            "bias_se": jnp.sqrt(discordant.astype(fine.p_hit.dtype)) / n,
            "discordant": discordant}
