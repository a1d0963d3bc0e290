"""fxjax benchmark suite: how fast, against what a user would do instead, at what accuracy.

    python benchmarks/run.py            # full run (a few minutes on 2 CPU cores)
    python benchmarks/run.py --quick    # tiny sizes (the test suite's smoke test)

Writes `benchmarks/results/latest.md` and `latest.json` (or `--out DIR`). Every comparison is a
ratio measured in the same run with alternating repetitions (median of several); every speed
figure carries its error against a tight-tolerance reference, so speed is never bought with
accuracy. All on the paper's Example 1 (`t ∈ [0, 40]`), float64 unless said.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # float64 is the benchmark's dtype (said in output)

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fxjax  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from _timing import alternating, compile_time, machine  # noqa: E402

EX = fxjax.examples.example1()
T1 = 40.0
TS = jnp.linspace(0.0, T1, 41)
TIGHT = dict(engine="joint", rtol=1e-12, atol=1e-15)


def corridor_of(p):
    """A random perturbation of Eq. (11): `p = (lo_offset, lo_amp, up_offset, up_amp)`."""
    return fxjax.Corridor(fxjax.SinusoidWall(p[0], p[1], 25.0),
                          fxjax.SinusoidWall(p[2], p[3], 40.0))


def random_params(n, seed=0):
    rng = np.random.default_rng(seed)
    base = np.array([-0.55, 0.03, 0.60, -0.05])
    spread = np.array([0.05, 0.02, 0.05, 0.02])
    return jnp.asarray(base + spread * rng.uniform(-1, 1, size=(n, 4)))


def joint(p, **kw):
    return fxjax.first_excursion(EX.system, corridor_of(p), 0.0, T1, ts=TS, **kw).p_hit


def batched(params, **kw):
    return fxjax.first_excursion_batch(EX.system, corridor_of, params, 0.0, T1, ts=TS,
                                       **kw).p_hit


def max_err(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


# ------------------------------------------------------------------------------------ sections


def single_solve(res, quick):
    p0 = jnp.array([-0.55, 0.03, 0.60, -0.05])
    ref = jax.jit(lambda p: joint(p, **TIGHT))(p0)
    variants = {"jit": jax.jit(joint), "joint": jax.jit(lambda p: joint(p, engine="joint"))}
    if not quick:
        variants["fast"] = jax.jit(lambda p: joint(p, engine="joint", rtol=1e-5, atol=1e-8))
        variants["tsit5"] = jax.jit(lambda p: joint(p, solver=diffrax.Tsit5(), rtol=1e-8,
                                                    atol=1e-12))
    compile_s = compile_time(lambda: variants["jit"](p0))
    fns = {name: (lambda f=f: f(p0)) for name, f in variants.items()}
    fns["python"] = lambda: fxjax.first_excursion(EX.system, EX.corridor, 0.0, T1, ts=TS).p_hit
    t = alternating(fns, repeats=3 if quick else 9)

    def steps(**kw):
        sol = fxjax.first_excursion(EX.system, EX.corridor, 0.0, T1, ts=TS, **kw)
        return int(sol.stats["num_steps"])

    res["single"] = {
        "compile_s": compile_s,
        "latency_s": t["jit"],
        "latency_python_call_s": t["python"],
        "steps": steps(),
        "error": max_err(variants["jit"](p0), ref),
        "joint_latency_s": t["joint"], "joint_steps": steps(engine="joint"),
        "joint_error": max_err(variants["joint"](p0), ref),
        "joint_compile_s": compile_time(lambda: jax.jit(
            lambda p: joint(p + 0.0, engine="joint"))(p0)),
    }
    if not quick:
        res["single"].update({
            "fast_latency_s": t["fast"],
            "fast_steps": steps(engine="joint", rtol=1e-5, atol=1e-8),
            "fast_error": max_err(variants["fast"](p0), ref),
            "tsit5_latency_s": t["tsit5"],
            "tsit5_steps": steps(solver=diffrax.Tsit5(), rtol=1e-8, atol=1e-12),
            "tsit5_error": max_err(variants["tsit5"](p0), ref),
        })
    return ref


REF_SUBSET = 200  # the tight reference is solved for at most this many candidates


def batches(res, quick):
    sizes = [3] if quick else [1, 10, 100, 1000, 10000]
    out = []
    f_joint = jax.jit(jax.vmap(lambda p: joint(p, engine="joint")))
    f_batch = jax.jit(batched)
    f_tight = jax.jit(jax.vmap(lambda p: joint(p, **TIGHT)))
    for n in sizes:
        params = random_params(n, seed=n)
        ref = f_tight(params[:REF_SUBSET])
        row = {"n": n, "reference_candidates": min(n, REF_SUBSET)}
        fns = {"batch": lambda: f_batch(params), "joint": lambda: f_joint(params)}
        row["batch_compile_s"] = compile_time(fns["batch"])
        row["joint_compile_s"] = compile_time(fns["joint"])
        reps = 3 if (quick or n >= 1000) else 7
        t = alternating(fns, repeats=reps, min_seconds=0.02)
        row["batch_s"] = t["batch"]
        row["batch_error"] = max_err(f_batch(params)[:REF_SUBSET], ref)
        row["joint_s"] = t["joint"]
        row["joint_error"] = max_err(f_joint(params)[:REF_SUBSET], ref)
        row["joint_over_batch"] = t["joint"] / t["batch"]
        out.append(row)
        print(f"  batch n={n}: {row}", flush=True)
    res["batch"] = out


def gradients(res, quick):
    p0 = jnp.array([-0.55, 0.03, 0.60, -0.05])

    def log_j(p, **kw):
        sol = fxjax.first_excursion(EX.system, corridor_of(p), 0.0, T1, ts=TS, **kw)
        return fxjax.risk_cost(sol, log=True)

    fwd = jax.jit(log_j)
    grad = jax.jit(jax.grad(log_j))
    fwd_joint = jax.jit(lambda p: log_j(p, engine="joint"))
    grad_joint = jax.jit(jax.grad(lambda p: log_j(p, engine="joint")))
    # Plant parameters: two entries of A (Eq. 10) and the noise scale.
    A0, G0 = EX.system.A(0.0), EX.system.G(0.0)
    a0 = jnp.array([-0.39, -0.69, 1.0])

    def log_j_plant(a):
        system = fxjax.LinearSystem(A0.at[1, 0].set(a[0]).at[1, 1].set(a[1]), G0 * a[2],
                                    EX.system.C)
        return fxjax.risk_cost(fxjax.first_excursion(system, EX.corridor, 0.0, T1, ts=TS),
                               log=True)

    fwd_plant = jax.jit(log_j_plant)
    grad_plant = jax.jit(jax.grad(log_j_plant))

    def log_j_forward_mode(p):
        sol = fxjax.first_excursion(EX.system, corridor_of(p), 0.0, T1, ts=jnp.array([T1]),
                                    adjoint=diffrax.ForwardMode())
        return fxjax.risk_cost(sol, log=True)

    jac_fwd = jax.jit(jax.jacfwd(log_j_forward_mode))
    n = 3 if quick else 1000
    params = random_params(n, seed=7)

    def log_j_batch(ps):
        sol = fxjax.first_excursion_batch(EX.system, corridor_of, ps, 0.0, T1,
                                          ts=jnp.array([T1]))
        return jnp.sum(fxjax.risk_cost(sol, log=True))

    fwd_b = jax.jit(log_j_batch)
    grad_b = jax.jit(jax.grad(log_j_batch))
    for f, x in ((fwd, p0), (grad, p0), (jac_fwd, p0), (fwd_b, params), (grad_b, params),
                 (fwd_joint, p0), (grad_joint, p0), (fwd_plant, a0), (grad_plant, a0)):
        compile_time(lambda f=f, x=x: f(x))
    t = alternating({"fwd": lambda: fwd(p0), "grad": lambda: grad(p0),
                     "fwd_joint": lambda: fwd_joint(p0), "grad_joint": lambda: grad_joint(p0),
                     "fwd_plant": lambda: fwd_plant(a0), "grad_plant": lambda: grad_plant(a0),
                     "jac_fwd": lambda: jac_fwd(p0),
                     "fwd_b": lambda: fwd_b(params), "grad_b": lambda: grad_b(params)},
                    repeats=3 if quick else 7)
    # Gradient error against central differences of a tight solve (single candidate).
    tight = jax.jit(lambda p: fxjax.risk_cost(fxjax.first_excursion(
        EX.system, corridor_of(p), 0.0, T1, ts=TS, **TIGHT), log=True))
    h = 1e-5
    fd = np.array([(float(tight(p0.at[i].add(h))) - float(tight(p0.at[i].add(-h)))) / (2 * h)
                   for i in range(4)])
    res["gradient"] = {
        "single_forward_s": t["fwd"], "single_grad_s": t["grad"],
        "single_ratio": t["grad"] / t["fwd"],
        "plant_forward_s": t["fwd_plant"], "plant_grad_s": t["grad_plant"],
        "plant_ratio": t["grad_plant"] / t["fwd_plant"],
        "joint_forward_s": t["fwd_joint"], "joint_grad_s": t["grad_joint"],
        "joint_ratio": t["grad_joint"] / t["fwd_joint"],
        "single_forward_mode_s": t["jac_fwd"],
        "single_forward_mode_ratio": t["jac_fwd"] / t["fwd_joint"],
        "forward_mode_error_vs_fd": float(np.max(np.abs(np.asarray(jac_fwd(p0)) - fd)
                                                 / np.abs(fd))),
        "batch_n": n, "batch_forward_s": t["fwd_b"], "batch_grad_s": t["grad_b"],
        "batch_ratio": t["grad_b"] / t["fwd_b"],
        "grad_error_vs_fd": float(np.max(np.abs(np.asarray(grad(p0)) - fd) / np.abs(fd))),
    }


def monte_carlo_equal_accuracy(res, ref, quick):
    p = float(ref[-1])
    target_se = 0.001
    paths = math.ceil(p * (1 - p) / target_se**2)
    run_paths = 2000 if quick else paths
    key = jax.random.PRNGKey(0)
    kw = dict(ts=jnp.array([T1]), key=key)
    # Compile (and warm up) with the very call that is timed.
    jax.block_until_ready(fxjax.monte_carlo(EX.system, EX.corridor, 0.0, T1,
                                            num_paths=run_paths, **kw).p_hit)
    start = time.perf_counter()
    mc = fxjax.monte_carlo(EX.system, EX.corridor, 0.0, T1, num_paths=run_paths, **kw)
    jax.block_until_ready(mc.p_hit)
    mc_s = time.perf_counter() - start
    ode_s = res["single"]["latency_s"]
    res["monte_carlo"] = {
        "p_hit_ode": p, "paths_for_se_0.001": paths, "paths_run": run_paths,
        "mc_s": mc_s, "mc_s_per_path": mc_s / run_paths,
        "mc_s_scaled_to_target": mc_s / run_paths * paths,
        "p_hit_mc": float(mc.p_hit[-1]), "stderr_mc": float(mc.stderr[-1]),
        "ratio_mc_over_ode": mc_s / run_paths * paths / ode_s,
    }


def scipy_comparison(res, ref, quick):
    from reference import reference_p_hit

    A = np.asarray(EX.system.A(0.0))
    G = np.asarray(EX.system.G(0.0))
    C = np.asarray(EX.system.C)
    w = 2 * np.pi

    def walls(t):
        return (-0.55 + 0.03 * np.sin(w * t / 25), 0.60 - 0.05 * np.sin(w * t / 40),
                0.03 * w / 25 * np.cos(w * t / 25), -0.05 * w / 40 * np.cos(w * t / 40))

    ts = np.asarray(TS)
    run = lambda: reference_p_hit(lambda t: A, lambda t: G, C, walls, 0.0, T1, ts, rtol=1e-8,
                                  atol=1e-12)
    run()
    reps = 1 if quick else 5
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        p = run()
        times.append(time.perf_counter() - start)
    scipy_s = float(np.median(times))
    res["scipy"] = {"scipy_s": scipy_s, "scipy_error": max_err(p, ref),
                    "ratio_scipy_over_fxjax": scipy_s / res["single"]["latency_s"]}


def float32(res, ref, quick):
    # Same call in both dtypes: the walls' parameters traced, the plant and report times
    # concrete (so both take the NumPy base grid), nothing left for XLA to constant-fold.
    ex32 = fxjax.examples.example1(jnp.float32)
    ts32 = TS.astype(jnp.float32)
    p0 = jnp.array([-0.55, 0.03, 0.60, -0.05])

    def solve(p, system, ts):
        return fxjax.first_excursion(system, corridor_of(p), 0.0, T1, ts=ts).p_hit

    f32 = jax.jit(lambda p: solve(p, ex32.system, ts32))
    f64 = jax.jit(lambda p: solve(p, EX.system, TS))
    p32 = p0.astype(jnp.float32)
    compile_time(lambda: f32(p32))
    compile_time(lambda: f64(p0))
    t = alternating({"f32": lambda: f32(p32), "f64": lambda: f64(p0)},
                    repeats=3 if quick else 9)
    res["float32"] = {"f32_s": t["f32"], "f64_s": t["f64"], "f64_over_f32": t["f64"] / t["f32"],
                      "f32_error": max_err(f32(p32), ref), "f64_error": max_err(f64(p0), ref)}


def peak_memory(res, quick):
    n = 3 if quick else 10000
    params = random_params(n, seed=3)
    compiled = jax.jit(batched).lower(params).compile()
    mem = compiled.memory_analysis()
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    jax.block_until_ready(compiled(params))
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    res["memory"] = {
        "n": n,
        "xla_temp_bytes": getattr(mem, "temp_size_in_bytes", None),
        "xla_argument_bytes": getattr(mem, "argument_size_in_bytes", None),
        "xla_output_bytes": getattr(mem, "output_size_in_bytes", None),
        "process_peak_rss_bytes": rss_after * 1024,
        "rss_growth_bytes": (rss_after - rss_before) * 1024,
    }


# ------------------------------------------------------------------------------------ report


def fmt_s(x):
    if x is None:
        return "–"
    if x < 1e-3:
        return f"{x * 1e6:.0f} µs"
    if x < 1:
        return f"{x * 1e3:.2f} ms"
    return f"{x:.2f} s"


def markdown(res):
    m = res["machine"]
    s = res["single"]
    lines = [
        "# fxjax benchmarks",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['platform']}; jax {m['jax']}, jaxlib "
        f"{m['jaxlib']}, diffrax {m['diffrax']}, equinox {m['equinox']}; backend "
        f"{m['backend']}; dtype float64 unless said. Command: `{res['command']}`"
        f"{' (quick sizes)' if res['quick'] else ''}. Errors are max |ΔP_hit| over "
        "`t ∈ [0, 40]` against a tight-tolerance solve (rtol 1e-12) of the same equations.",
        "",
        "## 1. Single `first_excursion` (Example 1, 41 report times)",
        "",
        "| configuration | latency | steps | error |",
        "|---|---|---|---|",
        "| defaults (quadrature engine from rest: dyadic-start panels of the 7-point Gauss "
        f"rule with its 15-point Kronrod extension), jitted | "
        f"{fmt_s(s['latency_s'])} | {s['steps']} panels | {s['error']:.1e} |",
        f"| `engine=\"joint\"` (Dopri8, rtol 1e-7), jitted | {fmt_s(s['joint_latency_s'])} | "
        f"{s['joint_steps']} | {s['joint_error']:.1e} |",
        f"| defaults, called from Python (wrapper + dispatch) | "
        f"{fmt_s(s['latency_python_call_s'])} | {s['steps']} | {s['error']:.1e} |",
    ]
    if "fast_latency_s" in s:
        lines += [
            f"| joint, Dopri8, rtol 1e-5, atol 1e-8, jitted | {fmt_s(s['fast_latency_s'])} | "
            f"{s['fast_steps']} | {s['fast_error']:.1e} |",
            f"| joint, Tsit5, rtol 1e-8, atol 1e-12, jitted | {fmt_s(s['tsit5_latency_s'])} | "
            f"{s['tsit5_steps']} | {s['tsit5_error']:.1e} |",
        ]
    lines += [
        "",
        f"Compile time (first call, trace + compile + run): defaults {fmt_s(s['compile_s'])}, "
        f"joint engine {fmt_s(s['joint_compile_s'])}.",
        "",
        "## 2. Batches of corridors (random perturbations of Eq. 11)",
        "",
        "| corridors | shared-Σ batch: total | per corridor | error | joint vmapped: total "
        "| per corridor | error | joint / batch |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in res["batch"]:
        lines.append(
            f"| {r['n']} | {fmt_s(r['batch_s'])} | {fmt_s(r['batch_s'] / r['n'])} | "
            f"{r['batch_error']:.1e} | {fmt_s(r['joint_s'])} | {fmt_s(r['joint_s'] / r['n'])} "
            f"| {r['joint_error']:.1e} | {r['joint_over_batch']:.1f}× |")
    lines += ["", f"Errors over the first {REF_SUBSET} candidates of each batch (all of them "
              "for smaller batches)."]
    g = res["gradient"]
    mc = res["monte_carlo"]
    sc = res["scipy"]
    f = res["float32"]
    mem = res["memory"]
    lines += [
        "",
        "## 3. Gradient cost (`∇ log J`, 41 report times, reverse mode unless said)",
        "",
        "| | forward | gradient | gradient / forward |",
        "|---|---|---|---|",
        f"| default call, 4 wall parameters (`jax.grad`) | "
        f"{fmt_s(g['single_forward_s'])} | {fmt_s(g['single_grad_s'])} | "
        f"{g['single_ratio']:.2f}× |",
        f"| default call, 3 plant parameters (2 entries of A, noise scale) | "
        f"{fmt_s(g['plant_forward_s'])} | {fmt_s(g['plant_grad_s'])} | "
        f"{g['plant_ratio']:.2f}× |",
        f"| joint engine, 4 wall parameters (default adjoint) | "
        f"{fmt_s(g['joint_forward_s'])} | {fmt_s(g['joint_grad_s'])} | "
        f"{g['joint_ratio']:.2f}× |",
        f"| joint engine, forward mode (`jax.jacfwd`, `diffrax.ForwardMode()`) | "
        f"{fmt_s(g['joint_forward_s'])} | {fmt_s(g['single_forward_mode_s'])} | "
        f"{g['single_forward_mode_ratio']:.2f}× |",
        f"| batch of {g['batch_n']} (shared Σ) | {fmt_s(g['batch_forward_s'])} | "
        f"{fmt_s(g['batch_grad_s'])} | {g['batch_ratio']:.2f}× |",
        "",
        f"Gradient vs central differences of a tight solve: max relative error "
        f"{g['grad_error_vs_fd']:.1e} (reverse), {g['forward_mode_error_vs_fd']:.1e} (forward).",
        "",
        "## 4. Equal accuracy against Monte Carlo",
        "",
        f"`P_hit(40) = {mc['p_hit_ode']:.5f}`; a standard error of 0.001 needs "
        f"{mc['paths_for_se_0.001']:,} paths. `fxjax.monte_carlo` ran {mc['paths_run']:,} paths "
        f"in {fmt_s(mc['mc_s'])} ({fmt_s(mc['mc_s_per_path'])} per path; MC gave "
        f"{mc['p_hit_mc']:.4f} ± {mc['stderr_mc']:.4f}); scaled to the target: "
        f"{fmt_s(mc['mc_s_scaled_to_target'])}, i.e. **{mc['ratio_mc_over_ode']:,.0f}×** one "
        "jitted default solve.",
        "",
        "## 5. Against a plain scipy implementation",
        "",
        f"scipy `solve_ivp(DOP853, rtol 1e-8)` of the same equations in numpy "
        f"(`tests/reference.py`): {fmt_s(sc['scipy_s'])} per solve, error "
        f"{sc['scipy_error']:.1e}; fxjax (jitted, defaults) is "
        f"**{sc['ratio_scipy_over_fxjax']:.0f}×** faster.",
        "",
        "## 6. float32 against float64 (single solve, default tolerances per dtype)",
        "",
        f"float32: {fmt_s(f['f32_s'])}, error {f['f32_error']:.1e}; float64: {fmt_s(f['f64_s'])},"
        f" error {f['f64_error']:.1e}; float64 / float32 time: {f['f64_over_f32']:.2f}×.",
        "",
        f"## 7. Memory of the {mem['n']:,}-corridor batch",
        "",
        f"XLA temporaries {mem['xla_temp_bytes'] / 2**20:.1f} MiB, arguments "
        f"{mem['xla_argument_bytes'] / 2**20:.2f} MiB, outputs "
        f"{mem['xla_output_bytes'] / 2**20:.2f} MiB; process peak RSS "
        f"{mem['process_peak_rss_bytes'] / 2**20:.0f} MiB (growth during the call "
        f"{mem['rss_growth_bytes'] / 2**20:.0f} MiB).",
    ]
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    parser.add_argument("--out", default=str(HERE / "results"), help="output folder")
    args = parser.parse_args(argv)
    res = {"machine": machine(), "quick": args.quick,
           "command": "python benchmarks/run.py" + (" --quick" if args.quick else "")}
    print("single solve", flush=True)
    ref = single_solve(res, args.quick)
    print("batches", flush=True)
    batches(res, args.quick)
    print("gradients", flush=True)
    gradients(res, args.quick)
    print("monte carlo", flush=True)
    monte_carlo_equal_accuracy(res, ref, args.quick)
    print("scipy", flush=True)
    scipy_comparison(res, ref, args.quick)
    print("float32", flush=True)
    float32(res, ref, args.quick)
    print("memory", flush=True)
    peak_memory(res, args.quick)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "latest.json").write_text(json.dumps(res, indent=2))
    (out / "latest.md").write_text(markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
