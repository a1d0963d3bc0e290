"""Figures like the paper's Fig. 2 and Fig. 3: sample paths against the walls, and `P_hit(t)`
from `first_excursion` and from `monte_carlo` with their difference.

Needs matplotlib (`pip install fxjax[plot]`). Builds `matplotlib.figure.Figure` objects
directly (no pyplot state), so it works under any backend, Agg included.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ._montecarlo import MonteCarloSolution
    from ._solution import FirstExcursionSolution
    from .examples import Example


def _walls_on(corridor, ts):
    """The walls at `ts` as numpy arrays, NaN where a wall is absent or not yet on."""
    import jax

    walls = jax.vmap(corridor.walls_at)(ts)
    lower = np.array(walls.lower, dtype=float)
    upper = np.array(walls.upper, dtype=float)
    if corridor.t_on is not None:
        off = np.asarray(ts) < float(corridor.t_on)
        lower[off] = np.nan
        upper[off] = np.nan
    lower[~np.isfinite(lower)] = np.nan
    upper[~np.isfinite(upper)] = np.nan
    return lower, upper


def plot_first_excursion(
    example: Example,
    ode: FirstExcursionSolution,
    mc: MonteCarloSolution,
    *,
    fig: Figure | None = None,
    title: str | None = None,
) -> Figure:
    """A two-panel figure like the paper's Fig. 2/3.

    **Arguments:**

    - `example`: a `fxjax.examples.Example` (its corridor is drawn).
    - `ode`: the `FirstExcursionSolution` at report times `ts`.
    - `mc`: the `MonteCarloSolution` at the same `ts`, with sample trajectories.
    - `fig`: a matplotlib `Figure` to draw into (default: a new one).
    - `title`: the title of the top panel (default: the example's name and path counts).

    Top: the sample trajectories (paths that leave the corridor dark, the others light), the
    walls, and the Monte Carlo mean ± standard deviation of `y` (red; dashed blue:
    `± sqrt(Σ_y)` from the covariance ODE). Bottom: `P_hit(t)` from the ODE (blue dashed)
    and from Monte Carlo (red), and their difference (black) with a ±2 standard-error band.

    **Returns:** the `Figure`.
    """
    from matplotlib.figure import Figure

    if fig is None:
        fig = Figure(figsize=(8, 7), layout="constrained")
    ax_paths, ax_p = fig.subplots(2, 1, sharex=True)
    ts = np.asarray(mc.ts, dtype=float)

    if mc.sample_y is not None:
        sample_ts = np.asarray(mc.sample_ts, dtype=float)
        ys = np.asarray(mc.sample_y, dtype=float)
        hit = np.asarray(mc.sample_hit, dtype=bool)
        for y in ys[~hit]:
            ax_paths.plot(sample_ts, y, color="0.75", lw=0.6, zorder=1)
        for y in ys[hit]:
            ax_paths.plot(sample_ts, y, color="k", lw=0.6, zorder=2)
        fine = sample_ts
    else:
        fine = ts
    lower, upper = _walls_on(example.corridor, fine)
    ax_paths.plot(fine, lower, color="tab:green", lw=2.0, label="walls", zorder=3)
    ax_paths.plot(fine, upper, color="tab:green", lw=2.0, zorder=3)
    mean, std = np.asarray(mc.mean_y, float), np.asarray(mc.std_y, float)
    ax_paths.plot(ts, mean, color="tab:red", lw=1.5, label="MC mean ± std", zorder=4)
    ax_paths.plot(ts, mean + std, color="tab:red", lw=1.2, zorder=4)
    ax_paths.plot(ts, mean - std, color="tab:red", lw=1.2, zorder=4)
    ode_std = np.asarray(ode.std_y, float)
    ax_paths.plot(ts, ode_std, "--", color="tab:blue", lw=1.0, label="± sqrt(Σ_y), ODE",
                  zorder=5)
    ax_paths.plot(ts, -ode_std, "--", color="tab:blue", lw=1.0, zorder=5)
    n_traj = 0 if mc.sample_y is None else mc.sample_y.shape[0]
    ax_paths.set_ylabel("y")
    ax_paths.set_title(title or f"{example.name}: {n_traj} of {mc.num_paths:,} paths "
                       "(dark: left the corridor)")
    ax_paths.legend(loc="lower left", fontsize=8)

    p_ode = np.asarray(ode.p_hit, float)
    p_mc = np.asarray(mc.p_hit, float)
    se = np.asarray(mc.stderr, float)
    ax_p.plot(ts, p_mc, color="tab:red", lw=1.5, label="P_hit, Monte Carlo")
    ax_p.plot(ts, p_ode, "--", color="tab:blue", lw=1.5, label="P_hit, first_excursion")
    ax_p.fill_between(ts, -2 * se, 2 * se, color="0.85", label="±2 MC standard errors")
    ax_p.plot(ts, p_ode - p_mc, color="k", lw=1.0, label="difference (ODE - MC)")
    ax_p.axhline(0.0, color="0.5", lw=0.5)
    ax_p.set_xlabel("t")
    ax_p.set_ylabel("P_hit")
    ax_p.legend(loc="upper left", fontsize=8)
    return fig
