"""Accuracy of the clumping-aware hazards at low damping (issues 5, 12), against Monte Carlo.

Two parts, reported separately:

- **design** (looked at while designing the hazards): round 1's cases, Au & Beck (2001)
  `ẍ + 2ζω ẋ + ω² x = W`, `ω = 7.85`, `ζ = 0.02`, `S = 1` from rest, `|x| < b`,
  `b ∈ {1.0, ..., 1.8}`, `T = 30`, and the unit family `ẍ + 2ζ ẋ + x = sqrt(4ζ) ξ` from rest,
  `|x| < k`, `k ∈ {2.5, 3, 3.5}`, `ζ ∈ {0.02, ..., 0.5}`, `T = 50`; plus a two-mode plant
  (far modes), asymmetric walls, a stationary start and a lightly damped mass-varying plant.
- **held aside** (set up before, run once after round 1's design was frozen): SDOF at other
  `ω` and `ζ ∈ [0.01, 0.15]`, close and dominated two-mode plants, a one-sided wall,
  asymmetric walls from stationarity, a second mass-varying plant. Round 2 (`"lookback"`)
  saw these rows while designing, so they are design rows for it.
- **held aside, round 2** (`held-aside-2`: chosen before any result, run once after
  `"lookback"` was frozen): SDOF ω = 1.5, ζ = 0.01; two modes (1, 2.2) one dominating; three
  modes from stationarity; a one-sided wall from stationarity; far modes with asymmetric
  walls.
- **held aside, round 3** (`held-aside-3`: chosen before any result, run once after round
  3's `"depletion"`; seen in round 5): SDOF ω = 4; two close modes from stationarity;
  asymmetric walls from stationarity; a mass-varying plant; three modes from rest.
- **held aside, round 6** (`held-aside-4`: seven rows drawn by the seeded rule of
  `held_aside_4.py` from the issue's ranges, levels from an MC pilot only, rule and rows
  committed before any hazard was evaluated on them, run once with round 5's methods):
  SDOF from rest and from stationarity, two close modes, two far modes one dominating from
  stationarity, asymmetric walls, a one-sided wall from stationarity, a growing mass.

Levels are in units of the stationary (or, for the mass-varying plants, initial frozen)
standard deviation of `y`. Monte Carlo: `fxjax.monte_carlo` (exact discretisation, Hermite
crossing test) with enough paths for a relative standard error of at most `--target-se`
(3 %) from a pilot estimate; results are cached in `benchmarks/results/low_damping_mc.json`
and re-used. The grid bias is checked on two cases: the same paths monitored only at grid
points (`crossing="grid"`, an upper bound on the Hermite test's bias) and an independent run
at half the step.

Writes `benchmarks/results/low_damping.{md,json}` and `low_damping.png`.

    python benchmarks/low_damping_accuracy.py            # everything (MC from cache if there)
    python benchmarks/low_damping_accuracy.py --mc-only  # just fill the MC cache
    python benchmarks/low_damping_accuracy.py --columns depletion  # only that column anew
    python benchmarks/low_damping_accuracy.py --part held-aside-4 --skip-timing  # those rows
    python benchmarks/low_damping_accuracy.py --timing-only  # the rows from the last run

Enables float64 (a script, not the library).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fxjax  # noqa: E402
import fxjax._spectral  # noqa: E402
import fxjax.examples  # noqa: E402

RESULTS = pathlib.Path(__file__).parent / "results"
MC_CACHE = RESULTS / "low_damping_mc.json"
METHODS = ("paper", "vanmarcke", "envelope", "lookback", "depletion")
# Also reported: Vanmarcke without the envelope-growth term (the stationary formula).
COLUMNS = METHODS + ("vanmarcke_g0",)
METHOD_ARG = {m: m for m in METHODS} | {"vanmarcke_g0": fxjax.VanmarckeHazard(growth=False)}
GOAL = 0.15
PARTS = ("design", "held-aside", "held-aside-2", "held-aside-3", "held-aside-4")
PILOT_PATHS = 20_000


def sdof(omega, zeta, g):
    A = jnp.array([[0.0, 1.0], [-omega**2, -2.0 * zeta * omega]])
    return fxjax.LinearSystem(A, jnp.array([[0.0], [g]]), jnp.array([1.0, 0.0]))


def modes(*specs):
    """`y = Σ_k x_k`, `ẍ_k + 2ζ_k ω_k ẋ_k + ω_k² x_k = g_k ξ_k` (independent white noises),
    `g_k` such that mode `k` has stationary variance `share_k`; `specs` = (ω, ζ, share)."""
    n = len(specs)
    A = np.zeros((2 * n, 2 * n))
    G = np.zeros((2 * n, n))
    C = np.zeros(2 * n)
    for k, (w, z, share) in enumerate(specs):
        A[2 * k, 2 * k + 1] = 1.0
        A[2 * k + 1, 2 * k] = -w * w
        A[2 * k + 1, 2 * k + 1] = -2.0 * z * w
        G[2 * k + 1, k] = math.sqrt(share * 4.0 * z * w**3)
        C[2 * k] = 1.0
    return fxjax.LinearSystem(jnp.asarray(A), jnp.asarray(G), jnp.asarray(C))


def mass_varying(m0, m_rate, b, k=1.0):
    """`m(t) ÿ + b ẏ + k y = f w`, `m(t) = m0 - m_rate t` (Example 2's form, lightly damped),
    `f` such that the frozen stationary variance at `t = 0`, `f² m0² / (2 b k)`, is 1."""
    f = math.sqrt(2.0 * b * k) / m0
    A = fxjax.examples.MassVaryingOscillator(*(jnp.asarray(float(x)) for x in (m0, m_rate, b, k)))
    return fxjax.LinearSystem(A, jnp.array([[0.0], [f]]), jnp.array([1.0, 0.0]))


def build(case):
    """`(system, corridor, cov0)` of a case (`cov0` None: from rest)."""
    kind = case["plant"]
    if kind == "sdof":
        system = sdof(case["omega"], case["zeta"], case["g"])
    elif kind == "modes":
        system = modes(*case["modes"])
    else:
        system = mass_varying(*case["mass"])
    corridor = fxjax.Corridor(case["lower"], case["upper"])
    cov0 = None
    if case.get("start") == "stationary":
        cov0 = fxjax._spectral.stationary_covariance(system.A.value, system.G.value)
    return system, corridor, cov0


def _sdof_case(name, family, omega, zeta, lower, upper, T, part, g=None, **kw):
    g = math.sqrt(4 * zeta * omega**3) if g is None else g
    return dict(name=name, family=family, part=part, plant="sdof", omega=omega, zeta=zeta,
                g=g, lower=lower, upper=upper, T=T, **kw)


def cases():
    out = []
    for b in (1.0, 1.2, 1.4, 1.6, 1.8):
        out.append(_sdof_case(f"aubeck_b{b}", "Au & Beck", 7.85, 0.02, -b, b, 30.0, "design",
                              g=math.sqrt(2 * math.pi)))
    for zeta in (0.02, 0.05, 0.1, 0.2, 0.5):
        for k in (2.5, 3.0, 3.5):
            out.append(_sdof_case(f"family_z{zeta}_k{k}", "unit oscillator", 1.0, zeta, -k, k,
                                  50.0, "design"))
    # ---- design additions (issue 12) ----
    out += [
        dict(name="modes_far_k3", family="two modes, far (1, 3)", part="design",
             plant="modes", modes=((1.0, 0.02, 0.5), (3.0, 0.02, 0.5)), zeta=0.02,
             lower=-3.0, upper=3.0, T=50.0),
        _sdof_case("asym_z0.05", "unit osc., walls -2.5/+3.5", 1.0, 0.05, -2.5, 3.5, 50.0,
                   "design"),
        _sdof_case("stat_z0.02_k3.5", "unit osc., stationary start", 1.0, 0.02, -3.5, 3.5,
                   50.0, "design", start="stationary"),
        dict(name="massvar_a", family="mass-varying, ζ 0.02-0.03", part="design",
             plant="mass", mass=(1.0, 0.006, 0.04), zeta=0.02, lower=-2.5, upper=2.5, T=100.0),
    ]
    # ---- held aside (issue 12): run once, after the design was fixed ----
    out += [
        _sdof_case("ho_w3_z0.01_k3", "SDOF ω=3", 3.0, 0.01, -3.0, 3.0, 30.0, "held-aside"),
        _sdof_case("ho_w2_z0.15_k3", "SDOF ω=2", 2.0, 0.15, -3.0, 3.0, 40.0, "held-aside"),
        _sdof_case("ho_w0.5_z0.03_k3", "SDOF ω=0.5", 0.5, 0.03, -3.0, 3.0, 150.0,
                   "held-aside"),
        _sdof_case("ho_w5_z0.07_k3.2", "SDOF ω=5", 5.0, 0.07, -3.2, 3.2, 20.0, "held-aside"),
        dict(name="ho_modes_close", family="two modes, close (1, 1.15)", part="held-aside",
             plant="modes", modes=((1.0, 0.02, 0.5), (1.15, 0.02, 0.5)), zeta=0.02,
             lower=-3.2, upper=3.2, T=60.0),
        dict(name="ho_modes_dominant", family="two modes, one dominant (1, 4)",
             part="held-aside", plant="modes", modes=((1.0, 0.01, 0.8), (4.0, 0.05, 0.2)),
             zeta=0.01, lower=-3.0, upper=3.0, T=60.0),
        dict(name="ho_modes_far_stat", family="two modes, far, stationary start",
             part="held-aside", plant="modes", modes=((1.0, 0.03, 0.6), (2.5, 0.02, 0.4)),
             zeta=0.02, lower=-3.5, upper=3.5, T=40.0, start="stationary"),
        _sdof_case("ho_onesided_z0.02", "unit osc., one-sided y < 3", 1.0, 0.02,
                   -math.inf, 3.0, 50.0, "held-aside"),
        _sdof_case("ho_asym_stat_w2_z0.01", "SDOF ω=2, walls -3.5/+2.8, stationary", 2.0,
                   0.01, -3.5, 2.8, 30.0, "held-aside", start="stationary"),
        dict(name="ho_massvar_b", family="mass-varying, growing mass", part="held-aside",
             plant="mass", mass=(0.6, -0.008, 0.03), zeta=0.02, lower=-5.0, upper=5.0,
             T=80.0),
    ]
    # ---- held aside in round 2 (issue 12): chosen before any result of them was seen, run
    # once after `"lookback"` was frozen (round 2 looked at the "held-aside" rows above) ----
    out += [
        _sdof_case("fr_w1.5_z0.01_k3.2", "SDOF ω=1.5", 1.5, 0.01, -3.2, 3.2, 60.0,
                   "held-aside-2"),
        dict(name="fr_modes_1_2.2", family="two modes (1, 2.2), 0.7/0.3", part="held-aside-2",
             plant="modes", modes=((1.0, 0.01, 0.7), (2.2, 0.015, 0.3)), zeta=0.01,
             lower=-3.0, upper=3.0, T=60.0),
        dict(name="fr_modes_three_stat", family="three modes (1, 1.6, 3.5), stationary",
             part="held-aside-2", plant="modes",
             modes=((1.0, 0.02, 0.4), (1.6, 0.02, 0.3), (3.5, 0.03, 0.3)), zeta=0.02,
             lower=-3.2, upper=3.2, T=50.0, start="stationary"),
        _sdof_case("fr_onesided_stat_w2_z0.03", "SDOF ω=2, one-sided y < 2.8, stationary",
                   2.0, 0.03, -math.inf, 2.8, 30.0, "held-aside-2", start="stationary"),
        dict(name="fr_modes_far_asym", family="two modes, far (1, 3), walls -3.5/+2.7",
             part="held-aside-2", plant="modes", modes=((1.0, 0.02, 0.5), (3.0, 0.02, 0.5)),
             zeta=0.02, lower=-3.5, upper=2.7, T=50.0),
    ]
    # ---- held aside in round 3 (issue 12): chosen before any result of them was seen, run
    # once after `"depletion"` was frozen (round 3 looked at every row above) ----
    out += [
        _sdof_case("h3_w4_z0.015_k2.8", "SDOF ω=4", 4.0, 0.015, -2.8, 2.8, 25.0,
                   "held-aside-3"),
        dict(name="h3_modes_close_stat", family="two modes, close (1, 1.3), stationary",
             part="held-aside-3", plant="modes", modes=((1.0, 0.01, 0.5), (1.3, 0.02, 0.5)),
             zeta=0.01, lower=-3.2, upper=3.2, T=40.0, start="stationary"),
        _sdof_case("h3_asym_stat_z0.04", "unit osc., walls -3/+2.6, stationary", 1.0, 0.04,
                   -3.0, 2.6, 40.0, "held-aside-3", start="stationary"),
        dict(name="h3_massvar_c", family="mass-varying, ζ 0.015-0.018", part="held-aside-3",
             plant="mass", mass=(1.0, 0.004, 0.03), zeta=0.015, lower=-2.8, upper=2.8,
             T=80.0),
        dict(name="h3_modes_three", family="three modes (0.8, 1, 2.5)", part="held-aside-3",
             plant="modes", modes=((0.8, 0.015, 0.3), (1.0, 0.02, 0.4), (2.5, 0.01, 0.3)),
             zeta=0.01, lower=-3.0, upper=3.0, T=60.0),
    ]
    # ---- held aside in round 6 (issue 12): drawn by the rule of `held_aside_4.py` (seeded
    # draws from the ranges, levels from an MC pilot only), committed before any
    # fxjax hazard was evaluated on them, run once after round 5's `"depletion"` ----
    out += [
        _sdof_case("h4_1", "SDOF ω=3.918", 3.918, 0.0193, -3.2, 3.2, 55.0, "held-aside-4"),
        _sdof_case("h4_2", "SDOF ω=0.655, stationary", 0.655, 0.0227, -3.2, 3.2, 230.0,
                   "held-aside-4", start="stationary"),
        dict(name="h4_3", family="two modes, close (1, 1.347), 0.5/0.5", part="held-aside-4",
             plant="modes", modes=((1.0, 0.014, 0.5), (1.347, 0.0479, 0.5)), zeta=0.014,
             lower=-3.4, upper=3.4, T=190.0),
        dict(name="h4_4", family="two modes, far (1, 2.63), 0.778/0.222, stationary",
             part="held-aside-4", plant="modes",
             modes=((1.0, 0.0389, 0.778), (2.63, 0.0139, 0.222)), zeta=0.0139,
             lower=-3.6, upper=3.6, T=220.0, start="stationary"),
        _sdof_case("h4_5", "SDOF ω=0.579, walls -3.882/+3", 0.579, 0.0236, -3.882, 3.0, 280.0,
                   "held-aside-4"),
        _sdof_case("h4_6", "SDOF ω=0.642, one-sided y < 3, stationary", 0.642, 0.0407,
                   -math.inf, 3.0, 100.0, "held-aside-4", start="stationary"),
        dict(name="h4_7", family="mass-varying, growing mass, m(T)/m0 = 1.306",
             part="held-aside-4", plant="mass", mass=(1.0, -0.003363, 0.0508), zeta=0.0254,
             lower=-3.2, upper=3.2, T=91.0),
    ]
    return out


def run_mc(case, num_paths, seed, dt=None, crossing="hermite"):
    system, corridor, cov0 = build(case)
    start = time.perf_counter()
    mc = fxjax.monte_carlo(system, corridor, 0.0, case["T"], ts=jnp.array([case["T"]]),
                           num_paths=num_paths, key=jax.random.key(seed), dt=dt,
                           crossing=crossing, chunk_size=16384, cov0=cov0)
    p = float(mc.p_hit[-1])
    return dict(p=p, se=float(mc.stderr[-1]), num_paths=int(num_paths), dt=float(mc.dt),
                num_steps=int(mc.num_steps), crossing=crossing, seed=seed,
                seconds=time.perf_counter() - start)


def load_cache():
    return json.loads(MC_CACHE.read_text()) if MC_CACHE.exists() else {}


def save_cache(cache):
    RESULTS.mkdir(exist_ok=True)
    MC_CACHE.write_text(json.dumps(cache, indent=1, sort_keys=True))


def fill_mc(target_se, max_paths, part=None):
    cache = load_cache()
    for i, case in enumerate(cases()):
        if case["name"] in cache or (part is not None and case["part"] != part):
            continue
        pilot = run_mc(case, PILOT_PATHS, seed=1000 + i)
        p = max(pilot["p"], 1.0 / PILOT_PATHS)
        need = math.ceil(1.1 * (1.0 - p) / (p * target_se**2))
        n = int(min(max(need, PILOT_PATHS), max_paths))
        # The pilot's paths are the first PILOT_PATHS of this run (same key): fold_in(key, i).
        res = pilot if n == PILOT_PATHS else run_mc(case, n, seed=1000 + i)
        cache[case["name"]] = res
        save_cache(cache)
        print(f"MC {case['name']}: P = {res['p']:.5f} ± {res['se']:.5f} "
              f"({res['num_paths']} paths, {res['seconds']:.0f} s)", flush=True)
    # Grid-bias checks on two cases.
    checks = cache.setdefault("_grid_bias", {})
    for name in ("aubeck_b1.6", "family_z0.02_k3.0"):
        if name in checks:
            continue
        case = next(c for c in cases() if c["name"] == name)
        ref = cache[name]
        seed = ref["seed"]
        grid_only = run_mc(case, ref["num_paths"], seed, crossing="grid")
        half = run_mc(case, ref["num_paths"], seed + 500, dt=0.5 * ref["dt"])
        checks[name] = dict(hermite=ref, grid_only_same_paths=grid_only, hermite_half_dt=half)
        save_cache(cache)
        print(f"grid bias {name}: hermite {ref['p']:.5f}, grid-only {grid_only['p']:.5f}, "
              f"hermite dt/2 {half['p']:.5f} ± {half['se']:.5f}", flush=True)
    return cache


def run_methods(case, columns=None):
    system, corridor, cov0 = build(case)
    out = {}
    for name in columns or COLUMNS:
        sol = fxjax.first_excursion(system, corridor, 0.0, case["T"],
                                    ts=jnp.array([case["T"]]), method=METHOD_ARG[name],
                                    cov0=cov0, rtol=1e-8, atol=1e-12, max_steps=100_000)
        out[name] = float(sol.p_hit[-1])
    return out


def time_methods(case, repeats=5):
    """Seconds per solve (compiled; contenders alternated, median of `repeats`) per method, in
    the joint engine (adaptive, rtol 1e-8, with its solver steps) and in the quadrature engine
    at its defaults (what `first_excursion` runs for a time-invariant plant without
    tolerances; `quadrature`: seconds and the relative difference in `P` to the joint
    solve)."""
    import timeit

    system, corridor, _ = build(case)
    ts = jnp.array([case["T"]])

    def compiled(name, **options):
        return jax.jit(lambda s, c: fxjax.first_excursion(
            s, c, 0.0, case["T"], ts=ts, method=METHOD_ARG[name], **options))

    solves, steps, p = {}, {}, {}
    for name in COLUMNS:
        solves[name] = compiled(name, rtol=1e-8, atol=1e-12, max_steps=100_000)
        solves["quadrature " + name] = compiled(name, engine="quadrature")
        sol = jax.block_until_ready(solves[name](system, corridor))
        steps[name] = (int(sol.stats["num_steps"]), int(sol.stats["num_rejected_steps"]))
        p[name] = float(sol.p_hit[-1])
        p["quadrature " + name] = float(solves["quadrature " + name](system, corridor).p_hit[-1])
    times = {name: [] for name in solves}
    for _ in range(repeats):
        for name, solve in solves.items():
            number = 1 if name in COLUMNS else 20
            times[name] += [t / number for t in timeit.repeat(
                lambda solve=solve: jax.block_until_ready(solve(system, corridor)),
                number=number, repeat=1)]
    load = os.getloadavg()[0]
    return {name: dict(seconds=float(np.median(times[name])), num_steps=steps[name][0],
                       num_rejected_steps=steps[name][1], load_average=load,
                       quadrature=dict(seconds=float(np.median(times["quadrature " + name])),
                                       rel_diff_to_joint=p["quadrature " + name] / p[name] - 1.0))
            for name in COLUMNS}


def in_goal(p):
    return 1e-3 <= p <= 0.3


def _worst(rows, part, m):
    errs = [abs(r["rel_err"][m]) for r in rows if in_goal(r["mc"]["p"]) and
            r["case"]["part"] == part]
    return max(errs) if errs else float("nan")


def _walls(c):
    lo, up = c["lower"], c["upper"]
    return f"{up:g}" if lo == -up else f"{lo:g}/{up:g}"


def write_outputs(rows, cache, timing):
    parts = PARTS
    worst = {p: {m: _worst(rows, p, m) for m in COLUMNS} for p in parts}
    lines = [
        "# Low damping: first-excursion probability against Monte Carlo",
        "",
        "Generated by `benchmarks/low_damping_accuracy.py`. MC: `fxjax.monte_carlo` (exact "
        "discretisation, Hermite crossing test), `P ± 1 SE`. Relative error `P/P_MC - 1`. "
        f"Goal: |error| ≤ {GOAL:.0%} on every case with 1e-3 ≤ P ≤ 0.3 (marked *). "
        "Part: `design` rows were looked at while designing; `held-aside` rows were run "
        "once, after. Walls in units of the stationary standard deviation of `y` (Au & Beck: "
        "absolute); `stat.`: start from the stationary state, else from rest.",
        "",
        "| part | case | ζ | walls | T | MC P ± SE | paths | " + " | ".join(COLUMNS) + " |",
        "|---|---|---|---|---|---|---|" + "---|" * len(COLUMNS),
    ]
    for r in rows:
        c, mc = r["case"], r["mc"]
        star = "*" if in_goal(mc["p"]) else ""
        stat = " (stat.)" if c.get("start") == "stationary" else ""
        cells = [f"{r['p'][m]:.4g} ({r['rel_err'][m]:+.0%})" for m in COLUMNS]
        lines.append(f"| {c['part']} | {c['family']}{stat}{star} | {c['zeta']} | {_walls(c)} | "
                     f"{c['T']:g} | {mc['p']:.4g} ± {mc['se']:.2g} | {mc['num_paths']} | "
                     + " | ".join(cells) + " |")
    lines.append("")
    for p in parts:
        lines.append(f"Worst |relative error| over the {p} goal cases: "
                     + ", ".join(f"`{m}` {worst[p][m]:.1%}" for m in COLUMNS))
    lines += ["", "(`vanmarcke_g0`: `VanmarckeHazard(growth=False)`, Vanmarcke's stationary "
              "formula with the nonstationary Rice rate.)", ""]
    checks = cache.get("_grid_bias", {})
    if checks:
        lines += ["Grid bias of the MC (same paths monitored only at grid points bound the "
                  "Hermite test's bias from above; an independent run at half the step):", ""]
        for name, ch in checks.items():
            h, g, half = ch["hermite"], ch["grid_only_same_paths"], ch["hermite_half_dt"]
            lines.append(f"- {name}: Hermite {h['p']:.5f} ± {h['se']:.5f} (dt {h['dt']:.4g}); "
                         f"grid-only, same paths {g['p']:.5f} "
                         f"({g['p'] / h['p'] - 1:+.2%}); Hermite at dt/2 {half['p']:.5f} ± "
                         f"{half['se']:.5f} ({half['p'] / h['p'] - 1:+.2%})")
        lines.append("")
    lines += ["Speed on the Au & Beck case b = 1.6 (compiled, CPU shared with other jobs, "
              "contenders alternated, median of 5): the joint engine at rtol 1e-8 (adaptive "
              "steps), and the quadrature engine at its defaults (the default engine for a "
              "time-invariant plant; its `P` relative to the joint solve's):", ""]
    base = timing["paper"]["seconds"]
    quad = timing["paper"].get("quadrature")
    for m, t in timing.items():
        line = (f"- `{m}`: joint {t['seconds'] * 1e3:.1f} ms ({t['seconds'] / base:.1f}x "
                f"paper), {t['num_steps']} steps"
                + (f" ({t['num_rejected_steps']} rejected)" if "num_rejected_steps" in t
                   else ""))
        if quad is not None and "quadrature" in t:
            q = t["quadrature"]
            line += (f"; quadrature {q['seconds'] * 1e3:.2f} ms "
                     f"({q['seconds'] / quad['seconds']:.1f}x paper), "
                     f"{q['rel_diff_to_joint']:+.1e} to the joint solve")
        lines.append(line)
    load = next(iter(timing.values())).get("load_average")
    if load is not None:
        lines.append(f"- load average (1 min) after the timing: {load:.1f} on "
                     f"{os.cpu_count()} cores")
    lines.append("")
    (RESULTS / "low_damping.md").write_text("\n".join(lines))
    (RESULTS / "low_damping.json").write_text(json.dumps(
        dict(rows=rows, worst_goal_cases=worst, goal=GOAL, timing=timing), indent=1))
    plot(rows)
    print("\n".join(lines))


def plot(rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.5, 5.6))
    markers = dict(paper="o", vanmarcke="s", envelope="^", lookback="D", depletion="*")
    for mi, m in enumerate(METHODS):
        for part, fill in zip(PARTS, (True, False, False, False, False), strict=True):
            rs = [r for r in rows if r["case"]["part"] == part and in_goal(r["mc"]["p"])]
            z = np.array([r["case"]["zeta"] for r in rs])
            e = np.array([r["rel_err"][m] for r in rs])
            ax.scatter(z * (1.0 + 0.05 * (mi - 2.0)), 100 * e, marker=markers[m],
                       s=70 if part == "held-aside-4" else 36,
                       facecolors=f"C{mi}" if fill else "none", edgecolors=f"C{mi}",
                       linewidths=2.2 if part == "held-aside-4" else 1.0,
                       label=f"{m} ({part})")
    ax.axhspan(-100 * GOAL, 100 * GOAL, color="0.9", zorder=-1)
    ax.set_xscale("log")
    zetas = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5)
    ax.set_xticks(zetas, [str(z) for z in zetas])
    ax.minorticks_off()
    ax.set_ylim(-60, 180)
    ax.set_xlabel("damping ratio ζ (lightest mode)")
    ax.set_ylabel("relative error of P(T) vs MC [%]")
    ax.set_title("Cases with 1e-3 ≤ P ≤ 0.3 (hollow: held aside; large, thick: round 6's "
                 "held-aside-4)", fontsize=9)
    ax.legend(fontsize=6, ncol=3)
    fig.tight_layout()
    fig.savefig(RESULTS / "low_damping.png", dpi=120)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--mc-only", action="store_true")
    parser.add_argument("--target-se", type=float, default=0.03)
    parser.add_argument("--max-paths", type=int, default=1_500_000)
    parser.add_argument("--part", choices=PARTS, default=None,
                        help="only fill the MC cache of this part, and compute only its rows "
                             "(the others from the previous results/low_damping.json)")
    parser.add_argument("--timing-only", action="store_true",
                        help="rerun only the timing, the rows from the previous "
                             "results/low_damping.json")
    parser.add_argument("--skip-timing", action="store_true",
                        help="take the timing from the previous results/low_damping.json")
    parser.add_argument("--columns", nargs="+", choices=COLUMNS, default=None,
                        help="recompute only these columns, the others from the previous "
                             "results/low_damping.json (the timing is always rerun)")
    args = parser.parse_args()
    cache = fill_mc(args.target_se, args.max_paths, args.part)
    if args.mc_only:
        return
    previous, old = {}, None
    if (args.columns is not None or args.part is not None or args.skip_timing
            or args.timing_only):
        old = json.loads((RESULTS / "low_damping.json").read_text())
        previous = {r["case"]["name"]: r["p"] for r in old["rows"]}
    rows = []
    for case in cases():
        mc = cache[case["name"]]
        if args.timing_only or (args.part is not None and case["part"] != args.part):
            p = previous[case["name"]]
        else:
            p = run_methods(case, args.columns)
            if args.columns is not None:
                p = {m: p[m] if m in p else previous[case["name"]][m] for m in COLUMNS}
        rel = {m: p[m] / mc["p"] - 1.0 for m in COLUMNS}
        rows.append(dict(case=case, mc=mc, p=p, rel_err=rel))
        print(f"{case['name']}: " + ", ".join(f"{m} {rel[m]:+.1%}" for m in COLUMNS),
              flush=True)
    if args.skip_timing:
        assert old is not None
        timing = old["timing"]
    else:
        timing = time_methods(next(c for c in cases() if c["name"] == "aubeck_b1.6"))
    write_outputs(rows, cache, timing)


if __name__ == "__main__":
    main()
