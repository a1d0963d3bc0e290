"""The front door of every engine: one place for input checks (both tiers), the working dtype
and the dtype-aware default tolerances.

- Trace-time checks (`make_problem`): types, shapes and, where values are concrete, their
  values, raising `TypeError` / `ValueError` with a message that says what to fix.
- Traced checks (`check_problem`, inside jit): the same conditions on traced values, with
  `eqx.error_if`, attached to the arrays the solve goes on to use, so that their message comes
  before any the solver itself would raise on the same bad values.

`require` is the one helper behind both tiers; the joint solve, the batched solve, Monte
Carlo and `risk_cost` all use it, so every message is written once. Options are checked by
one helper per kind: `check_choice` (string options), `check_int` (integer options) and
`check_key` (PRNG keys).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._corridor import Corridor
from ._linalg import is_concrete, is_positive_semidefinite
from ._system import LinearSystem, system_value_checks, system_values_checked

# Times sampled (with the report times) to check time-varying plants and walls inside jit.
NUM_CHECK_SAMPLES = 17


def require(x, ok, message: str, *, error: type[Exception] = ValueError):
    """Check `ok` about `x`: raise `error(message)` now when `ok` is concrete, else attach an
    `eqx.error_if` to `x` (returned). The one helper behind both tiers of checks."""
    if is_concrete(ok):
        if not bool(np.all(np.asarray(ok))):
            raise error(message)
        return x
    return eqx.error_if(x, ~jnp.all(ok), message)


def _traced_checks(checks) -> list:
    """The traced `(ok, message)` of `checks`, each `ok` reduced to a scalar; the concrete
    ones are done here (a failure raises `ValueError`, in order)."""
    traced = []
    for ok, message in checks:
        if is_concrete(ok):
            if not bool(np.all(np.asarray(ok))):
                raise ValueError(message)
        else:
            traced.append((jnp.all(ok), message))
    return traced


def all_hold(checks):
    """`checks` (`(ok, message)` pairs) without a runtime error: concrete failures raise
    now; the traced conditions come back as one boolean scalar (`None` if there are none),
    for a result code (`throw=False`: the compiled program then carries no host callback)."""
    traced = _traced_checks(checks)
    if not traced:
        return None
    return jnp.all(jnp.stack([ok for ok, _ in traced]))


def both_hold(a, b):
    """The conjunction of two optional conditions (`None`: nothing to check)."""
    if a is None:
        return b
    return a if b is None else a & b


def require_all(x, checks):
    """`require` for a list of `(ok, message)`: concrete failures raise `ValueError` now, in
    order; the traced ones become one `eqx.branched_error_if` on `x` (returned) that reports
    the first failing message. One runtime check instead of one per condition: each is a
    conditional in the compiled program, a synchronisation point that costs about a
    microsecond even when it passes."""
    traced = _traced_checks(checks)
    if not traced:
        return x
    oks = jnp.stack([ok for ok, _ in traced])
    first_failure = jnp.argmin(oks.astype(jnp.int32))
    return eqx.branched_error_if(x, ~jnp.all(oks), first_failure, [m for _, m in traced])


def check_choice(name: str, value: object, choices: Sequence[str]) -> str:
    """`value` if it is one of the string options `choices`, else a `ValueError` that lists
    them (the one check of every string option: `engine`, `covariance`, `crossing`, ...)."""
    if not isinstance(value, str) or value not in choices:
        options = ", ".join(repr(c) for c in choices)
        raise ValueError(f"`{name}` must be one of {options}; got {value!r}")
    return value


def check_int(name: str, value: object, *, minimum: int = 1) -> int:
    """`value` as an `int` if it is an integer (Python or numpy, not a bool) of at least
    `minimum`: else a `TypeError` (not an integer) or a `ValueError` (too small) that says
    what to pass (the one check of every integer option: `num_paths`, `chunk_size`, ...)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"`{name}` must be an int (at least {minimum}), got {value!r}")
    if value < minimum:
        raise ValueError(f"`{name}` must be at least {minimum}, got {value}")
    return int(value)


def check_key(key: object, name: str = "key") -> Array:
    """`key` if it is one JAX PRNG key: a typed key (`jax.random.key(0)`, shape `()`) or a
    legacy `uint32` key of shape `(2,)` (`jax.random.PRNGKey(0)`); else a `TypeError`
    (`ValueError` for a batch of typed keys) that says how to make one."""
    if isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"`{name}` must be a single PRNG key, got shape {key.shape}; "
                             f"pass one key, e.g. `jax.random.key(0)`")
        return key
    arr = jnp.asarray(key) if isinstance(key, (jax.Array, np.ndarray)) else None
    if arr is None or arr.dtype != jnp.uint32 or arr.shape != (2,):
        raise TypeError(f"`{name}` must be a JAX PRNG key, e.g. `jax.random.key(0)`, got "
                        f"{key!r}")
    return arr


def working_dtype(system: LinearSystem, cov0=None):
    """The working dtype: that of the system's array leaves (and `cov0`), never a guess and
    never widened by fxjax (float64 only where the user enabled it)."""
    leaves = [x for x in jax.tree_util.tree_leaves(system) if eqx.is_array(x)]
    dtypes = [x.dtype for x in leaves if jnp.issubdtype(x.dtype, jnp.inexact)]
    if cov0 is not None and hasattr(cov0, "dtype"):
        dtypes.append(cov0.dtype)
    dtype = jnp.result_type(*dtypes) if dtypes else jnp.result_type(float)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return dtype


def _as_array(x, dtype):
    """Python and numpy inputs stay numpy (cheap; the jitted solve takes them as arrays),
    JAX arrays and tracers stay JAX. A concrete JAX array already in `dtype` is returned as
    it is: inside a trace `jnp.asarray` would stage it, and a constant (e.g. report times
    closed over by a jitted function) would then look traced to the checks and to
    `_constant_base_grid`."""
    if isinstance(x, jax.Array) and is_concrete(x) and x.dtype == dtype:
        return x
    if isinstance(x, jax.Array) or not is_concrete(x):
        return jnp.asarray(x, dtype)
    return np.asarray(x, dtype)


def default_tolerances(dtype, rtol=None, atol=None, *, kind: str = "joint"):
    """`(rtol, atol)` of an adaptive solve in `dtype`.

    - `kind="joint"` (Σ and the cumulative hazard): 1e-7, 1e-10 in float64 (P_hit to ~1e-8 on
      the paper's examples), 1e-5, 1e-8 in float32 (tighter than float32 resolves only costs
      steps).
    - `kind="covariance"` (the batched engine's shared Σ, interpolated at every node):
      1e-10, 1e-14 in float64, 1e-6, 1e-9 in float32.
    - `kind="p_hit"` (the quadrature engine's target for its estimate of the error of
      `P_hit`: `atol + rtol · P_hit`): the joint engine's defaults.
    """
    single = jnp.finfo(dtype).bits <= 32
    defaults = {"joint": ((1e-7, 1e-10), (1e-5, 1e-8)),
                "covariance": ((1e-10, 1e-14), (1e-6, 1e-9))}[
                    "joint" if kind == "p_hit" else kind]
    default_rtol, default_atol = defaults[1] if single else defaults[0]
    return (default_rtol if rtol is None else rtol, default_atol if atol is None else atol)


class Problem(eqx.Module):
    """A first-excursion problem that has passed the trace-time checks: the plant, the
    corridor (or `None` for the batched engine, whose corridors come per candidate), the
    horizon `[t0, t1]`, the report times, `Σ(t0)` and the initial mean `m(t0)` (`None`:
    zero), all in the working dtype."""

    system: LinearSystem
    corridor: Corridor | None
    # numpy arrays where the inputs were Python/numpy values (cheap to check), which become JAX
    # arrays inside the jitted engines.
    t0: Float[Array, ""]
    t1: Float[Array, ""]
    ts: Float[Array, " times"]
    cov0: Float[Array, "q q"]
    mean0: Float[Array, " q"] | None = None
    # The groups of value checks `make_problem` already did on concrete values ("times",
    # "cov0", "mean0", "system"): `check_problem` does not repeat them inside jit.
    checked: frozenset[str] = eqx.field(static=True, default=frozenset())
    # `throw=False`: the traced checks give `valid` (a boolean scalar, for the solution's
    # result code) instead of runtime errors, so the compiled program has no host callback.
    throw: bool = eqx.field(static=True, default=True)
    valid: Array | None = None

    @property
    def dtype(self):
        return self.cov0.dtype

    @property
    def has_mean(self) -> bool:
        """Whether the state mean can be nonzero (a drift or a `mean0`): static, so that the
        engines skip the mean entirely for the paper's zero-mean problems."""
        return self.system.has_drift or self.mean0 is not None

    def mean_at_start(self) -> Float[Array, " q"]:
        """`m(t0)`: `mean0`, zeros without one."""
        if self.mean0 is None:
            return jnp.zeros(self.system.num_states, self.dtype)
        return self.mean0

    def replace(self, **changes) -> Problem:
        """A copy with some fields replaced (the checked arrays of `check_problem`, a corridor
        with its times cast to the dtype)."""
        return dataclasses.replace(self, **changes)


def check_types(system, corridor=None):
    if not isinstance(system, LinearSystem):
        raise TypeError(f"`system` must be a fxjax.LinearSystem, got {type(system).__name__}")
    if corridor is not None and not isinstance(corridor, Corridor):
        raise TypeError(f"`corridor` must be a fxjax.Corridor, got {type(corridor).__name__}")
    if corridor is not None and system.C.ndim != 1:  # a corridor bounds a scalar output
        raise ValueError("`C` of shape (2, q) is a two-channel output: track it against a region "
                         "(fxjax.ConvexPolygon, fxjax.PiecewiseRegion), not a corridor")


def make_problem(system, corridor, t0, t1, ts, cov0, mean0=None) -> Problem:
    """Trace-time validation and conversion shared by every engine (`corridor=None` for the
    batched engine, which checks each candidate's corridor with `check_corridor`). `mean0`
    (`m(t0)`, `(q,)`) stays `None` when not given: the zero-mean problem."""
    check_types(system, corridor)
    dtype = working_dtype(system, cov0)
    q = system.num_states
    t0 = _as_array(t0, dtype)
    t1 = _as_array(t1, dtype)
    if t0.ndim != 0 or t1.ndim != 0:
        raise ValueError("`t0` and `t1` must be scalars")
    if ts is None:
        raise TypeError("`ts` (the times at which to report P_hit) is required")
    ts = _as_array(ts, dtype)
    if ts.ndim == 0:
        ts = ts[None]
    if ts.ndim != 1 or ts.shape[0] == 0:
        raise ValueError(f"`ts` must be a non-empty 1-D array of times, got shape {ts.shape}")
    checked = set()
    if is_concrete(t0, t1, ts):
        checked.add("times")
        # One host transfer for all the concrete checks.
        t0_, t1_ = float(np.asarray(t0)), float(np.asarray(t1))
        ts_np = np.asarray(ts)
        if not (np.isfinite(t0_) and np.isfinite(t1_)):
            raise ValueError("`t0` and `t1` must be finite")
        if t1_ <= t0_:
            raise ValueError(f"need t1 > t0, got t0 = {t0_}, t1 = {t1_}")
        if np.any(np.diff(ts_np) < 0):
            raise ValueError("`ts` must be non-decreasing")
        if ts_np[0] < t0_ or ts_np[-1] > t1_:
            raise ValueError(f"`ts` must lie in [t0, t1] = [{t0_}, {t1_}]")
        if corridor is not None and corridor.t_on is not None and is_concrete(corridor.t_on):
            t_on = float(np.asarray(corridor.t_on))
            if not t0_ <= t_on <= t1_:
                raise ValueError(f"`t_on` = {t_on} must lie in [t0, t1]")
    if cov0 is None:
        cov0 = np.zeros((q, q), dtype)
        checked.add("cov0")
    else:
        cov0 = _as_array(cov0, dtype)
        if cov0.shape != (q, q):
            raise ValueError(f"`cov0` must have shape ({q}, {q}), got {cov0.shape}")
        if is_concrete(cov0):
            checked.add("cov0")
            c = np.asarray(cov0, dtype=np.float64)
            if not np.all(np.isfinite(c)):
                raise ValueError("`cov0` contains NaN or inf")
            scale = max(np.abs(c).max(), 1e-300)
            if np.abs(c - c.T).max() > 1e-6 * scale:
                raise ValueError("`cov0` must be symmetric")
            if np.linalg.eigvalsh(0.5 * (c + c.T)).min() < -1e-8 * scale:
                raise ValueError("`cov0` must be positive semi-definite")
    if mean0 is not None:
        mean0 = _as_array(mean0, dtype)
        if mean0.shape != (q,):
            raise ValueError(f"`mean0` (the initial state mean) must have shape ({q},), got "
                             f"{mean0.shape}")
        if is_concrete(mean0):
            checked.add("mean0")
            require(mean0, np.isfinite(np.asarray(mean0)), "`mean0` contains NaN or inf")
    if system_values_checked(system):
        checked.add("system")
    return Problem(system, corridor, t0, t1, ts, cov0, mean0,  # pyright: ignore[reportArgumentType]
                   frozenset(checked))


def check_samples(problem: Problem) -> Float[Array, " samples"]:
    """The times at which time-varying plants and walls are checked inside jit."""
    return jnp.concatenate([jnp.linspace(problem.t0, problem.t1, NUM_CHECK_SAMPLES,
                                         dtype=problem.dtype), problem.ts])


def corridor_checks(corridor: Corridor, samples, t0, t1, walls=None) -> list:
    """The value checks of a corridor at the sample times, as `(ok, message)` pairs (`walls`:
    `corridor.walls_at` at the samples, where the caller has them)."""
    if walls is None:
        walls = jax.vmap(corridor.walls_at)(samples)
    checks = [
        (~jnp.any(walls.lower >= walls.upper),
         "the corridor needs d_L(t) < d_U(t) while it is on; it fails at some sampled time"),
        (~jnp.any(jnp.isnan(walls.lower) | jnp.isnan(walls.upper)),
         "a wall is NaN at some sampled time"),
    ]
    if corridor.t_on is not None:
        checks.append(((corridor.t_on >= t0) & (corridor.t_on <= t1),
                       "`t_on` must lie in [t0, t1]"))
    return checks


def check_corridor(corridor: Corridor, samples, t0, t1, token, *, throw: bool = True,
                   walls=None):
    """`(token, valid)`: the traced checks of a corridor, one `eqx.branched_error_if`
    attached to `token` (`valid` is `None`), or with `throw=False` no runtime error and
    `valid` the boolean scalar that they hold (`None` if nothing is traced). `walls`: the
    walls at the samples, where the caller has them."""
    checks = corridor_checks(corridor, samples, t0, t1, walls)
    if throw:
        return require_all(token, checks), None
    return token, all_hold(checks)


def check_problem(problem: Problem) -> Problem:
    """The traced checks of a problem, inside jit, as one `eqx.branched_error_if` (see
    `require_all`) attached to `t1`, `ts`, `cov0` and `mean0`: use the returned problem. The groups
    `make_problem` already checked on concrete values (`problem.checked`) are skipped; the
    corridor, whose walls are usually traced (the parameters being optimised), is always
    checked, at `NUM_CHECK_SAMPLES` times and the report times."""
    t0, t1, ts, cov0 = problem.t0, problem.t1, problem.ts, problem.cov0
    dtype = problem.dtype
    done = problem.checked
    checks = []
    if "times" not in done:
        checks += [(t1 > t0, "need t1 > t0"),
                   (~(jnp.any(jnp.diff(ts) < 0) | (ts[0] < t0) | (ts[-1] > t1)),
                    "`ts` must be non-decreasing and lie in [t0, t1]")]
    if "cov0" not in done:
        scale = jnp.maximum(jnp.max(jnp.abs(cov0)), jnp.finfo(dtype).tiny)
        checks += [(jnp.all(jnp.isfinite(cov0)), "`cov0` contains NaN or inf"),
                   (jnp.max(jnp.abs(cov0 - cov0.T)) <= 1e-6 * scale, "`cov0` must be symmetric"),
                   (is_positive_semidefinite(cov0), "`cov0` must be positive semi-definite")]
    if problem.mean0 is not None and "mean0" not in done:
        checks.append((jnp.all(jnp.isfinite(problem.mean0)), "`mean0` contains NaN or inf"))
    samples = None
    if "system" not in done or problem.corridor is not None:
        samples = check_samples(problem)
    if "system" not in done:
        assert samples is not None
        checks += system_value_checks(problem.system, samples)
    if problem.corridor is not None:
        checks += corridor_checks(problem.corridor, samples, t0, t1)
    if not problem.throw:
        return problem.replace(valid=both_hold(problem.valid, all_hold(checks)))
    t1, ts, cov0, mean0 = require_all((t1, ts, cov0, problem.mean0), checks)
    return problem.replace(t1=t1, ts=ts, cov0=cov0, mean0=mean0)
