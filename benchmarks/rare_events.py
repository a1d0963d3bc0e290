"""Rare-event accuracy of the ODE hazards against `fxjax.importance_sampling`.

Writes `benchmarks/results/rare_events.json` and prints the markdown table of
`docs/rare_events.md`. Run: `python benchmarks/rare_events.py` (float64, ~2 min on 2 cores);
`--hazards-only` keeps the stored IS references and recomputes only the ODE hazards' columns
(after a change of a hazard).

- well damped: Example 1's plant and walls (Eq. 10-11) scaled by `s` about `y = 0`;
- lightly damped: `ẍ + 2ζ ẋ + x = sqrt(4ζ) ξ` (`σ∞ = 1`), `ζ = 0.05, 0.02`, from rest,
  `|x| < k`, `T = 50`.

IS uses 2000 samples at the default grid step `dt` and at `dt / 2` (the grid bias: IS
estimates the grid event, below the continuous one); the reference is the `dt / 2` value.
"""

import json
import math
import pathlib
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

import fxjax  # noqa: E402

METHODS = ("paper", "rice", "vanmarcke", "envelope", "auto")
N = 2000


def scaled_example1(s):
    ex = fxjax.examples.example1()
    c = ex.corridor
    corridor = eqx.tree_at(
        lambda c: (c.lower.offset, c.lower.amplitude, c.upper.offset, c.upper.amplitude), c,
        (c.lower.offset * s, c.lower.amplitude * s, c.upper.offset * s, c.upper.amplitude * s))
    return ex.system, corridor, 0.0, 40.0


def oscillator(zeta, k, T=50.0):
    A = jnp.array([[0.0, 1.0], [-1.0, -2.0 * zeta]])
    G = jnp.array([[0.0], [math.sqrt(4 * zeta)]])
    return fxjax.LinearSystem(A, G, jnp.array([1.0, 0.0])), fxjax.Corridor(-k, k), 0.0, T


def cases():
    for s in (1.6, 1.8, 2.0, 2.2, 2.4):
        yield dict(plant="Example 1 (well damped)", param=f"s = {s}"), scaled_example1(s)
    for zeta in (0.05, 0.02):
        for k in (4.5, 5.0, 5.5, 6.0, 6.5):
            yield dict(plant=f"oscillator ζ = {zeta}", param=f"k = {k}"), oscillator(zeta, k)


def grid_event_check(num_paths=100_000):
    """IS against Monte Carlo on the same grid event (`crossing="grid"`), and the grid's bias
    against the continuous-time event (`crossing="hermite"`), where MC is cheap."""
    system, corridor, t0, t1 = scaled_example1(1.15)
    ts = jnp.array([20.0, 40.0])
    is_ = fxjax.importance_sampling(system, corridor, t0, t1, ts=ts, num_paths=N,
                                    key=jax.random.key(0))
    out = dict(is_p=is_.p_hit.tolist(), is_se=is_.stderr.tolist())
    for crossing in ("grid", "hermite"):
        mc = fxjax.monte_carlo(system, corridor, t0, t1, ts=ts, num_paths=num_paths,
                               key=jax.random.key(1), crossing=crossing)
        out[f"mc_{crossing}"] = mc.p_hit.tolist()
        out[f"mc_{crossing}_se"] = mc.stderr.tolist()
    print(json.dumps(out), flush=True)
    return out


def main():
    rows = []
    for info, (system, corridor, t0, t1) in cases():
        ts = jnp.array([t1])
        start = time.perf_counter()
        coarse = fxjax.importance_sampling(system, corridor, t0, t1, num_paths=N,
                                           key=jax.random.key(0))
        fine = fxjax.importance_sampling(system, corridor, t0, t1, num_paths=N,
                                         key=jax.random.key(1), dt=coarse.dt / 2)
        elapsed = time.perf_counter() - start
        row = dict(info, is_dt=coarse.dt, is_coarse=float(coarse.p_hit[0]),
                   is_coarse_se=float(coarse.stderr[0]), is_fine=float(fine.p_hit[0]),
                   is_fine_se=float(fine.stderr[0]), is_steps=fine.num_steps,
                   mean_count=float(fine.mean_count), is_seconds=elapsed)
        for m in METHODS:
            sol = fxjax.first_excursion(system, corridor, t0, t1, ts=ts, method=m)
            row[m] = float(sol.p_hit[0])
        rows.append(row)
        print(json.dumps(row), flush=True)
    check = grid_event_check()
    out = pathlib.Path(__file__).parent / "results" / "rare_events.json"
    out.write_text(json.dumps(dict(rows=rows, grid_event=check), indent=1))
    print(table(rows))


def hazards_only():
    """Recompute the ODE hazards' columns against the stored IS references."""
    path = pathlib.Path(__file__).parent / "results" / "rare_events.json"
    stored = json.loads(path.read_text())
    rows = stored["rows"]
    for row, (info, (system, corridor, t0, t1)) in zip(rows, cases(), strict=True):
        assert row["plant"] == info["plant"] and row["param"] == info["param"]
        for m in METHODS:
            sol = fxjax.first_excursion(system, corridor, t0, t1, ts=jnp.array([t1]), method=m)
            row[m] = float(sol.p_hit[0])
        print(json.dumps(row), flush=True)
    path.write_text(json.dumps(dict(stored, rows=rows), indent=1))
    print(table(rows))


def table(rows):
    head = ("| plant | walls | IS `P_hit` (dt/2) ± SE | IS at dt | "
            + " | ".join(f"`{m}`" for m in METHODS) + " |")
    lines = [head, "|" + "---|" * (4 + len(METHODS))]
    for r in rows:
        ref = r["is_fine"]
        ratios = " | ".join(f"{r[m] / ref:.2f}" for m in METHODS)
        lines.append(f"| {r['plant']} | {r['param']} | {ref:.3g} ± {r['is_fine_se'] / ref:.1%} | "
                     f"{r['is_coarse'] / ref:.3f} | {ratios} |")
    return "\n".join(lines)


if __name__ == "__main__":
    hazards_only() if "--hazards-only" in sys.argv else main()
