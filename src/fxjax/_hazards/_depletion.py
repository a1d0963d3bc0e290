"""`"depletion"`: `"lookback"` times the factor by which the survivors' depleted envelope
lowers it (`DepletionHazard`), from a Markov chain of envelope samples (Rician transitions,
killed at the walls) over the last 20 periods; and `"auto"` (`AutoHazard`), the recommended
method, which is `"depletion"`. No empirical constant. See `docs/low_damping.md`."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import i0e
from jaxtyping import Array, Float

from .._corridor import WallState
from .._linalg import expm
from .._spectral import SpectralMoments, stationary_covariance
from .._system import LinearSystem
from .._validation import check_int
from ._base import AbstractKinkedHazard, HazardInputs
from ._common import TimeVaryingPlant, backward_transition
from ._lookback import LookbackConstants, LookbackHazard


def _coherence(A, G, C, moments: SpectralMoments, tau, num_samples: int):
    """`(ρ, σ²)`: the one-step coherence of the envelope chain and `σ² = E|z|²/2` (the
    Rayleigh scale of the envelope `|z|`) of the analytic signal `z = y + iŷ` of the
    stationary plant, for samples `τ` apart.

    The exact coherences `γ_k = |E[z(t) z̄(t-kτ)]| / E|z|²` over the window (`k = 1…m`) are
    not a geometric sequence for several modes (their phases drift apart and realign, their
    decay rates differ); the chain's `ρ^k` is. `γ_k²` is the correlation of the squared
    envelope `|z|²` at lag `kτ` (exact for a circular complex Gaussian `z`), `ρ^{2k}` the
    chain's, so `ρ` is taken such that the two have the same sum over the window,
    `Σ_k ρ^{2k} = Σ_k γ_k²` (the squared envelope's memory over the window; the integral
    time scale matched, as in fitting an AR(1) model). One lightly damped mode: `γ_k ≈ γ_1^k`,
    so `ρ ≈ γ_1 ≈ e^{-ζωτ}`. Differentiable: the root by bisection, then one Newton step
    (the implicit-function gradient)."""
    dtype = A.dtype
    cov = stationary_covariance(A, G)
    ell = moments.quadrature
    Phi = expm(A * tau)
    power = C @ cov @ C + ell @ cov @ ell  # E|z|²
    R, total = cov, jnp.zeros((), dtype)
    for _ in range(num_samples):
        R = Phi @ R  # Cov(x(t), x(t - kτ))
        re = C @ R @ C + ell @ R @ ell
        im = ell @ R @ C - C @ R @ ell
        total = total + (re * re + im * im)
    ok = power > jnp.finfo(dtype).tiny
    power_s = jnp.where(ok, power, 1.0)
    x_max = (1.0 - 1e-6) ** 2
    ks = jnp.arange(1, num_samples + 1, dtype=dtype)
    target = jnp.clip(jnp.where(ok, total / (power_s * power_s), 0.0), 0.0,
                      jnp.sum(x_max**ks))

    def f(x):  # Σ_k x^k, x = ρ²
        return jnp.sum(x ** ks)

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        below = f(mid) < target
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 60, bisect, (jnp.zeros((), dtype), jnp.asarray(x_max, dtype)))
    x0 = jax.lax.stop_gradient(0.5 * (lo + hi))
    df = jnp.sum(ks * x0 ** (ks - 1.0))
    x = jnp.clip(x0 - (f(x0) - target) / df, 0.0, x_max)
    rho = jnp.sqrt(jnp.maximum(x, jnp.finfo(dtype).tiny))
    return rho, 0.5 * power


def _cell_edges(num_cells: int, span: float, dtype):
    return jnp.asarray(np.linspace(0.0, span, num_cells + 1), dtype)


def _rician_kernel(rho, edges):
    """`K[i, j] = P(a' ∈ cell j | a = mid_i)` of the envelope of a circular complex Gaussian
    Markov signal one step on (`z' = ρ e^{iθ} z + √(1-ρ²) ξ`, unit scale): the Rice
    density `a'/v exp(-(a'² + ρ²a²)/2v) I₀(ρ a a'/v)`, `v = 1 - ρ²`, at the cell
    midpoints, times the cell width, rows normalised."""
    x = 0.5 * (edges[1:] + edges[:-1])
    width = edges[1:] - edges[:-1]
    v = jnp.maximum(1.0 - rho * rho, 1e-6)
    xi, xj = x[:, None], x[None, :]
    K = (xj / v) * jnp.exp(-0.5 * (xj - rho * xi) ** 2 / v) * i0e(rho * xi * xj / v) * width
    return K / jnp.sum(K, axis=1, keepdims=True)


def _rayleigh_cells(edges, s):
    """Cell masses of the Rayleigh law of scale² `s` (0: all mass in the first cell);
    broadcasts, the cells on the last axis."""
    pos = s > 0
    inv = jnp.where(pos, 1.0 / jnp.where(pos, s, 1.0), 0.0)
    cdf = -jnp.expm1(-0.5 * edges * edges * inv)
    cdf = jnp.where(pos, cdf, jnp.where(edges > 0, 1.0, 0.0))
    return jnp.diff(cdf, axis=-1)


def _inside_cells(edges, r):
    """The fraction of each cell below level `r` (a linear, differentiable indicator)."""
    return jnp.clip((r - edges[:-1]) / (edges[1:] - edges[:-1]), 0.0, 1.0)


def _backward_chain(own_at, opp_at, kernels):
    """`(table, lag_o, lag_s)`: the envelope chain in its backward (function) form.

    With `G_j = diag(keep at sample j)` (the opposite wall's at odd `j`, wall `w`'s at even
    `j`) the survivors' law now is `π G_m K G_{m-1} … K G_1`, so `c_m = ⟨π, V⟩/⟨π, U⟩` with
    `V_L = G_L K V_{L-1}`, `V_0 = K(1 - keep_own)` (a crossing now) and `U` the same from
    `U_0 = 1`. These depend on the plant and the walls only, not on `t` or `Σ(t)`: no
    `t`-dependent operand enters the recursion, so for a time-invariant plant and fixed walls
    it is invariant across the solve (XLA's loop-invariant code motion takes it out of the
    solver's loop), and what each evaluation adds is one gather and a few vectors.

    - `table` `(m, n, 12)`: for a window of `L` full steps and a fraction `f` of sample
      `J = L + 1` (its kill and its move each weighted by `f`, the forward chain's linear
      ramps), `((1 - f) + f G_J) ∘ ((1 - f) V_L + f K V_L)` is a quadratic in `f` with the
      coefficients `(V_L, G_J V_L + K V_L, G_J K V_L)`; beyond the window nothing more.
    - `lag_o`, `lag_s`: what `"lookback"` conditions on, in the chain: sample 1 (opposite
      wall) inside, or sample 2 (wall `w`) inside and moved on.
    """
    m = len(kernels)

    def keep4(j):  # sample j's kill (odd j: the opposite wall), for V and U: (n, 4)
        kp = opp_at[j] if j % 2 == 1 else own_at[j]
        return jnp.concatenate([kp, kp], axis=1)

    # (n, 2): P(a_0 beyond wall w's level | a_1 = cell)
    exit_now = kernels[0] @ (1.0 - own_at[0])
    ones = jnp.ones_like(exit_now)
    VU0 = jnp.concatenate([exit_now, ones], axis=1)  # (n, 4): V, U per wall

    # Unrolled (a static Python loop: no loop in the compiled vector field that would
    # keep the invariant products inside the solver's loop).
    moved, kept, VU = [], [], VU0
    for j in range(1, m + 1):  # from sample j - 1 to sample j
        move = VU if j == 1 else kernels[j - 1] @ VU  # none between sample 1 and its kill
        VU = keep4(j) * move  # odd j: the opposite wall
        moved.append(move)
        kept.append(VU)
    prevs = [VU0] + kept[:-1]
    table = jnp.stack([jnp.concatenate(
        [p, keep4(j + 1) * p + mv, kp], axis=1)
        for j, (p, mv, kp) in enumerate(zip(prevs, moved, kept, strict=True))])
    Kexit = kernels[1 % m] @ exit_now
    k1, k2 = opp_at[1 % (m + 1)], own_at[2 % (m + 1)]
    lag_o = jnp.concatenate([VU0, k1 * exit_now, k1], axis=1)
    lag_s = jnp.concatenate([VU0, k2 * exit_now + Kexit, 1.0 + k2, k2 * Kexit, k2], axis=1)
    return table, lag_o, lag_s


class _ChainConstants(eqx.Module):
    """Plant constants of `DepletionHazard` (time-invariant plant): the look-back's, the
    coherence `ρ` over one step `τ_o` and the envelope scale `σ²` of the stationary plant,
    and the one-step kernel on the cells."""

    lookback: LookbackConstants
    rho: Float[Array, ""]
    scale: Float[Array, ""]
    kernel: Float[Array, "n n"]


class DepletionHazard(AbstractKinkedHazard):
    r"""`"lookback"` corrected for the depletion of the survivors' envelope: the look-back
    sees one previous crossing opportunity, a Markov chain of envelope samples sees the last
    `num_samples` of them.

    Survivors at `t` are the paths whose envelope stayed inside at *every* earlier
    opportunity; their envelope law is depleted near the walls, so fewer of them cross next
    than the one-step look-back counts (the over-count of `"lookback"` near stationarity).
    The envelope `a = |z|`, `z = y + iŷ`, sampled every `τ_o` (the previous opportunity of
    the opposite wall), is modelled as the Markov chain of the envelope of a circular
    complex Gaussian Markov signal, `z_{k+1} = ρ e^{iθ} z_k + √(1-ρ²) σ ξ` (`ρ`: the
    window's memory of the exact coherences, `_coherence`; Rician transitions), killed
    when a sample exceeds its wall's level
    (the walls alternate from sample to sample; a missing wall kills nothing). With
    `c_m = P(a_0 > r_w | a_1 < r_{w'}, a_2 < r_w, …, a_m inside)` (the chain's crossing
    probability of wall `w` now, given the last `m` samples inside) the hazard of wall `w` is

    $h_w = h_w^{\rm lookback} \, c_m / c_1$,

    the look-back's term (one opportunity back, the exact Gaussian geometry: moving walls,
    several modes) times the factor by which the longer history lowers it. `c_m ≤ c_1`
    in effect; the factor is clipped to `[0, 1]`, so `0 ≤ h ≤ "rice"`.

    - History: the samples at `t - kτ_o`, `k = 1…m`; one before the start `t0` kills
      nothing and does not move (linear ramps over one step keep `h` continuous in `t`),
      and the chain starts from the Rayleigh law of the envelope variance at
      `max(t0, t - mτ_o)` (from `Σ(t)` through the chain's own variance recursion). Without
      `t0` (`HazardInputs.t0 = None`) the whole window counts.
    - Time-varying plant: the cells of sample `j` in units of the true envelope variance
      `P_j` there (the true past covariance, RK4 backwards over the window), so each
      sample kills at its own level `|d|/√P_j`, every start law is the unit Rayleigh, and
      the move from sample `j + 1` to `j` has the coherence `ρ √(P_{j+1}/P_j)` (`ρ`, `τ`
      frozen at `t`; `_past_chain`). For a constant plant it is the chain above.
    - Numerics: `num_cells` cells on `[0, span]` (in `σ`), the kernel once in `init`
      (`num_samples` kernels per evaluation for a time-varying plant).
      The chain is evaluated in its backward (function) form: the products of the kernel
      and the walls' kills over the window depend on neither `t` nor `Σ(t)`, so for a
      time-invariant plant and fixed walls they are loop invariants of the solve (computed
      once by XLA's loop-invariant code motion); an evaluation adds a gather and three
      reductions of length `num_cells` (the same values as the forward chain).
    - Broad band (`ρ → 0`): `c_m = c_1`, so `h = "lookback"` (which tends to `"rice"`).
    """

    num_samples: int = eqx.field(static=True, default=40)
    num_cells: int = eqx.field(static=True, default=64)
    span: float = eqx.field(static=True, default=8.0)
    lookback: LookbackHazard = LookbackHazard()

    def __check_init__(self):
        for name in ("num_samples", "num_cells"):
            check_int(name, getattr(self, name))
        if not self.span > 0:
            raise ValueError(f"`span` must be positive, got {self.span}")

    def init(self, system: LinearSystem):
        state = self.lookback.init(system)
        if not isinstance(state, LookbackConstants):
            return state
        A = system.A.value
        rho, scale = _coherence(A, system.G.value, system.C, state.moments, state.tau[0],
                                 self.num_samples)
        edges = _cell_edges(self.num_cells, self.span, A.dtype)
        return _ChainConstants(state, rho, scale, _rician_kernel(rho, edges))

    def kinks(self, state, t0) -> Float[Array, " kinks"] | None:
        """Where the window's linear ramps (and the look-back's start) bend, for a
        time-invariant plant: `t0 + kτ_o`, `k = 0…m + 1`, and `t0 + τ_s`. A time-varying
        plant's `τ` follows the frozen plant at `t`: None."""
        if not isinstance(state, _ChainConstants):
            return None
        tau = state.lookback.tau
        k = jnp.arange(self.num_samples + 2, dtype=tau.dtype)
        return jnp.concatenate([t0 + k * tau[0], t0 + tau[1:]])

    def __call__(self, inputs: HazardInputs, walls: WallState, state) -> Float[Array, ""]:
        dtype = inputs.cov_y.dtype
        h_l, h_u, moments, rho, scale, K, tau, past = self._constants(inputs, walls, state)
        edges = _cell_edges(self.num_cells, self.span, dtype)
        ok = moments.valid & jnp.isfinite(rho) & (scale > 0)
        scale = jnp.where(ok, scale, 1.0)
        rho = jnp.where(ok, rho, 0.0)
        age, starts = self._window(inputs, moments, tau, rho, scale, past is not None)
        own_at, opp_at, kernels = self._kills(walls, edges, scale, K, past)
        table, lag_o, lag_s = _backward_chain(own_at, opp_at, kernels)
        factor = self._factor(table, lag_o, lag_s, age, starts, edges)
        factor = jnp.where(ok, factor, 1.0)
        return h_l * factor[0] + h_u * factor[1]

    def _constants(self, inputs: HazardInputs, walls: WallState, state):
        """`(h_L, h_U, moments, ρ, σ², K, τ, past)`: the look-back's wall terms and the
        (frozen) spectral moments, the chain's coherence `ρ`, envelope scale `σ²`, one-step
        kernel `K` and step `τ`; `past = (P, K_j)` of a time-varying plant (`_past_chain`;
        then `K` is None), None for a time-invariant one (the constants from `init`)."""
        if isinstance(state, _ChainConstants):
            h_l, h_u, moments = self.lookback.wall_terms(inputs, walls, state.lookback)
            return (h_l, h_u, moments, state.rho, state.scale, state.kernel,
                    state.lookback.tau[0], None)
        h_l, h_u, moments = self.lookback.wall_terms(inputs, walls, state)
        tau = jnp.pi / moments.centroid_frequency  # frozen: half a period
        rho, scale = _coherence(inputs.A, state.G(inputs.t), inputs.C, moments, tau,
                                self.num_samples)
        past = self._past_chain(inputs, state, moments, tau, rho)
        return h_l, h_u, moments, rho, scale, None, tau, past

    def _window(self, inputs: HazardInputs, moments: SpectralMoments, tau, rho, scale,
                time_varying: bool):
        """`(age, starts)`: the window's age `(t - t0)/τ` in steps (samples `k = 1…m` at
        `t - kτ`, sample `k` active after `t0`; `inf` without `t0`) and the chain's start
        variances `(3,)`, in `σ²`, of `c_m`, `c_o` and `c_s` (unit for a time-varying plant,
        whose cells are in units of the true envelope variance)."""
        dtype = inputs.cov_y.dtype
        m = self.num_samples
        if inputs.t0 is None:
            age = jnp.asarray(jnp.inf, dtype)
        else:
            age = (inputs.t - inputs.t0) / tau  # in steps
        if time_varying:
            return age, jnp.ones((3,), dtype)
        # Envelope variance (in σ²) at the window's start, from now by the chain's recursion
        # s(t - jτ) = 1 - (1 - s(t)) ρ^{-2j} (exact for the Markov signal), clipped at 0.
        ell = moments.quadrature
        s_now = 0.5 * (inputs.cov_y + ell @ inputs.cov @ ell) / scale
        back = jnp.minimum(jnp.where(jnp.isfinite(age), age, float(m)), float(m))
        log_rho = jnp.log(jnp.maximum(rho, jnp.finfo(dtype).tiny))
        s_start = jnp.maximum(1.0 - (1.0 - s_now) * jnp.exp(jnp.minimum(-2.0 * log_rho * back,
                                                                          30.0)), 0.0)

        def s_chain(j):  # the chain's own (unkilled) variance at sample j
            return 1.0 - (1.0 - s_start) * jnp.exp(2.0 * log_rho * jnp.maximum(back - j, 0.0))

        return age, jnp.stack([s_start, s_chain(1), s_chain(2)])

    def _kills(self, walls: WallState, edges, scale, K, past):
        """`(own_at, opp_at, kernels)`: per sample `j = 0…m` the kept fractions `(n, 2)` of
        the cells at wall `w`'s level and at the opposite wall's (columns: lower, upper
        wall), and the `m` kernels of the moves from sample `j + 1` to `j`.

        Time-invariant plant: cells in units of the stationary envelope scale, one kernel.
        Time-varying plant: cells at sample `j` in units of the true envelope variance
        there, `P_j` (from the true past covariance), so sample `j` kills at `|d| / √P_j`
        and the move from sample `j + 1` to `j` has the coherence `ρ √(P_{j+1}/P_j)` (the
        same Markov signal, changed variables: a growing variance is partly new, so the
        normalised envelope remembers less)."""
        dtype = edges.dtype
        m = self.num_samples
        big = jnp.asarray(2.0 * self.span, dtype)
        tiny = jnp.finfo(dtype).tiny

        def keeps_for(var):  # the kept fractions of the cells, own and opposite wall, (n, 2)
            pos = var > tiny
            inv_sd = jnp.where(pos, jax.lax.rsqrt(jnp.where(pos, var, 1.0)), 0.0)

            def level(d):
                r = jnp.where(jnp.isfinite(d), jnp.abs(d), 0.0) * inv_sd
                return jnp.where(jnp.isfinite(d) & pos, jnp.minimum(r, big), big)

            r_l, r_u = level(walls.lower), level(walls.upper)
            own = jnp.stack([r_l, r_u])  # wall w's level; rows: lower, upper
            opp = jnp.stack([r_u, r_l])
            return (jax.vmap(lambda r: _inside_cells(edges, r))(own).T,
                    jax.vmap(lambda r: _inside_cells(edges, r))(opp).T)

        if past is None:
            keep_own, keep_opp = keeps_for(scale)
            return [keep_own] * (m + 1), [keep_opp] * (m + 1), [K] * m
        P, K_steps = past
        own_all, opp_all = jax.vmap(keeps_for)(P)  # (m + 1, n, 2)
        return ([own_all[j] for j in range(m + 1)], [opp_all[j] for j in range(m + 1)],
                [K_steps[j] for j in range(m)])

    def _factor(self, table, lag_o, lag_s, age, starts, edges):
        """The factor `c_m / c_1` per wall `(2,)`, weighted by sample 1's active fraction and
        clipped to `[0, 1]`: what depends on `t`, the window's length and the chain's start
        laws, applied to the invariant tables of `_backward_chain`."""
        dtype = edges.dtype
        m = self.num_samples
        tiny = jnp.finfo(dtype).tiny
        age_c = jnp.clip(jnp.where(jnp.isfinite(age), age, float(m)), 0.0, float(m))
        L = jnp.minimum(jnp.floor(age_c).astype(jnp.int32), m - 1)
        f = age_c - L.astype(dtype)
        # `active[k-1]`: the fraction of sample k after t0 (index 1 clamps to 0 when m = 1).
        active = jnp.clip(age - jnp.arange(1, m + 1, dtype=dtype) + 1.0, 0.0, 1.0)
        a1, a2 = active[0], active[1]
        pis = _rayleigh_cells(edges[None, :], starts[:, None])  # (3, n)

        def given(num, w):  # Σ_k w_k ⟨π, V_k⟩ / Σ_k w_k ⟨π, U_k⟩ per wall
            num = w @ num.reshape(w.shape[0], 4)
            return num[:2] / jnp.maximum(num[2:], tiny)

        def quad(x):
            return jnp.stack([(1.0 - x) ** 2, x * (1.0 - x), x * x])

        def dot(pi, V):  # ⟨π, V⟩ as a reduction (fused: no small matrix product per call)
            return jnp.sum(pi[:, None] * V, axis=0)

        c_m = given(dot(pis[0], table[L]), quad(f))
        c_o = given(dot(pis[1], lag_o), jnp.stack([1.0 - a1, a1]))
        c_s = given(dot(pis[2], lag_s), quad(a2))
        c_1 = jnp.minimum(c_o, c_s)
        pos = c_1 > tiny
        ratio = jnp.where(pos, c_m / jnp.where(pos, c_1, 1.0), 1.0)
        return jnp.clip(a1 * ratio + (1.0 - a1), 0.0, 1.0)

    def _past_chain(self, inputs: HazardInputs, state: TimeVaryingPlant, moments, tau,
                    rho):
        """`(P, K)` of a time-varying plant: the envelope variance `P_j = E|z|²/2` at the
        samples `t - jτ`, `j = 0…m`, from the true past covariance (RK4 backwards from
        `Σ(t)` with the true `A(s), G(s)`, as `"lookback"`; `ŷ`'s projection frozen at
        `t`; the times clamped to the solve's start `t0`, before which samples kill
        nothing), and the kernels `K_j` of the moves from sample `j + 1` to `j`
        (coherence `ρ √(P_{j+1}/P_j)`, clipped to `[0, 1)`)."""
        dtype = inputs.cov_y.dtype
        m = self.num_samples
        ell = moments.quadrature
        C = inputs.C
        tiny = jnp.finfo(dtype).tiny
        edges = _cell_edges(self.num_cells, self.span, dtype)

        def env(S):
            return jnp.maximum(0.5 * (C @ S @ C + ell @ S @ ell), 0.0)

        def clamp(s):
            return s if inputs.t0 is None else jnp.maximum(s, inputs.t0)

        def step(S, j):
            s_hi = clamp(inputs.t - j * tau)
            s_lo = clamp(inputs.t - (j + 1.0) * tau)
            S, _ = backward_transition(state.A, state.G, s_hi, s_hi - s_lo, S,
                                        self.lookback.num_steps)
            S = (0.5 * (S + S.T)).astype(dtype)  # a plant of another dtype: Σ's
            return S, env(S)

        _, P_past = jax.lax.scan(step, inputs.cov, jnp.arange(m, dtype=dtype))
        P = jnp.concatenate([env(inputs.cov)[None], P_past])
        later, earlier = P[:-1], P[1:]
        ok = (later > tiny) & (earlier > tiny)
        ratio = jnp.where(ok, earlier / jnp.where(ok, later, 1.0), 0.0)
        kappa = jnp.clip(rho * jnp.sqrt(jnp.where(ok, ratio, 1.0)), 0.0, 1.0 - 1e-6)
        kappa = jnp.where(ok, kappa, 0.0)
        return P, jax.vmap(lambda r: _rician_kernel(r, edges))(kappa)


class AutoHazard(AbstractKinkedHazard):
    r"""`"auto"`: the recommended clumping hazard, today `DepletionHazard()` with its
    defaults: within 15 % of Monte Carlo on all 47 goal rows of
    `benchmarks/low_damping_accuracy.py`, including the part `held-aside-4`, drawn by a
    committed rule and run once after the method was frozen (worst 4.2 % there; 14.2 % over
    all parts), with no constant fitted to them. It costs about twice `"lookback"` (which is
    26 % to 41 % off on lightly damped two-wall rows near stationarity); see
    `docs/low_damping.md`."""

    depletion: DepletionHazard = DepletionHazard()

    def init(self, system: LinearSystem):
        return self.depletion.init(system)

    def kinks(self, state, t0) -> Float[Array, " kinks"] | None:
        return self.depletion.kinks(state, t0)

    def __call__(self, inputs: HazardInputs, walls: WallState, state) -> Float[Array, ""]:
        return self.depletion(inputs, walls, state)
