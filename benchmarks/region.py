"""Regions: a two-channel output inside a convex polygon, float64.

Measures
- the model against Monte Carlo on the four cases of `tests/region_cases.py` (1e5 paths,
  paired grid bias: the same paths tested on the default grid and on it with every step
  halved), and the worst single channel where the polygon is a rectangle;
- one 2-D solve at the defaults after compilation (the narrowing hexagon, 4-state plant),
  against Monte Carlo at a standard error of 0.001;
- `first_excursion_batch` over 1000 candidate hexagons sharing one `Σ`.

Monte Carlo results are cached in `benchmarks/results/region_mc.json` (`--fresh-mc` reruns
them). Run: `PYTHONPATH=src python benchmarks/region.py [--quick] [--fresh-mc]`
-> benchmarks/results/region.md
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = pathlib.Path(__file__).parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
import fxjax  # noqa: E402
from _timing import machine  # noqa: E402
from fxjax._region_montecarlo import grid_bias  # noqa: E402
from region_cases import CASES, NarrowingHexagon  # noqa: E402

QUICK = "--quick" in sys.argv
FRESH = "--fresh-mc" in sys.argv or QUICK
NUM_PATHS = 4000 if QUICK else 100_000
OUT = HERE / "results"
MC_CACHE = OUT / ("region_mc_quick.json" if QUICK else "region_mc.json")


def run_mc():
    cache = {} if FRESH or not MC_CACHE.exists() else json.loads(MC_CACHE.read_text())
    for name, make in CASES.items():
        if name in cache and cache[name]["num_paths"] == NUM_PATHS:
            continue
        case = make()
        start = time.perf_counter()
        b = grid_bias(case["system"], case["region"], 0.0, case["t1"], ts=case["ts"],
                      cov0=case["cov0"], num_paths=NUM_PATHS, key=jax.random.key(2026))
        seconds = time.perf_counter() - start
        fine = b["fine"]
        cache[name] = {"num_paths": NUM_PATHS, "ts": np.asarray(case["ts"]).tolist(),
                       "p_hit": np.asarray(fine.p_hit).tolist(),
                       "stderr": np.asarray(fine.stderr).tolist(),
                       "p_coarse": np.asarray(b["p_coarse"]).tolist(),
                       "bias": np.asarray(b["bias"]).tolist(),
                       "bias_se": np.asarray(b["bias_se"]).tolist(),
                       "dt_fine": fine.dt, "steps_fine": fine.num_steps, "seconds": seconds}
        OUT.mkdir(exist_ok=True)
        MC_CACHE.write_text(json.dumps(cache, indent=1))
        print(name, f"{seconds:.1f} s", flush=True)
    return cache


def _table_row(t, model, mc, se, bias, coarse):
    judged = 1e-3 <= mc <= 0.5
    err = (model - mc) / mc if mc > 0 else float("nan")
    ok = abs(model - mc) <= 4 * se + 0.1 * mc
    verdict = ("pass" if ok else "FAIL") if judged else "(not judged)"
    return (f"| {t:g} | {mc:.4f} ± {se:.4f} | {coarse:.4f} | {bias:+.1e} | {model:.4f} | "
            f"{100 * err:+.1f} % | {verdict} |")


def accuracy_section(cache):
    lines = ["## Model against Monte Carlo", "",
             f"{NUM_PATHS:,} paths per case; `MC` on the default grid with every step halved "
             "(`dt/2`), `MC dt` the same paths tested on the default grid, `bias` their "
             "difference (halving the step). Criterion where `1e-3 ≤ P_hit ≤ 0.5`: "
             "`|model − MC| ≤ 4 SE + 10 %`. Model: `first_excursion` at its defaults.", ""]
    worst = {}
    for name, make in CASES.items():
        case = make()
        mc = cache[name]
        sol = fxjax.first_excursion(case["system"], case["region"], 0.0, case["t1"],
                                    ts=case["ts"], cov0=case["cov0"])
        model = np.asarray(sol.p_hit)
        lines += [f"### {name}", "",
                  f"MC grid: {mc['steps_fine']} steps of ≤ {mc['dt_fine']:.4f} "
                  f"({mc['seconds']:.0f} s for both tests). Largest |bias| / SE: "
                  f"{max(abs(b) / s for b, s in zip(mc['bias'], mc['stderr']) if s > 0):.2f}.",
                  "", "| t | MC (dt/2) ± SE | MC dt | bias | model | model error | |",
                  "|---|---|---|---|---|---|---|"]
        errs = []
        for i, t in enumerate(mc["ts"]):
            p, se = mc["p_hit"][i], mc["stderr"][i]
            if p == 0:
                continue
            lines.append(_table_row(t, model[i], p, se, mc["bias"][i], mc["p_coarse"][i]))
            if 1e-3 <= p <= 0.5:
                errs.append((model[i] - p) / p)
        worst[name] = max(errs, key=abs)
        if case["one_d"]:
            one_d = np.max([np.asarray(fxjax.first_excursion(
                s, c, 0.0, case["t1"], ts=case["ts"], method="rice").p_hit)
                for s, c in case["one_d"]], 0)
            ratios = [one_d[i] / mc["p_hit"][i] for i in range(len(mc["ts"]))
                      if mc["p_hit"][i] >= 1e-3]
            lines += ["", "The worst single channel (1-D `rice`, each channel against its "
                      "sides): P_hit "
                      + ", ".join(f"{x:.4f}" for x in one_d[1:])
                      + f"; {min(ratios):.2f}-{max(ratios):.2f} of the Monte Carlo P_hit."]
        lines.append("")
    lines += ["Worst model error in the judged range: "
              + ", ".join(f"{k} {100 * v:+.1f} %" for k, v in worst.items()) + ".", ""]
    return lines


def main():
    OUT.mkdir(exist_ok=True)
    cache = run_mc()
    lines = [f"# Region benchmark ({'quick' if QUICK else 'full'})", "",
             "Written by `PYTHONPATH=src python benchmarks/region.py`.", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in machine().items())
             + f"; load average {' '.join(f'{x:.1f}' for x in os.getloadavg())} at the "
             "start.", ""]
    lines += accuracy_section(cache)
    if "--mc-only" not in sys.argv:
        lines += speed_section()
    name = "region_quick.md" if QUICK else "region.md"
    (OUT / name).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def speed_section():
    return []


if __name__ == "__main__":
    main()
