"""Planar path planning at batch speed: the notebook's channel (Example 1's plant,
`U = 1`, banks at ±2, two rocks and a ledge), float64.

Measures, after compilation (medians of alternated runs, `benchmarks/_timing.py`):
- value and gradient of `log J` for one path (batched engine, exact walls) against its forward;
- `optimise_path` (one start, defaults: 60 Adam steps);
- `optimise_paths` with 64 diverse starts × 60 steps;
and the batched-vs-joint agreement in `P_hit` on the straight route.

Run: `PYTHONPATH=src python benchmarks/planning.py [--quick]` -> benchmarks/results/planning.md
"""

from __future__ import annotations

import os
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import fxjax  # noqa: E402
from _timing import alternating, compile_time, machine  # noqa: E402
from fxjax import planar  # noqa: E402

QUICK = "--quick" in sys.argv
NUM_SAMPLES = 64 if QUICK else 192
NUM_STARTS = 4 if QUICK else 64
STEPS = 3 if QUICK else 60

banks = [planar.Polyline([[-2.0, -2.0], [42.0, -2.0]]),
         planar.Polyline([[-2.0, 2.0], [42.0, 2.0]])]
rocks = [planar.Disc([14.0, 0.75], 0.6), planar.Disc([27.0, -0.75], 0.6)]
ledge = [planar.Polygon([[33.0, -2.0], [37.0, -2.0], [35.0, -1.3]])]
OBSTACLES = banks + rocks + ledge
SYSTEM = fxjax.examples.example1().system
STRAIGHT = jnp.stack([jnp.linspace(0.0, 40.0, 8), jnp.zeros(8)], -1)


def main():
    lines = [f"# Planning benchmark ({'quick' if QUICK else 'full'})", "",
             "Notebook channel (banks ±2, two rocks, a ledge; Example 1 plant, U = 1, 8 control "
             f"points, {NUM_SAMPLES} samples, float64); written by `PYTHONPATH=src python "
             "benchmarks/planning.py`.", ""]
    info = machine()
    load = os.getloadavg()
    lines += [f"Machine: {info['cpu']}, {info['cores']} cores, jax {info['jax']}; load average "
              f"at start {load[0]:.1f}, {load[1]:.1f}, {load[2]:.1f} (shared machine)", ""]

    def cost(cp):
        return planar.path_risk_cost(planar.BSplinePath(cp, 1.0), OBSTACLES, SYSTEM,
                                     num_samples=NUM_SAMPLES)

    # Compile times: wall time of the first call (trace, compile, one run) and the CPU time
    # of this process meanwhile (less sensitive to other load on a shared machine); with a
    # plain `jax.jit` and with `planar.compiler_options()` (what optimise_path(s) use).
    def first_call(fn):
        cpu = time.process_time()
        wall = compile_time(fn)
        return wall, time.process_time() - cpu

    options = planar.compiler_options()
    fwd = jax.jit(cost)
    vg = jax.jit(jax.value_and_grad(cost))
    c_fwd = first_call(lambda: fwd(STRAIGHT))
    c_vg = first_call(lambda: vg(STRAIGHT))
    fwd_o = jax.jit(cost, compiler_options=options)
    vg_o = jax.jit(jax.value_and_grad(cost), compiler_options=options)
    c_fwd_o = first_call(lambda: fwd_o(STRAIGHT))
    c_vg_o = first_call(lambda: vg_o(STRAIGHT))
    times = alternating({"forward": lambda: fwd(STRAIGHT), "value_and_grad": lambda: vg(STRAIGHT),
                         "forward_o": lambda: fwd_o(STRAIGHT),
                         "value_and_grad_o": lambda: vg_o(STRAIGHT)})

    def compiled(c):
        return f"compile {c[0]:.1f} s wall, {c[1]:.1f} s CPU"

    lines += ["## One path, `log J` (batched engine, exact walls)", "",
              "`jax.jit`:", "",
              f"- forward: {1e3 * times['forward']:.2f} ms ({compiled(c_fwd)})",
              f"- value and gradient: {1e3 * times['value_and_grad']:.2f} ms "
              f"({times['value_and_grad'] / times['forward']:.1f}× forward; "
              f"{compiled(c_vg)})", "",
              f"`jax.jit(..., compiler_options=planar.compiler_options())` ({options}):", "",
              f"- forward: {1e3 * times['forward_o']:.2f} ms ({compiled(c_fwd_o)})",
              f"- value and gradient: {1e3 * times['value_and_grad_o']:.2f} ms "
              f"({times['value_and_grad_o'] / times['forward_o']:.1f}× forward; "
              f"{compiled(c_vg_o)})", ""]

    # Agreement with the joint engine at tight tolerance.
    corridor = planar.corridor_from_path(planar.BSplinePath(STRAIGHT, 1.0), OBSTACLES,
                                         num_samples=NUM_SAMPLES)
    T = corridor.t_off_upper
    ref = fxjax.first_excursion(SYSTEM, corridor, 0.0, T, ts=T[None], engine="joint",
                                rtol=1e-12, atol=1e-14, max_steps=100_000)
    p_batch = -jnp.expm1(-(fwd(STRAIGHT) - jnp.log(T)))
    lines += [f"- straight route: P_hit batched {float(p_batch):.10f}, joint (rtol 1e-12) "
              f"{float(ref.p_hit[0]):.10f}, |Δ| = {abs(float(p_batch - ref.p_hit[0])):.1e}; "
              f"joint steps {int(ref.stats['num_steps'])}", ""]

    path = planar.BSplinePath(STRAIGHT, 1.0)
    kw = dict(num_samples=NUM_SAMPLES, steps=STEPS)
    c_one = first_call(lambda: planar.optimise_path(path, OBSTACLES, SYSTEM, **kw).cost)
    one = planar.optimise_path(path, OBSTACLES, SYSTEM, **kw)
    t_one = alternating({"one": lambda: planar.optimise_path(path, OBSTACLES, SYSTEM,
                                                             **kw).cost}, repeats=3)["one"]
    lines += [f"## `optimise_path`, one start, {STEPS} steps", "",
              f"- {t_one:.2f} s after compilation (first call {c_one[0]:.1f} s wall, "
              f"{c_one[1]:.1f} s CPU); J "
              f"{float(one.cost[0]):.3f} -> {float(one.cost[one.best_step]):.3f} "
              f"(step {one.best_step})", ""]

    starts = planar.diverse_starts([0.0, 0.0], [40.0, 0.0], OBSTACLES, num_starts=NUM_STARTS,
                                   num_control=8, spread=0.7, num_samples=NUM_SAMPLES)
    c_many = first_call(lambda: planar.optimise_paths(starts, OBSTACLES, SYSTEM, **kw).cost)
    many = planar.optimise_paths(starts, OBSTACLES, SYSTEM, **kw)
    t_many = alternating({"many": lambda: planar.optimise_paths(starts, OBSTACLES, SYSTEM,
                                                                **kw).cost},
                         repeats=3, min_seconds=0.0)["many"]
    lines += [f"## `optimise_paths`, {NUM_STARTS} starts × {STEPS} steps", "",
              f"- {t_many:.2f} s after compilation (median of 3; first call {c_many[0]:.1f} s "
              f"wall, {c_many[1]:.1f} s CPU); best J over "
              f"starts {float(jnp.min(many.cost[:, 0])):.3f} at step 0 -> "
              f"{float(jnp.min(many.cost)):.3f} (start {int(many.best_start)}); "
              f"dropped {int(jnp.sum(many.dropped))}, rejected steps "
              f"{int(jnp.sum(many.rejected))}", ""]
    load = os.getloadavg()
    lines += [f"Load average at the end {load[0]:.1f}, {load[1]:.1f}, {load[2]:.1f}.", ""]
    text = "\n".join(lines)
    print(text)
    if not QUICK:
        out = pathlib.Path(__file__).parent / "results" / "planning.md"
        out.write_text(text)


if __name__ == "__main__":
    main()
