"""The default engine's error control: accuracy on random corridors and cost against the horizon.

1. **Random corridors** (`tests/random_corridors.py`: oscillators with `ω ∈ [0.3, 3]`,
   `ζ ∈ [0.05, 0.8]` or Example 1's plant; sinusoid walls at 2-4 σ with periods from a tenth
   of the plant's natural period to 60 s; horizons of 5 to 10⁴ natural periods; one-sided
   walls, switch-on, wall jumps, a given `cov0`). Each is solved with the defaults, by
   `first_excursion` and by `first_excursion_batch`, and compared with a tight joint solve
   (Dopri8, rtol 1e-11, atol 1e-14) at 9 report times. The default must meet
   `max(1e-6, 1e-5 P_hit)` or raise; a silent miss is reported as such.
2. **Cost against the horizon** on Example 1's plant with walls `±0.6 ± 0.1 sin(2πt/4)`:
   `T = 40, 400, 4000`, the default (called from Python: it refines on concrete inputs) and
   the joint engine (jitted), with the panels the default chose and both errors.

Writes `benchmarks/results/quadrature_accuracy.{md,json}`.

    python benchmarks/quadrature_accuracy.py            # 60 corridors and the cost table
    python benchmarks/quadrature_accuracy.py --num 10   # fewer corridors

Enables float64 (a script, not the library).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fxjax  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
import random_corridors as rc  # noqa: E402
from _timing import alternating, machine  # noqa: E402


def _outcome(fn, reference, tol):
    """`(status, error, panels, estimate)`: status "ok" (within `tol`), "raised" (a clear
    refusal) or "SILENT MISS"."""
    try:
        sol = fn()
        p = np.asarray(sol.p_hit)
    except eqx.EquinoxRuntimeError as e:
        if "error estimate" not in str(e):
            raise
        return "raised", float("nan"), -1, float("nan")
    p = p.reshape(-1, reference.shape[-1])[0]
    err = np.abs(p - reference)
    status = "ok" if np.all(err <= tol) else "SILENT MISS"
    estimate = np.asarray(sol.stats["error_estimate"]).reshape(-1)
    return status, float(err.max()), int(np.asarray(sol.stats["quadrature_panels"]).max()), \
        float(estimate.max())


def random_part(num, seed):
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(num):
        case = rc.draw(rng)
        ref = np.asarray(rc.reference(case))
        tol = rc.tolerance(ref)
        start = time.perf_counter()
        single = _outcome(lambda: fxjax.first_excursion(
            case.system, case.corridor(), 0.0, case.t1, ts=case.ts, cov0=case.cov0), ref, tol)
        single_s = time.perf_counter() - start
        batch = _outcome(lambda: fxjax.first_excursion_batch(
            case.system, case.corridor_fn(), case.packed()[None], 0.0, case.t1, ts=case.ts,
            cov0=case.cov0), ref, tol)
        rows.append({"case": case.description, "p_hit": float(ref[-1]),
                     "tolerance": float(tol[-1]),
                     "single": single, "batch": batch, "single_first_call_s": single_s})
        print(f"{i:3d} {case.description}: P={ref[-1]:.4g} single {single[0]} err "
              f"{single[1]:.1e} ({single[2]} panels, est {single[3]:.1e}); batch {batch[0]} "
              f"err {batch[1]:.1e}", flush=True)
    return rows


def cost_part(horizons):
    ex = fxjax.examples.example1()
    corridor = fxjax.Corridor(fxjax.SinusoidWall(-0.6, 0.1, 4.0),
                              fxjax.SinusoidWall(0.6, 0.1, 4.0))
    rows = []
    for t1 in horizons:
        ts = jnp.linspace(0.0, t1, 41)
        ref = np.asarray(fxjax.first_excursion(ex.system, corridor, 0.0, t1, ts=ts,
                                               engine="joint", rtol=1e-11, atol=1e-14,
                                               max_steps=10_000_000).p_hit)

        def default():
            return fxjax.first_excursion(ex.system, corridor, 0.0, t1, ts=ts)

        joint = jax.jit(lambda level: fxjax.first_excursion(
            ex.system, fxjax.Corridor(fxjax.SinusoidWall(-level, 0.1, 4.0),
                                      fxjax.SinusoidWall(level, 0.1, 4.0)),
            0.0, t1, ts=ts, engine="joint", max_steps=1_000_000))
        level = jnp.asarray(0.6)
        sol = default()
        jsol = joint(level)
        times = alternating({"default": lambda: default().log_reliability,
                             "joint": lambda: joint(level).log_reliability}, repeats=5)
        rows.append({
            "t1": t1, "p_hit": float(ref[-1]),
            "default_s": times["default"], "joint_s": times["joint"],
            "default_panels": int(sol.stats["quadrature_panels"]),
            "joint_steps": int(jsol.stats["num_steps"]),
            "default_error": float(np.abs(np.asarray(sol.p_hit) - ref).max()),
            "default_estimate": float(np.asarray(sol.stats["error_estimate"]).max()),
            "joint_error": float(np.abs(np.asarray(jsol.p_hit) - ref).max()),
        })
        print(rows[-1], flush=True)
    return rows


def report(res) -> str:
    m = res["machine"]
    rows = res["random"]
    lines = [
        "# The default engine's error control",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores; jax {m['jax']}, diffrax {m['diffrax']}; "
        f"float64. Command: `{res['command']}`.",
        "",
        f"## Random corridors ({len(rows)}, seed {res['seed']})",
        "",
        "Each default answer against a tight joint solve (Dopri8, rtol 1e-11, atol 1e-14) at 9 "
        "report times; required: `max(1e-6, 1e-5 P_hit)` at each, or a clear refusal.",
        "",
    ]
    for engine in ("single", "batch"):
        status = [r[engine][0] for r in rows]
        ok = [r for r in rows if r[engine][0] == "ok"]
        worst = max(ok, key=lambda r: r[engine][1] / r["tolerance"]) if ok else None
        lines.append(
            f"- `{'first_excursion' if engine == 'single' else 'first_excursion_batch'}`: "
            f"{status.count('ok')} within tolerance, {status.count('raised')} refused, "
            f"**{status.count('SILENT MISS')} silent misses**."
            + (f" Worst error against its tolerance: {worst[engine][1]:.1e} "
               f"({worst[engine][1] / worst['tolerance']:.2f} of it) on {worst['case']}."
               if worst else ""))
    panels = [r["single"][2] for r in rows if r["single"][2] > 0]
    lines += [
        f"- Panels chosen: {min(panels)} to {max(panels)} (median {int(np.median(panels))}).",
        "",
        "| case | P_hit(T) | single: error (panels, estimate) | batch: error |",
        "|---|---|---|---|",
    ]
    for r in rows:
        s, b = r["single"], r["batch"]
        lines.append(f"| {r['case']} | {r['p_hit']:.4g} | {s[0]} {s[1]:.1e} ({s[2]}, "
                     f"{s[3]:.1e}) | {b[0]} {b[1]:.1e} |")
    lines += [
        "",
        "## Cost against the horizon (Example 1's plant, walls ±0.6 ± 0.1 sin(2πt/4), "
        "41 report times)",
        "",
        "The default called from Python on concrete inputs (it picks and refines its grid); "
        "the joint engine (Dopri8, rtol 1e-7) jitted. Errors are max |ΔP_hit| against the tight "
        "joint solve.",
        "",
        "| T | P_hit(T) | default | panels | error (estimate) | joint | steps | error |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in res["cost"]:
        lines.append(
            f"| {r['t1']:g} | {r['p_hit']:.4f} | {r['default_s'] * 1e3:.2f} ms | "
            f"{r['default_panels']} | {r['default_error']:.1e} ({r['default_estimate']:.1e}) | "
            f"{r['joint_s'] * 1e3:.2f} ms | {r['joint_steps']} | {r['joint_error']:.1e} |")
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num", type=int, default=60)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--horizons", type=float, nargs="*", default=[40.0, 400.0, 4000.0])
    parser.add_argument("--out", type=Path, default=HERE / "results")
    args = parser.parse_args()
    res = {"machine": machine(), "seed": args.seed,
           "command": "python benchmarks/quadrature_accuracy.py " + " ".join(sys.argv[1:])}
    res["random"] = random_part(args.num, args.seed)
    res["cost"] = cost_part(args.horizons)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "quadrature_accuracy.json").write_text(json.dumps(res, indent=1))
    (args.out / "quadrature_accuracy.md").write_text(report(res))
    print(report(res))


if __name__ == "__main__":
    main()
