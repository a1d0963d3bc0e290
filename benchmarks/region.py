"""Regions: a two-channel output inside a convex polygon, float64.

Measures
- the model against Monte Carlo on the four cases of `tests/region_cases.py` (1e5 paths,
  paired grid bias: the same paths tested on the default grid and on it with every step
  halved), and the worst single channel where the polygon is a rectangle;
- one 2-D solve at the defaults after compilation (the narrowing hexagon, 4-state plant),
  against Monte Carlo at a standard error of 0.001;
- `first_excursion_batch` over 1000 candidate hexagons sharing one `Σ`.

Monte Carlo results are cached in `benchmarks/results/region_mc.json` (`--fresh-mc` reruns
them; `--mc-only` skips the timings). Run:
`PYTHONPATH=src python benchmarks/region.py [--quick] [--fresh-mc] [--mc-only]`
-> benchmarks/results/region.md (`--quick`: a smoke run at tiny sizes, to a temporary folder)
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = pathlib.Path(__file__).parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
import fxjax  # noqa: E402
from _timing import alternating, compile_time, machine  # noqa: E402
from fxjax._region_montecarlo import grid_bias  # noqa: E402
from region_cases import CASES, NarrowingHexagon  # noqa: E402

QUICK = "--quick" in sys.argv
FRESH = "--fresh-mc" in sys.argv or QUICK
NUM_PATHS = 4000 if QUICK else 100_000
# --quick (a smoke run) writes to a temporary folder, not over the results.
OUT = pathlib.Path(tempfile.mkdtemp()) if QUICK else HERE / "results"
MC_CACHE = OUT / "region_mc.json"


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
        lines += [f"Load average at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())} "
                  "(the machine is shared: timings under load are slower than on a quiet "
                  "machine).", ""]
    (OUT / "region.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def speed_section():
    """One hexagon solve at the defaults (jit-compiled, 7 report times), the joint engine,
    Monte Carlo at SE 0.001, and a batch of 1000 hexagons."""
    case = CASES["narrowing_hexagon"]()
    system, t1, ts = case["system"], case["t1"], jnp.asarray(case["ts"])
    p0 = jnp.array([2.2, 1.7, 0.03, 0.04])

    def region_fn(p):
        return fxjax.ConvexPolygon(NarrowingHexagon(p[0], p[1], p[2], p[3]))

    def solve(p, engine="auto"):
        return fxjax.first_excursion(system, region_fn(p), 0.0, t1, ts=ts,
                                     engine=engine).p_hit

    default = jax.jit(solve)
    joint = jax.jit(lambda p: solve(p, "joint"))
    compile_default = compile_time(lambda: default(p0))
    compile_joint = compile_time(lambda: joint(p0))
    times = alternating({"default": lambda: default(p0), "joint": lambda: joint(p0)})
    p_final = float(default(p0)[-1])
    num_mc = int(np.ceil(p_final * (1 - p_final) / 1e-6))
    mc_args = (system, region_fn(p0), 0.0, t1)
    fxjax.monte_carlo(*mc_args, ts=ts, num_paths=1000, key=jax.random.key(0))  # compile
    start = time.perf_counter()
    mc = fxjax.monte_carlo(*mc_args, ts=ts, num_paths=num_mc, key=jax.random.key(1))
    jax.block_until_ready(mc.p_hit)
    mc_seconds = time.perf_counter() - start
    n = 10 if QUICK else 1000
    rng = np.random.default_rng(0)
    params = jnp.asarray(np.stack([rng.uniform(1.8, 2.6, n), rng.uniform(1.4, 2.0, n),
                                   rng.uniform(0.0, 0.04, n), rng.uniform(-0.05, 0.05, n)],
                                  -1))

    def batch():
        return fxjax.first_excursion_batch(system, region_fn, params, 0.0, t1, ts=ts).p_hit

    compile_batch = compile_time(batch)
    batch_seconds = alternating({"batch": batch}, repeats=3)["batch"]
    out = np.asarray(batch())
    check = [0, n // 2, n - 1]
    errs = [float(np.max(np.abs(out[i] - np.asarray(fxjax.first_excursion(
        system, region_fn(params[i]), 0.0, t1, ts=ts, engine="joint", rtol=1e-11,
        atol=1e-14).p_hit)))) for i in check]
    return ["## Speed (float64)", "",
            "The narrowing hexagon on the 4-state plant, 7 report times, `jax.jit` of "
            "`first_excursion(...).p_hit` at the defaults (the quadrature engine), medians "
            "of alternated runs after compilation.", "",
            "| | time | |", "|---|---|---|",
            f"| one solve, default engine | {1e3 * times['default']:.2f} ms | compile "
            f"{compile_default:.1f} s |",
            f"| one solve, `engine=\"joint\"` | {1e3 * times['joint']:.2f} ms | compile "
            f"{compile_joint:.1f} s |",
            f"| Monte Carlo at SE 0.001 ({num_mc:,} paths, P_hit = {p_final:.3f}) | "
            f"{mc_seconds:.1f} s | {mc_seconds / times['default']:,.0f}× one solve |",
            f"| `first_excursion_batch`, {n} hexagons | {batch_seconds:.3f} s | compile "
            f"{compile_batch:.1f} s; max \\|ΔP_hit\\| against the joint engine "
            f"{max(errs):.1e} (3 candidates) |", ""]


if __name__ == "__main__":
    main()
