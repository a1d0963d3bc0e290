"""Timing helpers: compile first, `block_until_ready`, alternate the contenders, take medians."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable

import jax


def _once(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - start


def compile_time(fn: Callable[[], object]) -> float:
    """Wall time of the first call (tracing + compilation + one run)."""
    return _once(fn)


def alternating(fns: dict[str, Callable[[], object]], *, repeats: int = 7,
                min_seconds: float = 0.05) -> dict[str, float]:
    """Median seconds per call of each function, measured in alternation so that machine noise
    hits all contenders alike. Each must already be compiled (call it once first)."""
    numbers = {}
    for name, fn in fns.items():
        jax.block_until_ready(fn())
        t = max(_once(fn), 1e-7)
        numbers[name] = max(1, int(min_seconds / t))
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            n = numbers[name]
            start = time.perf_counter()
            for _ in range(n):
                out = fn()
            jax.block_until_ready(out)
            samples[name].append((time.perf_counter() - start) / n)
    return {name: statistics.median(v) for name, v in samples.items()}


def machine() -> dict[str, object]:
    """CPU model, core count, versions."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import diffrax
    import equinox
    import jaxlib

    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "diffrax": diffrax.__version__,
        "equinox": equinox.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
    }
