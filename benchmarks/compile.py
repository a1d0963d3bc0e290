"""Compile time of a planning program on the notebook's channel, in a fresh process.

Reports, for `planar.path_risk_cost` on the notebook's channel (Example 1's plant, `U = 1`,
banks at ±2, two rocks and a ledge, 8 control points, 192 samples, float64):

- the size of the program: jaxpr equations of the forward and of `jax.value_and_grad`,
  counted through every sub-jaxpr (loop bodies, branches, custom rules);
- the trace + lowering time and the XLA compile time (`jax.jit(f).lower(x)`, `.compile()`)
  of the value and gradient, with a plain `jax.jit`;
- the yardstick: a Dopri8 solve of a 16-state linear ODE under `jax.jit(jax.value_and_grad)`
  compiled in the same process, and the ratio of the two first calls;
- `--optimise`: the first calls of `optimise_path` (60 steps) and `optimise_paths` (64
  starts × 60 steps);
- `--cache DIR`: JAX's persistent compilation cache in `DIR` (run twice: cold, then warm);
- `--kernels`: XLA's kernels (fusions) of the compiled value and gradient, attributed to the
  stage of the program and the line of fxjax that made them (through the stack frames XLA
  keeps in the optimised HLO): where the compile time goes, since it grows with the kernels;
- `--joint`: the joint engine's program (Example 1 with the paper's and the look-back hazard,
  and Example 2's time-varying plant) compiled with XLA's defaults and with the options that
  `first_excursion` applies on CPU (`fxjax._compile.LOOP_OPTIONS`), compile and run time in
  the same process; writes `benchmarks/results/compile_joint.md`.

Run: `PYTHONPATH=src python benchmarks/compile.py [--count] [--kernels] [--optimise]
[--cache DIR]` (`--count`: the equation counts only, a few seconds; `--kernels`: the kernel
attribution only, one compile). `--cache-pair` runs
`--optimise --cache DIR` twice in fresh processes on a new cache directory (cold, then warm)
and writes `benchmarks/results/compile.md` with both. Those processes run with
`EQX_ON_ERROR=nan` (equinox's run-time checks as NaN instead of a host callback), the
documented way to let the cache keep a `jax.jit` of `path_risk_cost` of your own.
"""

from __future__ import annotations

import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

CACHE = None
if "--cache" in sys.argv:
    CACHE = sys.argv[sys.argv.index("--cache") + 1]
    jax.config.update("jax_compilation_cache_dir", CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import jax.numpy as jnp  # noqa: E402

START = time.perf_counter()

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from _timing import compile_time, machine  # noqa: E402
from fxjax import planar  # noqa: E402
from planning import OBSTACLES, STRAIGHT, SYSTEM  # noqa: E402  (the notebook's channel)

NUM_SAMPLES = 192


def cost(cp):
    return planar.path_risk_cost(planar.BSplinePath(cp, 1.0), OBSTACLES, SYSTEM,
                                 num_samples=NUM_SAMPLES)


def _sub_jaxprs(eqn):
    for v in eqn.params.values():
        for x in (v if isinstance(v, (tuple, list)) else (v,)):
            if isinstance(x, jax.extend.core.ClosedJaxpr):
                yield x.jaxpr
            elif isinstance(x, jax.extend.core.Jaxpr):
                yield x


def count_equations(jaxpr) -> int:
    """Equations of `jaxpr` and of every sub-jaxpr (loop bodies, branches, custom rules)."""
    total = 0
    for eqn in jaxpr.eqns:
        subs = list(_sub_jaxprs(eqn))
        total += 0 if subs else 1
        total += sum(count_equations(s) for s in subs)
    return total


def yardstick():
    """A Dopri8 solve of a 16-state linear ODE: the compile of a typical diffrax program."""
    import diffrax

    n = 16
    A = -jnp.eye(n) + 0.1 * jnp.diag(jnp.ones(n - 1), 1) - 0.1 * jnp.diag(jnp.ones(n - 1), -1)

    def loss(y0):
        sol = diffrax.diffeqsolve(diffrax.ODETerm(lambda t, y, a: a @ y), diffrax.Dopri8(),
                                  0.0, 5.0, 0.1, y0, args=A,
                                  stepsize_controller=diffrax.PIDController(rtol=1e-8,
                                                                            atol=1e-10))
        assert sol.ys is not None
        return jnp.sum(sol.ys[-1] ** 2)

    f = jax.jit(jax.value_and_grad(loss))
    y0 = jnp.ones(n)
    start = time.perf_counter()
    jax.block_until_ready(f(y0))
    return time.perf_counter() - start


def equation_counts() -> str:
    fwd = count_equations(jax.make_jaxpr(cost)(STRAIGHT).jaxpr)
    vg = count_equations(jax.make_jaxpr(jax.value_and_grad(cost))(STRAIGHT).jaxpr)
    return f"jaxpr equations (through every sub-jaxpr): forward {fwd}, value and gradient {vg}"


# Stages of the planar value and gradient, by the fxjax function a kernel comes from (the
# first one found, innermost first, names the stage).
STAGES = ("tangent_ladder", "locate_switches", "ray_clearance_walls", "path_geometry",
          "pair_value_and_velocity", "candidate", "make_grid", "path_corridor")


def _stack_frames(hlo_lines):
    """`frame id -> [(file, function, line), ...]` (innermost first) from the tables that
    XLA prints after an HLO module (`FileNames`, `FunctionNames`, `FileLocations`,
    `StackFrames`; a frame's `parent_frame_id` counts from 1, 0 is none)."""
    import re

    tables, name = {}, None
    for line in hlo_lines:
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            name, tables[line] = line, {}
        elif name and re.match(r"\d+ ", line):
            key, value = line.split(" ", 1)
            tables[name][int(key)] = value
        elif name and not line.strip():
            name = None
    files = {k: v.strip('"') for k, v in tables.get("FileNames", {}).items()}
    functions = {k: v.strip('"') for k, v in tables.get("FunctionNames", {}).items()}
    locations = {}
    for k, v in tables.get("FileLocations", {}).items():
        fields = dict(re.findall(r"(\w+)=(\d+)", v))
        locations[k] = (files[int(fields["file_name_id"])],
                        functions.get(int(fields["function_name_id"]), "?"), int(fields["line"]))
    parents = {}
    for k, v in tables.get("StackFrames", {}).items():
        fields = dict(re.findall(r"(\w+)=(\d+)", v))
        parents[k] = (int(fields["file_location_id"]), int(fields["parent_frame_id"]) - 1)

    def chain(frame):
        out = []
        while frame in parents and len(out) < 200:
            location, frame = parents[frame]
            out.append(locations[location])
        return out

    return chain


def kernel_attribution() -> str:
    """XLA's kernels of the compiled value and gradient by stage and by fxjax source line."""
    import collections
    import re

    hlo = jax.jit(jax.value_and_grad(cost)).lower(STRAIGHT).compile().as_text()
    lines = hlo.splitlines()
    chain = _stack_frames(lines)
    by_stage, by_line = collections.Counter(), collections.Counter()
    fused = False
    for line in lines:
        if line and not line.startswith(" "):  # a computation's header
            fused = "fused" in line.split(" ")[0] or "wrapped" in line.split(" ")[0]
            continue
        if fused or " fusion(" not in line:
            continue
        frame = re.search(r"stack_frame_id=(\d+)", line)
        ours = [f for f in (chain(int(frame.group(1))) if frame else [])
                if "/fxjax/" in f[0]]
        names = [f[1] for f in ours]
        by_stage[next((s for s in STAGES if any(s in n for n in names)), "other")] += 1
        if ours:
            file, function, number = ours[0]
            by_line[f"{file.split('/src/')[-1]}:{number} ({function})"] += 1
    total = sum(by_stage.values())
    out = [f"XLA kernels (fusions) of the value and gradient: {total}", "", "by stage:"]
    out += [f"  {n:5d}  {stage}" for stage, n in by_stage.most_common()]
    out += ["", "by fxjax line (innermost), the 25 largest:"]
    out += [f"  {n:5d}  {where}" for where, n in by_line.most_common(25)]
    return "\n".join(out)


def main():
    lines = []
    if "--kernels" in sys.argv:
        print(kernel_attribution())
        return
    if "--count" in sys.argv:
        print(equation_counts())
        return

    f = jax.jit(jax.value_and_grad(cost))
    t = time.perf_counter()
    lowered = f.lower(STRAIGHT)
    t_lower = time.perf_counter() - t
    t = time.perf_counter()
    compiled = lowered.compile()
    t_compile = time.perf_counter() - t
    t = time.perf_counter()
    value, _ = compiled(STRAIGHT)
    jax.block_until_ready(value)
    t_run = time.perf_counter() - t
    first = t_lower + t_compile + t_run
    lines.append(f"value and gradient, plain jax.jit: trace+lower {t_lower:.2f} s, XLA compile "
                 f"{t_compile:.2f} s, first run {t_run:.3f} s; first call {first:.2f} s "
                 f"(log J = {float(value):.10f})")
    lines.append(f"first answer {time.perf_counter() - START:.2f} s after the imports")
    if "--optimise" in sys.argv:
        path = planar.BSplinePath(STRAIGHT, 1.0)
        t = time.perf_counter()
        one = planar.optimise_path(path, OBSTACLES, SYSTEM, num_samples=NUM_SAMPLES, steps=60)
        jax.block_until_ready(one.cost)
        lines.append(f"optimise_path (60 steps) first call {time.perf_counter() - t:.2f} s; "
                     f"J {float(one.cost[0]):.4f} -> {float(one.cost[one.best_step]):.4f}")
        starts = planar.diverse_starts([0.0, 0.0], [40.0, 0.0], OBSTACLES, num_starts=64,
                                       num_control=8, spread=0.7, num_samples=NUM_SAMPLES)
        t = time.perf_counter()
        many = planar.optimise_paths(starts, OBSTACLES, SYSTEM, num_samples=NUM_SAMPLES,
                                     steps=60)
        jax.block_until_ready(many.cost)
        lines.append(f"optimise_paths (64 starts x 60 steps) first call "
                     f"{time.perf_counter() - t:.2f} s; best J {float(jnp.min(many.cost)):.4f}")
    if "--yardstick" in sys.argv or "--optimise" in sys.argv:
        y = yardstick()
        lines.append(f"yardstick (Dopri8, 16 states, jit(value_and_grad)) first call {y:.2f} s; "
                     f"planning value and gradient / yardstick = {first / y:.2f}")
    if "--cache" not in sys.argv:
        lines.append(equation_counts())
    print("\n".join(lines))


def cache_pair():
    """Two fresh processes on one new cache directory: cold, then warm."""
    import os
    import subprocess
    import tempfile

    env = dict(os.environ, PYTHONPATH=str(pathlib.Path(__file__).parents[1] / "src"),
               EQX_ON_ERROR="nan")
    with tempfile.TemporaryDirectory() as cache:
        runs = []
        for _ in range(2):
            out = subprocess.run([sys.executable, __file__, "--optimise", "--cache", cache],
                                 env=env, capture_output=True, text=True, check=True)
            runs.append(out.stdout.strip())
    cpu = machine()["cpu"]
    text = (f"# Compile time of a planning program\n\nMachine: {cpu}, {os.cpu_count()} "
            f"cores; jax {jax.__version__}; float64; load average at the end "
            f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}. Command: "
            f"`PYTHONPATH=src python benchmarks/compile.py --cache-pair` (two fresh processes "
            f"sharing a new persistent-cache directory, with `EQX_ON_ERROR=nan`: no host "
            f"callback in the value and gradient).\n\n## Cold (empty cache)\n\n"
            + "\n".join(f"- {line}" for line in runs[0].splitlines())
            + "\n\n## Warm (second process)\n\n"
            + "\n".join(f"- {line}" for line in runs[1].splitlines()) + "\n")
    out = pathlib.Path(__file__).parent / "results" / "compile.md"
    out.write_text(text)
    print(text)


def _best_run(fn, x, repeats=5) -> float:
    """Best of `repeats` calls of a compiled `fn(x)`, after one warm-up call."""
    jax.block_until_ready(fn(x))
    return min(compile_time(lambda: fn(x)) for _ in range(repeats))


def joint_programs():
    """The joint engine compiled with XLA's defaults and with `LOOP_OPTIONS`, same process."""
    import os

    import numpy as np

    import fxjax
    from fxjax._compile import LOOP_OPTIONS

    ex1, ex2 = fxjax.examples.example1(), fxjax.examples.example2()
    a1, g1, c1 = (np.asarray(m) for m in (ex1.system.A(0.0), ex1.system.G(0.0), ex1.system.C))

    def example1(method):
        def p_hit(scale):
            system = fxjax.LinearSystem(a1, g1 * scale, c1)
            return fxjax.first_excursion(system, ex1.corridor, ex1.t0, ex1.t1, ts=ex1.ts(21),
                                         method=method, engine="joint").p_hit
        return p_hit

    def example2(scale):  # the default engine of a time-varying plant is the joint solve
        t1 = ex2.t1 * scale
        return fxjax.first_excursion(ex2.system, ex2.corridor, ex2.t0, t1,
                                     ts=jnp.linspace(ex2.t0, t1, 11)).p_hit

    rows = []
    for name, fn in [("Example 1, paper hazard", example1("paper")),
                     ("Example 1, look-back hazard", example1("lookback")),
                     ("Example 2 (time-varying plant)", example2)]:
        lowered = jax.jit(fn).lower(1.0)
        row = [name]
        for options in ({}, dict(LOOP_OPTIONS)):
            t = time.perf_counter()
            compiled = lowered.compile(options)
            row += [time.perf_counter() - t, _best_run(compiled, 1.0)]
        rows.append(row)
        print(row, flush=True)
    cpu = machine()["cpu"]
    lines = [f"# Compile time of the joint engine\n\nMachine: {cpu}, {os.cpu_count()} cores; "
             f"jax {jax.__version__}; float64; load average at the end "
             f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}. Command: "
             f"`PYTHONPATH=src python benchmarks/compile.py --joint`. One lowered program, "
             f"compiled twice in the same process: with XLA's defaults, and with the options "
             f"an eager `first_excursion` applies on CPU ({dict(LOOP_OPTIONS)}). Run time: the "
             f"best of 5 calls.\n",
             "| program | compile, XLA defaults | run | compile, fxjax's options | run |",
             "|---|---|---|---|---|"]
    lines += [f"| {n} | {c0:.2f} s | {r0 * 1e3:.2f} ms | {c1:.2f} s | {r1 * 1e3:.2f} ms |"
              for n, c0, r0, c1, r1 in rows]
    text = "\n".join(lines) + "\n"
    (pathlib.Path(__file__).parent / "results" / "compile_joint.md").write_text(text)
    print(text)


if __name__ == "__main__":
    if "--cache-pair" in sys.argv:
        cache_pair()
    elif "--joint" in sys.argv:
        joint_programs()
    else:
        main()
