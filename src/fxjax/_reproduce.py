"""The paper's Section 2 reproduced: Examples 1 and 2 with `first_excursion` and
`monte_carlo`, figures like Fig. 2/3 and a Table-1-like table of accuracy and timings."""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from . import examples as _examples
from ._first_excursion import first_excursion
from ._montecarlo import MonteCarloSolution, monte_carlo
from ._solution import FirstExcursionSolution
from .examples import Example

__all__ = ["ExampleReport", "reproduce", "run_example", "write_markdown"]

# Times at which the table reports P_hit (the figures use `num_times` points; these lie on
# the default grids of 11, 101 and 401 report times, which then need no extra points).
TABLE_TIMES = {"example1": (8.0, 16.0, 24.0, 32.0, 40.0),
               "example2": (20.0, 40.0, 60.0, 80.0, 100.0)}


def report_times(example: Example, num_times: int,
                 table_times: Sequence[float]) -> np.ndarray:
    """`num_times` evenly spaced times on `[t0, t1]`, plus any table time not among them."""
    ts = np.asarray(example.ts(num_times), dtype=np.float64)
    tol = 1e-9 * (example.t1 - example.t0)
    extra = [t for t in table_times if np.min(np.abs(ts - t)) > tol]
    return np.sort(np.concatenate([ts, np.asarray(extra, dtype=np.float64)]))


@dataclass
class ExampleReport:
    """Everything `reproduce` measured on one example (numpy / Python values)."""

    name: str
    example: Example
    ode: FirstExcursionSolution
    mc: MonteCarloSolution
    table_times: list[float]
    p_hit_ode: list[float]
    p_hit_mc: list[float]
    stderr: list[float]
    ode_seconds: float
    mc_seconds: float
    compile_seconds: float
    max_abs_diff: float = 0.0
    max_diff_over_se: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def mc_seconds_per_path(self) -> float:
        return self.mc_seconds / self.mc.num_paths

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "t0": self.example.t0,
            "t1": self.example.t1,
            "num_paths": self.mc.num_paths,
            "mc_dt": self.mc.dt,
            "mc_num_steps": self.mc.num_steps,
            "mc_crossing": self.mc.crossing,
            "table": [
                {"t": t, "p_hit_ode": po, "p_hit_mc": pm, "mc_stderr": se,
                 "difference": po - pm}
                for t, po, pm, se in zip(self.table_times, self.p_hit_ode, self.p_hit_mc,
                                         self.stderr)
            ],
            "max_abs_difference": self.max_abs_diff,
            "max_abs_difference_over_stderr": self.max_diff_over_se,
            "ode_solve_seconds": self.ode_seconds,
            "mc_seconds": self.mc_seconds,
            "mc_seconds_per_path": self.mc_seconds_per_path,
            "mc_over_ode_ratio": self.mc_seconds / self.ode_seconds,
            "ode_over_one_mc_path_ratio": self.ode_seconds / self.mc_seconds_per_path,
            "compile_seconds": self.compile_seconds,
            **self.extra,
        }


def _best_time(fn, repeats):
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - start)
    return best


def run_example(name: str, *, num_paths: int = 50_000, key: PRNGKeyArray | None = None,
                num_times: int = 401, num_trajectories: int = 100, dt: float | None = None,
                chunk_size: int = 8192, progress: bool = False,
                repeats: int = 5) -> ExampleReport:
    """Solves example `name` (`"example1"` or `"example2"`) both ways and times them.

    The ODE time is the best of `repeats` solves after compilation; the Monte Carlo time
    is one full run after a compiling warm-up run on one chunk (so neither includes
    compilation, which is reported separately as `compile_seconds`)."""
    ex = getattr(_examples, name)()
    key = jax.random.key(0) if key is None else key
    table_times = [t for t in TABLE_TIMES[name] if ex.t0 <= t <= ex.t1]
    ts = jnp.asarray(report_times(ex, num_times, table_times))

    def ode():
        return first_excursion(ex.system, ex.corridor, ex.t0, ex.t1, ts=ts)

    def mc(n, progress=False):
        return monte_carlo(ex.system, ex.corridor, ex.t0, ex.t1, ts=ts, num_paths=n, key=key,
                           dt=dt, chunk_size=chunk_size, num_trajectories=num_trajectories,
                           progress=progress)

    start = time.perf_counter()
    jax.block_until_ready(ode())
    jax.block_until_ready(mc(min(num_paths, chunk_size)).p_hit)
    compile_seconds = time.perf_counter() - start
    ode_seconds = _best_time(ode, repeats)
    start = time.perf_counter()
    mc_sol = mc(num_paths, progress)
    jax.block_until_ready(mc_sol.p_hit)
    mc_seconds = time.perf_counter() - start
    ode_sol = ode()

    ts_np = np.asarray(ts)
    rows = [int(np.argmin(np.abs(ts_np - t))) for t in table_times]
    p_ode = np.asarray(ode_sol.p_hit, float)
    p_mc = np.asarray(mc_sol.p_hit, float)
    se = np.asarray(mc_sol.stderr, float)
    diff = np.abs(p_ode - p_mc)
    over = np.where(se > 0, diff / np.where(se > 0, se, 1.0), 0.0)
    return ExampleReport(
        name=name, example=ex, ode=ode_sol, mc=mc_sol, table_times=table_times,
        p_hit_ode=[float(p_ode[i]) for i in rows], p_hit_mc=[float(p_mc[i]) for i in rows],
        stderr=[float(se[i]) for i in rows], ode_seconds=ode_seconds, mc_seconds=mc_seconds,
        compile_seconds=compile_seconds, max_abs_diff=float(diff.max()),
        max_diff_over_se=float(over.max()))


def write_markdown(reports: Sequence[ExampleReport], path: str | os.PathLike, *,
                   header: str = "") -> str:
    """A Table-1-like Markdown table (accuracy and timings) of `reports`; returns the text."""
    lines = [header] if header else []
    lines += ["| example | t | P_hit ODE | P_hit MC | MC std. error | ODE - MC | "
              "abs(ODE - MC) / SE |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for r in reports:
        for t, po, pm, se in zip(r.table_times, r.p_hit_ode, r.p_hit_mc, r.stderr):
            ratio = f"{abs(po - pm) / se:.2f}" if se > 0 else "-"
            lines.append(f"| {r.name} | {t:g} | {po:.5f} | {pm:.5f} | {se:.5f} | "
                         f"{po - pm:+.5f} | {ratio} |")
    lines += ["", "| example | MC paths | MC dt | max over t of abs(ODE - MC) | "
              "max abs(ODE - MC) / SE | ODE solve [s] | MC total [s] | MC per path [s] | "
              "MC / ODE | ODE / one MC path |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in reports:
        per = r.mc_seconds_per_path
        lines.append(
            f"| {r.name} | {r.mc.num_paths:,} | {r.mc.dt:.4g} | {r.max_abs_diff:.5f} | "
            f"{r.max_diff_over_se:.2f} | {r.ode_seconds:.4f} | {r.mc_seconds:.2f} | "
            f"{per:.3g} | {r.mc_seconds / r.ode_seconds:.0f} | {r.ode_seconds / per:.1f} |")
    text = "\n".join(lines) + "\n"
    with open(path, "w") as f:
        f.write(text)
    return text


def reproduce(out_dir: str | os.PathLike, *, num_paths: int = 50_000, seed: int = 0,
              num_times: int = 401, num_trajectories: int = 100, dt: float | None = None,
              chunk_size: int = 8192, progress: bool = False,
              names: Sequence[str] = ("example1", "example2"),
              repeats: int = 5) -> dict[str, Any]:
    """Runs the paper's examples and writes to `out_dir`: `<name>.png` (like Fig. 2/3),
    `table.md` (like Table 1, plus accuracy) and `results.json`. Returns the JSON data."""
    from ._plotting import plot_first_excursion

    os.makedirs(out_dir, exist_ok=True)
    key = jax.random.key(seed)
    reports = []
    for i, name in enumerate(names):
        report = run_example(name, num_paths=num_paths, key=jax.random.fold_in(key, i),
                             num_times=num_times, num_trajectories=num_trajectories, dt=dt,
                             chunk_size=chunk_size, progress=progress, repeats=repeats)
        fig = plot_first_excursion(report.example, report.ode, report.mc)
        fig.savefig(os.path.join(out_dir, f"{name}.png"), dpi=110)
        reports.append(report)
    dtype = str(reports[0].ode.p_hit.dtype) if reports else "?"
    device = jax.devices()[0]
    header = (f"fxjax reproduce: {num_paths:,} Monte Carlo paths, seed {seed}, {dtype}, "
              f"{device.platform} ({device.device_kind}, {os.cpu_count()} CPU cores), "
              f"jax {jax.__version__}.\n")
    write_markdown(reports, os.path.join(out_dir, "table.md"), header=header)
    data = {
        "num_paths": num_paths, "seed": seed, "dtype": dtype, "jax": jax.__version__,
        "platform": device.platform, "device_kind": device.device_kind,
        "cpu_count": os.cpu_count(), "machine": platform.machine(),
        "examples": [r.to_json() for r in reports],
    }
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(data, f, indent=2)
    return data
