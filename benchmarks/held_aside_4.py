"""The rule that produced the `held-aside-4` rows of `low_damping_accuracy.py` (issue 12).

Written and committed before any fxjax hazard was evaluated on these rows; the levels come
from a Monte Carlo pilot only (never from a hazard method). Run it to reproduce the rows:

    python benchmarks/held_aside_4.py

**Plants** (one `numpy.random.default_rng(SEED)` stream, drawn in this order; `logU[a, b]`
is log-uniform, `U[a, b]` uniform; every mode's noise scaled to unit stationary variance of
its share, as `low_damping_accuracy.modes`):

1. SDOF from rest: `ω ~ logU[0.5, 8]`, `ζ ~ logU[0.01, 0.2]`, symmetric walls.
2. SDOF from the stationary state: new `ω`, `ζ` as in 1, symmetric walls.
3. Two close modes, both dominating: `ω = (1, r)`, `r ~ U[1.1, 1.4]`, `ζ_k ~ logU[0.01,
   0.05]`, shares 0.5/0.5, from rest, symmetric walls.
4. Two far modes, one dominating: `ω = (1, r)`, `r ~ U[2.5, 5]`, `ζ_k ~ logU[0.01, 0.05]`,
   the dominant share `~ U[0.7, 0.85]` on the mode picked by a fair coin, from the
   stationary state, symmetric walls.
5. SDOF, asymmetric walls, from rest: `ω`, `ζ` as in 1, walls `-s k / +k`, `s ~ U[1.1, 1.3]`.
6. SDOF, one-sided wall `y < k`, from the stationary state: `ω`, `ζ` as in 1.
7. Mass-varying (Example 2's form, `low_damping_accuracy.mass_varying`, `m0 = 1`, `k = 1`),
   from rest: `ζ0 ~ logU[0.01, 0.05]` (`b = 2 ζ0`), `T ~ U[60, 100]`, the final mass ratio
   `m(T)/m0 ~ U[0.5, 1.6]` (`m_rate = (1 - ratio)/T`): growing or falling mass.

**Horizon** (rows 1–6): `T = n · 2π/ω_1` (ω_1 the lowest mode), `n ~ U[10, 40]`, rounded to
two significant digits.

**Level** `k` (units of the stationary standard deviation of `y`; row 7: of the initial
frozen one): start at 3.0; a pilot of 5,000 MC paths (`fxjax.monte_carlo`, key 4000 + row,
the default step); if `P > 0.15` raise `k` by 0.2, if `P < 0.01` lower it by 0.2, at most
four moves; keep the last `k`. This keeps the goal range `[1e-3, 0.3]` with margin and the
MC for ≤ 3 % SE at ≤ ~110,000 paths.

**MC budget**: if a row's MC (the benchmark's `--part held-aside-4`, ≤ 3 % SE) would take
more than 15 minutes (estimated from the pilot's seconds × paths needed / 5,000), its `T` is
halved and the level search repeated.

Its output (the rows in `low_damping_accuracy.cases()`, part `held-aside-4`): levels
`k` = 3.2, 3.2, 3.4, 3.6, 3.0, 3.0, 3.2 (pilot P 0.090, 0.093, 0.087, 0.095, 0.099, 0.079,
0.115); no row needed the MC-budget rule (estimates 6-54 s).
"""

from __future__ import annotations

import math
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fxjax  # noqa: E402

sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
import low_damping_accuracy as lda  # noqa: E402

SEED = 20261218
PILOT = 5_000


def _logu(rng, a, b):
    return float(math.exp(rng.uniform(math.log(a), math.log(b))))


def _round2(x):
    return float(f"{x:.2g}")


def draw():
    """The seven rows without levels (`lower`/`upper` in units of `k`)."""
    rng = np.random.default_rng(SEED)
    rows = []

    def sdof_draw():
        return round(_logu(rng, 0.5, 8.0), 3), round(_logu(rng, 0.01, 0.2), 4)

    def horizon(w1):
        return _round2(rng.uniform(10.0, 40.0) * 2.0 * math.pi / w1)

    w, z = sdof_draw()
    rows.append(dict(kind="sdof", omega=w, zeta=z, lo=-1.0, up=1.0, T=horizon(w)))
    w, z = sdof_draw()
    rows.append(dict(kind="sdof", omega=w, zeta=z, lo=-1.0, up=1.0, T=horizon(w),
                     start="stationary"))
    r = round(float(rng.uniform(1.1, 1.4)), 3)
    z1, z2 = round(_logu(rng, 0.01, 0.05), 4), round(_logu(rng, 0.01, 0.05), 4)
    rows.append(dict(kind="modes", modes=((1.0, z1, 0.5), (r, z2, 0.5)), zeta=min(z1, z2),
                     lo=-1.0, up=1.0, T=horizon(1.0)))
    r = round(float(rng.uniform(2.5, 5.0)), 3)
    z1, z2 = round(_logu(rng, 0.01, 0.05), 4), round(_logu(rng, 0.01, 0.05), 4)
    dom = round(float(rng.uniform(0.7, 0.85)), 3)
    first = bool(rng.integers(2))
    s1 = dom if first else round(1.0 - dom, 3)
    rows.append(dict(kind="modes", modes=((1.0, z1, s1), (r, z2, round(1.0 - s1, 3))),
                     zeta=min(z1, z2), lo=-1.0, up=1.0, T=horizon(1.0), start="stationary"))
    w, z = sdof_draw()
    s = round(float(rng.uniform(1.1, 1.3)), 3)
    rows.append(dict(kind="sdof", omega=w, zeta=z, lo=-s, up=1.0, T=horizon(w)))
    w, z = sdof_draw()
    rows.append(dict(kind="sdof", omega=w, zeta=z, lo=-math.inf, up=1.0, T=horizon(w),
                     start="stationary"))
    z0 = round(_logu(rng, 0.01, 0.05), 4)
    T = _round2(rng.uniform(60.0, 100.0))
    ratio = round(float(rng.uniform(0.5, 1.6)), 3)
    rows.append(dict(kind="mass", mass=(1.0, round((1.0 - ratio) / T, 6), 2.0 * z0), zeta=z0,
                     lo=-1.0, up=1.0, T=T, ratio=ratio))
    return rows


def family(row):
    if row["kind"] == "sdof":
        walls = ("one-sided" if row["lo"] == -math.inf else
                 f"walls -{-row['lo']:g}k/+k" if row["lo"] != -1.0 else "")
        return f"SDOF ω={row['omega']:g}" + (f", {walls}" if walls else "")
    if row["kind"] == "modes":
        (w1, _, s1), (w2, _, s2) = row["modes"]
        return f"two modes ({w1:g}, {w2:g}), {s1:g}/{s2:g}"
    return f"mass-varying, m(T)/m0 = {row['ratio']:g}"


def as_case(i, row, k):
    common = dict(part="held-aside-4", lower=row["lo"] * k, upper=row["up"] * k, T=row["T"])
    if row.get("start"):
        common["start"] = row["start"]
    name = f"h4_{i + 1}"
    if row["kind"] == "sdof":
        return lda._sdof_case(name, family(row), row["omega"], row["zeta"], **common)
    if row["kind"] == "modes":
        return dict(name=name, family=family(row), plant="modes", modes=row["modes"],
                    zeta=row["zeta"], **common)
    return dict(name=name, family=family(row), plant="mass", mass=row["mass"], zeta=row["zeta"],
                **common)


def pilot(case, seed):
    system, corridor, cov0 = lda.build(case)
    start = time.perf_counter()
    mc = fxjax.monte_carlo(system, corridor, 0.0, case["T"], ts=jnp.array([case["T"]]),
                           num_paths=PILOT, key=jax.random.key(seed), chunk_size=16384,
                           cov0=cov0)
    return float(mc.p_hit[-1]), time.perf_counter() - start


def level(i, row):
    k = 3.0
    for _ in range(4):
        p, sec = pilot(as_case(i, row, k), 4000 + i)
        print(f"  row {i + 1}: k = {k:.1f}: pilot P = {p:.4f} ({sec:.0f} s)", flush=True)
        if p > 0.15:
            k += 0.2
        elif p < 0.01:
            k -= 0.2
        else:
            break
    else:
        p, sec = pilot(as_case(i, row, k), 4000 + i)
        print(f"  row {i + 1}: k = {k:.1f}: pilot P = {p:.4f} ({sec:.0f} s)", flush=True)
    pp = max(p, 1.0 / PILOT)
    need = 1.1 * (1.0 - pp) / (pp * 0.03**2)
    return round(k, 1), p, sec * max(need, 20_000) / PILOT


def main():
    for i, row in enumerate(draw()):
        print(row, flush=True)
        k, p, mc_seconds = level(i, row)
        if mc_seconds > 15 * 60:
            row["T"] = _round2(row["T"] / 2)
            print(f"  row {i + 1}: MC ~{mc_seconds:.0f} s > 15 min: T halved", flush=True)
            k, p, mc_seconds = level(i, row)
        print(f"ROW {i + 1}: k = {k}, pilot P = {p:.4f}, MC estimate {mc_seconds:.0f} s, "
              f"{row}", flush=True)


if __name__ == "__main__":
    main()
