"""The picture of `docs/regions.md`: the narrowing, drifting hexagon of `tests/region_cases.py`
(an AUV's lateral and depth error inside a tube that narrows), sample paths in the plane of
the two channels, and `P_hit(t)` from `first_excursion` and from Monte Carlo.

Run: `PYTHONPATH=src python docs/images/region_hexagon.py` -> docs/images/region_hexagon.png
"""

from __future__ import annotations

import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

HERE = pathlib.Path(__file__).parent
sys.path.insert(0, str(HERE.parents[1] / "tests"))
import fxjax  # noqa: E402
from region_cases import CASES  # noqa: E402

NUM_PATHS = 20_000


def main():
    case = CASES["narrowing_hexagon"]()
    system, region, t1 = case["system"], case["region"], case["t1"]
    ts = jnp.linspace(0.0, t1, 49)
    sol = fxjax.first_excursion(system, region, 0.0, t1, ts=ts)
    mc = fxjax.monte_carlo(system, region, 0.0, t1, ts=ts, num_paths=NUM_PATHS,
                           key=jax.random.key(7), num_trajectories=60)
    assert mc.sample_y is not None and mc.sample_hit is not None
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.4))
    for y, hit in zip(np.asarray(mc.sample_y), np.asarray(mc.sample_hit)):
        ax.plot(y[:, 0], y[:, 1], lw=0.6, color="tab:red" if hit else "0.6",
                alpha=0.9 if hit else 0.5)
    for t, style in ((0.0, "-"), (6.0, "--"), (12.0, ":")):
        v = np.asarray(region.vertices_at(jnp.asarray(t))[0])
        v = np.vstack([v, v[:1]])
        ax.plot(v[:, 0], v[:, 1], style, color="k", lw=1.5, label=f"F({t:g})")
    ax.set_xlabel("y₁ (lateral error)")
    ax.set_ylabel("y₂ (depth error)")
    ax.set_aspect("equal")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("60 paths (red: they leave) and the polygon")
    p, se = np.asarray(mc.p_hit), np.asarray(mc.stderr)
    bx.fill_between(np.asarray(ts), p - 2 * se, p + 2 * se, color="tab:blue", alpha=0.25,
                    label=f"Monte Carlo ± 2 SE ({NUM_PATHS:,} paths)")
    bx.plot(ts, p, color="tab:blue", lw=1)
    bx.plot(ts, sol.p_hit, color="k", lw=1.5, ls="--", label="first_excursion")
    bx.set_xlabel("t")
    bx.set_ylabel("P_hit(t)")
    bx.legend(loc="upper left", fontsize=8)
    bx.set_title("P_hit(t) both ways")
    fig.tight_layout()
    fig.savefig(HERE / "region_hexagon.png", dpi=110)
    print(f"P_hit(12): model {float(sol.p_hit[-1]):.4f}, MC {p[-1]:.4f} ± {se[-1]:.4f}")


if __name__ == "__main__":
    main()
