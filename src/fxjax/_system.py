"""The plant `dx = A(t) x dt + G(t) dw`, `y = C x` (paper, Section 2.1)."""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._linalg import MAX_SQUARINGS, array_namespace, expm, is_concrete, scaled_expm_fractions


class AbstractTimeFunction(eqx.Module):
    """A matrix- or scalar-valued function of time, held as a pytree.

    Subclasses implement `__call__(t)`. Array-valued parameters of a subclass are pytree
    leaves, so they can be differentiated, vmapped and jit-compiled like any other input.
    """

    @abc.abstractmethod
    def __call__(self, t: Float[ArrayLike, ""]) -> Array:
        """The value at time `t`."""


class Constant(AbstractTimeFunction):
    """A value that does not depend on time (what `LinearSystem` makes of an array).

    **Arguments:**

    - `value`: the array returned at every `t`.
    """

    value: Array

    def __call__(self, t: Float[ArrayLike, ""]) -> Array:
        return self.value


class FunctionOfTime(AbstractTimeFunction):
    """Wraps a user callable `t -> value` (what `LinearSystem` makes of a plain function).

    **Arguments:**

    - `fn`: the callable.

    Arrays captured by the callable's closure are constants to JAX transforms: to
    differentiate or vmap with respect to them, write the function as an `eqx.Module`
    (its fields are then leaves), e.g. `fxjax.examples.MassVaryingOscillator`.
    """

    fn: Callable  # t -> array

    def __call__(self, t: Float[ArrayLike, ""]) -> Array:
        return self.fn(t)


def as_time_function(value, *, name: str) -> AbstractTimeFunction | Callable:
    """Arrays become `Constant`; `eqx.Module` callables stay as they are (their fields are
    leaves); other callables are wrapped in `FunctionOfTime`. Never guessed from rank."""
    if isinstance(value, AbstractTimeFunction):
        return value
    if isinstance(value, eqx.Module) and callable(value):
        return value
    if callable(value) and not isinstance(value, (jax.Array, np.ndarray)):
        return FunctionOfTime(value)
    try:
        arr = jnp.asarray(value)
    except TypeError as e:
        raise TypeError(
            f"`{name}` must be an array or a callable `t -> array`, got {value!r}") from e
    if not jnp.issubdtype(arr.dtype, jnp.inexact):
        arr = arr.astype(jnp.result_type(float))
    return Constant(arr)


def is_time_invariant(fn) -> bool:
    """True when `fn` is a `Constant` (known not to depend on time)."""
    return isinstance(fn, Constant)


class LinearSystem(eqx.Module):
    """The plant `dx = (A(t) x + b(t)) dt + G(t) dw`, `y = C x` with `C G = 0` (paper,
    Section 2.1, with a known drift `b`).

    **Arguments:**

    - `A`: `(q, q)` array, or a callable `t -> (q, q)`.
    - `G`: `(q, m)` array, or a callable `t -> (q, m)`; `w` is a unit Wiener process.
    - `C`: `(q,)` output row, or `(2, q)` for a two-channel output `y ∈ R²` (tracked
      against a region, `fxjax.ConvexPolygon`). The method requires `C G(t) = 0` for all `t`
      (no direct feed-through of noise to the output), checked per row.
    - `drift`: `None` (the paper's zero-mean plant), a `(q,)` array or a callable
      `t -> (q,)`: a deterministic input (a current, a cross-wind, a feed-forward command).
      The state mean then follows `m' = A m + b`, the output mean is `m_y = C m`, and the
      first-excursion problem is the zero-mean one with walls `d(t) - m_y(t)`; `Σ` does not
      change.

    Arrays are wrapped in `Constant`, so the code always calls `system.A(t)`. A callable that
    is an `eqx.Module` keeps its array fields as differentiable leaves.

    **Raises:** `ValueError` for shapes that do not match `C`, NaN/inf in a constant `A` or `G`,
    or a constant `G` with `C G ≠ 0`; time-varying `A`, `G` are checked inside the solves.
    """

    A: Callable
    G: Callable
    C: Float[Array, " q"] | Float[Array, "2 q"]
    drift: Callable | None

    def __init__(
        self,
        A: Float[ArrayLike, "q q"] | Callable[[Float[Array, ""]], Float[Array, "q q"]],
        G: Float[ArrayLike, "q m"] | Callable[[Float[Array, ""]], Float[Array, "q m"]],
        C: Float[ArrayLike, " q"] | Float[ArrayLike, "1 q"] | Float[ArrayLike, "2 q"],
        *,
        drift: Float[ArrayLike, " q"] | Callable[[Float[Array, ""]], Float[Array, " q"]]
        | None = None,
    ):
        self.A = as_time_function(A, name="A")
        self.G = as_time_function(G, name="G")
        self.drift = None if drift is None else as_time_function(drift, name="drift")
        C = jnp.asarray(C)
        if not jnp.issubdtype(C.dtype, jnp.inexact):
            C = C.astype(jnp.result_type(float))
        if C.ndim == 2 and C.shape[0] == 1:
            C = C[0]
        self.C = C

    def __check_init__(self):
        if not (self.C.ndim == 1 or (self.C.ndim == 2 and self.C.shape[0] == 2)):
            raise ValueError(f"`C` must be a (q,) row or a (2, q) two-channel output, got "
                             f"shape {self.C.shape}")
        q = self.C.shape[-1]
        a_shape = jax.eval_shape(self.A, 0.0).shape
        g_shape = jax.eval_shape(self.G, 0.0).shape
        if a_shape != (q, q):
            raise ValueError(f"`A(t)` must have shape ({q}, {q}) to match `C` of shape ({q},), "
                             f"got {a_shape}")
        if len(g_shape) != 2 or g_shape[0] != q:
            raise ValueError(f"`G(t)` must have shape ({q}, m), got {g_shape}")
        if self.drift is not None:
            b_shape = jax.eval_shape(self.drift, 0.0).shape
            if b_shape != (q,):
                raise ValueError(f"`drift` (b(t)) must have shape ({q},) to match `C`, got "
                                 f"{b_shape}")
        # Eager checks for constant, concrete matrices; everything else is checked
        # inside the solve with `eqx.error_if`.
        for name, fn in (("A", self.A), ("G", self.G), ("drift", self.drift)):
            if isinstance(fn, Constant) and is_concrete(fn.value):
                if not np.all(np.isfinite(np.asarray(fn.value))):
                    raise ValueError(f"`{name}` contains NaN or inf")
        if (is_time_invariant(self.G) and is_concrete(self.G.value)
                and is_concrete(self.C)):
            cg = np.asarray(self.C) @ np.asarray(self.G.value)  # (m,) or per row (2, m)
            scale = (np.linalg.norm(np.asarray(self.C), axis=-1, keepdims=True)
                     * np.linalg.norm(np.asarray(self.G.value)))
            if np.any(np.abs(cg) > cg_tolerance(self.C.dtype) * np.maximum(scale, 1e-300)):
                raise ValueError(
                    "the method needs `C @ G = 0` (noise must not act on the output directly), "
                    f"got C @ G = {cg}"
                )

    @property
    def num_states(self) -> int:
        return self.C.shape[-1]

    @property
    def num_outputs(self) -> int:
        """1 for a scalar output `C (q,)`, 2 for a two-channel output `C (2, q)`."""
        return 1 if self.C.ndim == 1 else self.C.shape[0]

    @property
    def time_invariant(self) -> bool:
        """Whether `A` and `G` are constants (enables closed-form covariances)."""
        return is_time_invariant(self.A) and is_time_invariant(self.G)

    @property
    def has_drift(self) -> bool:
        """Whether a drift `b(t)` was given (the mean may then be nonzero)."""
        return self.drift is not None

    def drift_at(self, t: Float[ArrayLike, ""]) -> Float[Array, " q"]:
        """`b(t)`, zeros without a drift."""
        if self.drift is None:
            return jnp.zeros(self.num_states, self.C.dtype)
        return self.drift(t)

    def output_moments(self, t: Float[ArrayLike, ""], cov: Float[Array, "q q"]
                       ) -> tuple[Float[Array, ""], Float[Array, ""], Float[Array, ""]]:
        """`(Σ_y, Σ_ρ, Σ_ẏ)` at time `t` (paper, Table 2): `CΣCᵀ`, `CΣAᵀCᵀ`, `CAΣAᵀCᵀ`."""
        return output_moments(self.A(t), self.C, cov)


def output_moments(A, C, cov):
    """`(Σ_y, Σ_ρ, Σ_ẏ)` from `A (q, q)`, `C (q,)`, `Σ (q, q)` (paper, Eq. 6 and Table 2)."""
    # One contraction of `Σ` with the three outer products of the rows `C`, `CA`: vectorised
    # over many covariances (the quadrature engine's nodes) it is one `(nodes, q²) × (q², 3)`
    # matmul, and its transpose in reverse mode another, so the elementwise hazard on either
    # side never fuses into a loop over the `q²` entries of `Σ` (which would evaluate it `q²`
    # times over).
    CA = C @ A
    weights = jnp.stack([jnp.outer(C, C), jnp.outer(C, CA), jnp.outer(CA, CA)])
    moments = jnp.tensordot(weights, cov, axes=2)  # Eq. (6) and Table 2
    return moments[0], moments[1], moments[2]


def cg_tolerance(dtype) -> float:
    """Relative tolerance on `|C G| / (|C| |G|)` for the `C G = 0` check."""
    return float(1e3 * jnp.finfo(dtype).eps)


def covariance_rhs(A, G, cov):
    """`Σ' = AΣ + ΣAᵀ + GGᵀ` (paper, Section 2.1), symmetric by construction."""
    AS = A @ cov
    GG = G @ G.T
    return AS + AS.T + 0.5 * (GG + GG.T)


def van_loan(A, G, h):
    """`(Φ, Q)` of a constant plant over a time `h`: `Φ = e^{Ah}` and
    `Q = ∫₀^h e^{As} G Gᵀ e^{Aᵀs} ds` (the covariance gained from zero), from one block
    exponential `expm([[-A, GGᵀ], [0, Aᵀ]] h)` (Van Loan 1978). `Q` is symmetrised.
    The exponential is matmul-only (`fxjax._linalg.expm`): safe under `vmap`."""
    q = A.shape[0]
    GG = G @ G.T
    block = jnp.block([[-A, 0.5 * (GG + GG.T)], [jnp.zeros_like(A), A.T]]) * h
    E = expm(block)
    Phi = E[q:, q:].T
    Q = Phi @ E[:q, q:]
    return Phi, 0.5 * (Q + Q.T)


def mean_rhs(A, b, mean):
    """`m' = A m + b`, the state mean of `dx = (A x + b) dt + G dw`."""
    return A @ mean + b


def van_loan_fractions(A, G, h, fractions):
    """`(Φ(f_i h), Q(f_i h))`, `(m, q, q)` each, for static `fractions f_i ∈ [0, 1]`: Van
    Loan's block exponential (as in `van_loan`) at every `f_i h 2^-s` from one set of powers
    of the block (`fxjax._linalg.scaled_expm_fractions`), then `s` doublings
    (`double_van_loan`) where the block's norm needs them. The doublings work on `(Φ, Q)`,
    not on the block: no `e^{-Aτ}` grows, and the matrices are `q × q`.

    For the quadrature engine's panels the norm is small (a panel resolves the hazard, so it
    is short against the plant's time scales) and `s` is 0: traced, the doublings sit behind
    one `lax.cond` that then skips them; with NumPy inputs (`array_namespace`) `s` is a
    number and exactly `s` doublings run."""
    xp = array_namespace(A, G, h)
    q = A.shape[0]
    GG = G @ G.T
    block = xp.block([[-A, 0.5 * (GG + GG.T)], [xp.zeros_like(A), A.T]]) * h
    E, s, too_large = scaled_expm_fractions(block, fractions)
    Phi = E[:, q:, q:].swapaxes(-1, -2)
    Q = Phi @ E[:, :q, q:]
    Q = 0.5 * (Q + Q.swapaxes(-1, -2))
    if xp is np:
        for _ in range(s):
            Phi, Q = double_van_loan(Phi, Q)
        if too_large:
            Phi, Q = np.full_like(Phi, np.nan), np.full_like(Q, np.nan)
        return Phi, Q

    def doublings(pq):
        # One doubling per step of a fixed-length scan (reverse mode needs a fixed trip
        # count), each behind a `lax.cond` so that only `s` of them run.
        def one(pq, i):
            return jax.lax.cond(i < s, lambda pq: double_van_loan(*pq), lambda pq: pq, pq), None

        return jax.lax.scan(one, pq, jnp.arange(MAX_SQUARINGS))[0]

    Phi, Q = jax.lax.cond(s > 0, doublings, lambda pq: pq, (Phi, Q))
    return jnp.where(too_large, jnp.nan, Phi), jnp.where(too_large, jnp.nan, Q)


def double_van_loan(Phi, Q):
    """`(Φ(2τ), Q(2τ))` from `(Φ(τ), Q(τ))` (any leading batch axes; NumPy or JAX): `Φ²`
    and `Q + Φ Q Φᵀ`, the covariance gained over `τ` and then carried over another `τ`."""
    Q = Q + Phi @ Q @ Phi.swapaxes(-1, -2)
    return Phi @ Phi, 0.5 * (Q + Q.swapaxes(-1, -2))


def system_values_checked(system: LinearSystem) -> bool:
    """Whether `LinearSystem`'s own checks already saw every value: constant, concrete `A`,
    `G`, `C` (and drift), checked for NaN/inf and `C G = 0` when it was built. The engines
    then skip `system_value_checks` inside jit."""
    fns = [system.A, system.G] + ([] if system.drift is None else [system.drift])
    return (all(isinstance(fn, Constant) and is_concrete(fn.value) for fn in fns)
            and is_concrete(system.C))


def system_value_checks(system: LinearSystem, ts: Float[Array, " samples"]) -> list:
    """Value checks at the sample times `ts` (at one time for a constant plant), as
    `(ok, message)` pairs for `fxjax._validation.require_all`: finite `A`, `G`, drift and
    `C G = 0`."""
    if system.time_invariant and (system.drift is None or is_time_invariant(system.drift)):
        ts = ts[:1]
    A = jax.vmap(system.A)(ts)
    G = jax.vmap(system.G)(ts)
    A = jnp.broadcast_to(A, (ts.shape[0],) + A.shape[-2:])
    G = jnp.broadcast_to(G, (ts.shape[0],) + G.shape[-2:])
    checks = [(jnp.all(jnp.isfinite(A)), "`A(t)` contains NaN or inf"),
              (jnp.all(jnp.isfinite(G)), "`G(t)` contains NaN or inf")]
    if system.drift is not None:
        b = jax.vmap(system.drift)(ts)
        checks.append((jnp.all(jnp.isfinite(b)), "`drift` (b(t)) contains NaN or inf"))
    C = jnp.atleast_2d(system.C)  # one row per output channel, each checked on its own
    cg = jnp.einsum("rq,tqm->trm", C, G)
    scale = jnp.linalg.norm(C, axis=-1)[None, :] * jnp.linalg.norm(G, axis=(1, 2))[:, None]
    bad = jnp.any(jnp.abs(cg) > cg_tolerance(cg.dtype) * scale[:, :, None])
    checks.append((~bad, "the method needs `C @ G(t) = 0` at every time (noise must not act "
                         "on the output directly); it fails at some sampled time"))
    return checks
